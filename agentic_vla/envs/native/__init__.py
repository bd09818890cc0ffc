"""The native control path: robosuite's OSC_POSE controller and Panda gripper ramp in compiled code.

robosuite runs its controller in Python at every one of the 25 physics substeps of a 20 Hz control
step, with two redundant ``mj_forward`` calls per substep around it; ``osc_step.c`` computes the
same torques after ``mj_step1`` of each substep and steps all 25 in one call. robosuite and LIBERO
still build the scenes, place objects, restore initial states, evaluate predicates and render.

The goal is computed in C too, once per control step, with robosuite's ``set_goal`` rules (its
action scaling, an all-zero rotation keeping the previous orientation goal, its float32 rotation
matrix); where the controller has position or orientation limits, absolute inputs or an overridden
method, robosuite's own ``set_goal`` runs instead. What stays in Python, once per control step: the
episode clock and LIBERO's object-state bookkeeping (``_post_process``).

Thread safety: the compiled step keeps no global state and MuJoCo's control callback is not used,
so separate environments may be stepped from separate threads; one environment must never be
stepped from two threads at once (MuJoCo's ``mjData`` is not thread-safe), and robosuite's Python
objects (controllers, grippers) are not either. The rollout engine runs one environment at a time
per worker process, which is the supported use.

The library is compiled with the system C compiler on first use (about a second) against the
headers and ``libmujoco`` of the installed ``mujoco`` wheel, and cached under
``$AGENTIC_VLA_CACHE`` (default ``~/.cache/agentic-vla``), keyed by the source, the compiler flags,
the MuJoCo version and the platform. ``ops/setup.sh`` builds it once.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

SOURCE = Path(__file__).with_name("osc_step.c")
ABI_VERSION = 3
MAX_ARM = 7
MAX_GRIP = 2
# No fused multiply-adds: the goal repeats robosuite's float32 and float64 roundings.
_CFLAGS = ("-O2", "-shared", "-fPIC", "-std=c99", "-ffp-contract=off")
_MJ_INT_RK4 = 1  # mjtIntegrator: mj_step1/mj_step2 are exact for Euler and the implicit integrators only


class NativeControlError(RuntimeError):
    """The native path cannot run this environment or could not be built here."""


class _Params(ctypes.Structure):
    _fields_ = [
        ("n_arm", ctypes.c_int),
        ("qpos_index", ctypes.c_int * MAX_ARM),
        ("qvel_index", ctypes.c_int * MAX_ARM),
        ("ctrl_index", ctypes.c_int * MAX_ARM),
        ("n_grip", ctypes.c_int),
        ("grip_ctrl_index", ctypes.c_int * MAX_GRIP),
        ("site", ctypes.c_int),
        ("kp", ctypes.c_double * 6),
        ("kd", ctypes.c_double * 6),
        ("torque_low", ctypes.c_double * MAX_ARM),
        ("torque_high", ctypes.c_double * MAX_ARM),
        ("initial_joint", ctypes.c_double * MAX_ARM),
        ("nullspace_kp", ctypes.c_double),
        ("grip_bias", ctypes.c_double * MAX_GRIP),
        ("grip_weight", ctypes.c_double * MAX_GRIP),
        ("grip_speed", ctypes.c_double),
        ("grip_direction", ctypes.c_double * MAX_GRIP),
        ("input_min", ctypes.c_double * 6),
        ("input_max", ctypes.c_double * 6),
        ("action_scale", ctypes.c_double * 6),
        ("input_transform", ctypes.c_double * 6),
        ("output_transform", ctypes.c_double * 6),
    ]


def cache_dir() -> Path:
    root = os.environ.get("AGENTIC_VLA_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "agentic-vla")
    return Path(root) / "native"


def _mujoco_paths() -> tuple[Path, Path, str]:
    import mujoco

    package = Path(mujoco.__file__).parent
    libs = sorted(package.glob("libmujoco.so*"))
    if not libs or not (package / "include" / "mujoco" / "mujoco.h").exists():
        raise NativeControlError(f"the mujoco package at {package} ships no libmujoco.so or headers")
    return package / "include", libs[0], mujoco.__version__


def library_path() -> Path:
    """Where the compiled library for this source, MuJoCo version and platform lives."""
    _include, lib, version = _mujoco_paths()
    key = hashlib.sha256(SOURCE.read_bytes() + f"|{version}|{lib.name}|{platform.machine()}|{_CFLAGS}".encode())
    key = key.hexdigest()
    return cache_dir() / f"avla_osc_{key[:16]}.so"


def build(force: bool = False) -> Path:
    """Compile the library if it is not cached yet; safe to call from several processes at once."""
    target = library_path()
    if target.exists() and not force:
        return target
    include, lib, _version = _mujoco_paths()
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise NativeControlError("no C compiler (cc or gcc) found to build the native control step; "
                                 "install one (Debian: apt-get install gcc) or use EnvConfig(control='robosuite')")
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target.parent / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if target.exists() and not force:
            return target
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
        os.close(fd)
        cmd = [compiler, *_CFLAGS, f"-I{include}", str(SOURCE), "-o", tmp,
               str(lib), f"-Wl,-rpath,{lib.parent}", "-lm"]
        try:
            result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.SubprocessError) as exc:
            os.unlink(tmp)
            raise NativeControlError(f"building the native control step failed: {compiler}: {exc}") from exc
        if result.returncode != 0:
            os.unlink(tmp)
            first = (result.stderr.strip().splitlines() or ["(no output)"])[0]
            raise NativeControlError(f"building the native control step failed: {first}")
        os.replace(tmp, target)
    return target


@lru_cache(maxsize=1)
def _library() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(build()))
    if lib.avla_abi_version() != ABI_VERSION:
        raise NativeControlError(f"{library_path()} has ABI {lib.avla_abi_version()}, expected {ABI_VERSION}")
    lib.avla_osc_step.restype = ctypes.c_int
    lib.avla_osc_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.POINTER(_Params), ctypes.c_void_p,
                                  ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p, ctypes.c_int,
                                  ctypes.c_void_p, ctypes.c_void_p]
    lib.avla_osc_goal.restype = ctypes.c_int
    lib.avla_osc_goal.argtypes = [ctypes.POINTER(_Params)] + [ctypes.c_void_p] * 5
    lib.avla_goal_orientation.restype = None
    lib.avla_goal_orientation.argtypes = [ctypes.c_void_p] * 3
    lib.avla_snapshot_size.restype = ctypes.c_int
    lib.avla_snapshot_size.argtypes = [ctypes.c_void_p]
    lib.avla_osc_control.restype = ctypes.c_int
    lib.avla_osc_control.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.POINTER(_Params), ctypes.c_void_p,
                                     ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p]
    return lib


def available() -> tuple[bool, str]:
    """(True, "") if the native path can run here, else (False, why)."""
    try:
        _library()
    except (NativeControlError, OSError) as exc:
        return False, str(exc)
    return True, ""


def unsupported_reason(raw: Any) -> str | None:
    """Why this robosuite environment's controller is not the one the compiled step implements."""
    from robosuite.controllers.osc import OperationalSpaceController
    from robosuite.models.grippers.panda_gripper import PandaGripper

    robots = getattr(raw, "robots", ())
    if len(robots) != 1:
        return f"{len(robots)} robots (the native step drives one arm)"
    robot = robots[0]
    c = robot.controller
    if not isinstance(c, OperationalSpaceController):
        return f"controller {type(c).__name__} (the native step implements OSC_POSE)"
    if c.impedance_mode != "fixed" or not c.use_ori or not c.uncoupling:
        return "an OSC variant other than fixed-impedance pose control with uncoupled position/orientation"
    if c.interpolator_pos is not None or c.interpolator_ori is not None:
        return "an OSC goal interpolator"
    if len(c.qvel_index) > MAX_ARM:
        return f"{len(c.qvel_index)} arm joints (at most {MAX_ARM})"
    gripper = getattr(robot, "gripper", None)
    if gripper is None or type(gripper).format_action is not PandaGripper.format_action or gripper.dof != 1 \
            or len(gripper.actuators) != 2:
        return f"gripper {type(gripper).__name__} (the native step implements the Panda gripper's ramp)"
    if raw.sim.model.opt.integrator == _MJ_INT_RK4:
        return "the RK4 integrator (the native step splits each substep as mj_step1/mj_step2)"
    return None


