"""One demonstration, as the policy's training code and the HDF5 layer exchange it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Demo:
    """A single successful episode.

    ``obs`` holds one array per observation key, each with ``len(actions)`` rows, in the same
    vocabulary as the environment's observation dict (see ``agentic_vla.envs.base``):
    ``proprio`` (T, 9), ``object_poses`` (T, n_objects, 14) and, in camera mode,
    ``agentview_image`` / ``robot0_eye_in_hand_image`` (T, H, W, 3) uint8.
    ``actions`` are 7-dim end-effector deltas in [-1, 1] (OSC_POSE: dx dy dz droll dpitch dyaw grip).
    """

    task_name: str
    instruction: str
    actions: np.ndarray
    obs: dict[str, np.ndarray]
    object_names: list[str] = field(default_factory=list)
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    # Flattened MuJoCo states, one per step, so that a demo can be replayed exactly.
    states: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.actions = np.asarray(self.actions, dtype=np.float32)
        if self.actions.ndim != 2 or self.actions.shape[1] != 7:
            raise ValueError(f"Demo.actions must have shape (T, 7), got {self.actions.shape}")
        T = len(self.actions)
        for key, value in self.obs.items():
            if len(value) != T:
                raise ValueError(f"Demo.obs[{key!r}] has {len(value)} rows but there are {T} actions")
        if self.rewards is None:
            self.rewards = np.zeros(T, dtype=np.float32)
            self.rewards[-1] = 1.0
        if self.dones is None:
            self.dones = np.zeros(T, dtype=np.int64)
            self.dones[-1] = 1

    def __len__(self) -> int:
        return len(self.actions)

    def head(self, n: int) -> Demo:
        """The first ``n`` steps (1 <= n <= len), attributes copied."""
        if not 1 <= n <= len(self):
            raise ValueError(f"Demo.head({n}) of a {len(self)}-step demo: n must be in 1..{len(self)}")
        cut = lambda a: None if a is None else a[:n]  # noqa: E731
        return Demo(self.task_name, self.instruction, self.actions[:n], {k: v[:n] for k, v in self.obs.items()},
                    list(self.object_names), cut(self.rewards), cut(self.dones), cut(self.states), dict(self.attrs))
