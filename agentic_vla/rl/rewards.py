"""Trajectory rewards: Adaptive Reward Synthesis (ARS) and its baselines, one equation per function.

Inputs per episode: the environment's success and, for the dense rewards, the ``ProgressTrace``
its progress critic recorded (p_k(t) at step 0, every ``check_interval`` steps and at the end; see
``agentic_vla.critics``). With K sub-goals:

===========================================  =============================  =====================
equation                                     function                       reward kind
===========================================  =============================  =====================
Delta_k = max_t p_k(t) - p_k(0)              ``progress_deltas``            every dense kind
achieved_k: p_k >= threshold at a milestone  ``subgoal_achieved``           every dense kind
R = sum_k w_k Delta_k                        ``ars_reward``                 ars and its controls
R = sum_k Delta_k                            ``progress_reward``            progress
R = 1[success]                               ``binary_reward``              binary (SimpleVLA-RL)
R = success_coef * success + R_dense         ``with_success_term``          every dense kind
w_k = 1 - c_k                                ``capability.ars_weights``     ars
w_k = 1 / K                                  ``uniform_weights``            uniform
w_k = 1 at k*(i), floor elsewhere            ``fixed_schedule_weights``     fixed_schedule
w_k = eps / K + (1 - eps) LP_k / sum_j LP_j  ``learning_progress_weights``  learning_progress
===========================================  =============================  =====================

The controls, each a run of the same flow:

* ``uniform``: the ARS pipeline with equal weights 1/K, the control for the capability weighting
  (under GRPO's per-group normalisation it ranks a group exactly as ``progress`` does; they differ
  only in scale);
* ``fixed_schedule``: a hand-set curriculum, the control for *measuring* capability: the weights
  follow the iteration index, not the policy. In iteration i of N the focus is sub-goal
  k*(i) = min(K - 1, floor(K * i / N)), with weight 1, and every other sub-goal gets
  ``schedule_floor`` (default 0.1);
* ``learning_progress``: learning-progress sampling (Oudeyer et al. 2007; Baranes & Oudeyer 2013)
  instead of "how far from mastered": LP_k = |c_k(t) - c_k(t - W)| (W = ``lp_window``; before W
  updates the initial capabilities stand in for c_k(t - W)), eps = ``lp_epsilon``, and w_k = 1 / K
  while no sub-goal has moved. The weights sum to 1 and every sub-goal keeps at least eps / K.

The success term is this project's recipe, not the paper's equation: without it a success is
ranked only by the progress its critic saw, and a failure that came close scores about as much.
With it a success outranks every failure whose dense reward exceeds the success's by less than
``success_coef``. ``success_coef=0`` is the paper's R alone; ``binary`` has no dense part.

Algorithm 1's order: rewards use the capabilities of the iteration *before* the update; the
capability update (``update_capabilities``) runs after the policy update.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from agentic_vla.config import positive_ints
from agentic_vla.critics.protocol import ProgressTrace
from agentic_vla.errors import ConfigError
from agentic_vla.rl.capability import CapabilityTracker
from agentic_vla.subgoals import SubGoal

REWARD_KINDS = ("ars", "binary", "progress", "uniform", "fixed_schedule", "learning_progress")


@dataclass
class RewardConfig:
    kind: str = "ars"  # "ars" | "binary" | "progress" | "uniform" | "fixed_schedule" | "learning_progress"
    alpha: float = 0.9  # capability EMA coefficient (paper)
    schedule_floor: float = 0.1  # fixed_schedule: weight of the sub-goals outside the current slice
    lp_window: int = 3  # learning_progress: W, iterations between the capabilities compared
    lp_epsilon: float = 0.1  # learning_progress: share of the weight spread uniformly (floor eps / K)
    success_threshold: float = 0.9  # progress at which a sub-goal counts as achieved
    check_interval: int = 16  # env steps between progress checks (paper, Table 8)
    milestone_interval: int = 64  # env steps between milestones: achievement checks (paper, Table 8)
    # Dense kinds: R = success_coef * success + R_dense (the recipe's success term; 0: the paper's R).
    success_coef: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in REWARD_KINDS:
            raise ConfigError(f"RewardConfig.kind must be one of {', '.join(REWARD_KINDS)}, got {self.kind!r}")
        if not 0.0 <= self.alpha < 1.0:
            raise ConfigError(f"RewardConfig.alpha must lie in [0, 1), got {self.alpha}")
        if not 0.0 < self.success_threshold <= 1.0:
            raise ConfigError(f"RewardConfig.success_threshold must lie in (0, 1], got {self.success_threshold}")
        if not 0.0 <= self.schedule_floor <= 1.0:
            raise ConfigError(f"RewardConfig.schedule_floor is a weight in [0, 1], got {self.schedule_floor}")
        if not 0.0 <= self.lp_epsilon <= 1.0:
            raise ConfigError(f"RewardConfig.lp_epsilon is a mixing share in [0, 1], got {self.lp_epsilon}")
        if isinstance(self.success_coef, bool) or not isinstance(self.success_coef, (int, float)) \
                or not 0.0 <= self.success_coef < float("inf"):
            raise ConfigError(f"RewardConfig.success_coef must be a finite number >= 0 (0 leaves the dense reward "
                              f"without a success term), got {self.success_coef!r}")
        positive_ints(self, "check_interval", "milestone_interval", "lp_window")
        if self.milestone_interval % self.check_interval:
            raise ConfigError(
                f"RewardConfig.milestone_interval={self.milestone_interval} must be a multiple of "
                f"check_interval={self.check_interval}: milestones are read from the progress checks"
            )

    @property
    def needs_critic(self) -> bool:
        return self.kind != "binary"


# ---------------------------------------------------------------------- from traces to deltas
def progress_deltas(trace: ProgressTrace) -> np.ndarray:
    """Delta_k, the progress gain on sub-goal k over the trajectory, (K,) in [0, 1]:

        Delta_k = max_t p_k(t) - p_k(0),   t over the trace's checks (0, 16, 32, ..., T)

    with p_k(t) the progress critic's estimate on sub-goal k at step t. The maximum, not the last
    value, because sub-goals are sequential: reaching the first of two objects is progress that
    moving on to the second must not take back.
    """
    values = trace.array()
    if not len(values):
        raise ValueError("an empty progress trace: the critic never ran for this episode")
    return values.max(axis=0) - values[0]


def subgoal_achieved(trace: ProgressTrace, config: RewardConfig) -> np.ndarray:
    """(K,) bool: sub-goal k is achieved when p_k(t) >= ``success_threshold`` at a milestone t
    (every ``milestone_interval`` steps after the start) or at the episode's end T."""
    values = trace.array()
    steps = np.asarray(trace.steps)
    at_milestone = ((steps > 0) & (steps % config.milestone_interval == 0)) | (steps == steps.max())
    return (values[at_milestone] >= config.success_threshold).any(axis=0)


