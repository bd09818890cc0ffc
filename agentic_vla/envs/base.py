"""The environment contract every pipeline stage relies on.

One Gymnasium-style interface over robosuite's tasks and LIBERO's (both are robosuite scenes):

    env = make_env("libero_object/0", EnvConfig(obs_mode="lowdim"))
    obs, info = env.reset(init_state_index=3)        # the same index always gives the same scene
    obs, reward, terminated, truncated, info = env.step(action)   # action: 7-dim OSC_POSE delta
    env.check_success()                              # the simulator's own success predicate

Observation dict (numpy), identical for both families:
    proprio                   float32 (9,)  eef position (3), eef quaternion xyzw (4), finger qpos (2)
    object_poses              float32 (n, 14) per object: world pos (3), world quat xyzw (4),
                              pos relative to the gripper (object minus eef, 3), quat relative to it (4)
    agentview_image           uint8 (H, W, 3), camera mode only, upright (robosuite renders upside down)
    robot0_eye_in_hand_image  uint8 (H, W, 3), camera mode only
``env.object_names`` gives the human-readable names of the rows of ``object_poses``.

Rewards: ``reward`` is 1.0 on the step the task succeeds and 0.0 otherwise (the binary reward of
SimpleVLA-RL); richer rewards are computed by the reward stage from privileged state or critics.
``terminated`` is True on success, ``truncated`` when the task's max episode length is reached.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from agentic_vla.errors import ConfigError, InvalidInstructionError

ACTION_DIM = 7
PROPRIO_DIM = 9
OBJECT_POSE_DIM = 14
CAMERA_NAMES = ("agentview", "robot0_eye_in_hand")
# Gripper command that keeps the hand open and still: used for settling no-op steps.
NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)


OBS_MODES = ("lowdim", "camera")  # EnvConfig.obs_mode: object poses and proprioception, or camera images too
CONTROLS = ("native", "robosuite")  # EnvConfig.control: the compiled step, or robosuite's own (the reference)


@dataclass
class EnvConfig:
    """How an environment is built. One instance configures every task family."""

    obs_mode: str = "lowdim"  # "lowdim" | "camera"
    image_size: int = 84  # square camera images, pixels per side
    cameras: tuple[str, ...] = CAMERA_NAMES
    # Rendering on the CPU costs per frame, not per pixel; MSAA and shadows off cut a frame ~3x.
    fast_render: bool = True
    # No-op steps after reset so that objects settle (LIBERO init states are not at rest);
    # they do not count toward the episode length. Public LIBERO protocols use 10.
    settle_steps: int = 10
    max_steps: int | None = None  # override the task's max episode length
    # "native": the OSC_POSE controller and gripper run compiled, inside one MuJoCo call per control
    # step (agentic_vla/envs/native); "robosuite": robosuite's own Python step, the reference.
    # Both give the same trajectories (tests/envs/test_native_control.py); where the native step
    # cannot be built (no C compiler) the robosuite step is used, with a warning.
    control: str = "native"
    # Reset LIBERO scenes in place instead of rebuilding them (same initial states, ~4x faster).
    fast_reset: bool = True

    def __post_init__(self) -> None:
        if self.obs_mode not in OBS_MODES:
            raise ConfigError(f"EnvConfig.obs_mode must be 'lowdim' or 'camera', got {self.obs_mode!r}")
        if not 16 <= self.image_size <= 512:
            raise ConfigError(f"EnvConfig.image_size must lie in [16, 512] pixels, got {self.image_size}")
        unknown = set(self.cameras) - set(CAMERA_NAMES)
        if unknown:
            raise ConfigError(f"EnvConfig.cameras: unknown {sorted(unknown)}; choose from {list(CAMERA_NAMES)}")
        if self.control not in CONTROLS:
            raise ConfigError(f"EnvConfig.control must be 'native' or 'robosuite', got {self.control!r}")
        if self.settle_steps < 0:
            raise ConfigError("EnvConfig.settle_steps must be >= 0")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError("EnvConfig.max_steps must be a positive number of steps (or None)")

    @property
    def use_camera(self) -> bool:
        return self.obs_mode == "camera"


@dataclass(frozen=True)
class TaskSpec:
    """A registered manipulation task: what a user names, what the policy is told, how it is built."""

    name: str  # e.g. "robosuite/lift", "libero_object/0"
    suite: str  # "robosuite", "libero_spatial", "libero_object", "libero_goal", "libero_10"
    instruction: str
    max_steps: int
    object_names: tuple[str, ...]
    # Builds the simulator-specific environment; called inside the process that steps it.
    factory: Callable[["TaskSpec", EnvConfig], "ManipulationEnv"] = field(compare=False, repr=False)
    n_init_states: int | None = None  # LIBERO ships 50 fixed initial states; robosuite seeds are unbounded
    metadata: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def family(self) -> str:
        return "libero" if self.suite.startswith("libero") else "robosuite"

    @property
    def slug(self) -> str:
        """A file-system safe form of the name, for run folders."""
        return self.name.replace("/", "__")


@runtime_checkable
class ManipulationEnv(Protocol):
    """What the rollout, reward and evaluation stages need from an environment."""

    task: TaskSpec
    object_names: tuple[str, ...]

    def reset(self, *, init_state_index: int | None = None, seed: int | None = None,
              init_state: np.ndarray | None = None) -> tuple[dict, dict]: ...

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]: ...

    def check_success(self) -> bool: ...

    def get_state(self) -> np.ndarray: ...

    def close(self) -> None: ...


_WORD = re.compile(r"[A-Za-z]")


def validate_instruction(instruction: Any) -> str:
    """Return the normalised instruction or raise a clear error.

    A usable instruction is a non-empty string of at most 512 characters with at least one letter
    and no control characters. Whitespace is collapsed.
    """
    if not isinstance(instruction, str):
        raise InvalidInstructionError(f"an instruction must be a string, got {type(instruction).__name__}")
    text = " ".join(instruction.split())
    if not text:
        raise InvalidInstructionError("the instruction is empty: say what the robot should do, e.g. 'lift the cube'")
    if len(text) > 512:
        raise InvalidInstructionError(f"the instruction has {len(text)} characters; keep it under 512")
    if not _WORD.search(text):
        raise InvalidInstructionError(f"the instruction {text!r} contains no words")
    if any(ord(c) < 32 for c in text):
        raise InvalidInstructionError("the instruction contains control characters")
    return text


def humanize_object_name(name: str, ambiguous: bool) -> str:
    """'alphabet_soup_1' -> 'alphabet soup'; keeps the index when several share a category."""
    parts = name.split("_")
    if not ambiguous and parts[-1].isdigit():
        parts = parts[:-1]
    return " ".join(parts)
