"""Scripted experts: the contract, the dispatch by task, and the episode runner.

An expert reads privileged simulator state (``env.privileged``) and returns one 7-dim OSC_POSE
action per step, in [-1, 1], gripper -1 open / +1 close:

    expert = expert_for("libero_object/0")          # None when the task has no expert
    episode = run_expert_episode(env, expert, init_state_index=3)
    episode.success, episode.steps
    demo = episode.to_demo()                        # agentic_vla.data.Demo, for SFT and HDF5

Experts live in one module per task family; ``expert_for`` imports them lazily so that asking
about one family never imports another's dependencies:

    robosuite/*                       -> agentic_vla.experts.robosuite_experts.make_expert
    libero_object/*, libero_spatial/* -> agentic_vla.experts.libero_pick_place.make_expert
    libero_goal/*, libero_10/*        -> agentic_vla.experts.libero_long_goal.make_expert

Each ``make_expert(spec)`` returns a fresh ``ScriptedExpert`` or None for a task it cannot solve.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field

import numpy as np

from agentic_vla.data.demo import Demo
from agentic_vla.envs.base import TaskSpec

_FAMILY_MODULES = {
    "robosuite": "agentic_vla.experts.robosuite_experts",
    "libero_object": "agentic_vla.experts.libero_pick_place",
    "libero_spatial": "agentic_vla.experts.libero_pick_place",
    "libero_goal": "agentic_vla.experts.libero_long_goal",
    "libero_10": "agentic_vla.experts.libero_long_goal",
}


class ScriptedExpert:
    """Base class of every expert. Subclasses implement ``reset`` and ``act``.

    ``reset(env, obs)`` is called once after ``env.reset`` (the expert may read ``env.privileged``
    to plan); ``act(env, obs)`` returns the next action. ``phase`` names what the expert is doing
    now (e.g. "descend"), for logs and for debugging a failed episode. ``off_plan`` turns true
    once the expert's plan stopped matching the scene (a phase ran out of steps without reaching
    its condition, e.g. a descent the hand never finished): its later actions presume what did not
    happen, so they are no labels for the states that follow (``policy.dagger``).
    """

    phase: str = "idle"
    off_plan: bool = False

    def reset(self, env, obs: dict) -> None:
        raise NotImplementedError

    def act(self, env, obs: dict) -> np.ndarray:
        raise NotImplementedError


def _spec(task: str | TaskSpec) -> TaskSpec:
    if isinstance(task, TaskSpec):
        return task
    from agentic_vla.envs import get_task
    return get_task(task)


def _family_module(suite: str):
    name = _FAMILY_MODULES.get(suite)
    if name is None:
        return None
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as err:
        # Only a family module that does not exist (yet) means "no expert"; a missing dependency
        # inside an existing module is a real error and must surface.
        if err.name == name:
            return None
        raise


def expert_for(task: str | TaskSpec) -> ScriptedExpert | None:
    """A fresh expert for a task (name or spec), or None if the task has no scripted expert."""
    spec = _spec(task)
    module = _family_module(spec.suite)
    return None if module is None else module.make_expert(spec)


def has_expert(task: str | TaskSpec) -> bool:
    return expert_for(task) is not None


@dataclass
class ExpertEpisode:
    """One expert rollout. The per-step lists are filled only when recorded.

    ``obs[t]`` is the observation the expert acted on at step t, ``states[t]`` the flattened MuJoCo
    state at that moment, so ``states[0]`` restores the episode's start exactly.
    """

    task_name: str
    instruction: str
    init_state_index: int | None
    success: bool
    steps: int
    object_names: list[str]
    obs: list[dict] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    dones: list[bool] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    phases: list[str] = field(default_factory=list)

    def to_demo(self, require_success: bool = True) -> Demo:
        """The recorded episode as a Demo; ``require_success=False`` also takes a failed one (DAgger
        keeps the expert's labels of every state the policy reached)."""
        if not self.actions:
            raise ValueError("this episode was run with record=False: nothing to turn into a Demo")
        if require_success and not self.success:
            raise ValueError(f"{self.task_name} episode (init state {self.init_state_index}) failed: "
                             "a Demo holds a successful episode only")
        keys = self.obs[0].keys()
        return Demo(
            task_name=self.task_name,
            instruction=self.instruction,
            actions=np.stack(self.actions),
            obs={k: np.stack([o[k] for o in self.obs]) for k in keys},
            object_names=list(self.object_names),
            rewards=np.asarray(self.rewards, dtype=np.float32),
            dones=np.asarray(self.dones, dtype=np.int64),
            states=np.stack(self.states),
            attrs={"init_state_index": -1 if self.init_state_index is None else int(self.init_state_index),
                   "source": "scripted_expert"},
        )


def run_expert_episode(env, expert: ScriptedExpert, init_state_index: int | None = None,
                       record: bool = True) -> ExpertEpisode:
    """Reset ``env`` to an initial state and let ``expert`` act until success or truncation.

    Success is the environment's own check (``terminated``); the episode stops on the step it
    becomes true, so a recorded demo ends on its first successful step. An expert with a ``label``
    attribute records that instead of the action it executed (``experts.perturb``: DART noise is
    executed, the expert's own action recorded).
    """
    obs, _ = env.reset(init_state_index=init_state_index)
    expert.reset(env, obs)
    episode = ExpertEpisode(env.task.name, env.task.instruction, init_state_index, False, 0,
                            list(env.object_names))
    while True:
        if record:
            episode.obs.append(obs)
            episode.states.append(env.get_state())
        action = np.clip(np.asarray(expert.act(env, obs), dtype=np.float32), -1.0, 1.0)
        if record:
            episode.phases.append(expert.phase)
        obs, reward, terminated, truncated, _ = env.step(action)
        episode.steps += 1
        if record:
            label = getattr(expert, "label", None)
            episode.actions.append(action if label is None else np.asarray(label, dtype=np.float32))
            episode.rewards.append(reward)
            episode.dones.append(terminated)
        if terminated or truncated:
            episode.success = bool(terminated)
            return episode
