"""Greedy success of adapt runs' checkpoints along the run: does the policy climb, or wander?

    python -m ops.bench.adapt_trajectory RUN_DIR [RUN_DIR ...] [--every 5] [--episodes 50] [--workers 2]
                                         [--out results/recipe/adapt_trajectory.json]

An ``adapt`` run keeps a checkpoint after every iteration (``RUN_DIR/iterations/NNNN``). This
evaluates every ``--every``-th one (and the first and last) greedily on the task's evaluation
states (LIBERO's fixed states 0..49; training started from sampled placements), success from the
environment's own check, with 95% Wilson intervals. One engine per task evaluates all the
checkpoints of that task, so the environments are built once. Embedded stand-ins: the policies
are TinyVLA checkpoints.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def checkpoints(run_dir: Path, every: int) -> list[int]:
    """Iterations done at the checkpoints to evaluate: 0, every ``every``-th, and the last."""
    done = sorted(int(p.name) for p in (run_dir / "iterations").iterdir() if p.name.isdigit())
    if not done:
        raise SystemExit(f"{run_dir}: no checkpoints under iterations/ (is it an adapt run folder?)")
    return sorted({0, done[-1], *(k for k in done if k % every == 0)})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path, help="adapt run folders (with adapt_config.json)")
    parser.add_argument("--every", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="results/recipe/adapt_trajectory.json")
    args = parser.parse_args()
    import torch

    from agentic_vla.envs import EnvConfig
    from agentic_vla.policy import load_policy
    from agentic_vla.rollout import RolloutEngine
    from agentic_vla.stats import rate_summary
    from ops.bench.common import BenchmarkRecord
    from tasks.evaluate import evaluate_policy

    torch.set_num_threads(1)
    record = BenchmarkRecord("adapt_trajectory", notes="embedded stand-ins: TinyVLA checkpoints of adapt runs; "
                                                       "greedy; success from the environment's check")
    record.settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    record.settings["run_dirs"] = [str(p) for p in args.run_dirs]
    runs = []
    for run_dir in args.run_dirs:
        config = json.loads((run_dir / "adapt_config.json").read_text())
        task = config["task"]
        env_config = EnvConfig(max_steps=config.get("max_steps"))
        points = checkpoints(run_dir, args.every)
        first = load_policy(run_dir / "iterations" / f"{points[0]:04d}" / "policy")
        curve = []
        with RolloutEngine(first, env_config, workers=args.workers, greedy=True, evaluation=True) as engine:
            for k in points:
                policy = load_policy(run_dir / "iterations" / f"{k:04d}" / "policy")
                evaluation = evaluate_policy(policy, [task], args.episodes, env_config, engine=engine, progress=False)
                successes = evaluation.tasks[0].successes
                curve.append({"iteration": k, "success": rate_summary(int(sum(successes)), len(successes))})
                print(f"{run_dir} iteration {k}: {int(sum(successes))}/{len(successes)}", flush=True)
        metrics = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").is_file() else []
        runs.append({"run_dir": str(run_dir), "task": task, "seed": config.get("seed"), "curve": curve,
                     "training_success": [round(m["rollout/success_rate"], 3) for m in metrics]})
        record.results["runs"] = runs
        record.write(args.out, markdown=markdown(runs, args.episodes))


def markdown(runs: list[dict], episodes: int) -> str:
    lines = ["# Greedy success along adapt runs (embedded stand-ins)", "",
             f"Each checkpoint evaluated greedily on {episodes} evaluation episodes (LIBERO's fixed states; training "
             "starts from sampled placements); successes and 95% Wilson interval.", "",
             "| run | task | seed | " + " | ".join(f"it {p['iteration']}" for p in runs[0]["curve"]) + " |",
             "|---|---|---|" + "---|" * len(runs[0]["curve"])]
    for r in runs:
        cells = [f"{p['success']['successes']}/{p['success']['episodes']} "
                 f"[{p['success']['ci95'][0]:.2f}, {p['success']['ci95'][1]:.2f}]" for p in r["curve"]]
        lines.append(f"| `{r['run_dir']}` | {r['task']} | {r['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
