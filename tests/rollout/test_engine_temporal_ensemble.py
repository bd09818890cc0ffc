"""The engine's temporal ensembling: in evaluation the policy is asked every step and each executed
action is the mean of the chunks covering that step; training engines refuse it (GRPO could not
credit an averaged action). robosuite/lift, 6 steps, an untrained TinyVLA, greedy."""

import numpy as np
import pytest
import torch

from agentic_vla.envs import EnvConfig
from agentic_vla.errors import ConfigError
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.rollout import EpisodeRequest, RolloutEngine

STEPS = 6


@pytest.fixture()
def policy():
    torch.manual_seed(0)
    return TinyVLAPolicy(TinyVLAConfig(n_action_steps=1, temporal_ensemble_coeff=0.0)).eval()


def test_each_executed_action_is_the_mean_of_the_chunks_covering_its_step(policy, monkeypatch):
    chunks, sent = [], []
    act = policy.act

    def recording_act(*args, **kwargs):
        out = act(*args, **kwargs)
        chunks.append(out.actions[0].numpy().copy())
        return out

    monkeypatch.setattr(policy, "act", recording_act)
    with RolloutEngine(policy, EnvConfig(max_steps=STEPS), workers=0, greedy=True, evaluation=True) as engine:
        send = engine._send

        def recording_send(w, command, *args):
            if command == "step_chunk":
                sent.append(np.array(args[0]))
            return send(w, command, *args)

        monkeypatch.setattr(engine, "_send", recording_send)
        (episode,) = engine.run([EpisodeRequest("robosuite/lift", init_state_index=0)], evaluation=True)
    assert episode.length == STEPS and len(chunks) == len(sent) == STEPS  # asked at every step
    horizon = chunks[0].shape[0]
    for t, executed in enumerate(sent):
        assert executed.shape == (1, chunks[0].shape[1])
        covering = [chunks[j][t - j] for j in range(max(0, t - horizon + 1), t + 1)]
        assert np.allclose(executed[0], np.mean(covering, axis=0), atol=1e-6)
    # Greedy chunks of an untrained policy differ step to step, so the mean is not the newest chunk.
    assert not np.allclose(sent[-1][0], chunks[-1][0])


def test_a_training_engine_refuses_temporal_ensembling(policy):
    with RolloutEngine(policy, EnvConfig(max_steps=STEPS), workers=0) as engine:
        with pytest.raises(ConfigError, match="GRPO cannot credit"):
            engine.run([EpisodeRequest("robosuite/lift", init_state_index=0, record=True)])


def test_a_config_changed_after_load_must_still_ask_every_step(policy):
    policy.config.n_action_steps = 8  # bypasses TinyVLAConfig's own check, as a loaded checkpoint's edit would
    with RolloutEngine(policy, EnvConfig(max_steps=STEPS), workers=0, greedy=True, evaluation=True) as engine:
        with pytest.raises(ConfigError, match="n_action_steps=1"):
            engine.run([EpisodeRequest("robosuite/lift", init_state_index=0)], evaluation=True)


def test_evaluate_policy_runs_an_ensembling_policy(policy):
    # evaluate_policy builds an evaluation engine and runs it without the per-run flag.
    from tasks.evaluate import evaluate_policy

    calls = []
    act = policy.act
    policy.act = lambda *a, **k: calls.append(1) or act(*a, **k)
    evaluation = evaluate_policy(policy, ["robosuite/lift"], 1, EnvConfig(max_steps=STEPS), progress=False)
    assert evaluation.tasks[0].lengths == [STEPS] and len(calls) == STEPS
