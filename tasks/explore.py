"""Stage: training rollouts with Language-Guided Exploration (LGE).

The rollout engine does the work (``agentic_vla.rollout``): every environment worker builds the
exploration critic, queries it every ``ExplorationConfig.interval`` steps, and the policy acts on
instruction + suggestion with a probability that falls as the recent reward R_bar rises (the
equation lives in ``agentic_vla.critics.exploration.suggestion_probability``). This stage supplies
R_bar and shows a sample of the suggestions in the Prefect UI.

Evaluation never explores: ``tasks.evaluate`` builds an evaluation engine, which refuses explorers.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.rollout import Episode, EpisodeRequest, RolloutEngine
from tasks.artifacts import publish_table


def recent_reward(rewards: Sequence[float] | None) -> float | None:
    """R_bar: the mean reward (ARS, or whichever the run uses) of the previous iteration's
    rollouts; None before the first iteration, which the probability counts as R_bar = 0."""
    if rewards is None or len(rewards) == 0:
        return None
    return float(np.mean(rewards))


def suggestion_rows(episodes: Sequence[Episode], limit: int = 20) -> list[dict]:
    """Up to ``limit`` suggestions the policy acted on, spread over the episodes, for the UI."""
    rows = [{"task": e.request.task_name, "episode": i, "step": step, "subgoal": suggestion.subgoal_index,
             "suggestion": suggestion.text, "source": suggestion.source, "success": e.success}
            for i, e in enumerate(episodes) for step, suggestion in e.suggestions]
    if len(rows) <= limit:
        return rows
    return [rows[int(k)] for k in np.linspace(0, len(rows) - 1, limit)]


def explore_rollouts(engine: RolloutEngine, requests: list[EpisodeRequest],
                     previous_rewards: Sequence[float] | None = None, seed: int | None = None) -> list[Episode]:
    """Run training rollouts on an engine built with ``explorer=ExplorationConfig(...)``; ``seed``
    is the run seed ``RolloutEngine.run`` derives every episode's draws from."""
    if engine.explorer is None:
        raise ValueError("explore_rollouts needs an engine built with explorer=ExplorationConfig(...); "
                         "for rollouts without LGE call engine.run directly")
    return engine.run(requests, recent_reward=recent_reward(previous_rewards), seed=seed)


@task(name="explore", cache_policy=NO_CACHE, task_run_name="rollouts with LGE ({iteration})")
def explore_rollouts_task(engine: RolloutEngine, requests: list[EpisodeRequest],
                          previous_rewards: list[float] | None = None, iteration: int = 0,
                          seed: int | None = None) -> list[Episode]:
    episodes = explore_rollouts(engine, requests, previous_rewards, seed)
    p = engine.explorer.probability(recent_reward(previous_rewards))
    publish_table(suggestion_rows(episodes), f"suggestions-{iteration}",
                  f"iteration {iteration}: suggestions acted on (p = {p:.2f})")
    return episodes
