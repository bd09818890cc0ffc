"""The `adapt` flow end to end on robosuite/lift under Prefect's harness, at tiny scale: two
iterations that write one memory entry, a resumed run, and a warm start from that entry."""

import asyncio
import json
from pathlib import Path

import pytest

from agentic_vla.errors import ConfigError
from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.rl.rewards import RewardConfig
from agentic_vla.rl.update import GRPOConfig
from flows.adapt_config import AdaptRunConfig

TASK = "robosuite/lift"


def tiny_config(base: str, run_dir: Path, memory: Path, iterations: int = 2, **overrides) -> AdaptRunConfig:
    settings = dict(task=TASK, base_checkpoint=base, run_dir=str(run_dir), memory=str(memory), iterations=iterations,
                    grpo=GRPOConfig(group_size=2, batch_size=4, epochs=1), reward=RewardConfig(kind="ars"),
                    eval_episodes=2, eval_before=False, insert_threshold=0.0, workers=0, max_steps=16)
    return AdaptRunConfig(**{**settings, **overrides})


def test_config_validates_itself(base_checkpoint, tmp_path):
    with pytest.raises(ConfigError, match="not a policy checkpoint"):
        AdaptRunConfig(task=TASK, base_checkpoint=str(tmp_path))
    with pytest.raises(ConfigError, match="retrieval"):
        AdaptRunConfig(task=TASK, base_checkpoint=base_checkpoint, retrieval="nearest")
    with pytest.raises(ConfigError, match="insert_threshold"):
        AdaptRunConfig(task=TASK, base_checkpoint=base_checkpoint, insert_threshold=1.5)


def test_adapt_writes_a_memory_entry_then_warm_starts_from_it(prefect_harness, base_checkpoint, tmp_path):
    from prefect import get_client

    from flows.adapt import adapt_flow
    from memory_store import MemoryStore

    memory = tmp_path / "memory"
    # "allow": the fixture's base was not trained on suggestions, and this run checks the LGE stage's name
    first = adapt_flow(tiny_config(base_checkpoint, tmp_path / "first", memory, eval_before=True,
                                   explorer=ExplorationConfig(untrained_base="allow")))
    assert first["retrieval"]["cold_start_reason"].startswith("the memory at")
    assert 0.0 <= first["success_before"] <= 1.0 and 0.0 <= first["success_after"] <= 1.0
    for k in range(3):  # the start and both iterations
        checkpoint = tmp_path / "first" / "iterations" / f"{k:04d}"
        assert (checkpoint / "policy" / "config.json").is_file() and (checkpoint / "state.json").is_file()
    assert (tmp_path / "first" / "iterations" / "0002" / "optimizer.safetensors").is_file()
    metrics = json.loads((tmp_path / "first" / "metrics.json").read_text())
    assert [m["iteration"] for m in metrics] == [0, 1]
    assert json.loads((tmp_path / "first" / "adapt_result.json").read_text())["memory_entry"] == first["memory_entry"]

    with MemoryStore(memory) as store:
        entry, = store.query()
    assert entry.id == first["memory_entry"] and entry.instruction == first["instruction"]
    assert entry.metadata.iterations == 2 and entry.metadata.complexity == len(first["subgoals"])
    assert entry.metadata.success_rate == first["success_after"]
    assert {"task": TASK, "reward": "ars", "base_checkpoint": base_checkpoint}.items() <= entry.metadata.tags.items()

    # The same task again: the first run's entry is its only neighbour, with all the weight.
    second = adapt_flow(tiny_config(base_checkpoint, tmp_path / "second", memory, iterations=1, explorer=None))
    neighbour, = second["retrieval"]["neighbours"]
    assert neighbour["id"] == entry.id and neighbour["weight"] == pytest.approx(1.0)
    assert neighbour["cosine"] == pytest.approx(1.0, abs=1e-5)

    async def records():
        async with get_client() as client:
            return await client.read_task_runs(), await client.read_artifacts()

    task_runs, artifacts = asyncio.run(records())
    names = {t.name for t in task_runs}
    assert {"decompose " + first["instruction"], "warm start (similarity)", "rollouts with LGE (0)", "rollouts (0)",
            "checkpoint 2", "memorize " + first["instruction"]} <= names
    assert {"adapt-metrics", "adapt-iterations", "retrieved-neighbours", "capability-curves", "training-curves",
            "adapt-subgoals", "memory-insertion", "grpo-metrics"} <= {a.key for a in artifacts}


