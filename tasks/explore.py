"""Stage: training rollouts with Language-Guided Exploration (LGE).

The rollout engine does the work (``agentic_vla.rollout``): every environment worker builds the
exploration critic, queries it every ``ExplorationConfig.interval`` steps, and the policy acts on
instruction + suggestion with a probability that falls as the recent reward R_bar rises (the
equation lives in ``agentic_vla.critics.exploration.suggestion_probability``). This stage supplies
R_bar, per sub-goal, and shows a sample of the suggestions in the Prefect UI.

LGE only helps a policy that has learnt to act on suggestions: ``lge_explorer`` decides, from the
policy (``follows_suggestions``) and ``ExplorationConfig.untrained_base``, whether a run explores.

Evaluation never explores: ``tasks.evaluate`` builds an evaluation engine, which refuses explorers.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.critics.exploration import ExplorationConfig, recent_reward
from agentic_vla.errors import ConfigError
from agentic_vla.policy.protocol import follows_suggestions
from agentic_vla.rollout import Episode, EpisodeRequest, RolloutEngine
from tasks.artifacts import publish_table

logger = logging.getLogger(__name__)

LGE_ON = "on"
LGE_UNTRAINED = "off: base not trained to follow suggestions"
LGE_ALLOWED = "on (allowed: base not trained to follow suggestions)"
LGE_NONE = "disabled (--no-lge)"


def lge_explorer(policy, explorer: ExplorationConfig | None) -> tuple[ExplorationConfig | None, str]:
    """(the explorer a run uses, what LGE does in it) for ``policy`` and the run's ``explorer``.

    A policy not trained to follow suggestions has an untrained suggestion input, so acting on
    suggestions conditions it on noise: ``explorer.untrained_base`` says whether LGE is then off
    ("disable", with one warning), the run refused ("refuse") or LGE run anyway ("allow")."""
    if explorer is None or explorer.kind == "none":
        return None, LGE_NONE
    if follows_suggestions(policy):
        return explorer, LGE_ON
    if explorer.untrained_base == "refuse":
        raise ConfigError("LGE needs a base trained to follow suggestions: pre-train it with "
                          "`agentic-vla sft --suggestions`, or pass --no-lge")
    if explorer.untrained_base == "allow":
        return explorer, LGE_ALLOWED
    logger.warning("LGE is off for this run: the base policy was not trained to follow suggestions "
                   "(pre-train with `agentic-vla sft --suggestions`, or set ExplorationConfig.untrained_base='allow')")
    return None, LGE_UNTRAINED


def reward_subgoals(requests: Sequence[EpisodeRequest], scores_progress: bool) -> int:
    """K for R_bar: the requests' sub-goals when the run scores progress (a dense reward, which
    sums over them), 1 when it does not (the binary reward: success only)."""
    if not scores_progress or not requests:
        return 1
    return max(1, len(requests[0].subgoals or ()))


def lge_probability(explorer: ExplorationConfig | None, requests: Sequence[EpisodeRequest],
                    previous_rewards: Sequence[float] | None, scores_progress: bool) -> float | None:
    """p = p_max exp(-lambda R_bar) this iteration's LGE rollouts act on, from the previous
    iteration's rewards (None: LGE off)."""
    if explorer is None:
        return None
    return float(explorer.probability(recent_reward(previous_rewards, reward_subgoals(requests, scores_progress))))


def suggestion_rows(episodes: Sequence[Episode], limit: int = 20) -> list[dict]:
    """Up to ``limit`` suggestions the policy acted on, spread over the episodes, for the UI."""
    rows = [{"task": e.request.task_name, "episode": i, "step": step, "subgoal": suggestion.subgoal_index,
             "suggestion": suggestion.text, "source": suggestion.source, "success": e.success}
            for i, e in enumerate(episodes) for step, suggestion in e.suggestions]
    if len(rows) <= limit:
        return rows
    return [rows[int(k)] for k in np.linspace(0, len(rows) - 1, limit)]


def explore_rollouts(engine: RolloutEngine, requests: list[EpisodeRequest],
                     previous_rewards: Sequence[float] | None = None, seed: int | None = None,
                     n_subgoals: int | None = None) -> list[Episode]:
    """Run training rollouts on an engine built with ``explorer=ExplorationConfig(...)``; ``seed``
    is the run seed ``RolloutEngine.run`` derives every episode's draws from; ``n_subgoals`` is K
    for R_bar (None: ``reward_subgoals``)."""
    if engine.explorer is None:
        raise ValueError("explore_rollouts needs an engine built with explorer=ExplorationConfig(...); "
                         "for rollouts without LGE call engine.run directly")
    k = reward_subgoals(requests, engine.critic is not None) if n_subgoals is None else n_subgoals
    return engine.run(requests, recent_reward=recent_reward(previous_rewards, k), seed=seed)


@task(name="explore", cache_policy=NO_CACHE, task_run_name="rollouts with LGE ({iteration})")
def explore_rollouts_task(engine: RolloutEngine, requests: list[EpisodeRequest],
                          previous_rewards: list[float] | None = None, iteration: int = 0,
                          seed: int | None = None, n_subgoals: int | None = None) -> list[Episode]:
    episodes = explore_rollouts(engine, requests, previous_rewards, seed, n_subgoals)
    k = reward_subgoals(requests, engine.critic is not None) if n_subgoals is None else n_subgoals
    p = engine.explorer.probability(recent_reward(previous_rewards, k))
    publish_table(suggestion_rows(episodes), f"suggestions-{iteration}",
                  f"iteration {iteration}: suggestions acted on (p = {p:.2f})")
    return episodes
