"""How a base's action chunks are executed, one checkpoint evaluated several ways (issue #20).

    python -m ops.bench.chunk_execution --checkpoint runs/bench/_sft/<hash> --task libero_10/0 \
        [--modes exec8 exec4 exec1 te0.01] [--episodes 50] [--max-steps N] [--workers 1] [--rerender] \
        [--out results/bc_recipe/chunk_execution.json]

Modes: ``execN`` runs the first N actions of each 8-step chunk before the policy is asked again
(receding horizon; exec8 is how every base is trained and evaluated); ``teC`` asks the policy every
step and runs ACT's temporal ensemble with coefficient C (``agentic_vla.policy.temporal_ensemble``).
Nothing is retrained: the same weights, the same held-out initial states and greedy decoding in
every mode, so the modes differ in execution only. Success is the environment's own check, with a
95% Wilson interval, and each mode is compared with the first by Newcombe's interval. Embedded
stand-in: TinyVLA on low-dim observations, not OpenVLA-OFT.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

MODE = re.compile(r"^(exec(?P<n>[1-9][0-9]*)|te(?P<coeff>[0-9]*\.?[0-9]+))$")


def parse_mode(mode: str) -> dict:
    """``exec4`` -> {"n_action_steps": 4}; ``te0.01`` -> {"temporal_ensemble": 0.01}."""
    match = MODE.match(mode)
    if match is None:
        raise SystemExit(f"unknown mode {mode!r}: use execN (N actions per chunk) or teC (temporal ensemble, "
                         "coefficient C), e.g. exec8 exec1 te0.01")
    if match["n"]:
        return {"n_action_steps": int(match["n"])}
    return {"temporal_ensemble": float(match["coeff"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="a policy folder (config.json + model.safetensors)")
    parser.add_argument("--task")
    parser.add_argument("--modes", nargs="+", default=["exec8", "exec4", "exec1", "te0.01"])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=None, help="episode cap (default: the task's own)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", default="results/bc_recipe/chunk_execution.json")
    parser.add_argument("--rerender", action="store_true", help="measure nothing: rewrite --out's Markdown from its JSON")
    args = parser.parse_args()
    if args.rerender:
        rerender(Path(args.out))
        return
    if not args.checkpoint or not args.task:
        parser.error("--checkpoint and --task are needed to measure (only --rerender goes without them)")
    modes = {m: parse_mode(m) for m in args.modes}
    import torch

    from agentic_vla.envs import EnvConfig
    from agentic_vla.policy import load_policy
    from agentic_vla.policy.protocol import reconfigure
    from agentic_vla.policy.temporal_ensemble import ask_every_step
    from agentic_vla.stats import gain_summary, rate_summary
    from ops.bench.common import BenchmarkRecord
    from tasks.evaluate import evaluate_policy

    torch.set_num_threads(1)
    record = BenchmarkRecord("chunk_execution", notes="embedded stand-in: TinyVLA, low-dim; greedy; success from "
                                                      "the environment's check; nothing retrained between modes")
    record.settings = vars(args) | {"base": base_summary(Path(args.checkpoint))}
    rows = []
    for mode, change in modes.items():
        policy = load_policy(args.checkpoint)
        if "n_action_steps" in change:
            policy = reconfigure(policy, n_action_steps=change["n_action_steps"])
        policy = ask_every_step(policy, change.get("temporal_ensemble"))
        started = time.perf_counter()
        evaluation = evaluate_policy(policy, [args.task], args.episodes, EnvConfig(max_steps=args.max_steps),
                                     workers=args.workers, seed=args.seed, progress=False)
        t = evaluation.tasks[0]
        row = {"mode": mode, **change, "success": rate_summary(int(sum(t.successes)), len(t.successes)),
               "mean_length": float(sum(t.lengths) / len(t.lengths)),
               "wall_time_s": round(time.perf_counter() - started, 1)}
        if rows:
            first = rows[0]["success"]
            g = gain_summary(row["success"]["successes"], row["success"]["episodes"], first["successes"], first["episodes"])
            row["vs_first"] = {"gain": round(g["gain"], 4), "ci95": [round(x, 4) for x in g["ci95"]],
                               "verdict": g["verdict"]}
        rows.append(row)
        print(f"{mode}: {row['success']['successes']}/{row['success']['episodes']} {row['success']['ci95']}", flush=True)
        record.results["rows"] = rows
        record.write(Path(args.out), markdown=markdown(rows, args.task, args.episodes, record.settings["base"]))


def rerender(path: Path) -> None:
    data = json.loads(path.read_text())
    settings = data["settings"]
    base = settings.get("base") or base_summary(Path(settings["checkpoint"]))
    header = (f"<!-- generated by `{data['command']}` on {data['started_utc']}, "
              f"wall time {data['wall_time_s']} s; do not edit -->\n")
    path.with_suffix(".md").write_text(header + markdown(data["results"]["rows"], settings["task"],
                                                         settings["episodes"], base))


def base_summary(checkpoint: Path) -> str:
    """What the checkpoint was trained on, from its ``training.json`` (a path alone says little)."""
    try:
        t = json.loads((checkpoint / "training.json").read_text())
    except (OSError, json.JSONDecodeError):
        return f"{checkpoint} (no readable training.json)"
    train = t.get("train_config") or {}
    extra = [f"{k} {train[k]}" for k in ("suggestion_fraction", "target_sigma_bins") if train.get(k)]
    if t.get("dagger_rounds"):
        extra.append(f"{len(t['dagger_rounds'])} DAgger rounds")
    return (f"{t.get('checkpoint', checkpoint)}: SFT on {', '.join(t.get('tasks', []))}, {t.get('demos_per_task')} demos "
            f"per task, {train.get('steps')} steps, seed {train.get('seed')}" + "".join(f", {e}" for e in extra))


def markdown(rows: list[dict], task: str, episodes: int, base: str) -> str:
    lines = [f"# Chunk execution: {task} (embedded TinyVLA, low-dim)", "",
             f"One checkpoint ({base}), greedy, {episodes} held-out episodes per mode; 95% Wilson interval. "
             "execN: N actions of each 8-step chunk before the next query; teC: asked every step, ACT's temporal "
             "ensemble with coefficient C.", "",
             f"| mode | success | 95% CI | mean length | vs {rows[0]['mode']} | wall s |", "|---|---|---|---|---|---|"]
    for r in rows:
        s = r["success"]
        vs = ""
        if "vs_first" in r:
            v = r["vs_first"]
            vs = f"{100 * v['gain']:+.0f} [{100 * v['ci95'][0]:+.0f}, {100 * v['ci95'][1]:+.0f}]: {v['verdict']}"
        lines.append(f"| {r['mode']} | {s['successes']}/{s['episodes']} ({s['rate']:.2f}) | "
                     f"{s['ci95'][0]:.2f}-{s['ci95'][1]:.2f} | {r['mean_length']:.0f} | {vs} | {r['wall_time_s']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