# ---------------------------------------------------------------------- rewards
def ars_reward(deltas: np.ndarray, weights: np.ndarray) -> float:
    """R = sum_k w_k * Delta_k  (Adaptive Reward Synthesis; the controls differ only in w)."""
    deltas, weights = np.asarray(deltas, dtype=np.float64), np.asarray(weights, dtype=np.float64)
    if deltas.shape != weights.shape:
        raise ValueError(f"{deltas.size} deltas but {weights.size} weights: one per sub-goal")
    return float(weights @ deltas)


def progress_reward(deltas: np.ndarray) -> float:
    """R = sum_k Delta_k: progress without sub-goal weights (baseline)."""
    return float(np.sum(deltas))


def binary_reward(success: bool) -> float:
    """R = 1 on success, else 0 (SimpleVLA-RL)."""
    return float(bool(success))


def with_success_term(dense: np.ndarray, successes: np.ndarray, coef: float) -> np.ndarray:
    """R = coef * success + R_dense per episode (the recipe's success term on a dense reward)."""
    return coef * np.asarray(successes, dtype=np.float64) + np.asarray(dense, dtype=np.float64)


# ---------------------------------------------------------------------- sub-goal weights of the controls
def uniform_weights(n_subgoals: int) -> np.ndarray:
    """w_k = 1 / K for every sub-goal (control for ARS's capability weighting)."""
    return np.full(n_subgoals, 1.0 / n_subgoals)


