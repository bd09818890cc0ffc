"""Evaluation on the GRPO loop's live engine (its workers keep their environments) gives what a
fresh evaluation engine gives, and LIBERO training never starts from an evaluation state."""

import json

import numpy as np
import pytest
import torch

from agentic_vla.critics import CriticConfig
from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.decomposers import DecomposerConfig, make_decomposer
from agentic_vla.envs import EnvConfig, get_task
from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET
from agentic_vla.policy import load_policy
from agentic_vla.rollout import EpisodeRequest, RolloutEngine
from tasks.evaluate import evaluate_policy, evaluation_init_states

TASKS = ["libero_object/0", "robosuite/lift"]
ENV = EnvConfig(max_steps=12)


def _subgoals(task):
    return make_decomposer(DecomposerConfig()).decompose(get_task(task).instruction)


def _training_engine(policy) -> RolloutEngine:
    """An engine as the adapt loop builds it: sampling, a progress critic and an explorer."""
    return RolloutEngine(policy, ENV, temperature=1.0, seed=3, critic=CriticConfig("state"),
                         explorer=ExplorationConfig(kind="scene", interval=4), check_interval=4)


def _train_once(engine, seed):
    requests = [EpisodeRequest(t, SAMPLED_STATE_OFFSET + 11, record=True, subgoals=_subgoals(t)) for t in TASKS]
    episodes = engine.run(requests, recent_reward=0.0, seed=seed)
    assert all(e.progress is not None for e in episodes)  # the critic ran
    return episodes


def test_live_engine_evaluation_equals_a_fresh_engine(base_checkpoint):
    torch.set_num_threads(1)
    fresh = evaluate_policy(load_policy(base_checkpoint), TASKS, 3, ENV, progress=False)

    learner = load_policy(base_checkpoint)
    learner.train()
    with _training_engine(learner) as engine:
        _train_once(engine, seed=5)  # the workers' environments are now mid-use
        live = evaluate_policy(load_policy(base_checkpoint), TASKS, 3, ENV, engine=engine, progress=False)
        assert engine.policy is learner and learner.training  # handed back as it was
        # Episode by episode, decision by decision: the same actions from the same observations.
        requests = [EpisodeRequest(t, i, record=True) for t in TASKS for i in evaluation_init_states(t, 2)]
        on_live = engine.run(requests, evaluation=True, greedy=True)
        _train_once(engine, seed=6)  # and the loop goes on as before
    with RolloutEngine(load_policy(base_checkpoint), ENV, greedy=True, evaluation=True) as new:
        on_fresh = new.run(requests)

    for a, b in zip(fresh.tasks, live.tasks):
        assert (a.task_name, a.init_states, a.successes, a.lengths) == (b.task_name, b.init_states, b.successes,
                                                                         b.lengths)
    assert fresh.env_steps == live.env_steps
    for a, b in zip(on_fresh, on_live):
        assert b.progress is None and b.suggestions == [] and all(d.suggestion is None for d in b.decisions)
        assert (a.success, a.length, len(a.decisions)) == (b.success, b.length, len(b.decisions))
        for da, db in zip(a.decisions, b.decisions):
            np.testing.assert_array_equal(da.tokens, db.tokens)
            for key in da.obs:
                np.testing.assert_array_equal(da.obs[key], db.obs[key])


def test_a_live_engine_with_other_environments_is_refused(base_checkpoint):
    from agentic_vla.errors import ConfigError

    with RolloutEngine(load_policy(base_checkpoint), EnvConfig(max_steps=5)) as engine:
        with pytest.raises(ConfigError, match="engine's environments"):
            evaluate_policy(load_policy(base_checkpoint), TASKS[:1], 1, ENV, engine=engine, progress=False)


def test_sampled_training_states_are_never_evaluation_states(base_checkpoint):
    from dataclasses import replace

    from flows.adapt import group_init_states, training_states_record
    from flows.adapt_config import AdaptRunConfig

    config = AdaptRunConfig(task="libero_object/4", base_checkpoint=base_checkpoint, iterations=30)
    assert config.train_states == "sampled" and config.eval_episodes == 50
    record = training_states_record(config)
    drawn = {s for states in record["train_init_states"] for s in states}
    assert len(drawn) > 30 and min(drawn) >= SAMPLED_STATE_OFFSET
    assert record["eval_init_states"] == list(range(50)) and record["train_eval_overlap"] == []
    # The other two options still draw among the fixed states.
    every = {s for i in range(30) for s in group_init_states(replace(config, train_states="all"), i)}
    assert every <= set(range(50)) and every & set(range(50))
    held_out = replace(config, train_states="held_out", eval_episodes=20)
    assert {s for i in range(30) for s in group_init_states(held_out, i)} <= set(range(20, 50))


def test_adapt_evaluates_on_the_loops_engine(prefect_harness, base_checkpoint, tmp_path, monkeypatch):
    """One engine for the whole flow (before, loop, after) on LIBERO; training on sampled placements."""
    from flows.adapt import adapt_flow
    from flows.adapt_config import AdaptRunConfig
    from agentic_vla.rl.rewards import RewardConfig
    from agentic_vla.rl.update import GRPOConfig

    built = []
    original = RolloutEngine.__init__

    def counting(self, *args, **kwargs):
        built.append(kwargs.get("evaluation", False))
        original(self, *args, **kwargs)

    monkeypatch.setattr(RolloutEngine, "__init__", counting)
    config = AdaptRunConfig(task="libero_object/0", base_checkpoint=base_checkpoint, run_dir=str(tmp_path / "run"),
                            memory=str(tmp_path / "memory"), iterations=1, use_memory=False,
                            grpo=GRPOConfig(group_size=2, batch_size=4, epochs=1), reward=RewardConfig(kind="ars"),
                            eval_episodes=2, eval_before=True, workers=0, max_steps=8)
    result = adapt_flow(config)
    assert built == [False]  # the loop's engine only: no evaluation engine of its own
    for when in ("before", "after"):
        evaluation = json.loads((tmp_path / "run" / f"eval_{when}.json").read_text())
        assert evaluation["tasks"][0]["init_states"] == [0, 1]
    assert result["train_states"] == "sampled" and result["train_eval_overlap"] == []
    (states,) = result["train_init_states"]
    assert len(states) == 2 and min(states) >= SAMPLED_STATE_OFFSET
    saved = json.loads((tmp_path / "run" / "adapt_result.json").read_text())
    assert saved["train_init_states"] == result["train_init_states"]
