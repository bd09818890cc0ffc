"""Waypoint machinery for scripted experts: phases composed into a state machine.

An expert is a list of phases run in order; each phase emits actions until it is done (or runs
out of steps, then the next phase starts anyway), and a ``WaypointExpert`` plays the list:

    from agentic_vla.experts.primitives import (CLOSE, OPEN, CarryTo, Hold, MoveTo, WaypointExpert,
                                                above, relative)

    def plan(ctx):                          # called at every reset, may read ctx.priv
        can = "alphabet soup"
        return [
            MoveTo("hover", above(can, 0.10)),                       # tracks the object
            MoveTo("descend", above(can, 0.01), tol=0.006),
            Hold("close", steps=12, gripper=CLOSE),
            MoveTo("lift", relative((0, 0, 0.12)), gripper=CLOSE),
            CarryTo("carry", can, above("basket", 0.12)),            # moves the *object* there
            Hold("release", steps=10, gripper=OPEN),
        ]
    expert = WaypointExpert(plan)

The macros ``pick(obj, grasp)`` and ``place(obj, goal)`` return those phase lists (with a retry
when the object is not in the hand after the lift, and a level transit at the lift height);
``centre_grasp`` and ``object_box`` derive grasp points and finger headings from an object's
collision geometry, ``scene_boxes`` lists the obstacles.

Conventions (PLATFORM.md, measured on robosuite 1.4.0 OSC_POSE):
- Position and rotation deltas are in the world frame. A unit position action settles at
  ~12.5 mm/step, and the response is linear, so ``a = gain * (target - eef)`` with gain 10 is a
  well-damped P controller (10 cm away -> full speed, 1 cm -> 1.2 mm/step); ``MoveTo`` adds an
  integral term near the goal because a held object's weight leaves the arm short.
- Sideways motion sags z and lets the orientation drift, so every phase holds the orientation
  ``ctx.target_rot`` (3x3, world) with a rotation-vector feedback and tracks a full 3-D target.
  It starts straight down at the reset heading; ``SetHeading``/``fingers_along`` change the
  heading, ``TurnTo`` makes large reorientations (e.g. pointing the hand at a door).
- The Panda's fingers open along the gripper's x axis; ``yaw_of`` is that axis' heading.
- Gripper: +1 (``CLOSE``) closes, -1 (``OPEN``) opens; it takes ~10 steps either way.

Targets are either fixed 3-vectors or callables ``ctx -> (3,)`` evaluated every step, so a hover
point follows an object that is still settling. ``relative(offset)`` is a target taken once at a
phase's start relative to the gripper (lift, push, pull).

For articulated objects: ``MoveTo(..., until=lambda ctx: ctx.priv.joint_qpos(j) < -0.14)`` pulls
until a drawer is open; ``RotateZ`` turns the gripper about world z with its position held
(knobs); ``TurnAbout`` swings it about any axis through a pivot (a grasped lever or a hinged
door: follow the joint's circle instead of fighting it); ``push(direction, distance)`` moves
along a direction; ``RetryIf`` jumps back to a named phase when a check fails.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence, Union

import numpy as np
from robosuite.utils import transform_utils as T

from agentic_vla.experts.base import ScriptedExpert

OPEN = -1.0
CLOSE = 1.0
POS_GAIN = 10.0  # action per metre of position error (saturates at 10 cm)
ROT_GAIN = 3.0  # action per radian of orientation error (a unit action is ~0.5 rad commanded)
# Largest rotation action while holding a heading. OSC_POSE takes deltas, so the lateral drift a fast
# wrist turn throws the hand into stays until corrected, and it depends on the arm's motion, which
# no observation shows (results/bc_recipe).
ROT_SPEED = 0.3

Target = Union[Sequence[float], np.ndarray, Callable[["Context"], np.ndarray]]


# ---------------------------------------------------------------------- rotation helpers (xyzw)
def quat_to_mat(q: np.ndarray) -> np.ndarray:
    return T.quat2mat(np.asarray(q, dtype=np.float64))


def mat_to_rotvec(m: np.ndarray) -> np.ndarray:
    """Axis times angle (radians) of a rotation matrix."""
    return np.asarray(T.quat2axisangle(T.mat2quat(m)))


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(m: np.ndarray) -> float:
    """Heading of a gripper: angle of its x axis (the axis the fingers open along) in world xy."""
    return float(np.arctan2(m[1, 0], m[0, 0]))


def down_rot(yaw: float) -> np.ndarray:
    """The gripper pointing straight down (approach axis = world -z), fingers opening along yaw.

    Columns are the gripper's x (finger axis), y and z (approach) axes in world coordinates; the
    Panda's fingers open along its x axis, in robosuite's tasks and LIBERO alike.
    """
    x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], axis=1)


def fingers_along(axis: np.ndarray, current_yaw: float) -> np.ndarray:
    """A down-pointing orientation whose fingers open along the horizontal ``axis``.

    The gripper is symmetric under a half turn, so of the two headings the one nearer to
    ``current_yaw`` is taken: never more than a quarter turn of the wrist.
    """
    yaw = float(np.arctan2(axis[1], axis[0]))
    delta = (yaw - current_yaw + np.pi / 2) % np.pi - np.pi / 2
    return down_rot(current_yaw + delta)


def grip_axis(box: "ObjectBox", current_yaw: float, square_within: float = 0.2) -> np.ndarray:
    """The horizontal axis the fingers close along: the box's thin one, or, where its footprint is
    square within ``square_within`` (relative), whichever needs the smaller wrist turn.

    robosuite draws a cube's sides independently (Lift: 20-22 mm half widths), so "the thin side" of
    a near-square box is set by a millimetre that no observation shows, and the same scene then
    asks for turns a quarter turn apart; for such a box either side fits the hand.
    """
    thin, w_thin, long_, w_long = box.horizontal_axes()
    if w_long - w_thin > square_within * w_thin:
        return thin

    def turn(axis: np.ndarray) -> float:
        return abs((float(np.arctan2(axis[1], axis[0])) - current_yaw + np.pi / 2) % np.pi - np.pi / 2)

    return min((thin, long_), key=turn)


def orientation_action(current: np.ndarray, target: np.ndarray, gain: float = ROT_GAIN,
                       speed: float | None = None) -> np.ndarray:
    """Rotation part of an action that turns orientation matrix ``current`` toward ``target``.

    OSC_POSE applies a rotation delta on the left (world frame): goal = R(delta) @ current, so the
    error to correct is target @ current.T expressed as a rotation vector. ``speed`` caps the
    largest component, scaling the vector so that the turn keeps its axis; without it each
    component is clipped to the action range.
    """
    a = gain * mat_to_rotvec(target @ current.T)
    return np.clip(a, -1.0, 1.0) if speed is None else _capped(a, speed)


def _capped(a: np.ndarray, speed: float) -> np.ndarray:
    """``a`` scaled down, direction kept, so that its largest component is at most ``speed``."""
    peak = np.max(np.abs(a))
    return a * (speed / peak) if peak > speed else a


def position_action(eef: np.ndarray, target: np.ndarray, gain: float = POS_GAIN,
                    speed: float = 1.0, bias: np.ndarray | None = None) -> np.ndarray:
    """P-control toward ``target``, scaled (not clipped per axis) so the path stays straight."""
    a = gain * (np.asarray(target, dtype=np.float64) - eef)
    if bias is not None:
        a = a + bias
    return _capped(a, speed)


# ---------------------------------------------------------------------- the context phases share
@dataclass
class Context:
    """What every phase reads: the env, its privileged state, and the orientation to hold."""

    env: Any
    target_rot: np.ndarray  # 3x3 world orientation the gripper holds; turns and headings change it
    memory: dict = field(default_factory=dict)  # scratch space phases may share (offsets, counts)

    @property
    def priv(self):
        return self.env.privileged

    def eef(self) -> np.ndarray:
        return self.priv.eef_pos()

    def eef_rot(self) -> np.ndarray:
        return quat_to_mat(self.priv.eef_quat())

    def action(self, target_pos: np.ndarray, gripper: float, gain: float = POS_GAIN,
               speed: float = 1.0, bias: np.ndarray | None = None) -> np.ndarray:
        """The 7-dim action that moves toward ``target_pos`` holding ``target_rot``.

        ``bias`` is added to the position command before the speed limit (an integral term)."""
        a = np.zeros(7)
        a[:3] = position_action(self.eef(), target_pos, gain, speed, bias)
        a[3:6] = orientation_action(self.eef_rot(), self.target_rot, speed=ROT_SPEED)
        a[6] = gripper
        return a


@dataclass(frozen=True)
class ObjectBox:
    """An object's collision geometry as a box in its own body frame, in world terms now.

    ``rot`` columns are the body's axes in the world; ``half`` the half extents along them;
    ``center`` the box centre (often not the body origin: meshes sit off-centre).
    """

    center: np.ndarray
    half: np.ndarray
    rot: np.ndarray

    @property
    def top(self) -> float:
        return float(self.center[2] + np.abs(self.rot[2]) @ self.half)

    @property
    def bottom(self) -> float:
        return float(self.center[2] - np.abs(self.rot[2]) @ self.half)

    def horizontal_axes(self) -> tuple[np.ndarray, float, np.ndarray, float]:
        """(thin axis, its half width, long axis, its half width) in the world xy plane."""
        spans = []
        for i in range(3):
            axis = self.rot[:, i]
            if abs(axis[2]) < 0.7:  # a horizontal body axis (objects stand or lie on a face)
                spans.append((self.half[i], axis[:2] / np.linalg.norm(axis[:2])))
        spans.sort(key=lambda s: s[0])
        (w_thin, thin), (w_long, long_) = spans[0], spans[-1]
        return thin, float(w_thin), long_, float(w_long)


def object_box(ctx: Context, obj: str) -> ObjectBox:
    """Bound the collision geoms of ``obj`` (and its child bodies) in the object's body frame.

    Uses MuJoCo's per-geom local bounding boxes (``model.geom_aabb``), so it works the same for
    primitive and mesh objects in robosuite and LIBERO.
    """
    sim = ctx.env.raw.sim
    model, data = sim.model, sim.data
    root = model.body_name2id(ctx.priv.object_model(obj).root_body)
    bodies = {root} | {b for b in range(model.nbody) if _descends_from(model, b, root)}
    rot = np.array(data.body_xmat[root]).reshape(3, 3)
    origin = np.array(data.body_xpos[root])
    corners = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] not in bodies or (model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0):
            continue
        c, h = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        g_rot = np.array(data.geom_xmat[g]).reshape(3, 3)
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        world = data.geom_xpos[g] + (c + signs * h) @ g_rot.T
        corners.append((world - origin) @ rot)  # into the object's body frame
    pts = np.concatenate(corners)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return ObjectBox(origin + rot @ ((lo + hi) / 2), (hi - lo) / 2, rot)


# Fingers are ~5 cm long: grasping deeper than this below an object's top brings the hand down
# onto it, so tall objects are held near the top.
MAX_GRASP_DEPTH = 0.025


def on_object(obj: str, offset: np.ndarray) -> Callable[[Context], np.ndarray]:
    """A point fixed to a (possibly moving) object: its origin plus a world-frame offset."""
    offset = np.asarray(offset, dtype=np.float64)
    return lambda ctx: ctx.priv.object_pos(obj) + offset


def centre_grasp(ctx: Context, obj: str, max_depth: float = MAX_GRASP_DEPTH) -> Callable[[Context], np.ndarray]:
    """Where to close on an object narrower than the open hand: the middle of its box, but at
    most ``max_depth`` below its top. Returns a target that follows the object."""
    box = object_box(ctx, obj)
    point = box.center.copy()
    point[2] = max(box.center[2], box.top - max_depth)
    return on_object(obj, point - ctx.priv.object_pos(obj))


def scene_boxes(ctx: Context, exclude: Sequence[str] = ()) -> list[ObjectBox]:
    """Every collision geom of the scene as a box (world pose), except the robot's and those of
    the objects named in ``exclude``: the obstacles a hand must keep clear of."""
    sim = ctx.env.raw.sim
    model, data = sim.model, sim.data
    skip = {model.body_name2id(ctx.priv.object_model(n).root_body) for n in exclude}
    boxes = []
    for g in range(model.ngeom):
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue
        body = int(model.geom_bodyid[g])
        name = model.body_id2name(body) or ""
        if body == 0 or name.startswith(("robot0", "gripper0", "mount0")) or body in skip \
                or any(_descends_from(model, body, root) for root in skip):
            continue
        rot = np.array(data.geom_xmat[g]).reshape(3, 3)
        c, h = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        boxes.append(ObjectBox(np.array(data.geom_xpos[g]) + rot @ c, np.array(h), rot))
    return boxes


def _descends_from(model, body: int, root: int) -> bool:
    while body > 0:
        body = model.body_parentid[body]
        if body == root:
            return True
    return False


def resolve(target: Target, ctx: Context) -> np.ndarray:
    return np.asarray(target(ctx) if callable(target) else target, dtype=np.float64)


# ---------------------------------------------------------------------- target builders
def above(obj: str, dz: float, dxy: Sequence[float] = (0.0, 0.0)) -> Callable[[Context], np.ndarray]:
    """A point ``dz`` above an object's origin (its body frame origin, not its top), shifted by dxy."""
    return on_object(obj, np.array([dxy[0], dxy[1], dz]))


