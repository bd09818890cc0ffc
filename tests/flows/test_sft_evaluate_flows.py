"""The `sft` and `evaluate` flows end to end on a real robosuite task, under Prefect's harness."""

import json
from pathlib import Path

import pytest

from agentic_vla.errors import ConfigError, UnknownTaskError
from agentic_vla.policy.training import TrainConfig
from flows.config import EvalRunConfig, SFTRunConfig


def test_configs_validate_themselves(tmp_path):
    with pytest.raises(UnknownTaskError):
        SFTRunConfig(tasks=["robosuite/lfit"])
    with pytest.raises(ConfigError, match="demos_per_task"):
        SFTRunConfig(tasks=["robosuite/lift"], demos_per_task=0)
    with pytest.raises(ConfigError, match="TinyVLAConfig: unknown key"):
        SFTRunConfig(tasks=["robosuite/lift"], policy={"hidden_size": 3})
    with pytest.raises(ConfigError, match="not a policy checkpoint"):
        EvalRunConfig(checkpoints=[str(tmp_path)], tasks=["robosuite/lift"])


def test_sft_then_evaluate(prefect_harness, tmp_path):
    from prefect import get_client

    import asyncio

    from flows.evaluate import evaluate_flow
    from flows.sft import sft_flow

    async def run_ids():
        async with get_client() as client:
            return {r.id for r in await client.read_flow_runs()}

    before = asyncio.run(run_ids())  # other tests share the session's server
    sft = sft_flow(SFTRunConfig(tasks=["robosuite/lift"], demos_per_task=2, seeds=[0],
                                run_dir=str(tmp_path / "sft"), data_dir=str(tmp_path / "demos"),
                                train=TrainConfig(steps=60, batch_size=32, log_every=10, warmup_steps=5),
                                collect_workers=1))
    checkpoint = Path(sft["checkpoints"][0])
    assert (checkpoint / "config.json").is_file() and (checkpoint / "training_curve.png").is_file()
    training = json.loads((checkpoint / "training.json").read_text())
    assert training["n_demos"] == 2
    assert training["history"][-1]["loss"] < training["history"][0]["loss"]
    assert sft["demos"][0]["expert_success_rate"] > 0

    result = evaluate_flow(EvalRunConfig(checkpoints=[str(checkpoint)], tasks=["robosuite/lift"], episodes=2,
                                         max_steps=16, run_dir=str(tmp_path / "eval")))
    row, = result["summary"]
    assert row["task"] == "robosuite/lift" and row["episodes_per_seed"] == 2
    assert 0.0 <= row["success_rate_mean"] <= 1.0
    task_eval = json.loads((tmp_path / "eval" / "eval_result.json").read_text())["evaluations"][0]["tasks"][0]
    for length, success in zip(task_eval["lengths"], task_eval["successes"]):
        assert length == 16 or (success and length < 16)

    async def records():
        async with get_client() as client:
            flows = {f.id: f.name for f in await client.read_flows()}
            flow_runs = [r for r in await client.read_flow_runs() if r.id not in before]
            task_runs = [t for t in await client.read_task_runs() if t.flow_run_id in {r.id for r in flow_runs}]
            artifacts = await client.read_artifacts()
        return flows, flow_runs, task_runs, artifacts

    flows, flow_runs, task_runs, artifacts = asyncio.run(records())
    # Every flow run and task run is recorded by the server (ephemeral mode lost some), and completed.
    assert sorted(flows[r.flow_id] for r in flow_runs) == ["evaluate", "sft"]
    assert all(r.state.is_completed() for r in flow_runs)
    names = {t.name for t in task_runs}
    assert {"collect robosuite/lift", "sft seed 0", f"evaluate {checkpoint}"} <= names
    assert all(t.state.is_completed() for t in task_runs)
    assert {"sft-demos", "sft-curve-seed-0", "sft-history-seed-0", "eval-summary"} <= {a.key for a in artifacts}


def test_camera_mode_evaluation_writes_a_rollout_video(tmp_path):
    """Plain-function use of the evaluate stage (no Prefect run needed): camera mode records a GIF."""
    from agentic_vla.envs import EnvConfig
    from agentic_vla.policy import TinyVLAConfig, make_policy
    from tasks.evaluate import evaluate_policy

    policy = make_policy(TinyVLAConfig(use_images=True))
    result = evaluate_policy(policy, ["robosuite/lift"], n_episodes=1,
                             env_config=EnvConfig(obs_mode="camera", image_size=32, max_steps=8),
                             video_dir=tmp_path / "videos", progress=False)
    video = result.tasks[0].video
    assert video is not None and Path(video).stat().st_size > 1000
    import imageio.v2 as imageio
    frames = imageio.mimread(video)
    assert len(frames) >= 4 and frames[0].shape[:2] == (32, 32)