@lru_cache(maxsize=1)
def _goal_orientation_matches_robosuite() -> bool:
    """Whether the compiled goal orientation is robosuite's here: its float32 steps are those of
    robosuite's numba-compiled quat2mat with this BLAS's sdot (the pure-Python one rounds otherwise)."""
    from robosuite.utils.control_utils import set_goal_orientation

    lib, rng, goal = _library(), np.random.default_rng(0), np.zeros((3, 3))
    for k in range(200):
        delta = rng.uniform(-0.6, 0.6, 3) * (1e-4 if k % 4 == 0 else 1.0)
        current = np.linalg.qr(rng.normal(size=(3, 3)))[0].copy()
        lib.avla_goal_orientation(delta.ctypes.data, current.ctypes.data, goal.ctypes.data)
        if not np.abs(goal - set_goal_orientation(delta, current)).max() <= 1e-12:
            return False
    return True


def goal_fallback_reason(controller: Any) -> str | None:
    """Why robosuite's own ``set_goal`` must compute this controller's goal (None: the compiled one can)."""
    from robosuite.controllers.base_controller import Controller
    from robosuite.controllers.osc import OperationalSpaceController

    c, cls = controller, type(controller)
    if (cls.set_goal is not OperationalSpaceController.set_goal or cls.scale_action is not Controller.scale_action
            or cls.update is not Controller.update or {"set_goal", "scale_action", "update"} & vars(c).keys()):
        return "an overridden set_goal, scale_action or update"
    if not c.use_delta:
        return "absolute (non-delta) inputs"
    if c.position_limits is not None or c.orientation_limits is not None:
        return "position or orientation limits"
    if not _goal_orientation_matches_robosuite():
        return "robosuite's quat2mat rounding otherwise than the compiled goal (numba disabled?)"
    return None


