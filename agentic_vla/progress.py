"""What a long command shows while it runs and prints when it ends.

* ``bar(...)``: a tqdm bar (stderr) that redraws at most every ``PIPED_INTERVAL_S`` seconds when
  stderr is not a terminal, so a piped or redirected run logs a few lines, not one per step.
* ``RunProgress``: the hooks of a flow run (``flows/adapt.py``): wall time per stage, one bar over
  the GRPO iterations whose postfix says whether the run learns (on a terminal) or one compact
  line per iteration on stdout (piped), the metrics as TensorBoard event files in the run folder
  (when ``tensorboard`` is installed: ``pip install 'agentic-vla[tensorboard]'``), every log
  record in ``<run folder>/run.log``, and the closing summary.
* ``closing_summary(...)``: the lines every long command ends with: success before -> after with
  95% intervals, wall time per stage, the run folder, the memory entry, the UI links.
* ``quiet_console(verbose)``: the CLI's console settings: Prefect's per-task INFO lines off the
  terminal (the Prefect server and ``run.log`` keep them), dependencies' deprecation warnings
  dropped; ``verbose`` (``agentic-vla -v``) shows both.

Lines are written to the real ``sys.stdout`` with ``write``, never ``print``: a flow with
``log_prints=True`` turns ``print`` into Prefect INFO logs, which the quiet console hides.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from agentic_vla.stats import gain_summary, wilson_interval

logger = logging.getLogger(__name__)

TTY_INTERVAL_S = 0.5  # redraws on a terminal are in place and cheap
PIPED_INTERVAL_S = 5.0  # piped, each redraw stays in the log: a few per minute
RUN_LOG = "run.log"
TENSORBOARD_DIR = "tensorboard"
TENSORBOARD_HINT = "pip install 'agentic-vla[tensorboard]'"
# Loggers whose INFO records run.log and the Prefect server keep (the console shows WARNING+).
PROJECT_LOGGERS = ("agentic_vla", "flows", "tasks", "memory_store", "ops")
_PROJECT_ROOT = Path(__file__).resolve().parent.parent


def is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or replaced streams
        return False


def write_line(text: str, stream=None) -> None:
    """``text`` and a newline on ``stream`` (the current ``sys.stdout``), flushed."""
    stream = stream or sys.stdout
    stream.write(text + "\n")
    stream.flush()


# ---------------------------------------------------------------------- bars
def bar(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "", disable: bool = False,
        unit: str = "it", **kwargs):
    """A tqdm bar on stderr. On a terminal it redraws in place and vanishes when done; piped, it
    redraws every ``PIPED_INTERVAL_S`` at most, in ASCII, and its last state stays as a line."""
    from tqdm.auto import tqdm

    tty = is_tty(sys.stderr)
    settings = dict(mininterval=TTY_INTERVAL_S if tty else PIPED_INTERVAL_S, leave=not tty, ascii=None if tty else True,
                    dynamic_ncols=tty)
    return tqdm(iterable, total=total, desc=desc, disable=disable, unit=unit, **{**settings, **kwargs})


# ---------------------------------------------------------------------- one GRPO iteration
def iteration_fields(row: Mapping[str, float], lge_probability: float | None) -> dict[str, str]:
    """The numbers that say whether a run learns, formatted, from one row of ``metrics.json``
    (the keys ``agentic_vla.rl`` logs): training-rollout success, mean reward, GRPO groups kept
    of all, approx KL of the update ("-" when no group had signal and nothing was updated), LGE's
    suggestion probability ("off" without LGE)."""
    kept, dropped = row.get("groups/kept"), row.get("groups/dropped")
    kl = row.get("losses/approx_kl")
    return {
        "success": _number(row.get("rollout/success_rate"), ".2f"),
        "reward": _number(row.get("rollout/reward_mean"), ".3f"),
        "groups": "-" if kept is None else f"{int(kept)}/{int(kept + (dropped or 0))}",
        "kl": "-" if kl is None else f"{kl:.2g}",
        "lge_p": "off" if lge_probability is None else f"{lge_probability:.2f}",
    }


def format_postfix(fields: Mapping[str, str]) -> str:
    return " ".join(f"{k}={v}" for k, v in fields.items())


def format_iteration_line(label: str, done: int, total: int, fields: Mapping[str, str], seconds: float,
                          eta_s: float | None) -> str:
    """One compact line per iteration for logs: ``<label> iter 3/20 success=... 4.1s/it eta 0:01:10``."""
    eta = "-" if eta_s is None else format_duration(eta_s)
    return f"{label} iter {done}/{total} {format_postfix(fields)} {seconds:.1f}s/it eta {eta}"


def format_duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _number(value, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


class IterationProgress:
    """The GRPO iterations of one run: a bar with an ETA and the learning numbers in its postfix
    when stdout is a terminal, else one line per iteration on stdout."""

    def __init__(self, total: int, done: int = 0, label: str = "adapt", tty: bool | None = None) -> None:
        self.total, self.done, self.label = total, done, label
        self.tty = is_tty(sys.stdout) if tty is None else tty
        self.seconds: list[float] = []
        self._last = time.perf_counter()
        self.bar = None
        if self.tty:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=done, desc=label, unit="iter", mininterval=TTY_INTERVAL_S,
                            dynamic_ncols=True, leave=True)

    def update(self, row: Mapping[str, float], lge_p: float | None = None) -> str:
        """Show one finished iteration; returns its line."""
        now = time.perf_counter()
        self.seconds.append(now - self._last)
        self._last = now
        self.done += 1
        fields = iteration_fields(row, lge_p)
        eta = (self.total - self.done) * sum(self.seconds) / len(self.seconds)
        line = format_iteration_line(self.label, self.done, self.total, fields, self.seconds[-1], eta)
        if self.bar is not None:
            self.bar.set_postfix_str(format_postfix(fields), refresh=False)
            self.bar.update(1)
        else:
            write_line(line)
        return line

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ---------------------------------------------------------------------- TensorBoard
_TENSORBOARD_MISSING_SAID = False


class ScalarWriter:
    """TensorBoard event files under ``log_dir`` (``torch.utils.tensorboard``); without the
    ``tensorboard`` package it writes nothing and says so in one logged line per process."""

    def __init__(self, log_dir: Path | str) -> None:
        global _TENSORBOARD_MISSING_SAID
        self.log_dir = Path(log_dir)
        self.writer = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:
            if not _TENSORBOARD_MISSING_SAID:
                logger.info("TensorBoard event files not written (%s): %s", exc, TENSORBOARD_HINT)
                _TENSORBOARD_MISSING_SAID = True
            return
        self.writer = SummaryWriter(str(self.log_dir))

    @property
    def enabled(self) -> bool:
        return self.writer is not None

    def scalars(self, values: Mapping[str, object], step: int) -> None:
        if self.writer is None:
            return
        for key, value in values.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                self.writer.add_scalar(key, float(value), step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


# ---------------------------------------------------------------------- the run log
class _RunLog:
    """Every log record (Prefect's task and flow runs, the project's INFO lines) in one file of
    the run folder while the run lasts; the console shows only what ``quiet_console`` lets through."""

    open_logs: list["_RunLog"] = []  # a run that failed never closed its own

    def __init__(self, path: Path) -> None:
        from prefect.logging.formatters import PrefectFormatter

        if is_top_level_flow_run():  # whatever is still open belongs to runs that ended
            for stale in list(self.open_logs):
                stale.close()

        self.handler = logging.FileHandler(path, encoding="utf-8")
        self.handler.setLevel(logging.INFO)
        self.handler.setFormatter(PrefectFormatter(
            format="%(asctime)s | %(levelname)-7s | %(name)s - %(message)s",
            flow_run_fmt="%(asctime)s | %(levelname)-7s | Flow run %(flow_run_name)r - %(message)s",
            task_run_fmt="%(asctime)s | %(levelname)-7s | Task run %(task_run_name)r - %(message)s"))
        logging.getLogger().addHandler(self.handler)
        for name in PROJECT_LOGGERS:  # their INFO records reach the file (the console's level drops them)
            if logging.getLogger(name).level == logging.NOTSET:
                logging.getLogger(name).setLevel(logging.INFO)
        self.open_logs.append(self)

    def close(self) -> None:
        logging.getLogger().removeHandler(self.handler)
        self.handler.close()
        if self in self.open_logs:
            self.open_logs.remove(self)


# ---------------------------------------------------------------------- a flow run
class StageClock:
    """Wall time per stage: each ``mark(name)`` closes the stage that ran since the last mark."""

    def __init__(self) -> None:
        self.started = self._last = time.perf_counter()
        self.stages: dict[str, float] = {}

    def mark(self, name: str) -> float:
        now = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + now - self._last
        self._last = now
        return self.stages[name]

    def total(self) -> float:
        return time.perf_counter() - self.started


class RunProgress:
    """The progress hooks of one flow run in ``run_dir`` (see the module docstring)."""

    def __init__(self, name: str, run_dir: Path | str, tensorboard: bool = True) -> None:
        self.name, self.run_dir = name, Path(run_dir)
        self.clock = StageClock()
        self.iterations: IterationProgress | None = None
        self.log = _RunLog(self.run_dir / RUN_LOG)
        self._tensorboard = tensorboard
        self._scalars: ScalarWriter | None = None

    @property
    def scalars(self) -> ScalarWriter:
        if self._scalars is None:  # imported at the first scalar: torch.utils.tensorboard takes seconds
            self._scalars = ScalarWriter(self.run_dir / TENSORBOARD_DIR) if self._tensorboard else _NoScalars()
        return self._scalars

    def stage(self, name: str) -> None:
        self.clock.mark(name)

    def start_iterations(self, total: int, done: int, label: str) -> None:
        self.iterations = IterationProgress(total, done, label)

    def iteration(self, row: Mapping[str, float], lge_p: float | None = None) -> None:
        """After iteration ``row["iteration"]``'s checkpoint: the bar or the line, and the scalars."""
        self.iterations.update(row, lge_p)
        values = {k: v for k, v in row.items() if k not in ("iteration", "seed")}
        if lge_p is not None:
            values["lge/probability"] = lge_p
        self.scalars.scalars(values, int(row["iteration"]) + 1)

    def end_iterations(self) -> None:
        if self.iterations is not None:
            self.iterations.close()
        self.clock.mark("iterations")

    def evaluation(self, success: float, iterations_done: int) -> None:
        self.scalars.scalars({"eval/success_rate": success}, iterations_done)

    def stages_s(self) -> dict[str, float]:
        return {k: round(v, 1) for k, v in {**self.clock.stages, "total": self.clock.total()}.items()}

    def finish(self, text: str | None) -> None:
        """Close the bar, the event files and the run log; print ``text`` (the closing summary)
        when this is the command's own flow run, not a sub-flow (whose parent reports)."""
        if self.iterations is not None:
            self.iterations.close()
        if self._scalars is not None:
            self._scalars.close()
        self.log.close()
        if text and is_top_level_flow_run():
            write_line(text)

    def tensorboard_line(self) -> str:
        if not self._tensorboard:
            return ""
        if self.scalars.enabled:
            return f"TensorBoard: tensorboard --logdir {self.run_dir / TENSORBOARD_DIR}"
        return f"TensorBoard: not written ({TENSORBOARD_HINT})"


