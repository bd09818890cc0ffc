"""ARS's capability curves (the paper's Figure 3) from one short, real adapt run.

    python -m ops.bench.capability_curves [--task robosuite/lift] [--demos 20] [--sft-steps 1000]
        [--iterations 12] [--batch-size 8] [--group-size 4] [--eval-episodes 8] [--seed 0]
        [--work-dir runs/bench-capability] [--port 4277] [--base POLICY_DIR] [--baseline JSON]
        [--notes TEXT] [--out results/subgoal_agreement/capability_curves.json]

Runs the two commands a user would, ``agentic-vla sft`` (a base from `--demos` expert demos) and
``agentic-vla adapt`` (ARS + LGE with the state critic; no Experience Memory, so the run starts
from the base alone), against a Prefect server of its own (``--port``, under a private
``PREFECT_HOME`` that it stops at the end). Then it reads the run's last checkpoint and writes,
per iteration, the share of that iteration's rollouts that achieved each sub-goal (s_k), the
capability c_k and the weight w_k = 1 - c_k, with the rollout success rate, and redraws Figure 3
(``tasks.reward.plot_capability_curves``) next to the JSON. ``--base`` skips the SFT step and
adapts that policy instead (to compare two versions of the code from the same base);
``--baseline`` puts such an earlier run's capabilities next to these in the Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

from ops.bench.common import BenchmarkRecord


def _cli() -> str:
    return str(Path(sys.executable).with_name("agentic-vla"))


def _run(command: list[str], env: dict) -> None:
    print("$", shlex.join(command), flush=True)
    subprocess.run(command, check=True, env=env)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="robosuite/lift")
    parser.add_argument("--demos", type=int, default=20)
    parser.add_argument("--sft-steps", type=int, default=1000)
    parser.add_argument("--iterations", type=int, default=12)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--group-size", type=int, default=4)
    parser.add_argument("--eval-episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work-dir", default="runs/bench-capability")
    parser.add_argument("--port", type=int, default=4277)
    parser.add_argument("--base", default="", help="a policy folder to adapt instead of training a base")
    parser.add_argument("--baseline", default="", help="an earlier run's JSON, compared in the table")
    parser.add_argument("--notes", default="", help="appended to the record's notes (e.g. which code ran)")
    parser.add_argument("--out", default="results/subgoal_agreement/capability_curves.json")
    args = parser.parse_args()

    from ops.prefect_server import stop_server
    from agentic_vla.rl.capability import CapabilityTracker
    from tasks.reward import plot_capability_curves

    work = Path(args.work_dir)
    run = work / "adapt"
    base = Path(args.base) if args.base else work / "base" / "checkpoints" / f"seed{args.seed}"
    home = Path(tempfile.mkdtemp(prefix="prefect-capability-"))
    env = dict(os.environ, PREFECT_HOME=str(home), OMP_NUM_THREADS="1")
    env.pop("PREFECT_API_URL", None)
    sft = [_cli(), "sft", "--task", args.task, "--demos", str(args.demos), "--seeds", str(args.seed),
           "--steps", str(args.sft_steps), "--run-dir", str(work / "base"), "--port", str(args.port)]
    adapt = [_cli(), "adapt", "--task", args.task, "--base", str(base),
             "--iterations", str(args.iterations), "--batch-size", str(args.batch_size),
             "--group-size", str(args.group_size), "--eval-episodes", str(args.eval_episodes), "--no-em",
             "--seed", str(args.seed), "--run-dir", str(run), "--port", str(args.port)]
    notes = "one adapt run (ARS + LGE, state critic, no memory) from an SFT base; embedded TinyVLA"
    record = BenchmarkRecord("capability_curves", notes=notes + (f"; {args.notes}" if args.notes else ""))
    commands = [adapt] if args.base else [sft, adapt]
    record.settings = vars(args) | {"commands": [shlex.join(c) for c in commands]}
    try:
        for command in commands:
            _run(command, env)
    finally:
        os.environ["PREFECT_HOME"] = str(home)
        stop_server(args.port)

    checkpoints = sorted(p for p in (run / "iterations").glob("[0-9][0-9][0-9][0-9]") if (p / "state.json").is_file())
    state = json.loads((checkpoints[-1] / "state.json").read_text())
    tracker = CapabilityTracker.from_state_dict(state["tracker"])
    result = json.loads((run / "adapt_result.json").read_text())
    metrics = {m["iteration"] + 1: m for m in state["metrics"]}
    record.results = {
        "task": args.task,
        "subgoals": [s.text for s in tracker.subgoals],
        "success_before": result.get("success_before"),
        "success_after": result.get("success_after"),
        "iterations": [{"iteration": h["iteration"], "achieved": h["success_rate"], "capability": h["capability"],
                        "weight": h["weight"],
                        "rollout_success": metrics.get(h["iteration"], {}).get("rollout/success_rate"),
                        "reward_mean": metrics.get(h["iteration"], {}).get("rollout/reward_mean")}
                       for h in tracker.history],
    }
    out = Path(args.out)
    plot_capability_curves(tracker, out.with_suffix(".png"))
    baseline = json.loads(Path(args.baseline).read_text()) if args.baseline else None
    record.write(out, markdown=markdown(record.results, record.settings["commands"], baseline))
    final = record.results["iterations"][-1] if tracker.history else {}
    print(f"wrote {out} and {out.with_suffix('.png')}: c_k after {len(tracker.history)} iterations "
          f"{[round(c, 3) for c in final.get('capability', [])]}")


def markdown(results: dict, commands: list[str], baseline: dict | None = None) -> str:
    names = results["subgoals"]
    rows = results["iterations"]
    lines = [f"# ARS capabilities per iteration (Figure 3), {results['task']}", "",
             "Commands: " + "; ".join(f"`{c}`" for c in commands) + ".", "",
             f"Evaluation success (the environment's check): {results['success_before']} before, "
             f"{results['success_after']} after.", "",
             "s_k: share of the iteration's rollouts that achieved sub-goal k (ARS's rule, success credit "
             "included); c_k <- 0.9 c_k + 0.1 s_k; w_k = 1 - c_k.", ""]
    old = {}
    if baseline is not None:
        old = {r["iteration"]: r for r in baseline["results"]["iterations"]}
        lines += [f"Baseline (c_k before): `{baseline['command']}` ({baseline['notes']}).", ""]
    header = ["iteration", "rollout success"] + [f"s_k {n}" for n in names] + [f"c_k {n}" for n in names]
    header += [f"c_k before {n}" for n in names] if old else []
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = [r["iteration"], r["rollout_success"], *r["achieved"], *r["capability"]]
        if old:
            cells += old.get(r["iteration"], {}).get("capability", [None] * len(names))
        lines.append("| " + " | ".join(str(round(c, 3)) if isinstance(c, float) else str(c) for c in cells) + " |")
    same = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]
            if all(r["capability"][names.index(a)] == r["capability"][names.index(b)] for r in rows)]
    if same:
        lines += ["", "Identical curves (drawn on top of each other): "
                  + "; ".join(f"{a!r} and {b!r}" for a, b in same) + "."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
