"""Stage: trajectory rewards (Adaptive Reward Synthesis and its baselines) and capability estimates.

Inputs per episode: the environment's success and, for the dense rewards, the ``ProgressTrace``
its progress critic recorded (p_k at step 0, every ``check_interval`` steps and at the end; see
``agentic_vla.critics``). Reward kinds, each a run of the same flow:

* ``ars``: sub-goals weighted by how far the policy still is from mastering them (the method);
* ``uniform``: the ARS pipeline with equal weights 1/K, the control for the capability weighting
  (under GRPO's per-group normalisation it ranks a group exactly as ``progress`` does; they differ
  only in scale);
* ``progress``: summed progress, no sub-goal weights;
* ``binary``: success only (SimpleVLA-RL);
* ``fixed_schedule``: a hand-set curriculum, the control for *measuring* capability: the weights
  follow the iteration index, not the policy. In iteration i of N, with K sub-goals, the focus is
  sub-goal k*(i) = min(K - 1, floor(K * i / N)) and

      w_k = 1 for k = k*(i),   w_k = ``schedule_floor`` (default 0.1) otherwise,

  so the first N/K iterations reward the first sub-goal, the next N/K the second, and so on;
* ``learning_progress``: learning-progress sampling (Oudeyer et al. 2007; Baranes & Oudeyer 2013)
  instead of "how far from mastered": with the same capabilities c_k(t) after t tracker updates
  and LP_k = |c_k(t) - c_k(t - W)| (W = ``lp_window`` iterations; before W updates the initial
  capabilities stand in for c_k(t - W)),

      w_k = eps / K + (1 - eps) * LP_k / sum_j LP_j     (eps = ``lp_epsilon``, default 0.1),

  and w_k = 1 / K while no sub-goal has moved (sum_j LP_j = 0). The weights sum to 1 (like
  ``uniform``'s) and every sub-goal keeps at least eps / K.

Every weighted kind (``ars``, ``uniform``, ``fixed_schedule``, ``learning_progress``) runs the same
pipeline: critic deltas Delta_k, R = sum_k w_k Delta_k, the capability tracker updated after the
policy; only the weights differ (``reward_weights``). ARS's w_k = 1 - c_k lives in
``CapabilityTracker.weights`` only.

The success term (this project's recipe, not the paper's equation): every dense kind adds the
environment's success,

    R = success_coef * success + R_dense        (R_dense: sum_k w_k Delta_k, or summed progress)

(``with_success_term``; ``RewardConfig.success_coef``, default 1). Without it a success is ranked
only by the progress its critic saw: a failure that came close scores about as much, and with a
critic that misjudges progress, more. With it a success outranks every failure whose dense reward
exceeds the success's by less than ``success_coef`` (with weights summing to at most 1, as
``uniform``'s, every failure), and succeeding is the largest contrast a group can hold.
``success_coef=0`` is the paper's R alone (the old behaviour); ``binary`` has no dense part and is
unchanged. ``RewardBatch.dense_rewards`` keeps R_dense.

Algorithm 1's order: rewards use the capabilities of the iteration *before* the update; the
capability update (``update_capabilities``) runs after the policy update.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.critics import ProgressTrace
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal
from tasks.artifacts import publish_media, publish_table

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
        for name in ("check_interval", "milestone_interval", "lp_window"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"RewardConfig.{name} must be a positive integer, got {value!r}")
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
    """(K,) bool: sub-goal k reached ``success_threshold`` at a milestone (every
    ``milestone_interval`` steps after the start) or at the episode's end."""
    values = trace.array()
    steps = np.asarray(trace.steps)
    at_milestone = ((steps > 0) & (steps % config.milestone_interval == 0)) | (steps == steps.max())
    return (values[at_milestone] >= config.success_threshold).any(axis=0)


# ---------------------------------------------------------------------- rewards
def ars_reward(deltas: np.ndarray, weights: np.ndarray) -> float:
    """R = sum_k w_k * Delta_k  (Adaptive Reward Synthesis)."""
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


def learning_progress_weights(tracker: "CapabilityTracker", window: int = 3, epsilon: float = 0.1) -> np.ndarray:
    """Learning-progress weights (control): w_k = eps / K + (1 - eps) LP_k / sum_j LP_j with
    LP_k = |c_k(t) - c_k(t - W)|; uniform while no capability has moved."""
    now = tracker.capabilities
    progress = np.abs(now - tracker.capabilities_at(len(tracker.history) - window))
    n = len(now)
    total = float(progress.sum())
    if total <= 1e-12:
        return uniform_weights(n)
    return epsilon / n + (1.0 - epsilon) * progress / total


