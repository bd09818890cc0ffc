"""LGE runs only for a base trained to follow suggestions, and R_bar is per sub-goal.

The checkpoints are real TinyVLAs trained for a few steps by ``train_supervised`` on a tiny demo;
the flow tests run the adapt flow at toy scale under Prefect's harness."""

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.data.demo import Demo
from agentic_vla.errors import ConfigError
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy, load_policy
from agentic_vla.policy.protocol import follows_suggestions
from agentic_vla.policy.training import TrainConfig, train_supervised
from agentic_vla.rollout import EpisodeRequest
from agentic_vla.subgoals import SubGoal
from tasks.explore import (
    LGE_ALLOWED,
    LGE_NONE,
    LGE_ON,
    LGE_UNTRAINED,
    explore_rollouts,
    lge_explorer,
    recent_reward,
)

torch.set_num_threads(1)
TASK = "robosuite/lift"


def tiny_demo(T: int = 12) -> Demo:
    """Left, then down with the gripper open, then closing: every step has a hindsight suggestion."""
    actions = np.zeros((T, 7))
    actions[:6, 1] = 0.5
    actions[6:9, 2] = -0.5
    actions[:, 6] = -1.0
    actions[10:, 6] = 1.0
    obs = {"proprio": np.zeros((T, 9), np.float32), "object_poses": np.zeros((T, 1, 14), np.float32)}
    return Demo(TASK, "lift the cube", actions, obs, ["cube"])


def trained_checkpoint(directory, suggestion_fraction: float) -> str:
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig())
    train_supervised(policy, [tiny_demo(), tiny_demo()],
                     TrainConfig(steps=3, batch_size=8, warmup_steps=1, log_every=1,
                                 suggestion_fraction=suggestion_fraction), progress=False)
    policy.save(directory)
    return str(directory)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("lge-bases")
    return {"plain": trained_checkpoint(root / "plain", 0.0), "suggestions": trained_checkpoint(root / "suggestions", 0.5)}


# ---------------------------------------------------------------------- the flag
def test_train_supervised_marks_a_policy_trained_with_suggestions_and_the_flag_survives_save_load(checkpoints, tmp_path):
    plain, taught = load_policy(checkpoints["plain"]), load_policy(checkpoints["suggestions"])
    assert not follows_suggestions(plain) and plain.config.trained_with_suggestions is False
    assert follows_suggestions(taught) and taught.config.trained_with_suggestions is True
    saved = json.loads((Path(checkpoints["suggestions"]) / "config.json").read_text())
    assert saved["trained_with_suggestions"] is True
    # An adapted or warm-started policy is saved with policy.save: the flag goes along.
    taught.save(tmp_path / "again")
    assert follows_suggestions(load_policy(tmp_path / "again"))


def test_a_checkpoint_from_before_the_flag_reads_as_not_trained(checkpoints, tmp_path):
    config = json.loads((Path(checkpoints["suggestions"]) / "config.json").read_text())
    del config["trained_with_suggestions"]
    old = tmp_path / "old"
    old.mkdir()
    (old / "config.json").write_text(json.dumps(config))
    weights = Path(checkpoints["suggestions"]) / "model.safetensors"
    (old / "model.safetensors").write_bytes(weights.read_bytes())
    assert not follows_suggestions(load_policy(old))


def test_a_backend_answers_for_itself_and_an_unknown_one_counts_as_not_trained():
    class Answers:
        follows_suggestions = True
        config = object()

    class Silent:
        config = object()

    assert follows_suggestions(Answers()) and not follows_suggestions(Silent())


# ---------------------------------------------------------------------- what LGE does with each base
def test_disable_turns_lge_off_with_one_warning(checkpoints, caplog):
    explorer = ExplorationConfig()
    assert explorer.untrained_base == "disable"
    with caplog.at_level(logging.WARNING, logger="tasks.explore"):
        assert lge_explorer(load_policy(checkpoints["plain"]), explorer) == (None, LGE_UNTRAINED)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING and "LGE is off" in r.getMessage()]
    assert len(warnings) == 1


def test_refuse_is_a_one_line_config_error_naming_both_ways_out(checkpoints):
    with pytest.raises(ConfigError) as raised:
        lge_explorer(load_policy(checkpoints["plain"]), ExplorationConfig(untrained_base="refuse"))
    message = str(raised.value)
    assert "\n" not in message and "agentic-vla sft --suggestions" in message and "--no-lge" in message


def test_allow_acts_on_suggestions_anyway(checkpoints):
    explorer = ExplorationConfig(untrained_base="allow")
    assert lge_explorer(load_policy(checkpoints["plain"]), explorer) == (explorer, LGE_ALLOWED)


