"""ops.bench.lge_rollouts on a real robosuite task and TinyVLA: the forced-LGE mode acts on the
scene critic's suggestions, the off mode on none, both on the adapt flow's training draw."""

import pytest
import torch

from agentic_vla.errors import ConfigError
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.rl.update import GRPOConfig
from ops.bench.lge_rollouts import measure

SMALL = dict(d_model=32, n_heads=2, n_layers=1, ff_dim=64)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("lge_rollouts")
    for name, taught in (("taught", True), ("plain", False)):
        TinyVLAPolicy(TinyVLAConfig(**SMALL, trained_with_suggestions=taught)).save(root / name)
    return root


def test_forced_lge_acts_on_suggestions_and_off_acts_on_none(checkpoints):
    grpo = GRPOConfig(group_size=2, batch_size=2)
    on = measure(str(checkpoints / "taught"), "robosuite/lift", 4, 1, 12, 0, 0, grpo)
    off = measure(str(checkpoints / "taught"), "robosuite/lift", None, 1, 12, 0, 0, grpo)
    assert on["success"]["episodes"] == off["success"]["episodes"] == 2
    assert on["suggestions_acted_per_episode"] >= 1 and sum(on["phrases_acted_on"].values()) >= 2
    assert off["suggestions_acted_per_episode"] == 0 and off["phrases_acted_on"] == {}


def test_a_base_not_trained_on_suggestions_is_refused(checkpoints):
    with pytest.raises(ConfigError, match="sft --suggestions"):
        measure(str(checkpoints / "plain"), "robosuite/lift", 4, 1, 12, 0, 0, GRPOConfig(group_size=2, batch_size=2))


def test_following_reports_the_shares_of_one_checkpoint(checkpoints):
    from ops.bench.lge_rollouts import following

    shares = following(str(checkpoints / "taught"), "robosuite/lift", 30, n_states=1)
    assert shares["n"] > 0 and shares["n_states"] == 1
    assert shares["suggested"] + shares["opposite"] == pytest.approx(1.0)  # each action scored along d and -d