class CapabilityTracker:
    """Per-sub-goal capability estimates c_k and the ARS weights w_k = 1 - c_k.

    After each iteration, with s_k the fraction of that iteration's trajectories that achieved
    sub-goal k:

        c_k <- alpha * c_k + (1 - alpha) * s_k

    c_k starts at 0 (every sub-goal weighted fully). One update per iteration, not per
    trajectory: per trajectory, a batch of 32 would leave alpha^32 = 3% of the old estimate and c
    would only echo the last batch.
    """

    def __init__(self, subgoals: Sequence[SubGoal], alpha: float = 0.9, initial: float = 0.0) -> None:
        if not subgoals:
            raise ValueError("a capability tracker needs at least one sub-goal")
        if not 0.0 <= alpha < 1.0:
            raise ConfigError(f"alpha must lie in [0, 1), got {alpha}")
        self.subgoals = tuple(subgoals)
        self.alpha = alpha
        self.initial = float(initial)
        self.capabilities = np.full(len(subgoals), self.initial)
        self.history: list[dict] = []  # one row per update: the paper's Figure 3 curves

    @property
    def weights(self) -> np.ndarray:
        """The ARS weights w_k = 1 - c_k (the one place this equation lives)."""
        return 1.0 - self.capabilities

    def capabilities_at(self, updates: int) -> np.ndarray:
        """c after ``updates`` updates (the initial value for 0 or fewer)."""
        if updates <= 0:
            return np.full(len(self.subgoals), self.initial)
        return np.asarray(self.history[updates - 1]["capability"], dtype=np.float64)

    def update(self, achieved: np.ndarray, reward_weights: np.ndarray | None = None,
               reward_kind: str | None = None) -> np.ndarray:
        """``achieved``: (N, K) bool per trajectory (or (K,) success rates); returns the new c.
        ``reward_weights``/``reward_kind``: the weights the iteration's rewards used, kept in the
        history for the plot when they are not ARS's."""
        achieved = np.asarray(achieved, dtype=np.float64)
        rates = achieved.mean(axis=0) if achieved.ndim == 2 else achieved
        if rates.shape != self.capabilities.shape:
            raise ValueError(f"achievement for {rates.size} sub-goals, tracker has {self.capabilities.size}")
        self.capabilities = self.alpha * self.capabilities + (1.0 - self.alpha) * rates
        row = {"iteration": len(self.history) + 1, "success_rate": rates.tolist(),
               "capability": self.capabilities.tolist(), "weight": self.weights.tolist()}
        if reward_weights is not None and reward_kind is not None:
            row.update(reward_kind=reward_kind, reward_weight=np.asarray(reward_weights, dtype=float).tolist())
        self.history.append(row)
        return self.capabilities

    def state_dict(self) -> dict:
        return {"subgoals": [s.to_dict() for s in self.subgoals], "alpha": self.alpha, "initial": self.initial,
                "capabilities": self.capabilities.tolist(), "history": list(self.history)}

    @classmethod
    def from_state_dict(cls, state: dict) -> "CapabilityTracker":
        tracker = cls([SubGoal.from_dict(s) for s in state["subgoals"]], state["alpha"], state.get("initial", 0.0))
        tracker.capabilities = np.asarray(state["capabilities"], dtype=np.float64)
        tracker.history = list(state["history"])
        return tracker


def reward_weights(config: RewardConfig, tracker: CapabilityTracker | None, n_subgoals: int,
                   iteration: int | None = None, total_iterations: int | None = None) -> np.ndarray | None:
    """The sub-goal weights a reward kind uses (None for the binary reward). ``fixed_schedule``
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
    if batch.achieved is None:
        raise ValueError("capabilities are estimated from sub-goal achievement: use a dense reward kind")
    # ARS's own weights are already in the history (1 - c); other kinds' are kept for the plot.
    other = batch.kind not in ("", "ars")
    return tracker.update(batch.achieved, batch.weights if other else None, batch.kind if other else None)


def plot_capability_curves(tracker: CapabilityTracker, path: str | Path) -> Path:
    """Capability c_k and weight w_k per sub-goal over iterations (the paper's Figure 3)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    iterations = [h["iteration"] for h in tracker.history]
    fig, (ax_c, ax_w) = plt.subplots(1, 2, figsize=(9, 3.2), sharex=True)
    # A control's own weights (the ones its rewards used) where the history has them, dashed
    # next to ARS's 1 - c_k, so a fixed schedule or learning-progress run shows what it rewarded.
    kinds = {h["reward_kind"] for h in tracker.history if "reward_kind" in h}
    for k, subgoal in enumerate(tracker.subgoals):
        ax_c.plot(iterations, [h["capability"][k] for h in tracker.history], label=subgoal.text)
        line, = ax_w.plot(iterations, [h["weight"][k] for h in tracker.history])
        if kinds:
            ax_w.plot(iterations, [h.get("reward_weight", [np.nan] * len(tracker.subgoals))[k]
                                   for h in tracker.history], linestyle="--", color=line.get_color())
    ax_c.set(xlabel="iteration", ylabel="capability c_k", ylim=(0, 1))
    ax_w.set(xlabel="iteration", ylim=(0, 1),
             ylabel="w_k = 1 - c_k" + (f" (dashed: {', '.join(sorted(kinds))})" if kinds else ""))
    ax_c.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@task(name="compute-rewards", cache_policy=NO_CACHE, task_run_name="rewards ({config.kind})")
def compute_rewards_task(successes: Sequence[bool], traces: Sequence[ProgressTrace] | None, config: RewardConfig,
                         tracker: CapabilityTracker | None = None, iteration: int | None = None,
                         total_iterations: int | None = None) -> RewardBatch:
    batch = compute_rewards(successes, traces, config, tracker, iteration, total_iterations)
    publish_table(batch.rows(), f"rewards-{config.kind}", "per sub-goal: mean progress gain, achievement, weight")
    return batch


@task(name="update-capabilities", cache_policy=NO_CACHE)
def update_capabilities_task(tracker: CapabilityTracker, batch: RewardBatch, plot_path: str | None = None) -> list[float]:
    capabilities = update_capabilities(tracker, batch)
    publish_table([{"subgoal": s.text, "capability": round(float(c), 4), "weight": round(float(w), 4)}
                   for s, c, w in zip(tracker.subgoals, capabilities, tracker.weights)],
                  "capabilities", "c_k and w_k = 1 - c_k after this iteration")
    if plot_path is not None:
        publish_media(plot_capability_curves(tracker, plot_path), "capability-curves", "Capabilities and weights")
    return capabilities.tolist()
