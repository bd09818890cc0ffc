"""The GRPO recipe's choices one at a time, each against the previous default (issue #15).

    python -m ops.bench.recipe_choices --base runs/.../checkpoints/seed0 [--arms previous +temperature recipe]
                                       [--task libero_object/4] [--iterations 10] [--seeds 0]

Every arm is one run of the ``adapt`` flow from the same base on the same task, seeds and budget
(iterations x group size x batch size), and changes one thing against the arm before it:

* ``previous``: the defaults before the recipe (rollout temperature 1.2, advantages divided by the
  group std alone, no success term, token-mean loss, no KL stop);
* ``+temperature``: the rollout temperature the recipe uses (0.5), everything else as ``previous``;
* ``recipe``: + the std floor, success term, episode-weighted loss and target-KL stop (the defaults).

Success before and after is greedy, on the task's fixed LIBERO states 0..49 (training starts only
from sampled placements), with 95% Wilson intervals and Newcombe's interval of the gain.
Embedded stand-ins: TinyVLA, the rule decomposer, the privileged-state progress critic.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ARMS: dict[str, dict] = {
    "previous": {"grpo": {"temperature": 1.2, "adv_std_floor": 0.0, "loss_aggregation": "token", "target_kl": None},
                 "reward": {"success_coef": 0.0}},
    "+temperature": {"grpo": {"temperature": 0.5, "adv_std_floor": 0.0, "loss_aggregation": "token",
                              "target_kl": None}, "reward": {"success_coef": 0.0}},
    "recipe": {"grpo": {"temperature": 0.5}, "reward": {}},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", required=True, help="the base policy checkpoint (e.g. the demo's SFT base)")
    parser.add_argument("--task", default="libero_object/4")
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--group-size", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=240)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work-dir", default="runs/bench-recipe")
    parser.add_argument("--out", default="results/recipe/recipe_choices.json")
    args = parser.parse_args()
    import torch

    from agentic_vla.critics.exploration import ExplorationConfig
    from agentic_vla.stats import gain_summary, rate_summary
    from flows.adapt import adapt_flow
    from flows.adapt_config import AdaptRunConfig
    from ops.bench.common import BenchmarkRecord
    from agentic_vla.rl.rewards import RewardConfig
    from agentic_vla.rl.update import GRPOConfig

    torch.set_num_threads(1)
    record = BenchmarkRecord("recipe_choices", notes="embedded stand-ins: TinyVLA (not OpenVLA-OFT), rule decomposer, "
                                                     "privileged-state progress critic; LGE off (plain base)")
    record.settings = vars(args) | {"arms_defined": {a: ARMS[a] for a in args.arms}}
    rows = []
    for arm in args.arms:
        for seed in args.seeds:
            spec = ARMS[arm]
            run_dir = Path(args.work_dir) / arm / f"seed{seed}-{int(time.time())}"
            config = AdaptRunConfig(
                task=args.task, base_checkpoint=args.base, run_dir=str(run_dir), memory=str(run_dir / "memory"),
                iterations=args.iterations,
                grpo=GRPOConfig(group_size=args.group_size, batch_size=args.batch_size, **spec["grpo"]),
                reward=RewardConfig(kind="ars", **spec["reward"]), explorer=ExplorationConfig(kind="scene"),
                eval_episodes=args.eval_episodes, eval_before=True, workers=args.workers,
                max_steps=args.max_steps, train_states="sampled", seed=seed)
            start = time.perf_counter()
            result = adapt_flow(config)
            n = args.eval_episodes
            k0, k1 = round(result["success_before"] * n), round(result["success_after"] * n)
            metrics = json.loads((run_dir / "metrics.json").read_text())
            gain = gain_summary(k1, n, k0, n)
            rows.append({"arm": arm, "seed": seed, "before": rate_summary(k0, n), "after": rate_summary(k1, n),
                         "gain": (k1 - k0) / n, "gain_ci95": [round(v, 4) for v in gain["ci95"]],
                         "verdict": gain["verdict"], "lge": result.get("lge"),
                         "training_success": [round(m["rollout/success_rate"], 3) for m in metrics],
                         "update_steps": [m["update/steps"] for m in metrics],
                         "wall_time_s": round(time.perf_counter() - start, 1), "run_dir": str(run_dir)})
            print(f"{arm} seed {seed}: {k0}/{n} -> {k1}/{n} gain CI {rows[-1]['gain_ci95']} {rows[-1]['verdict']}",
                  flush=True)
            record.results["rows"] = rows
            record.write(args.out, markdown=markdown(rows))


def markdown(rows: list[dict]) -> str:
    lines = ["# GRPO recipe choices, one at a time (embedded stand-ins)", "",
             "Greedy success on the fixed LIBERO states 0..49 before and after adaptation, from the same base; "
             "95% Wilson intervals; the gain's interval is Newcombe's.", "",
             "| arm | seed | before | after | gain (95% CI) | verdict | training-rollout success per iteration |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        b, a = r["before"], r["after"]
        lines.append(f"| {r['arm']} | {r['seed']} | {b['successes']}/{b['episodes']} {b['ci95']} | "
                     f"{a['successes']}/{a['episodes']} {a['ci95']} | {r['gain']:+.2f} {r['gain_ci95']} | "
                     f"{r['verdict']} | {', '.join(f'{s:.2f}' for s in r['training_success'])} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