@pytest.mark.parametrize("action", ["disable", "refuse", "allow"])
def test_a_base_trained_with_suggestions_is_accepted_whatever_the_setting(checkpoints, action):
    explorer = ExplorationConfig(untrained_base=action)
    assert lge_explorer(load_policy(checkpoints["suggestions"]), explorer) == (explorer, LGE_ON)


def test_no_explorer_means_no_lge_and_unknown_settings_are_refused(checkpoints):
    assert lge_explorer(load_policy(checkpoints["plain"]), None) == (None, LGE_NONE)
    with pytest.raises(ConfigError, match="untrained_base"):
        ExplorationConfig(untrained_base="ignore")


# ---------------------------------------------------------------------- R_bar per sub-goal
SUBGOALS = [SubGoal("reach the cube", "reach", "cube"), SubGoal("grasp the cube", "grasp", "cube"),
            SubGoal("lift the cube", "lift", "cube")]


class RecordingEngine:
    """Stands in for RolloutEngine.run: records the R_bar it is handed."""

    def __init__(self, critic) -> None:
        self.explorer, self.critic, self.seen = ExplorationConfig(), critic, []

    def run(self, requests, recent_reward=None, seed=None):
        self.seen.append(recent_reward)
        return []


def test_p_uses_r_bar_per_subgoal():
    explorer, k = ExplorationConfig(), len(SUBGOALS)
    assert recent_reward([k * 0.5] * 4, k) == pytest.approx(0.5)
    assert explorer.probability(recent_reward([k * 0.5] * 4, k)) == pytest.approx(0.8 * math.exp(-0.5 * 0.5))
    assert recent_reward(None, k) is None and explorer.probability(recent_reward(None, k)) == pytest.approx(0.8)


def test_explore_rollouts_divides_by_the_runs_subgoals_and_by_one_for_the_binary_reward():
    requests = [EpisodeRequest(TASK, 0, subgoals=list(SUBGOALS)) for _ in range(2)]
    k = len(SUBGOALS)
    dense = RecordingEngine(critic=object())  # a progress critic: a dense reward summed over K sub-goals
    explore_rollouts(dense, requests, [k * 0.5, k * 0.5], seed=0)
    assert dense.explorer.probability(dense.seen[-1]) == pytest.approx(0.8 * math.exp(-0.5 * 0.5))
    binary = RecordingEngine(critic=None)  # success only: K = 1
    explore_rollouts(binary, requests, [0.5, 0.5], seed=0)
    assert binary.seen[-1] == pytest.approx(0.5)
    explore_rollouts(dense, requests, [1.0], seed=0, n_subgoals=2)  # the caller's K wins
    assert dense.seen[-1] == pytest.approx(0.5)


# ---------------------------------------------------------------------- the adapt flow
def tiny_adapt(base: str, tmp_path, **overrides):
    from flows.adapt_config import AdaptRunConfig
    from agentic_vla.rl.update import GRPOConfig

    settings = dict(task=TASK, base_checkpoint=base, run_dir=str(tmp_path / "run"), memory=str(tmp_path / "memory"),
                    iterations=1, grpo=GRPOConfig(group_size=2, batch_size=4, epochs=1), eval_episodes=1,
                    eval_before=False, use_memory=False, workers=0, max_steps=8,
                    explorer=ExplorationConfig(p_max=1.0, interval=4))
    return AdaptRunConfig(**{**settings, **overrides})


@pytest.fixture
def explore_calls(monkeypatch):
    """The adapt flow's LGE rollout calls, each run through the plain stage function."""
    import flows.adapt

    calls = []

    def recording(engine, requests, previous_rewards=None, iteration=0, seed=None, n_subgoals=None):
        episodes = explore_rollouts(engine, requests, previous_rewards, seed, n_subgoals)
        calls.append(episodes)
        return episodes

    monkeypatch.setattr(flows.adapt, "explore_rollouts_task", recording)
    return calls


def test_adapt_runs_without_lge_on_an_untrained_base_and_says_why(prefect_harness, checkpoints, tmp_path,
                                                                  explore_calls):
    from flows.adapt import adapt_flow

    result = adapt_flow(tiny_adapt(checkpoints["plain"], tmp_path))
    assert result["lge"] == LGE_UNTRAINED and explore_calls == []
    assert json.loads((tmp_path / "run" / "adapt_result.json").read_text())["lge"] == LGE_UNTRAINED


def test_adapt_runs_lge_on_a_base_trained_with_suggestions_and_keeps_the_flag(prefect_harness, checkpoints,
                                                                             tmp_path, explore_calls):
    from flows.adapt import adapt_flow

    result = adapt_flow(tiny_adapt(checkpoints["suggestions"], tmp_path))
    assert result["lge"] == LGE_ON and len(explore_calls) == 1
    assert any(e.suggestions for e in explore_calls[0])  # p = 1 before the first iteration
    assert follows_suggestions(load_policy(tmp_path / "run" / "iterations" / "0001" / "policy"))