def at_site(site: str, offset: Sequence[float] = (0.0, 0.0, 0.0)) -> Callable[[Context], np.ndarray]:
    offset = np.asarray(offset, dtype=np.float64)
    return lambda ctx: ctx.priv.site_pos(site) + offset


@dataclass(frozen=True)
class relative:
    """A target given relative to the gripper position at the phase's start (lift, push, pull)."""

    offset: Sequence[float]


# ---------------------------------------------------------------------- phases
class Phase:
    """One step of a plan. ``step`` returns an action, or None when the phase is finished.

    ``max_steps`` bounds every phase: a phase that times out ends and the plan moves on, because
    a stalled expert (object slipped, target unreachable) should fail fast rather than burn the
    episode; ``RetryIf`` is the place to react to such failures.
    """

    # A phase whose length is its timer (a Hold) ends on time by design; any other phase that runs
    # out of steps ended without its condition, and the plan after it no longer matches the scene.
    ends_on_time = False

    def __init__(self, name: str, max_steps: int) -> None:
        self.name = name
        self.max_steps = max_steps
        self.t = 0
        self.timed_out = False

    def start(self, ctx: Context) -> None:
        self.t = 0
        self.timed_out = False

    def finished(self, ctx: Context) -> bool:
        return False

    def action(self, ctx: Context) -> np.ndarray:
        raise NotImplementedError

    def step(self, ctx: Context) -> np.ndarray | None:
        if self.t >= self.max_steps:
            self.timed_out = self.max_steps > 0 and not self.ends_on_time
            return None
        if self.finished(ctx):
            return None
        self.t += 1
        return self.action(ctx)


