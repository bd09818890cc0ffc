"""Flow ``curriculum``: the adapt flow over a list of tasks, the Experience Memory growing as it goes.

    for each task of the curriculum (``CurriculumConfig.plan()``):
        adapt (sub-flow): decompose -> warm start from the memory -> GRPO -> evaluate -> insert

Every task reads from and writes to the same store, so a later task warm-starts from what the
earlier ones stored (the paper's continual setting). Task i adapts in ``run_dir/NN-<task>``:

* a task whose folder holds ``adapt_result.json`` is finished and skipped when the curriculum is
  started again (its result is read back);
* an unfinished one is started again with the same folder, where the adapt flow resumes from its
  newest checkpoint.

``dated_subdir=True`` (what ``agentic-vla serve`` deploys) puts each flow run under
``run_dir/<scheduled start time>``: every scheduled run is then a new pass over the curriculum
with the memory the earlier ones grew, while a retry of the same flow run resumes its own folder.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from prefect import flow

from agentic_vla.errors import ConfigError
from agentic_vla.progress import RunProgress, curriculum_closing
from flows.adapt_config import AdaptRunConfig
from flows.curriculum_config import CurriculumConfig
from tasks.artifacts import publish_progress, publish_table


@flow(name="curriculum", log_prints=True)
def curriculum_flow(config: CurriculumConfig | str, run_dir: str | None = None, dated_subdir: bool = False) -> dict:
    """``config``: a CurriculumConfig or the path of its YAML file (a deployment passes the path, so
    an edited file applies from the next scheduled run). ``run_dir`` replaces the config's."""
    config = load_curriculum(config, run_dir, dated_subdir)
    root = Path(config.run_dir)
    root.mkdir(parents=True, exist_ok=True)
    (root / "curriculum_config.json").write_text(json.dumps(config.to_dict(), indent=2))
    shown = RunProgress("curriculum", root, tensorboard=False)  # run.log, wall time per task, closing summary

    plan = config.plan()
    progress = publish_progress(0.0, "curriculum-progress", f"tasks of the curriculum done ({len(plan)} in all)")
    rows: list[dict] = []
    previous_policy: str | None = None
    for index, item in enumerate(plan):
        base = previous_policy if config.base_from == "previous" else None
        adapt_config = config.adapt_config(index, base)
        result, status = finished_result(adapt_config), "done before"
        if result is None:
            from flows.dask_rollouts import adapt_flow_for  # the Dask task runner when the task asks for it

            status = "resumed" if (Path(adapt_config.run_dir) / "iterations").is_dir() else "ran"
            result = adapt_flow_for(adapt_config).with_options(
                flow_run_name=f"{index:02d} {adapt_config.task}")(adapt_config)
        previous_policy = final_policy(adapt_config, result)
        rows.append(summary_row(index, adapt_config, result, status, store_size(adapt_config.memory)))
        shown.stage(f"{index:02d} {adapt_config.task}")
        publish_table(rows, "curriculum", "per task: success before/after, memory entry, store size after")
        progress(100.0 * (index + 1) / len(plan))
        print(f"curriculum {index + 1}/{len(plan)} {adapt_config.task} ({status}): "
              f"success {_fmt(result.get('success_before'))} -> {_fmt(result.get('success_after'))}; "
              f"memory now {rows[-1]['store_entries_after']} entries")

    summary = {"run_dir": str(root), "memory": config.memory, "base_from": config.base_from,
               "tasks": rows, "store_entries": rows[-1]["store_entries_after"],
               "final_policy": previous_policy}
    (root / "curriculum_result.json").write_text(json.dumps(summary, indent=2))
    shown.finish(curriculum_closing(summary, shown))  # printed when not a sub-flow
    return summary


# ---------------------------------------------------------------------- plain functions
def load_curriculum(config: CurriculumConfig | str | dict, run_dir: str | None = None,
                    dated_subdir: bool = False) -> CurriculumConfig:
    if isinstance(config, (str, Path)):
        config = CurriculumConfig.from_yaml(config, run_dir=run_dir)
    elif isinstance(config, dict):
        config = CurriculumConfig.from_dict(config, run_dir=run_dir)
    elif run_dir is not None:
        config = replace(config, run_dir=run_dir)
    if dated_subdir:
        config = replace(config, run_dir=str(Path(config.run_dir) / _scheduled_time()))
    return config


def _scheduled_time() -> str:
    """The flow run's scheduled start (UTC): the same for a retry of the run, new for the next one."""
    from prefect.runtime import flow_run

    return flow_run.scheduled_start_time.strftime("%Y%m%d-%H%M%S")


def finished_result(config: AdaptRunConfig) -> dict | None:
    """The result of a finished adapt run in ``config.run_dir``, or None when it has not finished.
    (The folder's name holds the task, so a reordered curriculum never reads another task's run.)"""
    run_dir = Path(config.run_dir)
    result = run_dir / "adapt_result.json"
    if not result.is_file():
        return None
    try:
        return json.loads(result.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{result} is not valid JSON ({exc}): delete it to run that task's evaluation "
                          "and memory insertion again (its checkpoints are kept)") from exc


def final_policy(config: AdaptRunConfig, result: dict) -> str:
    """The policy a finished adapt run ended with: its last checkpoint (the count it ran with,
    which an edited file may since have changed)."""
    from flows.adapt import checkpoint_dir

    return str(checkpoint_dir(Path(config.run_dir), int(result.get("iterations", config.iterations))) / "policy")


def store_size(memory: str) -> int:
    """Entries in the store (0 when none was created: every task ran with use_memory=False)."""
    from memory_store import MemoryStore
    from memory_store.errors import StoreNotFoundError

    try:
        with MemoryStore(memory, create=False) as store:
            return int(store.stats()["entries"])
    except StoreNotFoundError:
        return 0


def summary_row(index: int, config: AdaptRunConfig, result: dict, status: str, store_entries: int) -> dict:
    return {"position": index, "task": config.task, "status": status,
            "success_before": result.get("success_before"), "success_after": result.get("success_after"),
            "memory_entry": result.get("memory_entry"), "memory": result.get("memory"),
            "store_entries_after": store_entries, "run_dir": config.run_dir,
            "eval_episodes": config.eval_episodes}  # the n of the success intervals


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.2f}"
