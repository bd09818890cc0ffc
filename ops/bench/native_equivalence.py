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

``--sensitivity`` then measures, for every replay whose difference exceeds 1e-6 m, how far the
reference drifts from itself when its controller's torques are scaled by (1 + 2^-52), one unit
of rounding: if that drift is as large, the difference is the reference's own sensitivity to
rounding (a different BLAS would move it as much), not a defect of the native path.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

import numpy as np

from agentic_vla.envs import EnvConfig, make_env
from agentic_vla.experts import expert_for, run_expert_episode
from ops.bench.common import BenchmarkRecord, select_expert_tasks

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


@contextlib.contextmanager
def rounding_perturbation(scale: float = 1.0 + 2.0**-52):
    """robosuite's OSC torques scaled by ``scale`` (a process-wide patch of the controller class)."""
    from robosuite.controllers.osc import OperationalSpaceController

    original = OperationalSpaceController.run_controller
    OperationalSpaceController.run_controller = lambda self: original(self) * scale
    try:
        yield
    finally:
        OperationalSpaceController.run_controller = original


def sensitivity(path: Path, threshold: float = 1e-6) -> dict:
    """Add ``reference_self_drift_m`` to every replay above ``threshold`` in ``path``'s results."""
    from agentic_vla.envs import get_task

    data = json.loads(path.read_text())
    for name, r in data["results"].items():
        for row in r["episodes"]:
            if row["replay_max_position_diff_m"] <= threshold:
                continue
            task = get_task(name)
            env = make_env(task, REFERENCE)
            try:
                episode = run_expert_episode(env, expert_for(task), init_state_index=row["init_state"])
                plain = replay(env, row["init_state"], episode.actions)
                with rounding_perturbation():
                    perturbed = replay(env, row["init_state"], episode.actions)
            finally:
                env.close()
            row["reference_self_drift_m"] = float(np.abs(plain - perturbed).max())
            print(f"{name} init {row['init_state']}: native vs reference {row['replay_max_position_diff_m']:.1e} m, "
                  f"reference vs itself perturbed {row['reference_self_drift_m']:.1e} m", flush=True)
    return data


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
    drifts = [(name, e) for name, r in results.items() for e in r["episodes"] if "reference_self_drift_m" in e]
    if drifts:
        lines += ["", "Replays above 1e-6 m, against the reference's drift from itself when its torques are scaled "
                      "by (1 + 2^-52), one unit of rounding (`--sensitivity`):", "",
                  "| task | init state | native vs reference (m) | reference vs itself, perturbed (m) |",
                  "|---|---|---|---|"]
        lines += [f"| {name} | {e['init_state']} | {e['replay_max_position_diff_m']:.1e} | "
                  f"{e['reference_self_drift_m']:.1e} |" for name, e in drifts]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=2, help="initial states per task (0..N-1)")
    parser.add_argument("--suites", default=",".join(SUITES), help=f"comma-separated, from {', '.join(SUITES)}")
    parser.add_argument("--out", default="results/native_equivalence/native_equivalence.json")
    parser.add_argument("--sensitivity", action="store_true",
                        help="add the reference's own rounding sensitivity to the replays of --out above 1e-6 m")
    args = parser.parse_args()
    import torch
    torch.set_num_threads(1)
    if args.sensitivity:
        out = Path(args.out)
        data = sensitivity(out)
        data.setdefault("settings", {})["sensitivity"] = ("reference replayed with robosuite's OSC torques scaled by "
                                                          "(1 + 2^-52), for replays above 1e-6 m")
        out.write_text(json.dumps(data, indent=2, default=float))
        episodes = data["settings"]["episodes_per_task"]
        header = out.with_suffix(".md").read_text().splitlines()[0]
        out.with_suffix(".md").write_text(header + "\n" + markdown(data["results"], episodes))
        print(f"updated {out}")
        return

    _, specs, _ = select_expert_tasks(args.suites)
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