class MoveTo(Phase):
    """Move the gripper to a target (tracked every step) with the orientation held.

    Done when within ``tol`` metres of the target, or when ``until(ctx)`` is true (e.g. a joint
    reached its goal), or, with ``stall_steps``, when the gripper has moved less than
    ``stall_tol`` metres over the last ``stall_steps`` steps (blocked: set down on something
    the ``until`` check does not see). ``speed`` caps the largest action component (1.0 ~ 12.5
    mm/step).

    An integral term removes the last centimetres of error: OSC_POSE does not compensate a held
    object's weight or friction, and the P-command alone stalled ~2 cm short with a bowl in hand.
    """

    KI = 1.5  # action per metre of error accumulated per step
    I_MAX = 0.5  # cap on the integral's share of the action (anti wind-up)
    I_ZONE = 0.06  # metres: the integral runs only this close to the goal

    def __init__(self, name: str, target: Target | relative, gripper: float = OPEN, tol: float = 0.01,
                 max_steps: int = 60, speed: float = 1.0, gain: float = POS_GAIN,
                 until: Callable[[Context], bool] | None = None, stall_steps: int = 0,
                 stall_tol: float = 0.002) -> None:
        super().__init__(name, max_steps)
        self.target, self.gripper, self.tol = target, gripper, tol
        self.speed, self.gain, self.until = speed, gain, until
        self.stall_steps, self.stall_tol = stall_steps, stall_tol
        self._fixed: np.ndarray | None = None
        self._integral = np.zeros(3)
        self._trail: list[np.ndarray] = []

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        self._integral = np.zeros(3)
        self._trail = []
        if isinstance(self.target, relative):
            self._fixed = ctx.eef() + np.asarray(self.target.offset, dtype=np.float64)

    def goal(self, ctx: Context) -> np.ndarray:
        return self._fixed if self._fixed is not None else resolve(self.target, ctx)

    def _stalled(self, ctx: Context) -> bool:
        if not self.stall_steps:
            return False
        self._trail = [*self._trail[-self.stall_steps:], ctx.eef()]
        return (self.t > self.stall_steps
                and float(np.linalg.norm(self._trail[-1] - self._trail[0])) < self.stall_tol)

    def finished(self, ctx: Context) -> bool:
        if self._stalled(ctx):
            return True
        if self.until is not None:
            return bool(self.until(ctx))
        return float(np.linalg.norm(self.goal(ctx) - ctx.eef())) < self.tol

    def action(self, ctx: Context) -> np.ndarray:
        goal = self.goal(ctx)
        error = goal - ctx.eef()
        if np.linalg.norm(error) < self.I_ZONE:  # integrate only near the goal: no overshoot from afar
            self._integral = np.clip(self._integral + self.KI * error, -self.I_MAX, self.I_MAX)
        return ctx.action(goal, self.gripper, self.gain, self.speed, bias=self._integral)


