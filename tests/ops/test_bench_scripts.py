"""The rollout-throughput and orchestration-overhead benchmarks at tiny settings: each writes its
JSON (+ Markdown) with every field its table reads, measured for real (robosuite/lift, in-process
env workers, Prefect's harness server)."""

import json

import numpy as np
import pytest


@pytest.fixture
def prefect_api(prefect_harness):
    """The API URL of the session's Prefect harness server (tests/conftest.py)."""
    return prefect_harness


def test_rollout_throughput_writes_engine_and_adapt_breakdown(prefect_api, tmp_path):
    from ops.bench.rollout_throughput import run

    out = tmp_path / "rollout_throughput.json"
    run(out, tasks=["robosuite/lift"], modes=["lowdim"], raw_steps=10, rounds=2, episodes=2, max_steps=4,
        adapt_iterations=2, adapt_max_steps=4, worker_counts=(0,), adapt_workers=0, adapt_task="robosuite/lift",
        adapt_sizes={"batch_size": 4, "group_size": 2, "eval_episodes": 1}, prefect_api_url=prefect_api)
    data = json.loads(out.read_text())
    assert {"command", "machine", "versions", "wall_time_s"} <= set(data)
    results = data["results"]
    lift = results["engine"]["lowdim:robosuite/lift"]
    assert lift["raw_robosuite"]["steps_per_s"] > 0
    for control in ("robosuite", "native"):
        engine = lift[control]["workers_0"]
        assert engine["control"] == control
        assert engine["env_steps"] == 8 and engine["steps_per_s"] > 0  # 2 episodes x 4 steps, per round
        assert len(engine["rounds"]) == 2 and engine["steps_per_s"] == pytest.approx(float(np.median(engine["rounds"])), abs=0.11)
        assert 0.0 < engine["policy_share"] < 1.0 and engine["policy_share"] + engine["env_wait_share"] <= 1.0
        assert lift[control]["vs_raw_robosuite"] > 0
    adapt = results["adapt"]
    assert adapt["control"] == "native" and results["adapt_robosuite"]["control"] == "robosuite"
    assert len(adapt["iteration_s"]) == 2 and results["adapt_iteration_speedup"] > 0
    assert adapt["env_steps"] == 2 * 4 * 4  # two iterations: 4 rollouts of 4 steps, from the engine's counters
    names = {r["name"] for r in adapt["task_runs"]}
    assert {"grpo-update", "compute-rewards", "checkpoint", "evaluate-policy"} <= names
    seconds = adapt["seconds"]
    for stage in ("rollouts: policy inference", "rollouts: env (waiting for workers)", "reward", "update",
                  "checkpointing", "orchestration (remainder)"):
        assert stage in seconds
    assert seconds["rollouts: env (waiting for workers)"] > 0 and seconds["update"] > 0
    # The stages Prefect timed fit inside the flow's wall time: what is left is orchestration.
    assert seconds["orchestration (remainder)"] > -0.5
    assert len(results["loadavg_before"]) == 3 and len(results["loadavg_after"]) == 3
    text = out.with_suffix(".md").read_text()
    assert "| robosuite/lift | lowdim |" in text and "An adapt iteration on both paths" in text


def test_orchestration_overhead_compares_prefect_with_plain_functions(prefect_api, tmp_path):
    from ops.bench.orchestration_overhead import run

    out = tmp_path / "orchestration_overhead.json"
    run(out, iterations=1, rounds=1, max_steps=4, workers=0, warmup=False, prefect_api_url=prefect_api,
        sizes={"batch_size": 4, "group_size": 2, "eval_episodes": 1})
    results = json.loads(out.read_text())["results"]
    for key in ("overhead_s", "overhead_pct", "overhead_per_iteration_s", "task_runs", "same_metrics",
                "loadavg_before", "loadavg_after"):
        assert key in results
    for mode in ("plain", "prefect"):
        assert results[mode]["wall_s"] > 0 and len(results[mode]["per_iteration_walls"][0]) == 1
    assert results["tasks_replaced"] > 5  # the plain run really ran without Prefect tasks
    assert results["task_runs"] >= 8  # ... and the Prefect run recorded one task run per stage call
    # Same seed, same code: the learning metrics agree exactly.
    assert results["same_metrics"], results["differences"]
    assert "losses/approx_kl" in results["metrics_compared"] or "rollout/reward_mean" in results["metrics_compared"]
