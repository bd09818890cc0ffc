"""Stage: trajectory rewards (Adaptive Reward Synthesis and its baselines) and capability estimates,
published to the Prefect UI.

The maths is in the domain package: the rewards and their weights in ``agentic_vla.rl.rewards``,
the capabilities c_k and w_k = 1 - c_k in ``agentic_vla.rl.capability``. These stages compute a
batch's rewards, update the capabilities after the policy update (Algorithm 1's order), and
publish the per-sub-goal tables and the capability curves (the paper's Figure 3).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.critics import ProgressTrace
from agentic_vla.rl.capability import CapabilityTracker
from agentic_vla.rl.rewards import RewardBatch, RewardConfig, compute_rewards, update_capabilities
from tasks.artifacts import publish_media, publish_table


def plot_capability_curves(tracker: CapabilityTracker, path: str | Path) -> Path:
    """Capability c_k and weight w_k per sub-goal over iterations (the paper's Figure 3)."""
    from agentic_vla.plots import saved_figure

    path = Path(path)
    iterations = [h["iteration"] for h in tracker.history]
    with saved_figure(path, 1, 2, figsize=(9, 3.2), sharex=True) as (fig, (ax_c, ax_w)):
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