def push(name: str, direction: Sequence[float], distance: float, gripper: float = CLOSE,
         speed: float = 0.5, max_steps: int = 80, until: Callable[[Context], bool] | None = None) -> MoveTo:
    """Move ``distance`` metres along ``direction`` from where the phase starts (push or pull)."""
    d = np.asarray(direction, dtype=np.float64)
    return MoveTo(name, relative(d / np.linalg.norm(d) * distance), gripper=gripper, tol=0.005,
                  max_steps=max_steps, speed=speed, until=until)


class Hold(Phase):
    """Keep the gripper where the phase started, commanding the fingers, for at most ``steps`` steps.

    Closing (``gripper=CLOSE``) and releasing (``OPEN``) are Holds; so is waiting for an object to
    settle (``settle=False``: the full ``steps``). A finger Hold ends as soon as the fingers have
    moved and stopped (gap change under ``settle_tol`` metres over the last step, after
    ``min_steps``), or have not moved within ``ramp_steps``: a fixed timer leaves states where the
    fingers are already still and the expert sometimes waits, sometimes moves on, which a policy
    that sees only the state cannot imitate. Fingers squeezing an object stay put for several steps
    after the command to open (robosuite ramps the finger command), so "still" alone would end a
    release before it starts and carry the object away in a hand that is only beginning to open.
    """

    ends_on_time = True

    def __init__(self, name: str, steps: int, gripper: float, settle: bool = True, min_steps: int = 3,
                 settle_tol: float = 5e-4, ramp_steps: int = 8) -> None:
        super().__init__(name, steps)
        self.gripper = gripper
        self.settle, self.min_steps, self.settle_tol = settle, min_steps, settle_tol
        self.ramp_steps = ramp_steps
        self._pos: np.ndarray | None = None
        self._gaps: list[float] = []

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        self._pos = ctx.eef()
        self._gaps = []

    def finished(self, ctx: Context) -> bool:
        if not self.settle:
            return False
        qpos = np.asarray(ctx.priv.gripper_qpos(), dtype=np.float64)
        self._gaps.append(float(qpos[0] - qpos[-1]) if qpos.size > 1 else float(qpos[0]))
        if self.t < self.min_steps or len(self._gaps) < 2 or abs(self._gaps[-1] - self._gaps[-2]) >= self.settle_tol:
            return False
        moved = abs(self._gaps[-1] - self._gaps[0]) >= 2 * self.settle_tol
        return moved or self.t >= self.ramp_steps

    def action(self, ctx: Context) -> np.ndarray:
        return ctx.action(self._pos, self.gripper)


