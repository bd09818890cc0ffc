"""Flow ``evaluate``: success rate per task over fixed initial states, mean and std over seeds."""

from __future__ import annotations

import json
from pathlib import Path

from prefect import flow

from agentic_vla.progress import StageClock, evaluate_closing, is_top_level_flow_run, write_line
from flows.config import EvalRunConfig
from tasks.artifacts import publish_table
from tasks.evaluate import Evaluation, evaluate_policy_task, summarize_over_seeds


@flow(name="evaluate", log_prints=True)
def evaluate_flow(config: EvalRunConfig) -> dict:
    clock = StageClock()
    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "eval_config.json").write_text(json.dumps(config.to_dict(), indent=2))
    evaluations = []
    for i, checkpoint in enumerate(config.checkpoints):
        raw = evaluate_policy_task(checkpoint, config.tasks, config.episodes, config.env_config(),
                                   config.workers, str(run_dir / f"checkpoint{i}.json"), config.greedy,
                                   temporal_ensemble=config.temporal_ensemble)
        evaluations.append(Evaluation.from_dict(raw))
    rows = summarize_over_seeds(evaluations)
    publish_table([{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items() if k != "per_seed"}
                   for r in rows], "eval-summary", "success rate per task: mean and std over seeds")
    result = {"run_dir": str(run_dir), "summary": rows, "evaluations": [e.to_dict() for e in evaluations],
              "mean_success_rate": sum(r["success_rate_mean"] for r in rows) / len(rows)}
    (run_dir / "eval_result.json").write_text(json.dumps(result, indent=2))
    for r in rows:
        print(f"{r['task']:<28} success {r['success_rate_mean']:.2f} +- {r['success_rate_std']:.2f} "
              f"({r['seeds']} seed(s) x {r['episodes_per_seed']} episodes)")
    clock.mark("evaluate")
    if is_top_level_flow_run():  # a parent flow (bench) reports its own
        write_line(evaluate_closing(result, {**clock.stages, "total": clock.total()}))
    return result
