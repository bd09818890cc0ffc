"""The paper's controls as switches of the `adapt` flow: one tiny iteration of each on
robosuite/lift under Prefect's harness, the critic chosen by config, and the config's checks."""

import json

import numpy as np
import pytest

from agentic_vla.cli.adapt_cmd import critic_option
from agentic_vla.critics import CriticConfig
from agentic_vla.errors import ConfigError
from agentic_vla.rl.rewards import RewardConfig, fixed_schedule_weights
from agentic_vla.rl.update import GRPOConfig
from flows.adapt_config import AdaptRunConfig

TASK = "robosuite/lift"


class RampCritic:
    """A progress critic with a known answer: sub-goal 0 ramps to ``scale`` over 16 steps, the
    others stay at 0. The run's rewards then show that the flow used the configured critic."""

    name = "ramp (test critic)"
    requires_env = False

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = scale

    def begin_episode(self, context, subgoals) -> None:
        pass

    def progress(self, context, subgoals) -> np.ndarray:
        values = np.zeros(len(subgoals))
        values[0] = self.scale * min(1.0, context.step / 16)
        return values


def tiny_config(base: str, run_dir, iterations: int = 1, **overrides) -> AdaptRunConfig:
    settings = dict(task=TASK, base_checkpoint=base, run_dir=str(run_dir), memory=str(run_dir / "memory"),
                    iterations=iterations, grpo=GRPOConfig(group_size=2, batch_size=4, epochs=1),
                    reward=RewardConfig(kind="ars"), eval_episodes=1, eval_before=False, insert_threshold=0.0,
                    workers=0, max_steps=16, explorer=None, use_memory=False)
    return AdaptRunConfig(**{**settings, **overrides})


def test_each_control_runs_one_iteration(prefect_harness, base_checkpoint, tmp_path):
    """Three runs cover every new switch (a flow run costs ~10 s here, mostly environment resets):
    a fixed schedule with RND, learning progress with a configured critic, ICM on the binary reward."""
    from flows.adapt import adapt_flow

    ramp = {"kind": f"{__name__}:RampCritic", "options": {"scale": 0.5}}
    runs = {
        "schedule+rnd": dict(reward=RewardConfig(kind="fixed_schedule", schedule_floor=0.2), intrinsic="rnd",
                             intrinsic_coef=0.5),
        "lp+critic": dict(reward=RewardConfig(kind="learning_progress"), critic=ramp),
        "binary+icm": dict(reward=RewardConfig(kind="binary"), intrinsic="icm", intrinsic_coef=0.5),
    }
    for name, overrides in runs.items():
        run_dir = tmp_path / name
        result = adapt_flow(tiny_config(base_checkpoint, run_dir, **overrides))
        metrics, = json.loads((run_dir / "metrics.json").read_text())
        history = json.loads((run_dir / "iterations" / "0001" / "state.json").read_text())["tracker"]["history"]
        n_subgoals = len(result["subgoals"])
        assert 0.0 <= result["success_after"] <= 1.0, name
        intrinsic = overrides.get("intrinsic")
        if intrinsic:
            assert (run_dir / "iterations" / "0001" / "intrinsic.safetensors").is_file()
            assert not (run_dir / "iterations" / "0000" / "intrinsic.safetensors").exists()
            assert metrics[f"intrinsic/{intrinsic}_samples"] > 0 and metrics["intrinsic/bonus_mean"] > 0
            # GRPO saw R_ext + 0.5 x bonus.
            assert metrics["rollout/reward_mean"] == pytest.approx(
                metrics["rollout/extrinsic_reward_mean"] + 0.5 * metrics["intrinsic/bonus_mean"])
        if name == "schedule+rnd":  # iteration 0 of 1: the focus is the first sub-goal
            assert history[0]["reward_kind"] == "fixed_schedule"
            assert history[0]["reward_weight"] == pytest.approx(fixed_schedule_weights(n_subgoals, 0, 1, 0.2).tolist())
        if name == "lp+critic":
            # Nothing learnt before the first iteration: uniform weights 1/K. The ramp critic's
            # only gain is Delta_0 = 0.5 on every 16-step episode (shorter only on success, which
            # a fresh policy does not reach), so every reward is 0.5 / K.
            assert history[0]["reward_weight"] == pytest.approx([1.0 / n_subgoals] * n_subgoals)
            assert metrics["rollout/reward_mean"] == pytest.approx(0.5 / n_subgoals)
            assert json.loads((run_dir / "adapt_config.json").read_text())["critic"] == ramp
        if name == "binary+icm":  # no critic, no capability update, yet a dense reward
            assert history == [] and metrics["rollout/reward_std"] > 0