class _NoScalars(ScalarWriter):
    def __init__(self) -> None:
        self.writer = None


# ---------------------------------------------------------------------- Prefect
def is_top_level_flow_run() -> bool:
    """True outside a flow run or in one that no other flow started (a command's own run)."""
    try:
        from prefect.context import FlowRunContext
    except ImportError:
        return True
    context = FlowRunContext.get()
    return context is None or context.flow_run is None or context.flow_run.parent_task_run_id is None


def ui_base_url() -> str | None:
    """The UI of the Prefect server this process reports to (None: none known)."""
    try:
        from prefect.settings import get_current_settings
    except ImportError:
        return None
    api_url = get_current_settings().api.url
    if not api_url:
        return None
    api_url = str(api_url).rstrip("/")
    return api_url[: -len("/api")] if api_url.endswith("/api") else api_url


def flow_run_links(artifact_keys: Sequence[str] = ()) -> list[str]:
    """Where the current flow run and its ``artifact_keys`` are in the Prefect UI, as summary lines."""
    from prefect.context import FlowRunContext

    base, context = ui_base_url(), FlowRunContext.get()
    if base is None or context is None or context.flow_run is None:
        return []
    return ui_lines(base, str(context.flow_run.id), context.flow_run.name, artifact_keys)


def ui_lines(base: str, flow_run_id: str | None, flow_run_name: str, artifact_keys: Sequence[str] = (),
             sub_runs: Mapping[str, str] | None = None) -> list[str]:
    """``Prefect UI: <flow run URL>``, then the sub-flow runs ({kind: run name}) and artifact keys."""
    where = f"{base}/runs/flow-run/{flow_run_id}" if flow_run_id else base
    lines = [f"Prefect UI: {where} (flow run {flow_run_name!r})"]
    if sub_runs:
        lines.append("  flow runs: " + ", ".join(f"{name} ({kind})" for kind, name in sub_runs.items()))
    if artifact_keys:
        lines.append(f"  artifacts: {', '.join(artifact_keys)} at {base}/artifacts/key/<key>")
    return lines


