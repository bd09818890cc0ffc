"""Where a behaviour-cloned policy's evaluation episodes fail, read from the simulator (issue #20).

    python -m ops.bench.bc_failures --checkpoint runs/bench-bc/robosuite_pick_place_can/<run> \
        --task robosuite/pick_place_can [--episodes 50] [--out results/bc_recipe/failures/<name>.json]

Each episode runs the policy greedily from the same evaluation states as ``tasks.evaluate``, with
the task's scripted expert riding along (``PolicyDrivenExpert`` at beta 0: it only labels, never
acts), so every step records the phase the expert would be in and the grasped object's height.
An episode is then put in the first outcome class it matches:

- ``success``: the environment's own check;
- ``never_lifted``: the object never rose 2 cm above where it started (no grasp, or a grasp that
  never left the table);
- ``dropped``: it rose, and at the end it is back within 2 cm of its start height or below;
- ``held_at_end``: still up at the end (carried but not placed, or placed where the check fails).

Beside each class: the expert's phase at the end (what the scene still needed, as the expert reads
it) and at the first step it went off its plan. Embedded stand-in: TinyVLA on low-dim observations.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

LIFTED_M = 0.02


def outcome_of(success: bool, rise) -> str:
    """The first class an episode matches (module docstring), from the environment's success and
    the tracked object's height above its start at every step."""
    if success:
        return "success"
    if max(rise) < LIFTED_M:
        return "never_lifted"
    return "dropped" if rise[-1] < LIFTED_M else "held_at_end"


def trace_episode(env, expert, policy, init_state_index: int, obj: str) -> dict:
    """One greedy policy episode with the expert shadowing it: outcome class, steps, phases."""
    import numpy as np

    from agentic_vla.envs.privileged import PrivilegedState
    from agentic_vla.experts import run_expert_episode
    from agentic_vla.policy.dagger import PolicyDrivenExpert

    driver = PolicyDrivenExpert(expert, policy, beta=0.0, seed=init_state_index)
    heights: list[float] = []
    closed_at: list[np.ndarray] = []  # eef minus object position at the policy's first close command
    last: list[float] = []  # the policy's latest gripper command (+1 close, -1 open)
    act = driver.act

    def act_and_record(env_, obs):
        priv = PrivilegedState(env_)
        pos = priv.object_pos(obj)
        heights.append(float(pos[2]))
        action = act(env_, obs)
        last[:] = [float(action[-1])]
        if not closed_at and action[-1] > 0:
            closed_at.append(priv.eef_pos() - pos)
        return action

    driver.act = act_and_record  # type: ignore[method-assign]
    episode = run_expert_episode(env, driver, init_state_index=init_state_index, record=True)
    priv = PrivilegedState(env)
    end_pos = priv.object_pos(obj)
    heights.append(float(end_pos[2]))
    # the second named object is the place target of a two-object task (a compartment, a cube, a peg)
    target = next((n for n in env.object_names if n != obj), None)
    rise = np.asarray(heights) - heights[0]
    off = driver.labelled_steps
    return {"init_state_index": init_state_index, "outcome": outcome_of(episode.success, rise), "steps": episode.steps,
            "close_offset_m": [round(float(v), 4) for v in closed_at[0]] if closed_at else None,
            "end_eef_distance_m": round(float(np.linalg.norm(priv.eef_pos() - end_pos)), 4),
            "end_xy_to_target_m": round(float(np.linalg.norm(priv.object_pos(target)[:2] - end_pos[:2])), 4) if target else None,
            "last_gripper_command": round(last[0], 2) if last else None,
            "max_rise_m": round(float(rise.max()), 4), "final_rise_m": round(float(rise[-1]), 4),
            "phase_at_end": episode.phases[-1] if episode.phases else None,
            "off_plan_step": off, "phase_at_off_plan": episode.phases[off] if off is not None and off < len(episode.phases) else None}


CLASSES = ("success", "never_lifted", "dropped", "held_at_end")


