"""A base on the start states it was cloned from against held-out ones (issue #20).

    python -m ops.bench.bc_generalisation --checkpoint runs/bench-bc/robosuite_pick_place_can/bc-5000+gauss2-d50-s0-e6-sampled \
        --task robosuite/pick_place_can [--demos data/demos/lowdim/robosuite_pick_place_can.hdf5] \
        [--episodes 50] [--workers 1] [--out results/bc_recipe/generalisation.json]

Two failure modes need different remedies. A base that also fails where its demos start cannot
follow what it was shown: its own errors compound over the episode, which DAgger's corrective
labels address. A base that succeeds there and fails on new placements has learnt its demos'
scenes and not how the scene maps to motion, which more scenes (more demos), not more labels on
the same scenes, would address. This runs one checkpoint greedily on the first N demos' own start
states (N: the demos it was trained on) and on the held-out evaluation states ``bc_recipe`` uses,
and gives Newcombe's interval of the difference. Success is the environment's own check. Embedded
stand-in: TinyVLA on low-dim observations, not OpenVLA-OFT.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a checkpoint folder with its training.json")
    parser.add_argument("--task", required=True)
    parser.add_argument("--demos", help="the HDF5 demos it was trained on (default: data/demos, low-dim, sampled)")
    parser.add_argument("--n-demos", type=int, help="demos it was trained on (default: its training.json says; "
                                                    "a DAgger round's folder has none)")
    parser.add_argument("--episodes", type=int, default=50, help="held-out episodes")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", default="results/bc_recipe/generalisation.json")
    args = parser.parse_args()
    import torch

    from agentic_vla.data import read_demos
    from agentic_vla.envs import EnvConfig
    from agentic_vla.policy import load_policy
    from agentic_vla.stats import gain_summary, rate_summary
    from ops.bench.chunk_execution import base_summary
    from ops.bench.common import BenchmarkRecord
    from tasks.collect import demo_path
    from tasks.evaluate import evaluate_policy

    torch.set_num_threads(1)
    checkpoint = Path(args.checkpoint)
    n_demos = args.n_demos
    if n_demos is None:
        try:
            n_demos = int(json.loads((checkpoint / "training.json").read_text())["demos_per_task"])
        except (OSError, ValueError, KeyError, TypeError) as error:
            parser.error(f"{checkpoint}/training.json does not say how many demos it was trained on ({error}): "
                         "pass --n-demos")
    demos_file = Path(args.demos) if args.demos else demo_path("data/demos", args.task, "lowdim")
    starts = [d.attrs.get("init_state_index") for d in read_demos(demos_file, limit=n_demos)]
    if len(starts) < n_demos or any(s is None for s in starts):
        parser.error(f"{demos_file} holds {len(starts)} demos with start states, the checkpoint was trained on "
                     f"{n_demos}: pass the demos it was trained on with --demos")
    record = BenchmarkRecord("bc_generalisation", notes="embedded stand-in: TinyVLA, low-dim; greedy; success from "
                                                        "the environment's check")
    record.settings = vars(args) | {"base": base_summary(checkpoint), "demo_start_states": starts}
    policy = load_policy(checkpoint)
    rows = {}
    for label, states in (("demo start states", {args.task: [int(s) for s in starts]}), ("held-out states", None)):
        t = evaluate_policy(policy, [args.task], args.episodes, EnvConfig(), workers=args.workers, progress=False,
                            init_states=states).tasks[0]
        rows[label] = {"success": rate_summary(int(sum(t.successes)), len(t.successes)),
                       "mean_length": float(sum(t.lengths) / len(t.lengths))}
        print(f"{label}: {rows[label]['success']['successes']}/{rows[label]['success']['episodes']}", flush=True)
    a, b = rows["held-out states"]["success"], rows["demo start states"]["success"]
    record.results = {"rows": rows, "held_out_vs_demo_starts": gain_summary(a["successes"], a["episodes"],
                                                                            b["successes"], b["episodes"])}
    record.write(Path(args.out), markdown=markdown(record.results, args.task, record.settings["base"]))


def markdown(results: dict, task: str, base: str) -> str:
    g = results["held_out_vs_demo_starts"]
    lines = [f"# Demo start states against held-out states: {task} (embedded TinyVLA, low-dim)", "",
             f"One checkpoint ({base}), greedy; 95% Wilson intervals.", "",
             "| start states | success | 95% CI | mean length |", "|---|---|---|---|"]
    for label, r in results["rows"].items():
        s = r["success"]
        lines.append(f"| {label} | {s['successes']}/{s['episodes']} ({s['rate']:.2f}) | "
                     f"{s['ci95'][0]:.2f}-{s['ci95'][1]:.2f} | {r['mean_length']:.0f} |")
    lines += ["", f"Held-out minus demo start states: {g['gain']:+.2f} [{g['ci95'][0]:+.2f}, {g['ci95'][1]:+.2f}]: "
                  f"{g['verdict']}."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
