"""What `agentic-vla adapt` prints when its output is piped (CI, nohup, a scheduler): one compact
line per GRPO iteration, no Prefect INFO lines, no dependency warnings, and the closing summary
(-v, which brings the INFO lines back, is tested in tests/test_progress.py). A tiny run: 2 iterations of 4 rollouts of 8 steps, in-process
environments, on the session's Prefect test server."""

import os
import re
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration

TASK = "robosuite/lift"
LINE = re.compile(r"^adapt robosuite/lift iter (\d+)/2 success=(\d\.\d\d) reward=(-?\d+\.\d{3}) groups=(\d+)/2 "
                  r"kl=(\S+) lge_p=(off|\d\.\d\d) \d+\.\ds/it eta \d+:\d\d:\d\d$")


def _adapt(base: str, tmp_path, *extra: str, iterations: int = 2) -> tuple[subprocess.CompletedProcess, str]:
    """``agentic-vla [extra] adapt ...`` in a subprocess; (its result, the run folder)."""
    from prefect.settings import get_current_settings

    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "agentic_vla.cli", *extra, "adapt", "--task", TASK, "--base", base,
               "--iterations", str(iterations), "--group-size", "2", "--batch-size", "4", "--max-steps", "8",
               "--workers", "0", "--eval-episodes", "1", "--insert-threshold", "0", "--memory",
               str(tmp_path / "memory"), "--run-dir", str(run_dir)]
    # The harness's server: the CLI uses PREFECT_API_URL instead of starting its own. stdout and
    # stderr are one pipe, as in `agentic-vla adapt ... > log 2>&1`.
    env = dict(os.environ, PREFECT_API_URL=str(get_current_settings().api.url))
    env.pop("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", None)
    result = subprocess.run(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stdout[-3000:]
    return result, str(run_dir.resolve())


def test_piped_adapt_prints_a_line_per_iteration_and_the_closing_summary(prefect_harness, base_checkpoint, tmp_path):
    result, run_dir = _adapt(base_checkpoint, tmp_path)
    out = result.stdout
    lines = out.splitlines()

    iterations = [m for m in map(LINE.match, lines) if m]
    assert [m.group(1) for m in iterations] == ["1", "2"], out
    assert all(0 <= int(m.group(4)) <= 2 for m in iterations)
    assert "| INFO" not in out and "Task run" not in out  # Prefect's per-task lines stay off the console
    assert "DeprecationWarning" not in out
    # Piped, a bar leaves its last state as a line of its own, not glued to the next output.
    assert any(line.startswith("evaluate after: 100%") for line in lines), out

    start = lines.index("== adapt robosuite/lift: 2 GRPO iterations ==")
    summary = lines[start:]
    assert re.match(r"success: \d\.\d\d \[\d\.\d\d, \d\.\d\d\] before -> \d\.\d\d \[\d\.\d\d, \d\.\d\d\] after "
                    r"\(1 episodes; 95% Wilson\); gain [+-]\d\.\d\d, 95% CI \[-?\d\.\d\d, -?\d\.\d\d\]: "
                    r"(higher|lower|within)$", summary[1]), summary
    assert summary[2].startswith("wall time (s): setup ") and " iterations " in summary[2] and ", total " in summary[2]
    assert summary[3] == f"run folder: {run_dir}"
    assert summary[4].startswith("memory: stored as entry ") and str(tmp_path / "memory") in summary[4]
    assert re.match(r"Prefect UI: http://127\.0\.0\.1:\d+/runs/flow-run/[0-9a-f-]{36} \(flow run '.+'\)$", summary[5])
    assert summary[6].startswith("  artifacts: adapt-metrics")

    # The console's silence loses nothing: the run folder's log has Prefect's INFO lines.
    log = (tmp_path / "run" / "run.log").read_text()
    assert "Task run 'checkpoint 2' - Finished in state Completed()" in log
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        assert "TensorBoard: not written (pip install 'agentic-vla[tensorboard]')" in summary
    else:
        assert f"TensorBoard: tensorboard --logdir {run_dir}/tensorboard" in summary
        assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
