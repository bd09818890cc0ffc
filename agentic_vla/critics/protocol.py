"""The progress-critic contract: per-sub-goal progress in [0, 1], scored where the episode runs.

Adaptive Reward Synthesis scores a trajectory per sub-goal: a critic estimates, at a step t, how
far the episode has got on each sub-goal k of the task, p_k(t) in [0, 1] (0: not started, 1:
done). The rollout engine calls the critic inside each environment worker every
``check_interval`` steps (16, paper Table 8), so a critic

* is built *in* the worker from a picklable ``CriticConfig``: a kind and keyword options. A
  spawned worker inherits none of the parent's runtime state, so a kind is either a built-in
  name or an import path ``"package.module:Class"``, never an object registered at run time;
* receives one ``CriticContext`` per call. It always carries the observation, instruction and
  object names, which is all that a learned critic (observations only) or an HTTP VLAC-style
  critic (the camera frames in ``obs`` plus the sub-goal texts) needs; ``env`` is the live
  simulator, present where the call happens next to it, for privileged critics
  (``requires_env = True``), which the engine must therefore run inside the worker;
* gets ``begin_episode`` right after every reset, so that it can keep per-episode references
  (start distances, the first frame a VLAC-style critic compares against);
* is cheap: one call per 16 environment steps must cost far less than those steps (~0.1 s).

Implementations: ``StateProgressCritic`` (kind ``"state"``, privileged simulator state, the
embedded stand-in for VLAC), ``LearnedProgressCritic`` (kind ``"learned"``, trained on demos,
reads ``obs["proprio"]`` and ``obs["object_poses"]`` only) and ``HTTPProgressCritic`` (kind
``"http"``, posts the camera frames and sub-goal texts to a VLAC-style server and validates the
reply with ``check_progress``); docs/critics.md has the HTTP contract.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal

BUILTIN_CRITICS = {
    "state": "agentic_vla.critics.state_progress:StateProgressCritic",
    "learned": "agentic_vla.critics.learned_progress:LearnedProgressCritic",  # options {"path": DIR}
    "http": "agentic_vla.critics.http_progress:HTTPProgressCritic",  # options {"url": ..., "fallback": ...}
}


@dataclass(frozen=True)
class CriticContext:
    """What a critic may look at, at one step of one episode."""

    instruction: str
    object_names: tuple[str, ...]
    obs: Mapping[str, np.ndarray]  # the environment's observation dict (see agentic_vla.envs.base)
    step: int = 0  # environment steps taken in this episode
    env: Any = None  # the live ManipulationEnv, only where the call runs next to the simulator

    @classmethod
    def from_env(cls, env, obs: Mapping[str, np.ndarray], step: int = 0,
                 instruction: str | None = None) -> "CriticContext":
        return cls(instruction or env.task.instruction, tuple(env.object_names), obs, step, env)


@runtime_checkable
class ProgressCritic(Protocol):
    name: str  # shown in logs and the UI; a stand-in says so
    requires_env: bool  # True: needs ``CriticContext.env`` (privileged state)

    def begin_episode(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> None:
        """Called once after each reset, before the first ``progress`` of the episode."""

    def progress(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> np.ndarray:
        """(K,) float progress of each sub-goal in [0, 1], in the order given."""


@dataclass
class CriticConfig:
    """A picklable recipe for a critic: ``make_critic(CriticConfig("state", {"lift_height": 0.05}))``."""

    kind: str = "state"  # a BUILTIN_CRITICS name or an import path 'package.module:Class'
    # keyword options of the critic (CLI: --critic-option KEY=VALUE, repeatable; values are parsed
    # as JSON where possible)
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in BUILTIN_CRITICS and ":" not in self.kind:
            raise ConfigError(
                f"unknown critic kind {self.kind!r}: use one of {sorted(BUILTIN_CRITICS)} or an import "
                "path 'package.module:Class' (importable in the environment worker processes)"
            )
        if not isinstance(self.options, dict):
            raise ConfigError(f"CriticConfig.options must be a dict of keyword arguments, got {self.options!r}")


def make_critic(config: CriticConfig) -> ProgressCritic:
    """Build the critic a config describes (in whichever process calls this)."""
    path = BUILTIN_CRITICS.get(config.kind, config.kind)
    module_name, _, attr = path.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"cannot import critic {path!r}: {exc}") from exc
    critic = cls(**config.options)
    if not isinstance(critic, ProgressCritic):
        raise ConfigError(f"{path} does not implement ProgressCritic (name, requires_env, begin_episode, progress)")
    return critic


def check_progress(values: Any, n_subgoals: int, critic_name: str) -> np.ndarray:
    """A critic's answer as a (K,) float64 array in [0, 1], or a ValueError saying what is wrong."""
    try:
        array = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"critic {critic_name!r} returned non-numeric progress {values!r}") from exc
    if array.shape != (n_subgoals,):
        raise ValueError(f"critic {critic_name!r} returned {array.size} progress values for {n_subgoals} sub-goals")
    if not np.all(np.isfinite(array)) or array.min() < 0.0 or array.max() > 1.0:
        raise ValueError(f"critic {critic_name!r} returned progress outside [0, 1]: {array.tolist()}")
    return array


