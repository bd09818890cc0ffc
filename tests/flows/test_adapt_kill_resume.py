"""Resume after killing a run: `agentic-vla adapt` in its own process group, SIGKILLed once its
first iteration is checkpointed, then started again with the same --run-dir."""

import json
import os
import signal
import subprocess
import sys
import time


TASK = "robosuite/lift"


def _command(base: str, run_dir) -> list[str]:
    # Tiny settings: groups of 2, 4 rollouts of 16 steps per iteration, in-process environments,
    # an RND bonus so that the module's state has to survive the kill too.
    return [sys.executable, "-m", "agentic_vla.cli", "adapt", "--task", TASK, "--base", base, "--iterations", "3",
            "--group-size", "2", "--batch-size", "4", "--max-steps", "16", "--workers", "0", "--eval-episodes", "1",
            "--no-eval-before", "--no-lge", "--no-em", "--intrinsic", "rnd", "--run-dir", str(run_dir)]


def _environment() -> dict:
    from prefect.settings import get_current_settings

    # The harness's server: the CLI uses PREFECT_API_URL instead of starting its own.
    return dict(os.environ, PREFECT_API_URL=str(get_current_settings().api.url))


def test_a_killed_run_resumes_after_its_last_complete_checkpoint(prefect_harness, base_checkpoint, tmp_path):
    run_dir = tmp_path / "run"
    iterations = run_dir / "iterations"
    log = open(tmp_path / "first.log", "wb")
    process = subprocess.Popen(_command(base_checkpoint, run_dir), env=_environment(), stdout=log,
                               stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not (iterations / "0001" / "state.json").is_file():
            assert process.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "no checkpoint of iteration 1 within 300 s"
            time.sleep(0.1)
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the whole group, as a crash or `kill -9` would
        process.wait(timeout=30)
        log.close()
    assert process.returncode == -signal.SIGKILL

    # Iteration 0002 is at most partial: the kill came while iteration 1 ran or was being saved.
    assert not (iterations / "0002" / "state.json").exists()
    first = json.loads((iterations / "0001" / "state.json").read_text())
    assert first["iteration"] == 1 and [m["iteration"] for m in first["metrics"]] == [0]
    written = (iterations / "0001" / "state.json").stat().st_mtime_ns
    # A kill in the middle of a checkpoint leaves a half-written NNNN.partial; make sure there is
    # one (the kill may have come before iteration 1 reached its checkpoint).
    partial = iterations / "0002.partial"
    if not partial.exists():
        (partial / "policy").mkdir(parents=True)
        (partial / "policy" / "model.safetensors").write_bytes(b"half a file")

    # Started again, in this process (a second CLI start would cost ~10 s of imports here), from
    # the config the killed run wrote: the same run, the same run_dir.
    from flows.adapt import adapt_flow
    from flows.adapt_config import AdaptRunConfig

    config = AdaptRunConfig(**json.loads((run_dir / "adapt_config.json").read_text()))
    assert (config.iterations, config.intrinsic, config.explorer) == (3, "rnd", None)
    adapt_flow(config)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert [m["iteration"] for m in metrics] == [0, 1, 2]
    assert metrics[0] == first["metrics"][0]  # iteration 0 was not run again ...
    assert (iterations / "0001" / "state.json").stat().st_mtime_ns == written  # ... nor its checkpoint rewritten
    assert sorted(p.name for p in iterations.iterdir()) == ["0000", "0001", "0002", "0003"]  # no .partial left
    assert all((iterations / f"{k:04d}" / "intrinsic.safetensors").is_file() for k in (1, 2, 3))
    result = json.loads((run_dir / "adapt_result.json").read_text())
    assert result["iterations"] == 3 and 0.0 <= result["success_after"] <= 1.0
