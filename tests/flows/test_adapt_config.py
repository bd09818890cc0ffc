"""AdaptRunConfig's shape: one threshold for an achieved sub-goal, workers one per core, one dict path."""

import pytest

from agentic_vla.errors import ConfigError
from flows.adapt_config import AdaptRunConfig

TASK = "robosuite/lift"


@pytest.fixture
def base(tmp_path):
    (tmp_path / "config.json").write_text("{}")  # what AdaptRunConfig checks of a checkpoint
    return str(tmp_path)


def test_the_explorer_threshold_is_the_rewards(base):
    config = AdaptRunConfig(task=TASK, base_checkpoint=base, reward={"success_threshold": 0.8})
    assert config.explorer.achieved_threshold == config.reward.success_threshold == 0.8
    agreeing = AdaptRunConfig(task=TASK, base_checkpoint=base, reward={"success_threshold": 0.7},
                              explorer={"achieved_threshold": 0.7})
    assert agreeing.explorer.achieved_threshold == 0.7
    with pytest.raises(ConfigError, match="set reward.success_threshold only"):
        AdaptRunConfig(task=TASK, base_checkpoint=base, explorer={"achieved_threshold": 0.5})


def test_workers_default_to_one_per_core_and_zero_stays_in_process(base):
    from agentic_vla.rollout import default_workers

    assert AdaptRunConfig(task=TASK, base_checkpoint=base).workers == default_workers()
    assert AdaptRunConfig(task=TASK, base_checkpoint=base, workers=0).workers == 0
    with pytest.raises(ConfigError, match="workers must be an integer >= 0; 0 runs the environments in-process"):
        AdaptRunConfig(task=TASK, base_checkpoint=base, workers=-1)


def test_from_dict_reads_nested_mappings_and_names_unknown_keys(base):
    config = AdaptRunConfig.from_dict({"task": TASK, "base_checkpoint": base, "grpo": {"group_size": 2, "batch_size": 4},
                                       "explorer": {"kind": "vlm", "client": {"model": "m"}}})
    assert config.grpo.n_groups == 2 and config.explorer.client.model == "m"  # the client too is a config now
    assert AdaptRunConfig.from_dict(config.to_dict()).to_dict() == config.to_dict()  # adapt_config.json round trip
    with pytest.raises(ConfigError, match=r"AdaptRunConfig.explorer: unknown key 'p'; valid keys: kind, p_max"):
        AdaptRunConfig.from_dict({"task": TASK, "base_checkpoint": base, "explorer": {"p": 1}})
