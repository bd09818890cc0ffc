"""agentic_vla.progress without a simulator or a Prefect server: the per-iteration line, the
closing summary, the piped bar settings, the warning filter and the TensorBoard writer."""

import logging
import os
import re
import sys
import warnings
from pathlib import Path

import pytest

from agentic_vla import progress
from agentic_vla.stats import gain_summary, wilson_interval

ROW = {"iteration": 2, "seed": 7, "rollout/success_rate": 0.25, "rollout/reward_mean": 0.81234,
       "groups/kept": 3.0, "groups/dropped": 1.0, "losses/approx_kl": 0.001234, "charts/iteration_s": 4.2}


def test_iteration_line_holds_the_numbers_that_say_whether_a_run_learns():
    fields = progress.iteration_fields(ROW, 0.6065)
    line = progress.format_iteration_line("adapt libero_object/4", 3, 20, fields, 4.21, 71.6)
    assert line == ("adapt libero_object/4 iter 3/20 success=0.25 reward=0.812 groups=3/4 kl=0.0012 lge_p=0.61 "
                    "4.2s/it eta 0:01:12")


def test_an_iteration_without_update_or_lge_says_so_instead_of_inventing_numbers():
    # No group with reward signal: the update is skipped and logs no losses.
    row = {k: v for k, v in ROW.items() if not k.startswith("losses/")} | {"groups/kept": 0.0, "groups/dropped": 4.0}
    fields = progress.iteration_fields(row, None)
    assert fields["kl"] == "-" and fields["lge_p"] == "off" and fields["groups"] == "0/4"
    assert progress.iteration_fields({}, None)["success"] == "-"


def test_durations_are_hours_minutes_seconds():
    assert progress.format_duration(0) == "0:00:00"
    assert progress.format_duration(3725.4) == "1:02:05"


def test_piped_iterations_print_one_line_each_and_no_bar(capsys):
    shown = progress.IterationProgress(total=3, done=1, label="adapt robosuite/lift", tty=False)
    shown.update(ROW, None)
    shown.update(ROW, 0.5)
    shown.close()
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert [re.match(r"adapt robosuite/lift iter (\d)/3 success=0\.25 ", line).group(1) for line in lines] == ["2", "3"]
    assert lines[1].endswith("eta 0:00:00") and "lge_p=0.50" in lines[1]
    assert err == ""  # no bar redraws


def test_on_a_terminal_the_iterations_are_a_bar_with_the_numbers_in_its_postfix(capsys):
    shown = progress.IterationProgress(total=2, label="adapt", tty=True)
    shown.update(ROW, None)
    assert "success=0.25" in shown.bar.postfix and shown.bar.n == 1
    shown.close()
    out, err = capsys.readouterr()
    assert out == "" and "adapt" in err


def test_a_piped_bar_redraws_every_few_seconds_and_leaves_its_last_state():
    assert not sys.stderr.isatty()  # pytest captures it
    bar = progress.bar(total=5, desc="sft")
    try:
        assert bar.mininterval == progress.PIPED_INTERVAL_S >= 2 and bar.leave and bar.ascii
    finally:
        bar.close()


def test_success_line_gives_both_wilson_intervals_and_the_gain_verdict():
    line = progress.success_line(0.2, 0.6, 50)
    low, high = wilson_interval(30, 50)
    gain = gain_summary(30, 50, 10, 50)
    assert f"0.60 [{low:.2f}, {high:.2f}] after (50 episodes; 95% Wilson)" in line
    assert line.startswith("success: 0.20 [") and line.endswith(f"[{gain['ci95'][0]:.2f}, {gain['ci95'][1]:.2f}]: higher")
    assert progress.success_line(None, 0.5, 4).startswith("success: not evaluated before -> 0.50")
    assert progress.success_line(0.5, 0.5, 4).endswith(": within")


