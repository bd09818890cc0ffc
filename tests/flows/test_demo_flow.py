"""The README's main job (`demo` flow) end to end under Prefect's harness at the --quick scale:
real demos of one LIBERO-Object task, a few SFT steps, one GRPO iteration with ARS, LGE and the
memory on a held-out task, evaluation before and after, and a memory entry (threshold 0)."""

import asyncio
import json

import pytest

from agentic_vla.errors import ConfigError
from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET
from flows.demo import UI_ARTIFACTS, DemoConfig, format_summary, training_init_states


def test_config_validates_itself(tmp_path):
    with pytest.raises(ConfigError, match="also a pre-training task"):
        DemoConfig(pretrain_tasks=["libero_object/0"], task="libero_object/0", run_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="pretrain_tasks is empty"):
        DemoConfig(pretrain_tasks=[], run_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="iterations must be a positive integer"):
        DemoConfig(iterations=0, run_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="multiple of"):
        DemoConfig(group_size=4, batch_size=6, run_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="position_noise is a noise std"):
        DemoConfig(position_noise=-0.001, run_dir=str(tmp_path))
    config = DemoConfig(run_dir=str(tmp_path))
    assert config.task not in config.pretrain_tasks and config.memory_path == str(tmp_path / "memory")
    assert DemoConfig(position_noise=0.0, run_dir=str(tmp_path)).sft_config().train.position_noise == 0.0


def test_quick_flag_builds_the_smoke_config(tmp_path):
    from agentic_vla.cli import build_parser
    from agentic_vla.cli.demo_cmd import config_from_args

    args = build_parser().parse_args(["demo", "--quick", "--iterations", "2", "--run-dir", str(tmp_path)])
    config = config_from_args(args)
    assert config.iterations == 2 and config.max_steps == 16 and config.pretrain_tasks == ["libero_object/0"]
    assert config.run_dir == str(tmp_path)


def test_demo_pretrains_adapts_to_a_new_task_and_writes_the_memory(prefect_harness, tmp_path):
    from prefect import get_client

    from flows.demo import demo_flow
    from memory_store import MemoryStore

    config = DemoConfig.quick(run_dir=str(tmp_path / "demo"), data_dir=str(tmp_path / "demos"), workers=0,
                              batch_size=4, group_size=2, suggestions=True)
    summary = demo_flow(config)
    # The suggestion recipe reached SFT: perturbed demos plus their counterfactual branch segments.
    training, = json.loads((tmp_path / "demo" / "sft" / "sft_result.json").read_text())["training"]
    assert training["demos_per_task"] == 2 and training["n_demos"] > 2
    assert training["train_config"]["suggestion_fraction"] == 0.5

    assert summary["task"] == "libero_object/4" and summary["pretrain_tasks"] == ["libero_object/0"]
    assert 0.0 <= summary["success_before"] <= 1.0 and 0.0 <= summary["success_after"] <= 1.0
    assert summary["eval_init_states"] == [0, 1] and summary["eval_episodes"] == 2
    # The overlap the summary reports is exactly the training groups' states that are evaluation states.
    trained = {s for states in summary["train_init_states"] for s in states}
    assert len(summary["train_init_states"]) == 1 and len(summary["train_init_states"][0]) == 2
    assert summary["train_eval_overlap"] == sorted(trained & {0, 1}) == []  # train_states="sampled"
    assert summary["train_states"] == "sampled" and min(trained) >= SAMPLED_STATE_OFFSET
    assert summary["retrieval"]["cold_start_reason"].startswith("the memory at")  # a fresh store per run
    assert summary["ui"]["url"].startswith("http://127.0.0.1:")
    assert set(summary["ui"]["flow_runs"]) == {"demo", "sft", "adapt"}
    assert {"adapt-subgoals", "retrieved-neighbours", "capability-curves", "training-curves",
            "suggestions-sample", "adapt-metrics"} <= set(summary["ui"]["artifacts"])
    assert set(summary["stages_s"]) >= {"sft_flow", "sft_training", "adapt_flow", "eval_before", "eval_after"}

    # Threshold 0: the adapted policy is in the store, under the new task's instruction.
    assert summary["memory_entry"] is not None and "stored as entry" in summary["memory"]
    with MemoryStore(summary["memory_store"]) as store:
        entry, = store.query()
    assert entry.id == summary["memory_entry"] and entry.instruction == summary["instruction"]
    assert entry.metadata.success_rate == summary["success_after"]
    assert json.loads((tmp_path / "demo" / "demo_result.json").read_text())["memory_entry"] == entry.id
    text = format_summary(summary)
    assert "before ->" in text and summary["memory_store"] in text and summary["ui"]["flow_runs"]["adapt"] in text

    # The runs and artifacts the summary points at exist on the server.
    async def records():
        async with get_client() as client:
            return await client.read_flow_runs(), await client.read_artifacts()

    flow_runs, artifacts = asyncio.run(records())
    mine = {r.id for r in flow_runs if r.name in set(summary["ui"]["flow_runs"].values())}
    assert len(mine) == 3  # demo and its two sub-flow runs, under the names the summary prints
    assert set(UI_ARTIFACTS) <= {a.key for a in artifacts if a.flow_run_id in mine}


def test_training_states_follow_the_adapt_flows_draw(tmp_path):
    """The overlap report recomputes the groups' initial states: it must match the flow's own draw."""
    from agentic_vla.policy import TinyVLAConfig, make_policy
    from flows.adapt import group_requests, iteration_seed
    from agentic_vla.subgoals import SubGoal
    from agentic_vla.rl.capability import CapabilityTracker

    make_policy(TinyVLAConfig()).save(tmp_path / "policy")
    config = DemoConfig(run_dir=str(tmp_path), iterations=3).adapt_config(str(tmp_path / "policy"))
    tracker = CapabilityTracker([SubGoal("grasp the ketchup", "grasp", "ketchup")], config.reward.alpha)
    drawn = [[r.init_state_index for r in group_requests(config, tracker, i, iteration_seed(config.seed, i))]
             [::config.grpo.group_size] for i in range(3)]
    assert training_init_states(config) == drawn


def test_demo_training_never_starts_from_an_evaluation_state(tmp_path):
    """The demo evaluates on all 50 fixed states and trains on sampled placements only."""
    from dataclasses import replace

    from agentic_vla.errors import ConfigError
    from agentic_vla.policy import TinyVLAConfig, make_policy
    from flows.adapt import group_init_states, training_states_record
    from flows.adapt_config import AdaptRunConfig

    make_policy(TinyVLAConfig()).save(tmp_path / "policy")
    config = DemoConfig(run_dir=str(tmp_path), iterations=40).adapt_config(str(tmp_path / "policy"))
    assert config.train_states == "sampled" and config.eval_episodes == 50
    record = training_states_record(config)
    trained = {s for states in record["train_init_states"] for s in states}
    assert record["train_init_states"] == training_init_states(config)
    assert record["train_eval_overlap"] == [] and min(trained) >= SAMPLED_STATE_OFFSET
    every = {s for i in range(40) for s in group_init_states(replace(config, train_states="all"), i)}
    assert every & set(range(config.eval_episodes))  # "all" does draw evaluation states
    held_out = replace(config, train_states="held_out", eval_episodes=20)
    drawn = {s for states in training_init_states(held_out) for s in states}
    assert drawn and drawn.isdisjoint(range(20)) and max(drawn) < 50
    with __import__("pytest").raises(ConfigError, match="eval_episodes < 50"):
        AdaptRunConfig(task="libero_object/4", base_checkpoint=str(tmp_path / "policy"), train_states="held_out",
                       eval_episodes=50)
