"""An episode's draws depend on (run seed, request index) only: not on the worker that ran it,
on which other episodes shared its inference batch, or on what the engine ran before.

Worker replies arrive in timing order, so with several worker processes batch membership differs
from run to run; before each episode had its own sampling generator, two runs of the same seed
(and the same adaptation run, resumed or not) could sample different actions.
(robosuite/lift, 24 steps, an untrained TinyVLA at the paper's temperature 1.2.)
"""

import pytest
import torch

from agentic_vla.envs import EnvConfig
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.rollout import EpisodeRequest, RolloutEngine, _LocalWorker, _WorkerSetup

ENV = EnvConfig(max_steps=24)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return TinyVLAPolicy(TinyVLAConfig()).eval()


def _requests():
    # Two groups of two: episodes of a group share an initial state and must still differ.
    return [EpisodeRequest("robosuite/lift", init_state_index=i // 2, record=True) for i in range(4)]


def _tokens(episodes):
    return [torch.stack([torch.as_tensor(d.tokens) for d in e.decisions]) for e in episodes]


def _log_probs(episodes):
    return [torch.stack([torch.as_tensor(d.log_probs) for d in e.decisions]) for e in episodes]


def test_the_same_run_seed_gives_the_same_episodes_in_process_and_on_two_worker_processes(policy):
    with RolloutEngine(policy, ENV, workers=0, temperature=1.2, seed=5) as engine:
        engine.run(_requests()[:1])  # an earlier run must not shift the seeded one's draws
        local = engine.run(_requests(), seed=1234)
    with RolloutEngine(policy, ENV, workers=2, temperature=1.2, seed=99) as engine:
        pooled = engine.run(_requests(), seed=1234)
    for a, b in zip(_tokens(local), _tokens(pooled)):
        assert torch.equal(a, b)
    assert [e.length for e in local] == [e.length for e in pooled] == [24] * 4
    # Same initial state, different draws: GRPO's group needs distinct rollouts.
    assert not torch.equal(_tokens(local)[0], _tokens(local)[1])


def test_without_a_run_seed_successive_runs_differ_and_repeat_with_the_engine_seed(policy):
    def two_runs(seed):
        with RolloutEngine(policy, ENV, workers=0, temperature=1.2, seed=seed) as engine:
            return [_tokens(engine.run(_requests()[:1]))[0] for _ in range(2)]

    first, second = two_runs(3)
    assert not torch.equal(first, second)
    again = two_runs(3)
    assert torch.equal(first, again[0]) and torch.equal(second, again[1])


def test_an_episode_is_the_same_bit_for_bit_whether_or_not_it_shared_an_inference_batch(policy):
    """Two in-process workers are always ready together, so every decision is asked for in pairs;
    a batched forward would round each sample's log-probabilities by its neighbour (~1e-7), and
    GRPO's ratios and the next iteration's weights would inherit the drift."""
    with RolloutEngine(policy, ENV, workers=0, temperature=1.2) as engine:
        alone = engine.run(_requests(), seed=77)
    with RolloutEngine(policy, ENV, workers=0, temperature=1.2) as engine:
        engine.workers.append(_LocalWorker(_WorkerSetup(ENV, None, None, 16, 0)))
        paired = engine.run(_requests(), seed=77)
    assert engine.stats.decisions > 0
    for a, b in zip(_log_probs(alone), _log_probs(paired)):
        assert torch.equal(a, b)
    for a, b in zip(_tokens(alone), _tokens(paired)):
        assert torch.equal(a, b)
