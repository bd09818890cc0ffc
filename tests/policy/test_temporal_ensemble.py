"""ACT's temporal ensembling: the executed action is the exp(-coeff * i)-weighted mean (i = 0 the
oldest) of the predictions every still-live chunk holds for the current step."""

import numpy as np
import pytest

from agentic_vla.errors import ConfigError
from agentic_vla.policy import TinyVLAConfig
from agentic_vla.policy.temporal_ensemble import TemporalEnsembler, ensemble_weights


def _chunk(start, horizon=3, dim=2):
    # Chunk predicted at `start`: its action for step t is (t, start), so a mean is easy to read.
    return np.array([[start + k, start] for k in range(horizon)], dtype=np.float32)[:, :dim]


def test_weights_favour_the_oldest_prediction_and_sum_to_one():
    w = ensemble_weights(3, 0.5)
    assert w.sum() == pytest.approx(1.0)
    assert w[0] > w[1] > w[2]
    assert w[1] / w[0] == pytest.approx(np.exp(-0.5))
    assert np.allclose(ensemble_weights(4, 0.0), 0.25)


def test_first_step_executes_the_first_chunk_as_it_is():
    ens = TemporalEnsembler(0.01)
    assert np.allclose(ens(0, _chunk(0)), [0, 0])


def test_overlapping_chunks_are_averaged_and_expired_ones_dropped():
    ens = TemporalEnsembler(0.0)
    ens(0, _chunk(0))
    ens(1, _chunk(1))
    # Step 2: chunks from 0, 1, 2 all cover it; their actions are (2, 0), (2, 1), (2, 2).
    assert np.allclose(ens(2, _chunk(2)), [2, 1])
    # Step 3: the chunk from step 0 (horizon 3) has expired; chunks 1, 2, 3 remain.
    assert np.allclose(ens(3, _chunk(3)), [3, 2])


def test_weighted_mean_uses_the_coefficient():
    ens = TemporalEnsembler(1.0)
    ens(0, _chunk(0))
    got = ens(1, _chunk(1))
    w = ensemble_weights(2, 1.0)
    assert np.allclose(got, w[0] * np.array([1, 0]) + w[1] * np.array([1, 1]))


def test_skipped_steps_keep_only_chunks_that_still_cover_the_step():
    ens = TemporalEnsembler(0.0)
    ens(0, _chunk(0))
    assert np.allclose(ens(5, _chunk(5)), [5, 5])  # the step-0 chunk ended at step 2


def test_bad_coefficients_and_out_of_order_steps_are_refused():
    for bad in (-0.1, float("nan"), "0.01", True):
        with pytest.raises(ConfigError, match="temporal_ensemble_coeff"):
            TemporalEnsembler(bad)
    ens = TemporalEnsembler(0.0)
    ens(3, _chunk(3))
    with pytest.raises(ValueError, match="step order"):
        ens(3, _chunk(3))


def test_config_requires_one_action_per_query():
    with pytest.raises(ConfigError, match="n_action_steps=1"):
        TinyVLAConfig(temporal_ensemble_coeff=0.01)
    config = TinyVLAConfig(n_action_steps=1, temporal_ensemble_coeff=0.01)
    assert TinyVLAConfig.from_dict(config.to_dict()).temporal_ensemble_coeff == 0.01
    assert TinyVLAConfig.from_dict({k: v for k, v in TinyVLAConfig().to_dict().items()
                                    if k != "temporal_ensemble_coeff"}).temporal_ensemble_coeff is None


def test_an_evaluation_config_checks_the_coefficient_first():
    from flows.config import EvalRunConfig

    with pytest.raises(ConfigError, match="temporal_ensemble_coeff must be a finite number"):
        EvalRunConfig(checkpoints=["missing"], tasks=["robosuite/lift"], temporal_ensemble=-1.0)


def test_reconfigure_runs_the_configs_checks_and_leaves_a_refused_policy_as_it_was():
    from agentic_vla.policy import TinyVLAPolicy
    from agentic_vla.policy.protocol import reconfigure

    policy = TinyVLAPolicy(TinyVLAConfig(d_model=32, n_heads=2, ff_dim=32, n_layers=1))
    assert reconfigure(policy, n_action_steps=4).config.n_action_steps == 4
    with pytest.raises(ConfigError, match="exceeds chunk_size=8"):
        reconfigure(policy, n_action_steps=9)
    with pytest.raises(ConfigError, match="has no field colour"):
        reconfigure(policy, colour="red")
    assert policy.config.n_action_steps == 4
    with pytest.raises(ConfigError, match="needs n_action_steps=1"):
        reconfigure(policy, temporal_ensemble_coeff=0.01)
    assert policy.config.temporal_ensemble_coeff is None