def fixed_schedule_weights(n_subgoals: int, iteration: int, total_iterations: int, floor: float = 0.1) -> np.ndarray:
    """A hand-set curriculum (control): w_k = 1 for the focus k* = min(K - 1, floor(K i / N)),
    ``floor`` for every other sub-goal; i is the 0-based iteration, N the run's iterations."""
    if total_iterations < 1 or not 0 <= iteration:
        raise ValueError(f"the fixed schedule needs 0 <= iteration and total_iterations >= 1, "
                         f"got iteration={iteration}, total_iterations={total_iterations}")
    focus = min(n_subgoals - 1, (n_subgoals * iteration) // total_iterations)
    weights = np.full(n_subgoals, float(floor))
    weights[focus] = 1.0
    return weights


def learning_progress_weights(tracker: CapabilityTracker, window: int = 3, epsilon: float = 0.1) -> np.ndarray:
    """Learning-progress weights (control): w_k = eps / K + (1 - eps) LP_k / sum_j LP_j with
    LP_k = |c_k(t) - c_k(t - W)|; uniform while no capability has moved."""
    now = tracker.capabilities
    progress = np.abs(now - tracker.capabilities_at(len(tracker.history) - window))
    n = len(now)
    total = float(progress.sum())
    if total <= 1e-12:
        return uniform_weights(n)
    return epsilon / n + (1.0 - epsilon) * progress / total


def reward_weights(config: RewardConfig, tracker: CapabilityTracker | None, n_subgoals: int,
                   iteration: int | None = None, total_iterations: int | None = None) -> np.ndarray | None:
    """The sub-goal weights w a reward kind uses (None for the binary reward). ``fixed_schedule``
    needs the 0-based ``iteration`` and the run's ``total_iterations``."""
    if config.kind in ("ars", "learning_progress"):
        if tracker is None:
            raise ValueError(f"the {config.kind!r} reward needs a CapabilityTracker")
        if config.kind == "ars":
            return tracker.weights
        return learning_progress_weights(tracker, config.lp_window, config.lp_epsilon)
    if config.kind == "fixed_schedule":
        if iteration is None or total_iterations is None:
            raise ValueError("the 'fixed_schedule' reward follows the iteration index: pass iteration and "
                             "total_iterations to compute_rewards")
        return fixed_schedule_weights(n_subgoals, iteration, total_iterations, config.schedule_floor)
    if config.kind == "uniform":
        return uniform_weights(n_subgoals)
    if config.kind == "progress":
        return np.ones(n_subgoals)  # implicit in progress_reward; reported for the UI
    return None


# ---------------------------------------------------------------------- one iteration's batch
@dataclass
class RewardBatch:
    rewards: np.ndarray  # (N,)
    successes: np.ndarray  # (N,) bool, the environment's own check
    deltas: np.ndarray | None = None  # (N, K), dense kinds only
    achieved: np.ndarray | None = None  # (N, K) bool, dense kinds only
    weights: np.ndarray | None = None  # (K,) used for this batch
    subgoals: tuple[SubGoal, ...] = field(default_factory=tuple)
    kind: str = ""  # the RewardConfig.kind that computed it
    dense_rewards: np.ndarray | None = None  # (N,) dense kinds: R_dense, before the success term

    def rows(self) -> list[dict]:
        """Per sub-goal: mean gain, achievement rate and weight (for the UI)."""
        if self.deltas is None:
            return []
        return [{"subgoal": s.text, "mean_delta": round(float(self.deltas[:, k].mean()), 4),
                 "achieved": round(float(self.achieved[:, k].mean()), 4),
                 "weight": round(float(self.weights[k]), 4)} for k, s in enumerate(self.subgoals)]


def compute_rewards(successes: Sequence[bool], traces: Sequence[ProgressTrace] | None, config: RewardConfig,
                    tracker: CapabilityTracker | None = None, iteration: int | None = None,
                    total_iterations: int | None = None) -> RewardBatch:
    """One reward per episode, by ``config.kind`` (``iteration``/``total_iterations``: see
    ``reward_weights``)."""
    successes = np.asarray(successes, dtype=bool)
    if not config.needs_critic:
        return RewardBatch(np.array([binary_reward(s) for s in successes]), successes, kind=config.kind)
    if traces is None or len(traces) != len(successes):
        raise ValueError(f"the {config.kind!r} reward needs one progress trace per episode "
                         f"({len(successes)} episodes, {0 if traces is None else len(traces)} traces)")
    subgoals = traces[0].subgoals
    if any(t.subgoals != subgoals for t in traces):
        raise ValueError("progress traces of one batch must score the same sub-goals")
    deltas = np.stack([progress_deltas(t) for t in traces])
    achieved = np.stack([subgoal_achieved(t, config) for t in traces])
    weights = reward_weights(config, tracker, len(subgoals), iteration, total_iterations)
    if config.kind == "progress":
        dense = np.array([progress_reward(d) for d in deltas])
    else:
        dense = np.array([ars_reward(d, weights) for d in deltas])
    rewards = with_success_term(dense, successes, config.success_coef)
    return RewardBatch(rewards, successes, deltas, achieved, weights, subgoals, config.kind, dense)


def update_capabilities(tracker: CapabilityTracker, batch: RewardBatch) -> np.ndarray:
    """Algorithm 1's capability step, after the policy update: c_k from the batch's achievements."""
    if batch.achieved is None:
        raise ValueError("capabilities are estimated from sub-goal achievement: use a dense reward kind")
    # ARS's own weights are already in the history (1 - c); other kinds' are kept for the plot.
    other = batch.kind not in ("", "ars")
    return tracker.update(batch.achieved, batch.weights if other else None, batch.kind if other else None)