# ---------------------------------------------------------------------- the closing summary
def success_line(before: float | None, after: float | None, episodes: int, where: str = "") -> str:
    """``success 0.20 [0.11, 0.33] -> 0.40 [0.28, 0.54] (50 episodes, 95% Wilson); gain +0.20,
    95% CI [0.02, 0.37]: higher``; rates are of ``episodes`` evaluation episodes each, ``where``
    says which (", fixed initial states 0..49")."""
    if after is None:
        return "success: not evaluated"
    k_after = round(after * episodes)
    text_after = f"{after:.2f} {_interval(wilson_interval(k_after, episodes))}"
    if before is None:
        return f"success: not evaluated before -> {text_after} after ({episodes} episodes{where}; 95% Wilson)"
    k_before = round(before * episodes)
    gain = gain_summary(k_after, episodes, k_before, episodes)
    return (f"success: {before:.2f} {_interval(wilson_interval(k_before, episodes))} before -> {text_after} after "
            f"({episodes} episodes{where}; 95% Wilson); gain {gain['gain']:+.2f}, 95% CI {_interval(gain['ci95'])}: "
            f"{gain['verdict']}")


def _interval(interval: Sequence[float]) -> str:
    return f"[{interval[0]:.2f}, {interval[1]:.2f}]"