def test_a_run_started_again_resumes_from_its_last_iteration(prefect_harness, base_checkpoint, tmp_path):
    from flows.adapt import adapt_flow

    run_dir, memory = tmp_path / "run", tmp_path / "memory"
    # The binary reward's path too: no progress critic, no capability update.
    quick = dict(explorer=None, use_memory=False, eval_episodes=1, max_steps=8, reward=RewardConfig(kind="binary"))
    adapt_flow(tiny_config(base_checkpoint, run_dir, memory, iterations=1, **quick))
    first = json.loads((run_dir / "metrics.json").read_text())
    after_one = run_dir / "iterations" / "0001" / "state.json"
    written = after_one.stat().st_mtime_ns
    adapt_flow(tiny_config(base_checkpoint, run_dir, memory, iterations=2, **quick))
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert [m["iteration"] for m in metrics] == [0, 1] and metrics[0] == first[0]
    assert after_one.stat().st_mtime_ns == written  # iteration 0 was not run again
    assert json.loads((run_dir / "iterations" / "0002" / "state.json").read_text())["iteration"] == 2
    with pytest.raises(ConfigError, match="already holds 2 iterations"):
        adapt_flow(tiny_config(base_checkpoint, run_dir, memory, iterations=1, **quick))
    assert not memory.exists()  # --no-em: the memory plays no part


def test_retrieval_controls_and_the_insertion_threshold(base_checkpoint, tmp_path):
    """Plain-function use of the retrieve and memorize stages: cold starts, the threshold, no
    duplicate for a run stored twice, and random retrieval's uniform mixture."""
    import torch

    from agentic_vla.policy import TinyVLAConfig, load_policy, make_policy
    from tasks.memorize import memorize_policy
    from tasks.retrieve import retrieve_warm_start

    memory = str(tmp_path / "memory")
    policy = load_policy(base_checkpoint)
    assert retrieve_warm_start(policy, "lift the cube", memory).cold_start_reason.startswith("the memory at")
    refused = memorize_policy(policy, "lift the cube", memory, 0.05, 1, 1, {}, threshold=0.1)
    assert refused.entry_id is None and "below the insertion threshold" in refused.reason

    stored = [make_policy(TinyVLAConfig()) for _ in range(2)]
    ids = [memorize_policy(p, text, memory, 0.5, 1, 1, {"n": n}, threshold=0.1).entry_id
           for n, (p, text) in enumerate(zip(stored, ["lift the cube", "open the drawer"]))]
    again = memorize_policy(stored[0], "lift the cube", memory, 0.5, 1, 1, {"n": 0}, threshold=0.1)
    assert again.entry_id == ids[0] and "already stored" in again.reason

    retrieval = retrieve_warm_start(policy, "lift the cube", memory, k=2, mode="random", seed=0)
    assert sorted(n.id for n in retrieval.neighbours) == sorted(ids)
    assert [n.weight for n in retrieval.neighbours] == [0.5, 0.5]
    for name, tensor in policy.state_dict().items():
        mean = (stored[0].state_dict()[name] + stored[1].state_dict()[name]) / 2
        assert torch.allclose(tensor, mean, atol=1e-6) if tensor.is_floating_point() else True

    other_architecture = make_policy(TinyVLAConfig(d_model=64))
    for mode in ("similarity", "random"):
        cold = retrieve_warm_start(other_architecture, "lift the cube", memory, mode=mode)
        assert not cold.warm and "architecture" in cold.cold_start_reason


def test_checkpoints_round_trip_the_optimizer_state(base_checkpoint, tmp_path):
    import torch

    from agentic_vla.policy import load_policy
    from flows.adapt import LoopState, latest_checkpoint, load_optimizer, save_checkpoint
    from tasks.decompose import decompose_instruction
    from agentic_vla.rl.capability import CapabilityTracker
    from agentic_vla.rl.update import make_optimizer

    policy, grpo = load_policy(base_checkpoint), GRPOConfig(group_size=2, batch_size=4)
    optimizer = make_optimizer(policy, grpo)
    sum(p.square().sum() for p in policy.parameters()).backward()
    optimizer.step()
    tracker = CapabilityTracker(decompose_instruction("lift the cube"))
    save_checkpoint(tmp_path, policy, optimizer, LoopState(1, tracker, [{"iteration": 0}], [0.5], {}))
    assert latest_checkpoint(tmp_path).name == "0001"
    restored = load_optimizer(make_optimizer(policy, grpo), tmp_path, 1).state_dict()
    for index, values in optimizer.state_dict()["state"].items():
        assert all(torch.equal(value, restored["state"][index][name]) for name, value in values.items())