class CarryTo(MoveTo):
    """Move a held object (not the gripper) to a target.

    The object-to-gripper offset is measured when the phase starts, after the grasp and lift, so
    an off-centre grasp still puts the object itself on the target. ``keep_height`` never lets the
    object go lower than it was at the start: a transit over walls and other objects stays flat.
    """

    def __init__(self, name: str, obj: str, target: Target, gripper: float = CLOSE,
                 keep_height: bool = False, **kwargs) -> None:
        super().__init__(name, target, gripper=gripper, **kwargs)
        self.obj, self.keep_height = obj, keep_height
        self._offset = np.zeros(3)
        self._start_z = 0.0

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        obj_pos = ctx.priv.object_pos(self.obj)
        self._offset = obj_pos - ctx.eef()
        self._start_z = float(obj_pos[2])
        ctx.memory[f"offset/{self.obj}"] = self._offset

    def goal(self, ctx: Context) -> np.ndarray:
        target = resolve(self.target, ctx)
        if self.keep_height:
            target[2] = max(target[2], self._start_z)
        return target - self._offset


def axis_rotation(axis: Sequence[float], angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    return T.quat2mat(T.axisangle2quat(axis / np.linalg.norm(axis) * angle))


class TurnAbout(Phase):
    """Swing the gripper (position and orientation together) by ``angle`` about an axis.

    The axis runs along ``axis`` through ``pivot`` (a point, a callable, or None for the gripper
    itself, i.e. turning on the spot). With a handle, lever or knob grasped and the pivot on its
    joint, the hand follows the joint's circle instead of fighting it. The commanded angle
    advances at most ``rate`` radians per step, so turns beyond a quarter turn go the intended way
    (a rotation-vector error near a half turn has no preferred side). Sets ``ctx.target_rot`` to
    the final orientation for later phases. Done when the turn is reached within ``tol`` radians,
    or when ``until(ctx)`` is true.
    """

    def __init__(self, name: str, axis: Sequence[float], angle: float, pivot: Target | None = None,
                 gripper: float = CLOSE, tol: float = 0.05, max_steps: int = 40, rate: float = 0.1,
                 until: Callable[[Context], bool] | None = None) -> None:
        super().__init__(name, max_steps)
        self.axis, self.angle, self.pivot = np.asarray(axis, dtype=np.float64), angle, pivot
        self.gripper, self.tol, self.rate, self.until = gripper, tol, rate, until
        self._pivot = np.zeros(3)
        self._arm = np.zeros(3)  # gripper position relative to the pivot at the start
        self._start_rot = np.eye(3)
        self._commanded = 0.0

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        eef = ctx.eef()
        self._pivot = eef if self.pivot is None else resolve(self.pivot, ctx)
        self._arm = eef - self._pivot
        self._start_rot = ctx.target_rot
        self._commanded = 0.0
        ctx.target_rot = axis_rotation(self.axis, self.angle) @ self._start_rot

    def finished(self, ctx: Context) -> bool:
        if self.until is not None and self.until(ctx):
            return True
        reached = abs(self._commanded - self.angle) < 1e-9
        return reached and float(np.linalg.norm(mat_to_rotvec(ctx.target_rot @ ctx.eef_rot().T))) < self.tol

    def action(self, ctx: Context) -> np.ndarray:
        self._commanded += float(np.clip(self.angle - self._commanded, -self.rate, self.rate))
        turn = axis_rotation(self.axis, self._commanded)
        a = np.zeros(7)
        a[:3] = position_action(ctx.eef(), self._pivot + turn @ self._arm)
        a[3:6] = orientation_action(ctx.eef_rot(), turn @ self._start_rot)
        a[6] = self.gripper
        return a


class TurnTo(TurnAbout):
    """Turn the gripper on the spot to the orientation ``rotation(ctx)`` (taken at the start).

    Large reorientations (pointing the hand at a door instead of down) go through the
    rate-limited turn of ``TurnAbout`` about the single axis that joins the two orientations;
    commanding the end orientation at once while moving sent the arm astray.
    """

    def __init__(self, name: str, rotation: Callable[[Context], np.ndarray], gripper: float = OPEN,
                 tol: float = 0.05, max_steps: int = 60, rate: float = 0.08) -> None:
        super().__init__(name, (0.0, 0.0, 1.0), 0.0, None, gripper, tol, max_steps, rate)
        self.rotation = rotation

    def start(self, ctx: Context) -> None:
        rotvec = mat_to_rotvec(self.rotation(ctx) @ ctx.target_rot.T)
        self.angle = float(np.linalg.norm(rotvec))
        self.axis = rotvec / self.angle if self.angle > 1e-9 else np.array([0.0, 0.0, 1.0])
        super().start(ctx)


class RotateZ(TurnAbout):
    """Turn the gripper by ``angle`` radians about world z with its position held (knobs)."""

    def __init__(self, name: str, angle: float, gripper: float = CLOSE, tol: float = 0.05,
                 max_steps: int = 40, rate: float = 0.1, until: Callable[[Context], bool] | None = None) -> None:
        super().__init__(name, (0.0, 0.0, 1.0), angle, None, gripper, tol, max_steps, rate, until)


class SetHeading(Phase):
    """Zero-step phase: hold a new orientation from now on (the motion happens in later phases)."""

    def __init__(self, name: str, rotation: Callable[[Context], np.ndarray]) -> None:
        super().__init__(name, 0)
        self.rotation = rotation

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        ctx.target_rot = self.rotation(ctx)


class RetryIf(Phase):
    """Zero-step phase: if ``failed(ctx)``, jump back to the phase named ``back_to``.

    At most ``max_retries`` jumps per episode, so a hopeless attempt still ends.
    """

    def __init__(self, name: str, failed: Callable[[Context], bool], back_to: str, max_retries: int = 2) -> None:
        super().__init__(name, 0)
        self.failed, self.back_to, self.max_retries = failed, back_to, max_retries
        self.retries = 0

    def jump(self, ctx: Context) -> str | None:
        if self.retries < self.max_retries and self.failed(ctx):
            self.retries += 1
            return self.back_to
        return None


# ---------------------------------------------------------------------- pick and place macros
def pick(obj: str, grasp: Target, hover: float = 0.10, lift: float = 0.12, close_steps: int = 12,
         descend_tol: float = 0.006, retries: int = 1) -> list[Phase]:
    """Hover above ``grasp``, descend onto it, close, lift; retry from the hover if not held.

    ``grasp`` is where the gripper site (between the finger tips) should be at closing, e.g.
    ``above("cube", 0.0)``; the hover point is ``hover`` metres above it.
    """
    hover_target = lambda ctx: resolve(grasp, ctx) + np.array([0.0, 0.0, hover])  # noqa: E731
    return [
        MoveTo(f"hover/{obj}", hover_target, OPEN, tol=0.012, max_steps=80),
        # A hand blocked on the way down (a finger on the object's top) closes there at once, as it
        # would after timing out, without the still steps in between.
        MoveTo(f"descend/{obj}", grasp, OPEN, tol=descend_tol, max_steps=50, stall_steps=3),
        Hold(f"close/{obj}", close_steps, CLOSE),
        MoveTo(f"lift/{obj}", relative((0.0, 0.0, lift)), CLOSE, tol=0.02, max_steps=40),
        RetryIf(f"check/{obj}", lambda ctx: not ctx.priv.is_grasped(obj), back_to=f"hover/{obj}",
                max_retries=retries),
    ]


def place(obj: str, goal: Target, hover: float = 0.10, release_above: float = 0.0, release_steps: int = 10,
          retreat: float = 0.08, carry_tol: float = 0.02, lower_tol: float = 0.01) -> list[Phase]:
    """Carry a held ``obj`` to ``hover`` above ``goal``, lower it, release, retreat.

    ``goal`` is where the object's body origin should be when placed; it is let go
    ``release_above`` metres above that (0 for a snug placement, a few cm to drop into a bin).
    The hover point is only a via point, hence the looser ``carry_tol``: a held object's weight
    leaves OSC_POSE a centimetre or two short until the integral term catches up.
    """
    hover_goal = lambda ctx: resolve(goal, ctx) + np.array([0.0, 0.0, hover])  # noqa: E731
    release_goal = lambda ctx: resolve(goal, ctx) + np.array([0.0, 0.0, release_above])  # noqa: E731
    return [
        # Level transit first (never below the lift height), then down to the hover point.
        CarryTo(f"carry/{obj}", obj, hover_goal, tol=carry_tol, max_steps=120, keep_height=True),
        CarryTo(f"approach/{obj}", obj, hover_goal, tol=carry_tol, max_steps=40),
        CarryTo(f"lower/{obj}", obj, release_goal, tol=lower_tol, max_steps=50, speed=0.5),
        Hold(f"release/{obj}", release_steps, OPEN),
        MoveTo(f"retreat/{obj}", relative((0.0, 0.0, retreat)), OPEN, tol=0.02, max_steps=30),
    ]


# ---------------------------------------------------------------------- the expert
class WaypointExpert(ScriptedExpert):
    """Plays the phases that ``plan(ctx)`` returns; ``plan`` is called at every reset.

    The orientation held starts as straight down at the gripper's heading at reset. When the plan is exhausted the gripper holds still with its last finger command.
    """

    def __init__(self, plan: Callable[[Context], list[Phase]], name: str = "waypoint") -> None:
        self.plan = plan
        self.name = name
        self.phases: list[Phase] = []
        self.ctx: Context | None = None
        self._index = 0
        self._last_gripper = OPEN

    def reset(self, env, obs: dict) -> None:
        # Hold the gripper level (straight down) at its starting heading: a slight initial tilt
        # would otherwise be kept all episode and shift every grasp.
        self.ctx = Context(env, down_rot(yaw_of(quat_to_mat(env.privileged.eef_quat()))))
        self.phases = list(self.plan(self.ctx))
        names = [p.name for p in self.phases]
        if len(set(names)) != len(names):
            raise ValueError(f"{self.name}: phase names must be unique (RetryIf jumps by name): {names}")
        self._index = 0
        self._last_gripper = OPEN
        self._started = False
        self.off_plan = False
        self.phase = self.phases[0].name if self.phases else "done"

    def act(self, env, obs: dict) -> np.ndarray:
        ctx = self.ctx
        while self._index < len(self.phases):
            phase = self.phases[self._index]
            if not self._started:
                phase.start(ctx)
                self._started = True
            if isinstance(phase, RetryIf):
                back_to = phase.jump(ctx)
                self._goto(self._position_of(back_to) if back_to else self._index + 1)
                continue
            action = phase.step(ctx)
            if action is None:
                self.off_plan = self.off_plan or phase.timed_out
                self._goto(self._index + 1)
                continue
            self.phase = phase.name
            self._last_gripper = float(action[6])
            return action
        self.phase = "done"
        if "done_pos" not in ctx.memory:
            ctx.memory["done_pos"] = ctx.eef()
        return ctx.action(ctx.memory["done_pos"], self._last_gripper)

    def _goto(self, index: int) -> None:
        self._index = index
        self._started = False

    def _position_of(self, name: str) -> int:
        for i, p in enumerate(self.phases):
            if p.name == name:
                return i
        raise KeyError(f"{self.name}: no phase named {name!r}")