def test_the_closing_summary_has_every_part_in_order(tmp_path):
    text = progress.closing_summary(
        "adapt robosuite/lift: 2 GRPO iterations", success=progress.success_line(0.0, 0.5, 2),
        stages={"setup": 5.04, "iterations": 63.2, "total": 70.0}, run_dir=tmp_path, memory="stored as entry 3 (...)",
        memory_entry=3, memory_store="/m", ui=progress.ui_lines("http://127.0.0.1:4200", "abc", "merry-fox", ["adapt-metrics"]),
        extra=["TensorBoard: tensorboard --logdir x", ""])
    lines = text.splitlines()
    assert lines[0] == "== adapt robosuite/lift: 2 GRPO iterations =="
    assert lines[1].startswith("success: 0.00 [")
    assert lines[2] == "wall time (s): setup 5.0, iterations 63, total 70"
    assert lines[3] == f"run folder: {tmp_path.resolve()}"
    assert lines[4] == "memory: stored as entry 3 (...); store /m"  # the entry is in the reason already
    assert lines[5] == "Prefect UI: http://127.0.0.1:4200/runs/flow-run/abc (flow run 'merry-fox')"
    assert lines[6] == "  artifacts: adapt-metrics at http://127.0.0.1:4200/artifacts/key/<key>"
    assert lines[7:] == ["TensorBoard: tensorboard --logdir x"]


def test_stage_clock_adds_up_a_stage_marked_twice():
    clock = progress.StageClock()
    clock.mark("a")
    clock.mark("b")
    first = clock.stages["a"]
    clock.mark("a")
    assert list(clock.stages) == ["a", "b"] and clock.stages["a"] >= first
    assert clock.total() >= sum(clock.stages.values())


def _warn_from(path: str, category=DeprecationWarning) -> None:
    # A message per call: "once" shows a (message, category) pair only once.
    warnings.warn_explicit(f"old API of {path} ({category.__name__})", category, path, 10, module="somewhere")


def test_dependency_deprecations_are_dropped_even_after_a_library_resets_the_filters():
    site = str(Path(logging.__file__).parent.parent / "site-packages" / "fastapi" / "telemetry" / "_api.py")
    ours = str(Path(progress.__file__))
    shown = []
    with warnings.catch_warnings():  # restores the filters and showwarning afterwards
        warnings.resetwarnings()
        warnings.showwarning = lambda message, category, filename, *rest: shown.append((category, filename))
        progress.quiet_warnings()
        warnings.simplefilter("once", DeprecationWarning)  # what LIBERO's import does
        _warn_from(site)
        _warn_from(ours)
        _warn_from(site, UserWarning)
    # A dependency's deprecation is dropped; the project's own and a dependency's other warnings are not.
    assert shown == [(DeprecationWarning, ours), (UserWarning, site)]
    assert progress.is_dependency_deprecation(PendingDeprecationWarning, site)
    assert not progress.is_dependency_deprecation(DeprecationWarning, ours)


