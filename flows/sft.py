"""Flow ``sft``: collect expert demos for each task, then pre-train one base policy per seed."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from prefect import flow

from agentic_vla.progress import StageClock, is_top_level_flow_run, sft_closing, write_line
from flows.config import SFTRunConfig
from tasks.artifacts import publish_table
from tasks.collect import collect_demos_task
from tasks.sft import train_base_policy_task


@flow(name="sft", log_prints=True)
def sft_flow(config: SFTRunConfig) -> dict:
    clock = StageClock()
    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "sft_config.json").write_text(json.dumps(config.to_dict(), indent=2))

    # 1. Demonstrations: one HDF5 file per task, reused across runs once collected; perturbed
    #    collection adds counterfactual branches, for learning to follow suggestions (docs/lge.md).
    reports = [collect_demos_task(t, config.demos_per_task, config.data_dir, config.obs_mode,
                                  config.image_size, config.collect_workers, perturbation=config.perturbation)
               for t in config.tasks]
    publish_table([{"task": r.task_name, "demos": r.kept, "expert_success_rate": round(r.expert_success_rate, 3),
                    "attempted": r.attempted} for r in reports], "sft-demos", "expert demonstrations per task")
    clock.mark("collect")

    # 2. Behaviour cloning, one policy per seed (the paper reports mean and std over seeds).
    demo_files = {r.task_name: r.path for r in reports}
    branch_files = {r.task_name: r.branches_path for r in reports if r.branches_path}
    summaries = [train_base_policy_task(demo_files, config.demos_per_task, config.policy,
                                        replace(config.train, seed=seed), config.checkpoint_dir(seed),
                                        branch_files=branch_files or None, dagger=config.dagger,
                                        workers=max(1, config.collect_workers or 2))
                 for seed in config.seeds]
    result = {"run_dir": str(run_dir), "checkpoints": [s["checkpoint"] for s in summaries],
              "demos": [vars(r) for r in reports], "training": summaries}
    (run_dir / "sft_result.json").write_text(json.dumps(result, indent=2))
    print(f"SFT done: {len(summaries)} checkpoint(s) under {run_dir / 'checkpoints'}")
    clock.mark("training")
    if is_top_level_flow_run():  # a parent flow (demo, bench) prints its own summary
        write_line(sft_closing(result, {**clock.stages, "total": clock.total()}))
    return result

