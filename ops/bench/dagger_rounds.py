"""Success after each DAgger round of one ``ops.bench.bc_recipe`` run (issue #20).

    python -m ops.bench.dagger_rounds --checkpoint runs/bench-bc/libero_10_0/bc-5000+gauss2+dagger3-d50-s0-e4-sampled \
        --task libero_10/0 [--episodes 50] [--seed 0] [--workers 1] [--out results/bc_recipe/dagger_rounds.json]

A DAgger run saves the policy before each labelled round (``dagger/roundR``: the demos' BC for
R = 0, then R rounds of labels and training on the aggregate) and the final policy beside them.
Each is evaluated greedily on the same held-out episodes as ``bc_recipe`` (LIBERO's fixed states,
robosuite placement seeds from 100000), so one run shows what every round bought on one set of
demos. Success is the environment's own check, with a 95% Wilson interval. Embedded stand-in:
TinyVLA on low-dim observations, not OpenVLA-OFT.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a bc_recipe DAgger checkpoint folder")
    parser.add_argument("--task", required=True)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", default="results/bc_recipe/dagger_rounds.json")
    args = parser.parse_args()
    import torch

    from agentic_vla.envs import EnvConfig
    from agentic_vla.policy import load_policy
    from agentic_vla.stats import rate_summary
    from ops.bench.common import BenchmarkRecord
    from tasks.evaluate import evaluate_policy

    torch.set_num_threads(1)
    checkpoint = Path(args.checkpoint)
    summary = json.loads((checkpoint / "training.json").read_text())
    rounds = summary.get("dagger_rounds", [])
    if not rounds:
        raise SystemExit(f"{checkpoint} is not a DAgger run (its training.json lists no rounds)")
    stages = [(f"before round {r['round']}", checkpoint / "dagger" / f"round{r['round']}", r) for r in rounds]
    stages.append((f"after round {rounds[-1]['round']} (final)", checkpoint, None))
    record = BenchmarkRecord("dagger_rounds", notes="embedded stand-in: TinyVLA, low-dim; greedy; success from the "
                                                    "environment's check")
    record.settings = vars(args) | {"dagger": summary.get("dagger"), "demos_per_task": summary.get("demos_per_task")}
    rows = []
    for label, folder, info in stages:
        policy = load_policy(folder)
        evaluation = evaluate_policy(policy, [args.task], args.episodes, EnvConfig(), workers=args.workers,
                                     seed=args.seed, progress=False)
        t = evaluation.tasks[0]
        row = {"stage": label, "checkpoint": str(folder), "success": rate_summary(int(sum(t.successes)), len(t.successes)),
               "mean_length": float(sum(t.lengths) / len(t.lengths))}
        if info is not None:  # what the round that followed this policy labelled, and how its episodes went
            row["round_executed_success"] = info["executed_success"]
            row["round_beta"] = info["beta"]
        rows.append(row)
        print(f"{label}: {row['success']['successes']}/{row['success']['episodes']} {row['success']['ci95']}", flush=True)
        record.results["rows"] = rows
        record.write(Path(args.out), markdown=markdown(rows, args.task, args.episodes))


def markdown(rows: list[dict], task: str, episodes: int) -> str:
    lines = [f"# DAgger round by round: {task} (embedded TinyVLA, low-dim)", "",
             f"Greedy success on {episodes} held-out episodes of the policy before each labelled round and "
             "after the last; 95% Wilson interval. `executed` is the success of that round's own episodes, "
             "in which the expert drove each chunk with probability beta.", "",
             "| policy | success | 95% CI | mean length | next round: beta, executed |", "|---|---|---|---|---|"]
    for r in rows:
        s = r["success"]
        nxt = (f"{r['round_beta']:g}, {next(iter(r['round_executed_success'].values())):.2f}"
               if "round_beta" in r else "")
        lines.append(f"| {r['stage']} | {s['successes']}/{s['episodes']} ({s['rate']:.2f}) | "
                     f"{s['ci95'][0]:.2f}-{s['ci95'][1]:.2f} | {r['mean_length']:.0f} | {nxt} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