def format_stages(stages: Mapping[str, float]) -> str:
    return "wall time (s): " + ", ".join(f"{k} {v:.0f}" if v >= 10 else f"{k} {v:.1f}" for k, v in stages.items())


def closing_summary(title: str | None, *, success: str | Sequence[str], stages: Mapping[str, float],
                    run_dir: Path | str, context: Sequence[str] = (),
                    memory: str | None = None, memory_entry: int | None = None, memory_store: str | None = None,
                    ui: Sequence[str] = (), extra: Sequence[str] = ()) -> str:
    """The block every long command ends with, in this order: title (None: the caller prints its
    own), ``context`` lines, success line(s), wall time per stage, run folder, memory, the UI lines
    (``flow_run_links``), then ``extra`` lines."""
    lines = ([f"== {title} =="] if title else []) + list(context)
    lines += [success] if isinstance(success, str) else list(success)
    lines.append(format_stages(stages))
    lines.append(f"run folder: {Path(run_dir).resolve()}")
    if memory is not None:  # the insertion's reason ("stored as entry 3 ..." or why not)
        entry = f" (entry id {memory_entry})" if memory_entry is not None and f"entry {memory_entry}" not in memory else ""
        store = f"; store {memory_store}" if memory_store else ""
        lines.append(f"memory: {memory}{entry}{store}")
    lines += [line for line in (*ui, *extra) if line]
    return "\n".join(lines)


ADAPT_ARTIFACTS = ("adapt-metrics", "training-curves", "capability-curves")


def adapt_closing(config, result: Mapping, shown: RunProgress) -> str:
    """The ``adapt`` flow's closing summary, from its ``AdaptRunConfig`` and result dict."""
    run_dir = Path(result["run_dir"]).resolve()
    return closing_summary(
        f"adapt {result['task']}: {result['iterations']} GRPO iterations",
        success=success_line(result.get("success_before"), result["success_after"], config.eval_episodes),
        stages=shown.stages_s(), run_dir=run_dir, memory=result["memory"], memory_entry=result["memory_entry"],
        memory_store=str(Path(config.memory).resolve()) if config.use_memory else None,
        ui=flow_run_links(ADAPT_ARTIFACTS),
        extra=[shown.tensorboard_line(), f"details: {run_dir}/adapt_result.json, metrics.json, {RUN_LOG}"])


def curriculum_closing(summary: Mapping, shown: RunProgress) -> str:
    """The ``curriculum`` flow's closing summary: one success line per task, in order."""
    rows = summary["tasks"]
    success = [f"{row['position']:02d} {row['task']} ({row['status']}) "
               + success_line(row.get("success_before"), row.get("success_after"), row.get("eval_episodes") or 1)
               for row in rows]
    return closing_summary(
        f"curriculum: {len(rows)} task(s)", success=success, stages=shown.stages_s(), run_dir=summary["run_dir"],
        memory=f"{summary['store_entries']} entries after the curriculum", memory_store=summary["memory"],
        ui=flow_run_links(("curriculum",)),
        extra=[f"details: {Path(summary['run_dir']).resolve()}/curriculum_result.json, {RUN_LOG}"])


