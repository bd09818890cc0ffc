"""The `curriculum` flow: its YAML file validated up front, two tiny robosuite tasks adapted in order
with one memory that grows, and a second start that skips finished tasks and resumes an unfinished one."""

import asyncio
import json
from pathlib import Path

import pytest
import yaml

from agentic_vla.errors import ConfigError, UnknownTaskError
from flows.curriculum_config import CurriculumConfig

TINY = {"iterations": 1, "grpo": {"group_size": 2, "batch_size": 2, "epochs": 1}, "eval_episodes": 1,
        "insert_threshold": 0.0, "max_steps": 8, "workers": 0, "explorer": None}


def write_curriculum(path: Path, **data) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_curriculum_file_is_checked_before_anything_runs(base_checkpoint, tmp_path):
    good = write_curriculum(tmp_path / "c.yaml", base_checkpoint=base_checkpoint, run_dir=str(tmp_path / "run"),
                            defaults={"iterations": 2, "grpo": {"group_size": 2, "batch_size": 4}},
                            tasks=["robosuite/lift", {"task": "robosuite/door", "iterations": 3,
                                                      "grpo": {"epochs": 1}}], repeat=2)
    config = CurriculumConfig.from_yaml(good)
    assert [item.task for item in config.plan()] == ["robosuite/lift", "robosuite/door"] * 2
    assert config.task_run_dir(3) == str(tmp_path / "run" / "03-robosuite__door")
    door = config.adapt_config(1)
    # Per-task fields over the defaults; nested mappings merge key by key.
    assert (door.iterations, door.grpo.group_size, door.grpo.batch_size, door.grpo.epochs) == (3, 2, 4, 1)
    assert door.memory == config.memory and door.run_dir == str(tmp_path / "run" / "01-robosuite__door")
    assert CurriculumConfig.from_yaml(good, run_dir=str(tmp_path / "other")).task_run_dir(0).startswith(
        str(tmp_path / "other"))

    base = {"base_checkpoint": base_checkpoint, "tasks": ["robosuite/lift"]}
    cases = [({"iterations": 1}, r"unknown curriculum key 'iterations'; valid keys: base_checkpoint, tasks"),
             ({"defaults": {"iteration": 1}}, r"defaults: unknown key 'iteration'; valid keys: iterations"),
             ({"defaults": {"grpo": {"groups": 2}}}, r"defaults.grpo: unknown key 'groups'; valid keys: group_size"),
             ({"defaults": {"memory": "elsewhere"}}, "set once for the whole curriculum"),
             ({"defaults": {"iterations": 0}}, "iterations must be a positive integer"),
             ({"tasks": [{"iterations": 2}]}, "has no 'task' key"),
             ({"tasks": []}, "non-empty list"),
             ({"repeat": 0}, "repeat must be a positive integer"),
             ({"base_from": "last"}, "base_from must be one of base, previous"),
             ({"base_checkpoint": str(tmp_path)}, "not a policy checkpoint")]
    for change, message in cases:
        with pytest.raises(ConfigError, match=message):
            CurriculumConfig.from_yaml(write_curriculum(tmp_path / "bad.yaml", **{**base, **change}))
    with pytest.raises(UnknownTaskError, match="unknown task 'robosuite/lfit'"):
        CurriculumConfig.from_yaml(write_curriculum(tmp_path / "bad.yaml", **{**base, "tasks": ["robosuite/lfit"]}))
    (tmp_path / "broken.yaml").write_text("tasks: [robosuite/lift\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        CurriculumConfig.from_yaml(tmp_path / "broken.yaml")
    with pytest.raises(ConfigError, match="no curriculum file"):
        CurriculumConfig.from_yaml(tmp_path / "missing.yaml")


def test_the_shipped_curricula_parse(base_checkpoint):
    """ops/curricula/*.yaml are valid once their base checkpoint exists."""
    paths = sorted((Path(__file__).resolve().parents[2] / "ops" / "curricula").glob("*.yaml"))
    assert {p.name for p in paths} >= {"libero_object_quick.yaml", "smoke.yaml"}
    for path in paths:
        data = yaml.safe_load(path.read_text())
        config = CurriculumConfig.from_dict({**data, "base_checkpoint": base_checkpoint})
        assert config.plan(), path


def test_curriculum_grows_the_memory_then_skips_and_resumes(prefect_harness, base_checkpoint, tmp_path):
    from prefect import get_client

    from flows.curriculum import curriculum_flow

    run_dir, memory = tmp_path / "run", tmp_path / "memory"
    path = write_curriculum(tmp_path / "c.yaml", base_checkpoint=base_checkpoint, memory=str(memory),
                            run_dir=str(run_dir), base_from="previous", defaults=TINY,
                            tasks=["robosuite/lift", {"task": "robosuite/door", "eval_before": False}])
    summary = curriculum_flow(str(path))
    lift, door = summary["tasks"]
    assert [r["task"] for r in summary["tasks"]] == ["robosuite/lift", "robosuite/door"]
    assert [r["status"] for r in summary["tasks"]] == ["ran", "ran"]
    assert [r["store_entries_after"] for r in summary["tasks"]] == [1, 2]  # the memory grew by one per task
    assert lift["memory_entry"] != door["memory_entry"] and summary["store_entries"] == 2
    assert 0.0 <= lift["success_before"] <= 1.0 and door["success_before"] is None
    assert json.loads((run_dir / "curriculum_result.json").read_text()) == summary
    lift_dir, door_dir = run_dir / "00-robosuite__lift", run_dir / "01-robosuite__door"
    # The door task warm-started from the memory, whose only entry was the lift task's ...
    door_result = json.loads((door_dir / "adapt_result.json").read_text())
    neighbour, = door_result["retrieval"]["neighbours"]
    assert neighbour["id"] == lift["memory_entry"]
    # ... and base_from: previous handed it the lift task's final policy as its base.
    assert json.loads((door_dir / "adapt_config.json").read_text())["base_checkpoint"] == str(
        lift_dir / "iterations" / "0001" / "policy")
    assert summary["final_policy"] == str(door_dir / "iterations" / "0001" / "policy")

    # Started again: the finished lift task is skipped; the door task, whose result was lost after
    # its last checkpoint, resumes there (evaluation and insertion again, no new iteration).
    lift_written = (lift_dir / "adapt_result.json").stat().st_mtime_ns
    door_checkpoint = (door_dir / "iterations" / "0001" / "state.json").stat().st_mtime_ns
    (door_dir / "adapt_result.json").unlink()
    again = curriculum_flow(str(path))
    assert [r["status"] for r in again["tasks"]] == ["done before", "resumed"]
    assert (lift_dir / "adapt_result.json").stat().st_mtime_ns == lift_written
    assert (door_dir / "iterations" / "0001" / "state.json").stat().st_mtime_ns == door_checkpoint
    assert again["tasks"][1]["memory_entry"] == door["memory_entry"] and again["store_entries"] == 2

    async def records():
        async with get_client() as client:
            return await client.read_flow_runs(), await client.read_artifacts()

    flow_runs, artifacts = asyncio.run(records())
    names = {r.name for r in flow_runs}
    assert {"00 robosuite/lift", "01 robosuite/door"} <= names  # the adapt sub-flows, named by position
    table = [a for a in artifacts if a.key == "curriculum"]
    assert table and {"curriculum-progress"} <= {a.key for a in artifacts}
    assert any("resumed" in str(a.data) for a in table)  # the latest table shows the second start