@dataclass
class ProgressTrace:
    """Progress of every sub-goal at the checked steps of one episode: what the reward stage scores."""

    subgoals: tuple[SubGoal, ...]
    critic: str
    steps: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)
    success_step: int | None = None  # the first step the environment reported success, if any

    def record(self, step: int, values: np.ndarray, success: bool = False) -> None:
        """One check. ``success``: the environment reports the task done at this step, so every
        sub-goal counts as achieved (see ``ProgressMonitor``)."""
        values = check_progress(values, len(self.subgoals), self.critic)
        if success:
            values = np.ones_like(values)
            if self.success_step is None:
                self.success_step = int(step)
        self.steps.append(int(step))
        self.values.append(values)

    def array(self) -> np.ndarray:
        """(T, K) progress at ``steps``."""
        return np.stack(self.values) if self.values else np.zeros((0, len(self.subgoals)))


class ProgressMonitor:
    """Runs a critic on its schedule over one episode, next to the environment.

    ``start`` after reset, ``after_step`` after every environment step (it checks every
    ``check_interval`` steps), ``finish`` at the end (which also scores the final state).

    Success credit: a step at which the environment reports success (``after_step(...,
    success=True)``) is checked even off the schedule, and every sub-goal is recorded there as
    done (progress 1). The sub-goals decompose the instruction whose goal the environment checks,
    so a goal that holds implies each step toward it was taken, or was not needed; a critic that
    sees less than the simulator (a camera, a learned model) must not veto the task's own check.
    """

    def __init__(self, critic: ProgressCritic, subgoals: Sequence[SubGoal], check_interval: int = 16) -> None:
        if check_interval < 1:
            raise ConfigError(f"check_interval must be a positive number of steps, got {check_interval}")
        self.critic = critic
        self.subgoals = tuple(subgoals)
        self.check_interval = check_interval
        self.trace = ProgressTrace(self.subgoals, critic.name)

    def start(self, context: CriticContext) -> None:
        self.trace = ProgressTrace(self.subgoals, self.critic.name)
        self.critic.begin_episode(context, self.subgoals)
        self._check(context)

    def after_step(self, context: CriticContext, success: bool = False) -> None:
        """``success``: the environment's own check at this step (``info["success"]``)."""
        first_success = success and self.trace.success_step is None
        if first_success or context.step % self.check_interval == 0:
            self._check(context, success)

    def finish(self, context: CriticContext, success: bool = False) -> ProgressTrace:
        if not self.trace.steps or self.trace.steps[-1] != context.step:
            self._check(context, success)
        return self.trace

    def _check(self, context: CriticContext, success: bool = False) -> None:
        self.trace.record(context.step, self.critic.progress(context, self.subgoals), success)
