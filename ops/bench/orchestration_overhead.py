"""What Prefect costs: one ``adapt`` run as a Prefect flow against the same stages as plain functions.

    python -m ops.bench.orchestration_overhead [--iterations 2] [--rounds 2]

Both modes run ``flows.adapt.adapt_flow`` with the same config, seed and budget, in this process:

* ``prefect``: the flow as users run it, reporting to a real local Prefect server
  (``ops.prefect_server.ensure_server``): a flow run, one task run per stage call, artifacts;
* ``plain``: ``adapt_flow.fn(config)``, with every Prefect task object of ``flows.adapt`` and
  ``tasks.*`` temporarily replaced by its ``.fn`` (a benchmark harness, not a test mock: the stage
  code that runs is the same; only the orchestration around it is gone, and the artifact helpers
  do nothing outside a run).

Rounds alternate the order (plain first, then Prefect first, ...) so that warm caches and the
other processes on the machine do not favour one mode. Reported: total wall per mode (median
over rounds), per-iteration wall (between consecutive checkpoints), overhead in seconds and
percent, and whether both produced the same metrics (they should: same seed, same code).
``os.getloadavg()`` is recorded before and after (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from ops.bench.common import BenchmarkRecord
from ops.bench.rollout_throughput import loadavg, prefect_server, save_fresh_policy, small_adapt_config, task_run_durations

DEFAULT_OUT = Path("results/orchestration/orchestration_overhead.json")
# Metrics that measure time, not learning: they may differ between two identical runs.
TIMING_KEYS = ("time", "_s", "per_s", "SPS")


def _stage_modules() -> list:
    import flows.adapt  # noqa: F401  (imports the tasks.* modules the flow calls)

    return [m for name, m in sorted(sys.modules.items())
            if m is not None and (name == "flows.adapt" or name.startswith("tasks.") or name.startswith("flows."))]


@contextmanager
def plain_functions():
    """Replace every Prefect task object in the flow's and the stages' modules by its function;
    restored on exit. Yields how many were replaced."""
    from prefect import Task

    replaced = []
    for module in _stage_modules():
        for name, obj in list(vars(module).items()):
            if isinstance(obj, Task):
                replaced.append((module, name, obj))
                setattr(module, name, obj.fn)
    try:
        yield len(replaced)
    finally:
        for module, name, obj in replaced:
            setattr(module, name, obj)


@contextmanager
def checkpoint_times():
    """Timestamps at the end of every ``checkpoint_task`` call of the flow (works for the task and
    for its plain function): consecutive differences are the iterations' wall times."""
    import flows.adapt as adapt_module

    original = adapt_module.checkpoint_task
    stamps: list[float] = []

    def timed(*args, **kwargs):
        out = original(*args, **kwargs)
        stamps.append(time.perf_counter())
        return out

    adapt_module.checkpoint_task = timed
    try:
        yield stamps
    finally:
        adapt_module.checkpoint_task = original


def run_once(mode: str, config) -> dict:
    """One adapt run in ``mode`` ("plain" or "prefect"; the latter inside ``prefect_server``)."""
    from flows.adapt import adapt_flow

    task_runs = None
    if mode == "plain":
        with plain_functions() as n_tasks, checkpoint_times() as stamps:
            start = time.perf_counter()
            result = adapt_flow.fn(config)
            wall = time.perf_counter() - start
    else:
        n_tasks = None
        with checkpoint_times() as stamps:
            start = time.perf_counter()
            state = adapt_flow(config, return_state=True)
            wall = time.perf_counter() - start
        result = state.result()
        task_runs = task_run_durations(state.state_details.flow_run_id)
    loop = stamps[-config.iterations - 1:]  # checkpoint 0 (after the warm start), then one per iteration
    per_iteration = [b - a for a, b in zip(loop, loop[1:])]
    metrics = json.loads((Path(config.run_dir) / "metrics.json").read_text())
    return {"mode": mode, "wall_s": round(wall, 3), "per_iteration_s": [round(x, 3) for x in per_iteration],
            "tasks_replaced": n_tasks, "task_runs": None if task_runs is None else len(task_runs),
            "task_run_s": None if task_runs is None else round(sum(r["seconds"] for r in task_runs), 3),
            "metrics": metrics, "success_after": result["success_after"],
            "capabilities": result["capabilities"]}


def learning_metrics(run: dict) -> dict:
    rows = [{k: v for k, v in row.items() if not any(t in k for t in TIMING_KEYS)} for row in run["metrics"]]
    return {"metrics": rows, "success_after": run["success_after"], "capabilities": run["capabilities"]}