def summarise(episodes: list[dict]) -> dict:
    """Per outcome class: its episodes, where the expert's phase stood, and median distances (mm)."""
    by_class = {}
    for name in CLASSES:
        members = [e for e in episodes if e["outcome"] == name]
        by_class[name] = {
            "episodes": len(members),
            "phase_at_end": dict(collections.Counter(e["phase_at_end"] for e in members).most_common()),
            "phase_at_off_plan": dict(collections.Counter(e["phase_at_off_plan"] for e in members).most_common()),
            "close_offset_xy_mm_median": _median_mm([e["close_offset_m"][:2] for e in members if e["close_offset_m"]]),
            "close_offset_z_mm_median": _median_mm([e["close_offset_m"][2:] for e in members if e["close_offset_m"]]),
            "never_closed": sum(e["close_offset_m"] is None for e in members),
            "end_eef_distance_mm_median": _median_mm([[e["end_eef_distance_m"]] for e in members]),
            "end_xy_to_target_mm_median": _median_mm([[e["end_xy_to_target_m"]] for e in members
                                                      if e["end_xy_to_target_m"] is not None]),
            "gripper_closed_at_end": sum((e["last_gripper_command"] or 0) > 0 for e in members),
            "mean_steps": round(sum(e["steps"] for e in members) / len(members), 1) if members else None,
        }
    return by_class


def markdown(results: dict) -> str:
    s = results["success"]
    lines = [f"# Where the BC base fails: {results['task']} (embedded TinyVLA, low-dim)", "",
             f"Greedy, {s['episodes']} evaluation episodes; success {s['successes']}/{s['episodes']} "
             f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] (the environment's check). Checkpoint `{results['checkpoint']}`; "
             f"tracked object: {results['object']}; lifted = {1e3 * results['lifted_threshold_m']:.0f} mm above its start.", "",
             "| outcome | episodes | gripper-object xy at first close (median mm) | hand-object at end (mm) | "
             "object xy to the target object at end (mm) | gripper closed at end | expert phase at end (top) |",
             "|---|---|---|---|---|---|---|"]
    for name, c in results["by_class"].items():
        top = next(iter(c["phase_at_end"]), "-")
        lines.append(f"| {name} | {c['episodes']} | {c['close_offset_xy_mm_median']} | {c['end_eef_distance_mm_median']} | "
                     f"{c['end_xy_to_target_mm_median']} | {c['gripper_closed_at_end']} | {top} |")
    lines += ["", "Classes: `never_lifted` the object never rose 2 cm; `dropped` it rose and ended within 2 cm of its "
              "start height; `held_at_end` it ended higher (still in the hand, or resting on something). The target "
              "object is the task's second named one (a compartment's centre, a cube, a peg). The expert rides along "
              "without acting (`PolicyDrivenExpert`, beta 0), so its phase is where it would be in that scene."]
    return "\n".join(lines) + "\n"


def _median_mm(vectors: list[list[float]]) -> float | None:
    """Median Euclidean norm in millimetres (None for no vectors)."""
    import numpy as np

    return round(1e3 * float(np.median([np.linalg.norm(v) for v in vectors])), 1) if vectors else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--task", required=True)
    parser.add_argument("--object", default=None, help="the object to track (default: the task's first)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    import torch

    from agentic_vla.envs import EnvConfig, make_env
    from agentic_vla.experts import EXPERT_VERSION, expert_for
    from agentic_vla.policy import load_policy
    from agentic_vla.stats import rate_summary
    from ops.bench.common import BenchmarkRecord
    from tasks.evaluate import evaluation_init_states

    torch.set_num_threads(1)
    record = BenchmarkRecord("bc_failures", notes="embedded stand-in: TinyVLA, low-dim; greedy; outcome classes from the "
                             "simulator's object height, success from the environment's own check")
    record.settings.update(vars(args), shadow_expert_version=EXPERT_VERSION)
    policy = load_policy(args.checkpoint)
    policy.eval()
    env = make_env(args.task, EnvConfig())
    obj = args.object or env.object_names[0]
    expert = expert_for(env.task)
    episodes = []
    start = time.perf_counter()
    with torch.no_grad():
        for index in evaluation_init_states(args.task, args.episodes):
            episodes.append(trace_episode(env, expert, policy, index, obj))
            print(json.dumps(episodes[-1]), flush=True)
    env.close()
    outcomes = collections.Counter(e["outcome"] for e in episodes)
    by_class = summarise(episodes)
    record.results.update({
        "task": args.task, "checkpoint": args.checkpoint, "object": obj, "lifted_threshold_m": LIFTED_M,
        "success": rate_summary(outcomes["success"], len(episodes)),
        "outcomes": dict(outcomes), "by_class": by_class, "episodes": episodes,
        "trace_wall_s": round(time.perf_counter() - start, 1),
        "stand_in": "TinyVLA (embedded, low-dim observations), not OpenVLA-OFT",
    })
    out = Path(args.out or f"results/bc_recipe/failures_{env.task.slug}.json")
    record.write(out, markdown=markdown(record.results))
    print(markdown(record.results))


if __name__ == "__main__":
    main()