def test_tensorboard_event_files_hold_the_scalars(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    writer = progress.ScalarWriter(tmp_path / "tb")
    writer.scalars({"rollout/success_rate": 0.25, "note": "text", "flag": True, "bad": float("nan")}, 1)
    writer.scalars({"rollout/success_rate": 0.5}, 2)
    writer.close()
    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    assert events.Tags()["scalars"] == ["rollout/success_rate"]
    assert [(s.step, s.value) for s in events.Scalars("rollout/success_rate")] == [(1, 0.25), (2, 0.5)]


def test_without_tensorboard_nothing_is_written_and_one_line_says_so(tmp_path, monkeypatch, caplog):
    # The package is optional: here it is made unimportable, as on an install without the extra.
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    monkeypatch.setattr(progress, "_TENSORBOARD_MISSING_SAID", False)
    with caplog.at_level(logging.INFO, logger="agentic_vla.progress"):
        for _ in range(2):
            writer = progress.ScalarWriter(tmp_path / "tb")
            writer.scalars({"a": 1.0}, 0)
            writer.close()
    assert not writer.enabled and not (tmp_path / "tb").exists()
    said = [r for r in caplog.records if "TensorBoard" in r.getMessage()]
    assert len(said) == 1 and progress.TENSORBOARD_HINT in said[0].getMessage()


def test_the_console_level_follows_the_verbose_flag(monkeypatch):
    from prefect.logging.configuration import ensure_logging_setup
    from prefect.logging.handlers import PrefectConsoleHandler

    from agentic_vla.cli import build_parser

    assert build_parser().parse_args(["-v", "tasks"]).verbose and not build_parser().parse_args(["tasks"]).verbose
    ensure_logging_setup()  # Prefect's own console handler, as `from prefect import flow` sets it up
    consoles = [h for h in logging.getLogger().handlers if isinstance(h, PrefectConsoleHandler)]
    assert consoles
    saved = [h.level for h in consoles]
    monkeypatch.delenv("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", raising=False)  # restored after the test
    try:
        with warnings.catch_warnings():
            progress.quiet_console(verbose=False)
            assert {h.level for h in consoles} == {logging.WARNING}
            # A Prefect imported later reads the level from the environment.
            assert os.environ["PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL"] == "WARNING"
            progress.quiet_console(verbose=True)
            assert {h.level for h in consoles} == {logging.INFO}
            assert os.environ["PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL"] == "INFO"
            assert logging.getLogger("prefect").getEffectiveLevel() <= logging.INFO  # the API handler gets INFO
    finally:
        for handler, level in zip(consoles, saved):
            handler.setLevel(level)


def test_sft_and_evaluate_summaries_give_demos_training_and_wilson_success(tmp_path):
    sft = {"run_dir": str(tmp_path), "checkpoints": [str(tmp_path / "checkpoints" / "seed0")],
           "demos": [{"task_name": "robosuite/lift", "kept": 5, "attempted": 6, "expert_success_rate": 5 / 6}],
           "training": [{"final_loss": 0.51234, "final_token_accuracy": 0.8}]}
    text = progress.sft_closing(sft, {"collect": 3.0, "training": 12.0, "total": 15.0})
    lines = text.splitlines()
    assert lines[0] == "== sft: 1 checkpoint(s) =="
    assert lines[1] == "robosuite/lift: 5 demos (6 expert episodes, 0.83 success)"
    assert lines[2] == "seed 0: final loss 0.512, token accuracy 0.800"
    assert lines[3].startswith("wall time (s): collect 3.0, training 12") and f"run folder: {tmp_path}" in text
    evaluation = {"run_dir": str(tmp_path), "evaluations": [{"checkpoint": "/x/seed0", "tasks": [
        {"task_name": "libero_object/0", "successes": [True] * 30 + [False] * 20}]}]}
    line = progress.evaluate_closing(evaluation, {"evaluate": 4.0}).splitlines()[1]
    low, high = wilson_interval(30, 50)
    assert line == (f"libero_object/0 (seed0): success 30/50 = 0.60 [{low:.2f}, {high:.2f}] "
                    "(95% Wilson, the environment's own check)")


def test_bench_closing_gives_the_protocols_claims_as_measured(tmp_path):
    import json
    from types import SimpleNamespace

    from agentic_vla.cli.bench_cmd import bench_closing

    out = tmp_path / "results" / "main"
    out.mkdir(parents=True)
    rows = [{"suite": "libero_10", "arm": arm, "success": {"mean": v, "values": [v]}} for arm, v in (("sft", 0.1), ("full", 0.7))]
    (out / "main.json").write_text(json.dumps({"results": {"suites": ["libero_10"], "rows": rows},
                                               "profile": {"name": "quick", "eval_episodes": 50}}))
    runs = {"adapt_ran": 2, "adapt_reused": 1, "eval_ran": 3, "eval_reused": 0, "adapt_wall_s": 100.0}
    text = bench_closing("main", "quick", SimpleNamespace(out_dir=out, work_dir=tmp_path / "work", runs=runs), 120.0)
    assert text.splitlines()[0] == "== bench main (profile quick, embedded stand-ins) =="
    assert "runs: 2 adaptation(s) run, 1 read back; 3 evaluation(s) run, 0 read back" in text
    assert "LIBERO-Long: full method over the SFT base: +60.0 points [" in text and "(reproduced)" in text
    assert "wall time (s): protocol 120, adaptation runs 100" in text
