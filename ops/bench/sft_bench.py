"""SFT base policy: training time and success on its training tasks, 50 demos vs 1 demo.

    python -m ops.bench.sft_bench [--tasks robosuite/lift libero_object/0] [--seeds 0 1 2]
                                  [--episodes 20] [--steps 1500] [--workers 2]

Embedded default only: TinyVLA (0.7 M parameters, low-dim observations) trained by behaviour
cloning on scripted-expert demos; success from the environment's own check, greedy decoding.
Demos come from initial states 0..N-1; evaluation uses initial states 0..M-1 (LIBERO) or placement
seeds from 100000 (robosuite).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from agentic_vla.envs import EnvConfig
from agentic_vla.policy import load_policy
from agentic_vla.policy.training import TrainConfig
from ops.bench.common import BenchmarkRecord
from tasks.collect import collect_demos
from tasks.evaluate import evaluate_policy
from tasks.sft import train_base_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["robosuite/lift", "libero_object/0"])
    parser.add_argument("--demo-counts", type=int, nargs="+", default=[50, 1])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work-dir", default="runs/bench-sft")
    parser.add_argument("--out", default="results/sft/sft_bench.json")
    args = parser.parse_args()
    import torch
    torch.set_num_threads(1)

    record = BenchmarkRecord("sft", notes="embedded stand-in: TinyVLA + scripted-expert demos, not OpenVLA-OFT")
    record.settings = vars(args) | {"decoding": "greedy", "obs_mode": "lowdim",
                                    "cut_vs_paper": f"{len(args.tasks)} tasks, {args.episodes} episodes per task "
                                                    "(paper: 50), SFT on the evaluation tasks themselves"}
    work = Path(args.work_dir)
    collection = {}
    for task in args.tasks:
        report = collect_demos(task, max(args.demo_counts), work / "demos")
        collection[task] = {"path": report.path, "expert_success_rate": report.expert_success_rate,
                            "attempted": report.attempted, "wall_time_s": report.wall_time_s}
    record.results["collection"] = collection
    demo_files = {t: c["path"] for t, c in collection.items()}

    rows = []
    for n_demos in args.demo_counts:
        runs = []
        for seed in args.seeds:
            checkpoint = work / f"demos{n_demos}" / f"seed{seed}"
            summary = train_base_policy(demo_files, n_demos, {}, TrainConfig(steps=args.steps, seed=seed), checkpoint)
            evaluation = evaluate_policy(load_policy(checkpoint), args.tasks, args.episodes, EnvConfig(),
                                         workers=args.workers, seed=seed, checkpoint=str(checkpoint))
            runs.append({"seed": seed, "sft_wall_time_s": round(summary["wall_time_s"], 1),
                         "final_loss": summary["final_loss"], "final_token_accuracy": summary["final_token_accuracy"],
                         "eval_wall_time_s": round(evaluation.wall_time_s, 1),
                         "success": {t.task_name: t.success_rate for t in evaluation.tasks}})
            print(f"demos={n_demos} seed={seed}: {runs[-1]['success']} (sft {runs[-1]['sft_wall_time_s']} s)", flush=True)
        per_task = {}
        for task in args.tasks:
            rates = [r["success"][task] for r in runs]
            per_task[task] = {"mean": statistics.fmean(rates), "std": statistics.pstdev(rates), "per_seed": rates}
            rows.append(f"| {task} | {n_demos} | {per_task[task]['mean']:.2f} +- {per_task[task]['std']:.2f} | "
                        f"{', '.join(f'{r:.2f}' for r in rates)} | "
                        f"{statistics.fmean(r['sft_wall_time_s'] for r in runs):.0f} |")
        record.results[f"demos_{n_demos}"] = {"runs": runs, "per_task": per_task}
        record.write(args.out)  # partial results survive an interrupted run

    table = ("| task | demos per task | success (mean +- std over seeds) | per seed | SFT time s |\n"
             "|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
             + "| task | expert success rate | attempted |\n|---|---|---|\n"
             + "\n".join(f"| {t} | {c['expert_success_rate']:.2f} | {c['attempted']} |" for t, c in collection.items())
             + f"\n\nEmbedded stand-in (TinyVLA, low-dim observations), {args.episodes} episodes per task and seed, "
               f"{len(args.seeds)} seeds, {args.steps} SFT steps.\n")
    record.write(args.out, markdown=table)


if __name__ == "__main__":
    main()
