"""The rollout engine runs the progress critic and the explorer inside its workers: traces and
suggestions come back with the episodes (robosuite/lift, 20 steps, an untrained TinyVLA)."""

import pytest
import torch

from agentic_vla.critics import CriticConfig
from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.envs import EnvConfig
from agentic_vla.errors import ConfigError
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.rollout import EpisodeRequest, RolloutEngine
from tasks.explore import explore_rollouts
from tests.critics.scenes import PICK

ENV = EnvConfig(max_steps=20)
CRITIC = CriticConfig("state", {"use_text_encoder": False})
INTERVAL = 5  # shorter than a chunk (8), so that the engine must cut chunks at query steps


def explorer(p_max: float = 1.0) -> ExplorationConfig:
    return ExplorationConfig("scene", p_max=p_max, interval=INTERVAL, options={"use_text_encoder": False})


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return TinyVLAPolicy(TinyVLAConfig()).eval()


def _requests(n: int):
    return [EpisodeRequest("robosuite/lift", init_state_index=i, record=True, subgoals=PICK) for i in range(n)]


def _assert_trace(episode):
    trace = episode.progress
    assert trace is not None and "stand-in for VLAC" in trace.critic
    assert trace.steps == [0, 16, 20]  # every 16 steps, and the final state
    values = trace.array()
    assert values.shape == (3, len(PICK)) and values.min() >= 0.0 and values.max() <= 1.0


def test_in_process_engine_returns_traces_and_acts_on_suggestions_at_query_steps(policy):
    with RolloutEngine(policy, ENV, workers=0, seed=0, critic=CRITIC, explorer=explorer()) as engine:
        guided = explore_rollouts(engine, _requests(1), previous_rewards=None)  # p = p_max = 1: every query
        unguided = explore_rollouts(engine, _requests(1), previous_rewards=[1e3, 1e3])  # p ~ 0: none
        with pytest.raises(ConfigError, match="no subgoals"):
            engine.run([EpisodeRequest("robosuite/lift", 0)])
    for episode in guided:
        _assert_trace(episode)
        assert [d.n_executed for d in episode.decisions] == [INTERVAL] * 4  # chunks cut at steps 5, 10, 15
        steps = [step for step, _ in episode.suggestions]
        assert steps[0] == 0 and set(steps) <= {0, 5, 10, 15}
        by_step = dict(episode.suggestions)
        for k, decision in enumerate(episode.decisions):  # each decision acted on the suggestion in force
            assert decision.suggestion == (by_step[k * INTERVAL].text if k * INTERVAL in by_step else None)
        assert all(s.source == "scene" and s.direction is not None for _, s in episode.suggestions)
    (quiet,) = unguided
    _assert_trace(quiet)
    assert quiet.suggestions == [] and all(d.suggestion is None for d in quiet.decisions)


def test_a_held_suggestion_ends_after_hold_steps_and_the_policy_is_back_on_the_instruction(policy):
    held = ExplorationConfig("scene", p_max=1.0, interval=10, hold=3, options={"use_text_encoder": False})
    with RolloutEngine(policy, ENV, workers=0, seed=0, explorer=held) as engine:
        (episode,) = engine.run(_requests(1))
    # queries at 0 and 10, each held 3 steps: chunks cut at 3, 10, 13 (and the 8-step cap)
    starts = [0]
    for d in episode.decisions[:-1]:
        starts.append(starts[-1] + d.n_executed)
    assert starts[:4] == [0, 3, 10, 13]
    by_step = dict(episode.suggestions)
    for start, decision in zip(starts, episode.decisions):
        assert decision.suggestion == (by_step[start].text if start in by_step else None)
    assert episode.decisions[1].suggestion is None and episode.decisions[3].suggestion is None
    with pytest.raises(ConfigError, match="hold must be a positive number of steps"):
        ExplorationConfig(hold=0)


def test_an_explorer_without_a_progress_critic_judges_the_subgoal_itself(policy):
    with RolloutEngine(policy, ENV, workers=0, seed=0, explorer=explorer()) as engine:
        (episode,) = engine.run(_requests(1))
    assert episode.progress is None
    assert episode.suggestions[0][0] == 0 and episode.suggestions[0][1].subgoal_index == 0


def test_worker_processes_build_the_critic_and_send_the_trace_back(policy):
    with RolloutEngine(policy, ENV, workers=1, seed=0, critic=CRITIC) as engine:
        episodes = engine.run(_requests(1))
    for episode in episodes:
        _assert_trace(episode)
        assert episode.suggestions == [] and all(d.suggestion is None for d in episode.decisions)
        assert sum(d.n_executed for d in episode.decisions) == episode.length == 20