def test_config_checks_for_the_controls(base_checkpoint, tmp_path):
    with pytest.raises(ConfigError, match="--no-lge"):
        AdaptRunConfig(task=TASK, base_checkpoint=base_checkpoint, intrinsic="rnd")  # LGE is on by default
    for bad, message in ((dict(intrinsic="count"), "intrinsic must be one of"),
                         (dict(intrinsic="rnd", intrinsic_coef=-1.0), "intrinsic_coef"),
                         (dict(rollout_backend="ray"), "rollout_backend must be one of"),
                         (dict(dask_address="tcp://127.0.0.1:8786"), "only read with rollout_backend='dask'"),
                         (dict(rollout_backend="dask", dask_address="tcp://a b"), "scheduler address"),
                         (dict(critic={"kind": "vlac"}), "unknown critic kind"),
                         (dict(critic="state"), "CriticConfig or a dict")):
        with pytest.raises(ConfigError, match=message):
            AdaptRunConfig(task=TASK, base_checkpoint=base_checkpoint, explorer=None, **bad)
    config = AdaptRunConfig(task=TASK, base_checkpoint=base_checkpoint, explorer=None, intrinsic="icm",
                            critic={"kind": "state", "options": {"lift_height": 0.05}}, rollout_backend="dask",
                            dask_address="tcp://127.0.0.1:8786")
    assert config.critic == CriticConfig("state", {"lift_height": 0.05})
    assert AdaptRunConfig(task=TASK, base_checkpoint=base_checkpoint).critic == CriticConfig("state")


def test_cli_switches(base_checkpoint, tmp_path, capsys):
    from agentic_vla.cli import main

    assert critic_option("lift_height=0.05") == ("lift_height", 0.05)
    assert critic_option("use_text_encoder=false") == ("use_text_encoder", False)
    assert critic_option("url=http://127.0.0.1:8000/v1") == ("url", "http://127.0.0.1:8000/v1")
    # Refused before any Prefect server or simulator is touched: one clear line, exit code 2.
    assert main(["adapt", "--task", TASK, "--base", base_checkpoint, "--intrinsic", "rnd",
                 "--run-dir", str(tmp_path / "run")]) == 2
    assert "pass explorer=None (CLI: --no-lge)" in capsys.readouterr().err
    assert main(["adapt", "--task", TASK, "--base", base_checkpoint, "--critic", "vlac",
                 "--run-dir", str(tmp_path / "run")]) == 2
    assert "unknown critic kind 'vlac'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["adapt", "--task", TASK, "--base", base_checkpoint, "--critic-option", "no-equals-sign"])


def test_cli_picks_the_decomposer_and_exploration_backends(base_checkpoint, monkeypatch):
    from agentic_vla.cli import build_parser
    from agentic_vla.cli.adapt_cmd import config_from_args

    def parse(*extra):
        return config_from_args(build_parser().parse_args(["adapt", "--task", TASK, "--base", base_checkpoint,
                                                           "--workers", "0", *extra]))

    default = parse()
    assert default.decomposer.backend == "rule" and default.explorer.kind == "scene"
    served = parse("--decomposer", "llm", "--llm-url", "http://127.0.0.1:9/v1", "--llm-model", "qwen3:8b",
                   "--explorer", "vlm", "--vlm-url", "http://127.0.0.1:9/v1", "--vlm-model", "qwen3-vl",
                   "--api-key-env", "MY_KEY")
    assert (served.decomposer.backend, served.decomposer.url, served.decomposer.model) == (
        "llm", "http://127.0.0.1:9/v1", "qwen3:8b")
    assert served.explorer.kind == "vlm" and served.explorer.client.model == "qwen3-vl"
    assert served.decomposer.api_key_env == served.explorer.client.api_key_env == "MY_KEY"
    assert parse("--decomposer", "fixed3", "--no-lge").explorer is None
