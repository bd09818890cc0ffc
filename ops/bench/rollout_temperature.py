"""Success of one policy when its actions are sampled at each temperature, against greedy decoding.

    python -m ops.bench.rollout_temperature --checkpoint runs/.../seed0 [--task libero_object/4]
                                            [--temperatures 0 0.3 0.5 0.8 1.2] [--episodes 50]

GRPO learns from the rollouts it samples; when sampling is much worse than the greedy policy that
evaluation runs, the groups mostly contrast accidents. This measures that gap for the recipe's
choice of temperature (issue #15): the task's fixed states 0..N-1, the environment's own success
check, 95% Wilson intervals. Temperature 0 stands for greedy decoding. Embedded stand-in: TinyVLA.
"""

from __future__ import annotations

import argparse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--task", default="libero_object/4")
    parser.add_argument("--temperatures", type=float, nargs="+", default=[0.0, 0.3, 0.5, 0.8, 1.2])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=240)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/recipe/rollout_temperature.json")
    args = parser.parse_args()
    import torch

    from agentic_vla.envs import EnvConfig
    from agentic_vla.policy import load_policy
    from agentic_vla.stats import rate_summary
    from ops.bench.common import BenchmarkRecord
    from tasks.evaluate import evaluate_policy

    torch.set_num_threads(1)
    record = BenchmarkRecord("rollout_temperature", notes="embedded stand-in: TinyVLA, low-dim")
    record.settings = vars(args)
    rows = []
    for temperature in args.temperatures:
        evaluation = evaluate_policy(load_policy(args.checkpoint), [args.task], args.episodes,
                                     EnvConfig(max_steps=args.max_steps), workers=args.workers,
                                     greedy=temperature == 0, temperature=temperature or 1.0, seed=args.seed,
                                     progress=False)
        t = evaluation.tasks[0]
        rows.append({"temperature": temperature, "decoding": "greedy" if temperature == 0 else "sampled",
                     "success": rate_summary(int(sum(t.successes)), len(t.successes)),
                     "mean_length": sum(t.lengths) / len(t.lengths)})
        print(rows[-1], flush=True)
        record.results["rows"] = rows
        table = ["| decoding | temperature | success | 95% CI | mean length |", "|---|---|---|---|---|"]
        table += [f"| {r['decoding']} | {r['temperature']} | {r['success']['successes']}/{r['success']['episodes']} | "
                  f"{r['success']['ci95'][0]:.2f}-{r['success']['ci95'][1]:.2f} | {r['mean_length']:.0f} |" for r in rows]
        record.write(args.out, markdown=f"# Rollout temperature vs greedy on {args.task} (TinyVLA)\n\n"
                     + "\n".join(table) + "\n")


if __name__ == "__main__":
    main()
