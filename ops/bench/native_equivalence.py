"""The native control step against robosuite's, on every task that has a scripted expert.

    python -m ops.bench.native_equivalence [--episodes 2] [--suites robosuite,libero_object]

Per task and initial state (0..N-1):
* the expert runs closed-loop on the robosuite path (``EnvConfig(control="robosuite",
  fast_reset=False)``, the reference) and on the native path (the default ``EnvConfig()``, with
  LIBERO's fast resets): success (the environment's own check) and episode length of each;
* the reference episode's actions are replayed open-loop on the native path from the same
  initial state: the largest distance, over all steps, between the two paths' positions of the
  gripper site and of every body in the scene.
Writes ``results/native_equivalence/native_equivalence.json`` and a Markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from agentic_vla.envs import EnvConfig, list_tasks, make_env
from agentic_vla.experts import expert_for, run_expert_episode
from ops.bench.common import BenchmarkRecord

SUITES = ("robosuite", "libero_spatial", "libero_object", "libero_goal", "libero_10")
REFERENCE = EnvConfig(control="robosuite", fast_reset=False)
NATIVE = EnvConfig()


def positions(env) -> np.ndarray:
    data = env.raw.sim.data
    return np.concatenate([data.site_xpos[env.raw.robots[0].eef_site_id], np.asarray(data.xpos[1:]).ravel()])


def replay(env, index: int, actions: list[np.ndarray]) -> np.ndarray:
    env.reset(init_state_index=index)
    out = []
    for action in actions:
        env.step(action)
        out.append(positions(env))
    return np.stack(out)


def measure(task, episodes: int) -> dict:
    reference, native = make_env(task, REFERENCE), make_env(task, NATIVE)
    rows = []
    try:
        for index in range(episodes):
            start = time.perf_counter()
            ref = run_expert_episode(reference, expert_for(task), init_state_index=index)
            ref_s = time.perf_counter() - start
            ref_positions = replay(reference, index, ref.actions)
            start = time.perf_counter()
            nat = run_expert_episode(native, expert_for(task), init_state_index=index, record=False)
            nat_s = time.perf_counter() - start
            nat_positions = replay(native, index, ref.actions)
            rows.append({"init_state": index, "reference": {"success": ref.success, "steps": ref.steps},
                         "native": {"success": nat.success, "steps": nat.steps},
                         "replay_max_position_diff_m": float(np.abs(ref_positions - nat_positions).max()),
                         "expert_episode_speedup": round((ref_s / ref.steps) / (nat_s / nat.steps), 2)})
    finally:
        reference.close()
        native.close()
    return {"episodes": rows,
            "same_outcomes": all(r["reference"] == r["native"] for r in rows),
            "max_position_diff_m": max(r["replay_max_position_diff_m"] for r in rows),
            "median_speedup": float(np.median([r["expert_episode_speedup"] for r in rows]))}


def markdown(results: dict, episodes: int) -> str:
    lines = [f"# Native control step vs robosuite's ({episodes} initial states per task)", "",
             "| task | expert success (robosuite / native) | steps (robosuite / native) | same outcomes | "
             "replay: max position difference (m) | expert episode speed-up |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        ref = sum(e["reference"]["success"] for e in r["episodes"])
        nat = sum(e["native"]["success"] for e in r["episodes"])
        steps = ", ".join(f"{e['reference']['steps']}/{e['native']['steps']}" for e in r["episodes"])
        lines.append(f"| {name} | {ref}/{len(r['episodes'])} / {nat}/{len(r['episodes'])} | {steps} | "
                     f"{'yes' if r['same_outcomes'] else '**no**'} | {r['max_position_diff_m']:.1e} | "
                     f"{r['median_speedup']:.1f}x |")
    same = sum(r["same_outcomes"] for r in results.values())
    worst = max(r["max_position_diff_m"] for r in results.values())
    lines += ["", f"Same success and episode length on both paths: {same}/{len(results)} tasks. Largest position "
                  f"difference over every replayed reference episode: {worst:.1e} m. Speed-up: seconds per step of "
                  "the expert's closed-loop episode (resets included), robosuite over native."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=2, help="initial states per task (0..N-1)")
    parser.add_argument("--suites", default=",".join(SUITES), help=f"comma-separated, from {', '.join(SUITES)}")
    parser.add_argument("--out", default="results/native_equivalence/native_equivalence.json")
    args = parser.parse_args()
    import torch
    torch.set_num_threads(1)

    specs = [s for suite in args.suites.split(",") for s in list_tasks(suite) if expert_for(s) is not None]
    record = BenchmarkRecord("native_equivalence", notes="one process; lowdim observations")
    record.settings = {"episodes_per_task": args.episodes, "init_states": f"0..{args.episodes - 1}",
                       "reference": "EnvConfig(control='robosuite', fast_reset=False)",
                       "native": "EnvConfig() (control='native', fast_reset=True)",
                       "positions": "gripper site and every body's world position, every step"}
    for spec in specs:
        record.results[spec.name] = r = measure(spec, args.episodes)
        print(f"{spec.name}: same outcomes {r['same_outcomes']}, max diff {r['max_position_diff_m']:.1e} m, "
              f"{r['median_speedup']}x", flush=True)
    record.write(args.out, markdown=markdown(record.results, args.episodes))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
