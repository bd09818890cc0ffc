"""How often suggestions are acted on: p = p_max * exp(-lambda * R_bar), queried at step 0 and every
``interval`` steps, seeded; and never at evaluation."""

import inspect
import math
import pickle

import numpy as np
import pytest

from agentic_vla.critics.exploration import (
    ExplorationConfig,
    SuggestionSchedule,
    make_explorer,
    suggestion_probability,
)
from agentic_vla.errors import ConfigError
from agentic_vla.rollout import Episode, EpisodeRequest, RolloutEngine
from tasks import evaluate
from tasks.explore import explore_rollouts, recent_reward, suggestion_rows


def test_probability_follows_the_papers_equation():
    assert suggestion_probability(None) == pytest.approx(0.8)  # no reward yet counts as R_bar = 0
    assert suggestion_probability(0.0) == pytest.approx(0.8)
    assert suggestion_probability(1.0) == pytest.approx(0.8 * math.exp(-0.5))
    assert suggestion_probability(2.0, p_max=0.5, lam=1.0) == pytest.approx(0.5 * math.exp(-2.0))
    rewards = np.linspace(0, 5, 11)
    assert np.all(np.diff([suggestion_probability(r) for r in rewards]) < 0)  # more reward, less guidance
    assert ExplorationConfig(p_max=0.6, lam=0.25).probability(0.4) == pytest.approx(0.6 * math.exp(-0.1))
    with pytest.raises(ValueError, match="finite"):
        suggestion_probability(float("nan"))


def test_recent_reward_is_the_mean_of_the_last_iteration():
    assert recent_reward([0.2, 0.4, 0.9]) == pytest.approx(0.5)
    assert recent_reward([]) is None and recent_reward(None) is None


def test_schedule_queries_every_interval_and_draws_at_rate_p_reproducibly():
    schedule = SuggestionSchedule(0.3, 50, np.random.default_rng(7))
    assert [s for s in range(0, 201) if schedule.due(s)] == [0, 50, 100, 150, 200]
    draws = [schedule.draw() for _ in range(4000)]
    assert np.mean(draws) == pytest.approx(0.3, abs=0.03)
    again = SuggestionSchedule(0.3, 50, np.random.default_rng(7))
    assert [again.draw() for _ in range(4000)] == draws
    never = SuggestionSchedule(0.0, 50, np.random.default_rng(0))
    always = SuggestionSchedule(1.0, 50, np.random.default_rng(0))
    assert not any(never.draw() for _ in range(100)) and all(always.draw() for _ in range(100))


@pytest.mark.parametrize("kwargs, match", [
    ({"kind": "rnd"}, "kind"), ({"p_max": 1.5}, "p_max"), ({"lam": -1.0}, "lam"),
    ({"interval": 0}, "interval"), ({"achieved_threshold": 0.0}, "achieved_threshold"),
    ({"options": {"align_tolerence": 0.02}}, "align_tolerence"), ({"options": {"open_width": 0.0}}, "open_width"),
])
def test_config_is_validated_on_construction(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        ExplorationConfig(**kwargs)


def test_config_is_picklable_and_none_builds_nothing():
    config = pickle.loads(pickle.dumps(ExplorationConfig("scene", interval=25, options={"use_text_encoder": False})))
    assert config.interval == 25 and config.p_max == 0.8 and config.lam == 0.5
    assert make_explorer(ExplorationConfig("none")) is None


class _Policy:
    """Never asked to act: these tests stop at the engine's constructor."""

    config = None


def test_an_evaluation_engine_refuses_every_source_of_suggestions():
    with pytest.raises(ConfigError, match="evaluation never explores"):
        RolloutEngine(_Policy(), evaluation=True, explorer=ExplorationConfig("scene"))
    with pytest.raises(ConfigError, match="evaluation never explores"):
        RolloutEngine(_Policy(), evaluation=True, suggestion_fn=lambda episode, obs: "move left")
    with pytest.raises(ConfigError, match="not both"):
        RolloutEngine(_Policy(), explorer=ExplorationConfig("scene"), suggestion_fn=lambda episode, obs: None)
    engine = RolloutEngine(_Policy(), evaluation=True, explorer=ExplorationConfig("none"))  # "none": no explorer
    with pytest.raises(ValueError, match="needs an engine built with explorer"):
        explore_rollouts(engine, [])
    engine.close()


def test_evaluate_policy_cannot_be_given_an_explorer_and_builds_an_evaluation_engine(monkeypatch):
    assert not {"explorer", "suggestion_fn"} & set(inspect.signature(evaluate.evaluate_policy).parameters)
    built = []

    class RecordingEngine:
        def __init__(self, policy, env_config=None, **kwargs):
            built.append(kwargs)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            pass

        def run(self, requests, progress=None):
            return [Episode(r, "lift the cube", ("cube",)) for r in requests]

    class Policy:
        def eval(self):
            return self

    monkeypatch.setattr(evaluate, "RolloutEngine", RecordingEngine)
    result = evaluate.evaluate_policy(Policy(), ["robosuite/lift"], n_episodes=2, progress=False)
    assert len(result.tasks[0].successes) == 2
    assert built == [{"workers": 0, "temperature": 1.0, "greedy": True, "seed": 0, "evaluation": True}]


def test_suggestion_rows_sample_what_was_acted_on():
    from agentic_vla.critics.exploration import Suggestion

    episodes = []
    for i in range(3):
        episode = Episode(EpisodeRequest("robosuite/lift", i), "lift the cube", ("cube",))
        episode.suggestions = [(step, Suggestion(f"lower the gripper toward the cube {i}", None, 0, "scene"))
                               for step in (0, 50, 100)]
        episodes.append(episode)
    rows = suggestion_rows(episodes, limit=4)
    assert len(rows) == 4 and rows[0]["step"] == 0 and rows[-1]["episode"] == 2
    assert len(suggestion_rows(episodes)) == 9