def _memoize_joint_addresses(model: Any) -> None:
    """Remember robosuite's ``get_joint_qpos_addr`` answers on this model wrapper: LIBERO's
    ``_post_process`` looks joints up by name every step, and a compiled model's joint addresses
    never change (a rebuilt sim comes with a new wrapper, and so with an empty memo)."""
    if "get_joint_qpos_addr" in vars(model):
        return
    lookup, memo = model.get_joint_qpos_addr, {}

    def get_joint_qpos_addr(name):
        try:
            return memo[name]
        except KeyError:
            memo[name] = address = lookup(name)
            return address

    model.get_joint_qpos_addr = get_joint_qpos_addr


class NativeOSC:
    """Steps one robosuite environment with the compiled controller; re-``bind`` after every reset.

    ``step`` does what robosuite's ``env.step`` does to the simulation (25 substeps of control and
    physics, the episode clock, LIBERO's ``_post_process``) and leaves positions, velocities,
    camera poses and contacts current (forces, accelerations and sensor data are the last
    substep's), but updates no observables and renders nothing: the caller reads what it needs.

    The first substep of a step reuses the previous step's closing kinematics and contacts where
    the state is still the one they were computed on (``osc_step.c`` checks the positions);
    ``invalidate`` after anything else that may have changed the model or state, and ``bind``
    does so too. ``reuse_position = False`` recomputes them every time (tests compare the two).

    The goal is compiled too (``goal_fallback`` says why not, where robosuite's ``set_goal`` runs):
    it reads the controller's action scaling at ``bind``, so bind again after changing those.
    """

    reuse_position = True
    goal_in_c = True  # False: robosuite's set_goal computes every goal (tests compare the two)

    def __init__(self, raw: Any) -> None:
        reason = unsupported_reason(raw)
        if reason is not None:
            raise NativeControlError(f"the native control step does not support {reason}; "
                                     "use EnvConfig(control='robosuite')")
        self.lib = _library()
        self.raw = raw
        self.params = _Params()
        self._params_ref = ctypes.byref(self.params)
        self.nstep = int(raw.control_timestep / raw.model_timestep)  # robosuite's own substep count
        # The goal handed to (or computed by) the compiled step, copied here each step (fixed addresses).
        self._goal_pos, self._goal_ori = np.zeros(3), np.zeros((3, 3))
        self._goal_pos_ptr, self._goal_ori_ptr = self._goal_pos.ctypes.data, self._goal_ori.ctypes.data
        self._action, self._grip = np.zeros(7), np.zeros(MAX_GRIP)  # the step's action and gripper ramp
        self._action_ptr, self._grip_ptr = self._action.ctypes.data, self._grip.ctypes.data
        self.bind()

    def bind(self) -> None:
        """Read indices, gains and limits from the current sim, robot and controller."""
        raw = self.raw
        robot = raw.robots[0]
        c, gripper, model = robot.controller, robot.gripper, raw.sim.model
        p = self.params
        n = len(c.qvel_index)
        p.n_arm = n
        for i in range(n):
            p.qpos_index[i] = int(c.qpos_index[i])
            p.qvel_index[i] = int(c.qvel_index[i])
            p.ctrl_index[i] = int(robot._ref_joint_actuator_indexes[i])
            p.initial_joint[i] = float(c.initial_joint[i])
        low, high = robot.torque_limits
        for i in range(n):
            p.torque_low[i], p.torque_high[i] = float(low[i]), float(high[i])
        for i in range(6):
            p.kp[i], p.kd[i] = float(c.kp[i]), float(c.kd[i])
        p.site = int(model.site_name2id(c.eef_name))
        p.nullspace_kp = 10.0  # robosuite's nullspace_torques(joint_kp=10)
        actuators = [model.actuator_name2id(a) for a in gripper.actuators]
        p.n_grip = len(actuators)
        ranges = np.asarray(model.actuator_ctrlrange[actuators], dtype=np.float64)
        for g, idx in enumerate(actuators):
            p.grip_ctrl_index[g] = int(idx)
            p.grip_bias[g] = 0.5 * (ranges[g, 1] + ranges[g, 0])
            p.grip_weight[g] = 0.5 * (ranges[g, 1] - ranges[g, 0])
        p.grip_direction[0], p.grip_direction[1] = -1.0, 1.0
        p.grip_speed = float(gripper.speed)
        self.goal_fallback = goal_fallback_reason(c)
        if self.goal_fallback is None:
            if c.action_scale is None:  # what scale_action computes on its first call
                c.action_scale = abs(c.output_max - c.output_min) / abs(c.input_max - c.input_min)
                c.action_output_transform = (c.output_max + c.output_min) / 2.0
                c.action_input_transform = (c.input_max + c.input_min) / 2.0
            for name, values in (("input_min", c.input_min), ("input_max", c.input_max),
                                 ("action_scale", c.action_scale), ("input_transform", c.action_input_transform),
                                 ("output_transform", c.action_output_transform)):
                getattr(p, name)[:] = np.broadcast_to(np.asarray(values, dtype=np.float64), (6,))
        self.controller, self.gripper = c, gripper
        self.model_ptr = raw.sim.model._model._address
        self.data_ptr = raw.sim.data._data._address
        self.data = raw.sim.data._data
        _memoize_joint_addresses(raw.sim.model)
        # Views into this mjData's buffers, which live as long as it does (a rebuild binds again).
        self._site_xpos, self._site_xmat = self.data.site_xpos, self.data.site_xmat
        self._snapshot = np.zeros(self.lib.avla_snapshot_size(self.model_ptr))
        self._snapshot_ptr = self._snapshot.ctypes.data
        # [the snapshot describes the current state, steps that reused it so far] (osc_step.c)
        self._reuse = np.zeros(2, dtype=np.intc)
        self._reuse_ptr = self._reuse.ctypes.data

    def invalidate(self) -> None:
        """The next step computes its first substep's position stage afresh."""
        self._reuse[0] = 0

    @property
    def reused_steps(self) -> int:
        """Steps since the last bind whose first substep reused the previous step's position stage."""
        return int(self._reuse[1])

    def control(self, goal_pos: np.ndarray, goal_ori: np.ndarray, gripper_command: float,
                gripper_state: np.ndarray) -> np.ndarray:
        """The controller alone on the current (forwarded) data: writes and returns ``ctrl``.
        For checking it against robosuite's own controller; stepping uses ``step``."""
        goal_pos = np.ascontiguousarray(goal_pos, dtype=np.float64)
        goal_ori = np.ascontiguousarray(goal_ori, dtype=np.float64).reshape(9)
        if gripper_state.dtype != np.float64 or not gripper_state.flags.c_contiguous or gripper_state.shape != (2,):
            raise ValueError("gripper_state must be a contiguous float64 array of 2 values (updated in place)")
        if not self.lib.avla_osc_control(self.model_ptr, self.data_ptr, ctypes.byref(self.params), goal_pos.ctypes.data,
                                         goal_ori.ctypes.data, float(gripper_command), gripper_state.ctypes.data):
            raise NativeControlError("the OSC controller met a singular matrix")
        return np.array(self.raw.sim.data.ctrl)

    def goal(self, action: np.ndarray, ee_pos: np.ndarray, ee_ori: np.ndarray,
             previous_ori: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The compiled goal (position, orientation matrix) for ``action[:6]`` at this pose, as
        robosuite's ``set_goal`` would set it with ``previous_ori`` as the current orientation goal."""
        action = np.ascontiguousarray(action[:6], dtype=np.float64)
        goal_pos, goal_ori = np.zeros(3), np.array(previous_ori, dtype=np.float64, order="C")
        ee_pos = np.ascontiguousarray(ee_pos, dtype=np.float64)
        ee_ori = np.ascontiguousarray(ee_ori, dtype=np.float64)
        self.lib.avla_osc_goal(self._params_ref, action.ctypes.data, ee_pos.ctypes.data, ee_ori.ctypes.data,
                               goal_pos.ctypes.data, goal_ori.ctypes.data)
        return goal_pos, goal_ori

    def step(self, action: np.ndarray) -> None:
        raw, c = self.raw, self.controller
        raw.timestep += 1
        # robosuite's set_goal reads the pose its update() caches; the data is forwarded, so the
        # pose is the current one and update() itself (a forward, Jacobians, mass matrix) is skipped.
        site = self.params.site
        c.ee_pos = np.array(self._site_xpos[site])
        c.ee_ori_mat = np.array(self._site_xmat[site].reshape(3, 3))
        c.new_update = False
        # Limits or absolute inputs set since bind() also leave the goal to robosuite.
        in_c = (self.goal_in_c and self.goal_fallback is None and c.use_delta and c.position_limits is None
                and c.orientation_limits is None)
        if in_c:
            self._action[:] = action[:7]
            self._goal_ori[:] = c.goal_ori  # kept where the rotation is zero, whoever set it last
            action_ptr = self._action_ptr
        else:
            c.set_goal(action[:6])
            self._goal_pos[:] = c.goal_pos
            self._goal_ori[:] = c.goal_ori
            action_ptr = None
        # The ramp starts as zeros(dof) and broadcasts to one value per finger on first use.
        grip = self._grip[:self.params.n_grip]
        grip[:] = self.gripper.current_action
        if not self.reuse_position:
            self._reuse[0] = 0
        failed = self.lib.avla_osc_step(self.model_ptr, self.data_ptr, self._params_ref, action_ptr,
                                        self._goal_pos_ptr, self._goal_ori_ptr, float(action[6]), self._grip_ptr,
                                        self.nstep, self._snapshot_ptr, self._reuse_ptr)
        if in_c:  # what set_goal leaves on the controller (fresh arrays, as it makes)
            c.goal_pos = self._goal_pos.copy()
            c.goal_ori = self._goal_ori.copy()
        self.gripper.current_action = grip.copy()
        c.new_update = True  # a later robosuite-side update() must re-read the sim
        raw.cur_time += raw.control_timestep
        post_process = getattr(raw, "_post_process", None)
        if post_process is not None:
            post_process()
        if failed:
            raise NativeControlError(f"the OSC controller met a singular matrix in {failed} of {self.nstep} "
                                     "substeps (arm at a singularity); use EnvConfig(control='robosuite')")


def main() -> int:
    """``python -m agentic_vla.envs.native``: build (or rebuild with --force) and print the path."""
    force = "--force" in sys.argv[1:]
    try:
        print(build(force=force))
    except NativeControlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