def differences(a: dict, b: dict, path: str = "") -> list[str]:
    """Where two nested JSON values differ (exactly: the same seed and code should give the same floats)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{path}.{k}: only in one" for k in sorted(set(a) ^ set(b))]
        for k in sorted(set(a) & set(b)):
            out += differences(a[k], b[k], f"{path}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} vs {len(b)} items"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]


def markdown(results: dict) -> str:
    p, q = results["plain"], results["prefect"]
    lines = [f"**Prefect against plain function calls** (`adapt`, {results['task']}, {results['iterations']} "
             f"iterations x {results['batch_size']} rollouts of <= {results['max_steps']} steps, "
             f"{results['eval_episodes']} evaluation episodes, {results['workers']} env workers; "
             f"median of {results['rounds']} round(s), order alternated)", "",
             "| mode | total wall s | per-iteration wall s |", "|---|---|---|",
             f"| plain functions | {p['wall_s']:.2f} (rounds: {', '.join(f'{w:.1f}' for w in p['walls'])}) | "
             f"{p['per_iteration_s']:.2f} |",
             f"| Prefect flow (local server) | {q['wall_s']:.2f} (rounds: {', '.join(f'{w:.1f}' for w in q['walls'])}) | "
             f"{q['per_iteration_s']:.2f} |", "",
             f"Overhead: {results['overhead_s']:+.2f} s ({results['overhead_pct']:+.1f}%) in total, "
             f"{results['overhead_per_iteration_s']:+.2f} s per iteration; {results['task_runs']} task runs per "
             f"Prefect run ({results['overhead_per_task_run_s']:+.3f} s per task run if all of it is charged to "
             f"them). Same metrics in both modes: **{'yes' if results['same_metrics'] else 'no'}**"
             + ("" if results["same_metrics"] else f" ({len(results['differences'])} differences, first: "
                f"{results['differences'][0]})") + ".",
             "The overhead covers creating the flow run and its task runs, the state and log traffic to the "
             "server, and the artifacts (tables, embedded plots) that only the Prefect mode publishes; the stage "
             "code, plots written to the run folder included, runs in both modes.",
             f"Load average before/after: {results['loadavg_before']} / {results['loadavg_after']} "
             "(2 cores shared with other processes)."]
    return "\n".join(lines) + "\n"


def run(out: Path = DEFAULT_OUT, iterations: int = 2, rounds: int = 2, max_steps: int = 40, workers: int = 0,
        task: str = "robosuite/lift", seed: int = 0, prefect_api_url: str | None = None, warmup: bool = True,
        sizes: dict | None = None) -> dict:
    """Run both modes ``rounds`` times, alternating, and write ``out`` (+ ``.md``). ``warmup``
    first runs one untimed plain iteration (the sentence encoder and the env build caches load
    once per process: without it the first measured run pays for them). ``sizes``: batch_size,
    group_size, eval_episodes of ``small_adapt_config``."""
    sizes = sizes or {}
    import torch

    torch.set_num_threads(1)
    record = BenchmarkRecord("orchestration_overhead", notes="2-core machine shared with other processes; "
                                                             "TinyVLA freshly initialised (embedded, not OpenVLA-OFT)")
    results: dict = {"loadavg_before": loadavg()}
    runs: dict[str, list[dict]] = {"plain": [], "prefect": []}
    with tempfile.TemporaryDirectory(prefix="orchestration-") as tmp, prefect_server(prefect_api_url) as api:
        base = save_fresh_policy(Path(tmp) / "base")
        if warmup:
            run_once("plain", small_adapt_config(base, Path(tmp) / "warmup", 1, task=task, max_steps=max_steps,
                                                 workers=workers, seed=seed, **sizes))
        for r in range(rounds):
            for mode in (("plain", "prefect") if r % 2 == 0 else ("prefect", "plain")):
                config = small_adapt_config(base, Path(tmp) / f"{mode}-{r}", iterations, task=task,
                                            max_steps=max_steps, workers=workers, seed=seed, **sizes)
                runs[mode].append(run_once(mode, config))
                print(f"round {r} {mode}: {runs[mode][-1]['wall_s']} s", flush=True)
    summary = {}
    for mode, items in runs.items():
        summary[mode] = {"wall_s": statistics.median(x["wall_s"] for x in items),
                         "per_iteration_s": statistics.median(s for x in items for s in x["per_iteration_s"]),
                         "walls": [x["wall_s"] for x in items],
                         "per_iteration_walls": [x["per_iteration_s"] for x in items]}
    reference = learning_metrics(runs["plain"][0])
    diffs = [d for x in runs["plain"][1:] + runs["prefect"] for d in differences(reference, learning_metrics(x))]
    overhead = summary["prefect"]["wall_s"] - summary["plain"]["wall_s"]
    results.update({
        "prefect_api": api, "task": task, "iterations": iterations, "rounds": rounds, "max_steps": max_steps,
        "workers": workers, "seed": seed, "batch_size": config.grpo.batch_size,
        "group_size": config.grpo.group_size, "eval_episodes": config.eval_episodes,
        "plain": summary["plain"], "prefect": summary["prefect"],
        "overhead_s": round(overhead, 3), "overhead_pct": round(100 * overhead / summary["plain"]["wall_s"], 2),
        "overhead_per_iteration_s": round(summary["prefect"]["per_iteration_s"]
                                          - summary["plain"]["per_iteration_s"], 3),
        "task_runs": runs["prefect"][0]["task_runs"], "tasks_replaced": runs["plain"][0]["tasks_replaced"],
        "overhead_per_task_run_s": round(overhead / runs["prefect"][0]["task_runs"], 4)
        if runs["prefect"][0]["task_runs"] else None,
        "same_metrics": not diffs, "differences": diffs[:20],
        "metrics_compared": sorted({k for row in reference["metrics"] for k in row}),
    })
    results["loadavg_after"] = loadavg()
    record.settings = {k: results[k] for k in ("task", "iterations", "rounds", "max_steps", "workers", "seed",
                                               "batch_size", "group_size", "eval_episodes")}
    record.results = results
    return record.write(out, markdown=markdown(results))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2, help="runs per mode, order alternated")
    parser.add_argument("--max-steps", type=int, default=40)
    parser.add_argument("--workers", type=int, default=0, help="env worker processes (0: in-process)")
    parser.add_argument("--task", default="robosuite/lift")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-warmup", action="store_true", help="skip the untimed warm-up run")
    args = parser.parse_args()
    run(args.out, args.iterations, args.rounds, args.max_steps, args.workers, args.task, args.seed,
        warmup=not args.no_warmup)


if __name__ == "__main__":
    main()