def sft_closing(result: Mapping, stages: Mapping[str, float]) -> str:
    """The ``sft`` flow's closing summary: demos per task, then each seed's final training numbers."""
    lines = [f"{d['task_name']}: {d['kept']} demos ({d['attempted']} expert episodes, "
             f"{d['expert_success_rate']:.2f} success)" for d in result["demos"]]
    lines += [f"seed {i}: final loss {t['final_loss']:.3f}, token accuracy {t['final_token_accuracy']:.3f}"
              for i, t in enumerate(result["training"])]
    return closing_summary(f"sft: {len(result['checkpoints'])} checkpoint(s)", success=lines, stages=stages,
                           run_dir=result["run_dir"], ui=flow_run_links(("sft-demos",)),
                           extra=["checkpoints: " + ", ".join(result["checkpoints"]),
                                  f"details: {Path(result['run_dir']).resolve()}/sft_result.json"])


def evaluate_closing(result: Mapping, stages: Mapping[str, float]) -> str:
    """The ``evaluate`` flow's closing summary: one success line (95% Wilson) per checkpoint and task."""
    lines = []
    for evaluation in result["evaluations"]:
        for t in evaluation["tasks"]:
            k, n = int(sum(t["successes"])), len(t["successes"])
            lines.append(f"{t['task_name']} ({Path(evaluation['checkpoint']).name or 'policy'}): success {k}/{n} = "
                         f"{k / n:.2f} {_interval(wilson_interval(k, n))} (95% Wilson, the environment's own check)")
    return closing_summary(f"evaluate: {len(result['evaluations'])} checkpoint(s)", success=lines, stages=stages,
                           run_dir=result["run_dir"], ui=flow_run_links(("eval-summary",)),
                           extra=[f"details: {Path(result['run_dir']).resolve()}/eval_result.json"])


# ---------------------------------------------------------------------- the console
def quiet_console(verbose: bool = False) -> None:
    """The CLI's console: Prefect's INFO records (task runs finished, flow run started) kept off
    the terminal but still sent to the Prefect server (and ``run.log``); dependencies' deprecation
    warnings dropped. ``verbose``: both shown, as Prefect and Python would."""
    level = "INFO" if verbose else "WARNING"
    # Read when Prefect configures its logging, at its first import (after this in a CLI process).
    # INFO at the loggers, so that the API handler still gets every record; the console's level decides.
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
    # Prefect's client telemetry, like the server's analytics (ops/prefect_server.py), is off: it
    # fails offline, and its first-run notice on a terminal says nothing about this run.
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ["PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL"] = level  # -v or not: the flag decides, every call
    _apply_console_level(getattr(logging, level))
    if not verbose:
        quiet_warnings()


def quiet_warnings() -> None:
    """Dependencies' deprecation warnings (e.g. fastapi's import of a deprecated opentelemetry
    module, at every command's start) not shown; the project's own still are."""
    # LIBERO's import calls warnings.simplefilter("once", DeprecationWarning), which puts its rule
    # before any filter set here; so the display hook decides, whatever the filters say.
    if not getattr(warnings.showwarning, "_agentic_vla_quiet", False):
        warnings.showwarning = _quiet_showwarning(warnings.showwarning)


def _apply_console_level(level: int) -> None:
    """The same for a Prefect already imported (and its logging configured) in this process."""
    if "prefect.logging.handlers" not in sys.modules:
        return
    from prefect.logging.handlers import PrefectConsoleHandler

    for name in ("", *list(logging.root.manager.loggerDict)):
        for handler in getattr(logging.getLogger(name), "handlers", []):
            if isinstance(handler, PrefectConsoleHandler):
                handler.setLevel(level)
    if logging.getLogger("prefect").getEffectiveLevel() > logging.INFO:
        logging.getLogger("prefect").setLevel(logging.INFO)


def is_dependency_deprecation(category: type, filename: str) -> bool:
    """A deprecation warning raised outside this repository (a dependency about another): it
    tells a user of agentic-vla nothing they can act on."""
    if not issubclass(category, (DeprecationWarning, PendingDeprecationWarning)):
        return False
    try:
        Path(filename).resolve().relative_to(_PROJECT_ROOT)
    except ValueError:
        return True
    return "site-packages" in Path(filename).parts or ".venv" in Path(filename).parts


def _quiet_showwarning(inner):
    def showwarning(message, category, filename, lineno, file=None, line=None):
        if is_dependency_deprecation(category, filename):
            return
        inner(message, category, filename, lineno, file, line)

    showwarning._agentic_vla_quiet = True
    return showwarning
