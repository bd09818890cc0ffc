"""The curriculum deployment: registered with its cron schedule and parameters, and served by
`agentic-vla serve` in a subprocess, where a triggered run executes a one-task curriculum to COMPLETED."""

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from agentic_vla.errors import ConfigError

TINY = {"iterations": 1, "grpo": {"group_size": 2, "batch_size": 2, "epochs": 1}, "eval_episodes": 1,
        "eval_before": False, "insert_threshold": 0.0, "max_steps": 8, "workers": 0, "explorer": None}


@pytest.fixture(scope="module")
def curriculum_file(tmp_path_factory):
    import torch

    from agentic_vla.policy import TinyVLAConfig, make_policy

    root = tmp_path_factory.mktemp("curriculum")
    torch.manual_seed(0)
    make_policy(TinyVLAConfig()).save(root / "base")
    path = root / "smoke-test.yaml"
    path.write_text(yaml.safe_dump({"base_checkpoint": str(root / "base"), "memory": str(root / "memory"),
                                    "run_dir": str(root / "runs"), "defaults": TINY, "tasks": ["robosuite/lift"]}))
    return path


def read(coroutine_fn):
    from prefect import get_client

    async def call():
        async with get_client() as client:
            return await coroutine_fn(client)

    return asyncio.run(call())


def test_the_deployment_is_registered_with_its_cron_schedule_and_parameters(prefect_harness, curriculum_file):
    from ops.deployment import build_deployment

    deployment = build_deployment(curriculum_file, cron="0 3 * * *", name="nightly-registration")
    deployment_id = deployment.apply()
    stored = read(lambda client: client.read_deployment(deployment_id))
    assert stored.name == "nightly-registration" and "curriculum" in stored.tags
    assert [s.schedule.cron for s in stored.schedules] == ["0 3 * * *"] and all(s.active for s in stored.schedules)
    assert stored.parameters == {"config": str(curriculum_file.resolve()), "run_dir": None, "dated_subdir": True}
    assert stored.entrypoint == "flows.curriculum.curriculum_flow"
    flow = read(lambda client: client.read_flow(stored.flow_id))
    assert flow.name == "curriculum"

    with pytest.raises(ConfigError, match="not a cron expression"):
        build_deployment(curriculum_file, cron="every night at 3")
    bad = curriculum_file.with_name("bad.yaml")
    bad.write_text(yaml.safe_dump({"base_checkpoint": "nowhere", "tasks": ["robosuite/lift"]}))
    with pytest.raises(ConfigError, match="not a policy checkpoint"):  # a bad file fails now, not at 03:00
        build_deployment(bad)


@pytest.mark.slow
def test_a_served_deployment_runs_a_triggered_curriculum(prefect_harness, curriculum_file):
    """`agentic-vla serve` in its own process group; run_deployment from here; everything stopped after."""
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL

    env = dict(os.environ, PREFECT_API_URL=PREFECT_API_URL.value(), PREFECT_RUNNER_POLL_FREQUENCY="2",
               OMP_NUM_THREADS="1", PREFECT_SERVER_ANALYTICS_ENABLED="false")
    server = subprocess.Popen([sys.executable, "-m", "agentic_vla.cli", "serve", str(curriculum_file),
                               "--cron", "0 3 * * *", "--name", "served-smoke"],
                              env=env, cwd=Path(__file__).resolve().parents[2], start_new_session=True,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:  # `serve` registers the deployment before it polls for runs
            try:
                read(lambda client: client.read_deployment_by_name("curriculum/served-smoke"))
                break
            except Exception:
                assert server.poll() is None, server.stdout.read()
                assert time.monotonic() < deadline, "serve did not register its deployment within 120 s"
                time.sleep(1)
        started = time.monotonic()
        flow_run = run_deployment("curriculum/served-smoke", timeout=300)
        took = time.monotonic() - started
        assert flow_run.state.is_completed(), (flow_run.state, took)
    finally:
        stopped_gracefully = None
        if server.poll() is None:
            # SIGTERM, as a service manager stops it (SIGINT may be ignored in a background job):
            # Prefect's runner pauses the schedule and exits.
            os.killpg(server.pid, signal.SIGTERM)
            try:
                server.wait(timeout=60)
                stopped_gracefully = True
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
                server.wait()
                stopped_gracefully = False
        output = server.stdout.read()
    assert stopped_gracefully, output[-3000:]
    stored = read(lambda client: client.read_deployment_by_name("curriculum/served-smoke"))
    assert stored.paused  # paused on shutdown: no scheduled runs pile up while nothing serves them
    # Parameters the deployment gave the run; the dated folder under the file's run_dir.
    assert flow_run.parameters["config"] == str(curriculum_file.resolve()) and flow_run.parameters["dated_subdir"]
    results = list((curriculum_file.parent / "runs").glob("*/curriculum_result.json"))
    assert len(results) == 1, output[-3000:]
    summary = yaml.safe_load(results[0].read_text())  # JSON is YAML
    assert [r["task"] for r in summary["tasks"]] == ["robosuite/lift"] and summary["store_entries"] == 1
    assert "serving curriculum/served-smoke on cron '0 3 * * *'" in output
    print(f"triggered run completed in {took:.0f} s")
