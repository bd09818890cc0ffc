"""DAgger for the base policy: the scripted expert labels the states the policy itself visits.

Behaviour cloning from demos alone sees only the expert's own states; the policy's small errors
take it to states no demo covers, and its errors there compound (Ross et al., 2011). Every task
here has a scripted expert that reads privileged state, so it can say what it would do from any
state the policy reaches. One DAgger round:

    for each initial state of the demos (the demo-count knob stays what limits the scenes seen;
    ``start_states="fresh"`` starts as many episodes from placements no demo or evaluation uses):
        run the current policy (greedy, chunks as deployed); with probability ``beta`` per chunk
        the expert's actions are executed instead; at every step record the expert's action
    aggregate those labelled episodes with the demos, then train on the aggregate

The expert runs alongside on the executed trajectory, so its phases advance as the policy's
motion meets their conditions; a labelled episode is kept whether or not it succeeded (the labels
are the expert's, the states the policy's), up to the step where the expert went off its plan
(``ScriptedExpert.off_plan``: a phase ran out of steps, e.g. a descent the policy never finished).
From there the scripted plan moves on as if that phase had succeeded (close on nothing, carry
what was never grasped, go for the next object), which labels the policy's states with the plan's
later steps instead of a correction. ``PolicyDrivenExpert`` plugs into
``run_expert_episode`` through the ``label`` attribute, as the perturbed expert does.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from agentic_vla.config import positive_ints
from agentic_vla.data.demo import Demo
from agentic_vla.errors import ConfigError
from agentic_vla.experts.base import ScriptedExpert, run_expert_episode
from agentic_vla.policy.batch import collate
from agentic_vla.policy.history import ObservationHistory


DAGGER_START_STATES = ("demos", "fresh")
# Fresh DAgger placements: sampled-state indices from here, 100000 per round. Demos are collected
# from SAMPLED_STATE_OFFSET on (a few hundred indices), evaluation uses robosuite seeds from
# 100000 and LIBERO's 50 fixed states, so none of these scenes is a demo's or an evaluation's.
FRESH_STATE_OFFSET = 500_000
FRESH_STATES_PER_ROUND = 100_000


def fresh_start_states(round_index: int, n: int) -> list[int]:
    """``n`` initial-state indices for DAgger round ``round_index`` with ``start_states="fresh"``."""
    from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET

    first = SAMPLED_STATE_OFFSET + FRESH_STATE_OFFSET + round_index * FRESH_STATES_PER_ROUND
    if n > FRESH_STATES_PER_ROUND:
        raise ConfigError(f"{n} fresh DAgger episodes in one round: at most {FRESH_STATES_PER_ROUND}")
    return list(range(first, first + n))


@dataclass(frozen=True)
class DAggerConfig:
    rounds: int = 2
    episodes_per_state: int = 1  # labelled policy episodes per demo initial state and round
    beta: float = 0.5  # chance that a chunk is the expert's in round 0 ...
    beta_decay: float = 0.5  # ... times this each later round
    steps_per_round: int = 1000  # training steps on the aggregate after each round
    max_steps: int | None = None  # episode cap (None: the task's own)
    # Keep a labelled episode only up to where the expert went off its plan (see the module doc);
    # False keeps every step, as before (results/bc_recipe rows without this field).
    stop_off_plan: bool = True
    # "demos": every round starts from the demos' own initial states, so DAgger corrects the
    # policy on the scenes it was cloned from. "fresh": from new sampled placements each round
    # (``fresh_start_states``), which adds scenes: supervision beyond the demo count.
    start_states: str = "demos"

    def __post_init__(self) -> None:
        positive_ints(self, "rounds", "episodes_per_state", "steps_per_round")
        if self.start_states not in DAGGER_START_STATES:
            raise ConfigError(f"DAggerConfig.start_states must be one of {list(DAGGER_START_STATES)}, "
                              f"got {self.start_states!r}")
        if not isinstance(self.stop_off_plan, bool):
            raise ConfigError(f"DAggerConfig.stop_off_plan must be true or false, got {self.stop_off_plan!r}")
        if not 0.0 <= self.beta <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise ConfigError(f"DAggerConfig.beta and beta_decay are probabilities in [0, 1], got "
                              f"{self.beta}, {self.beta_decay}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"DAggerConfig.max_steps must be positive or None, got {self.max_steps}")

    def beta_at(self, round_index: int) -> float:
        return self.beta * self.beta_decay ** round_index

    def to_dict(self) -> dict:
        return asdict(self)


class PolicyDrivenExpert(ScriptedExpert):
    """Executes the policy's chunks (the expert's with probability ``beta`` per chunk) and exposes
    the expert's own action of every step as ``label``."""

    def __init__(self, expert: ScriptedExpert, policy, beta: float, seed: int) -> None:
        self.expert, self.policy, self.beta = expert, policy, beta
        self.rng = np.random.default_rng(seed)
        self.label: np.ndarray | None = None
        self._queue: list[np.ndarray] = []
        self._expert_chunk = False
        self.expert_steps = 0

    @property
    def phase(self) -> str:  # type: ignore[override]
        return self.expert.phase

    def reset(self, env, obs: dict) -> None:
        self.expert.reset(env, obs)
        self._names, self._instruction = list(env.object_names), env.task.instruction
        self._queue, self.label, self.expert_steps = [], None, 0
        self.steps, self.labelled_steps = 0, None
        history_steps = int(getattr(self.policy.config, "history_steps", 0))
        self._history = ObservationHistory(history_steps) if history_steps > 0 else None

    def act(self, env, obs: dict) -> np.ndarray:
        self.label = np.clip(np.asarray(self.expert.act(env, obs), dtype=np.float32), -1.0, 1.0)
        if self.labelled_steps is None and getattr(self.expert, "off_plan", False):
            self.labelled_steps = self.steps  # this step's label is already the plan's next phase
        if self._history is not None:  # every step: the policy sees what a rollout would show it
            self._history.push(self.steps, obs)
        self.steps += 1
        if not self._queue:
            earlier = None if self._history is None else [self._history.earlier(self.steps - 1)]
            batch = collate([obs], [self._names], [self._instruction], history=earlier)
            chunk = self.policy.act(batch, greedy=True).actions[0].numpy()
            n = int(getattr(self.policy.config, "n_action_steps", len(chunk)))
            self._queue = list(chunk[:n])
            self._expert_chunk = bool(self.rng.random() < self.beta)
        policy_action = self._queue.pop(0)
        if self._expert_chunk:
            self.expert_steps += 1
            return self.label
        return np.asarray(policy_action, dtype=np.float32)


def labelled_episode(env, expert: ScriptedExpert, policy, init_state_index: int, beta: float, seed: int,
                     stop_off_plan: bool = True) -> tuple[Demo | None, bool]:
    """One policy-driven episode from ``init_state_index``: (its states with the expert's labels,
    whether the executed trajectory succeeded). With ``stop_off_plan`` the states from the step the
    expert went off its plan are left out (None if that was the first step)."""
    torch.manual_seed(seed)
    driver = PolicyDrivenExpert(expert, policy, beta, seed)
    episode = run_expert_episode(env, driver, init_state_index=init_state_index, record=True)
    kept = episode.steps if driver.labelled_steps is None or not stop_off_plan else driver.labelled_steps
    demo = episode.to_demo(require_success=False).head(kept) if kept else None
    if demo is not None:
        demo.attrs.update({"source": "dagger", "beta": float(beta), "success": bool(episode.success),
                           "expert_steps": int(driver.expert_steps), "executed_steps": int(episode.steps)})
    return demo, bool(episode.success)
