"""Success rate of the scripted experts on every task that has one.

    python -m ops.bench.expert_success [--episodes 10] [--suites robosuite,libero_object] [--tasks T1,T2]

Each task runs its expert from initial states 0..N-1 (LIBERO's fixed states; seeds for robosuite),
one episode at a time in one process, and success is the environment's own check. Tasks whose
``expert_for`` returns None are listed as having no expert. Writes
``results/experts/expert_success.json`` and a Markdown table next to it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from agentic_vla.envs import make_env
from agentic_vla.experts import expert_for, run_expert_episode
from ops.bench.common import BenchmarkRecord, select_expert_tasks

SUITES = ("robosuite", "libero_spatial", "libero_object", "libero_goal", "libero_10")


def measure(task, episodes: int) -> dict:
    env = make_env(task)
    start = time.perf_counter()
    outcomes = []
    try:
        for index in range(episodes):
            episode = run_expert_episode(env, expert_for(task), init_state_index=index, record=False)
            outcomes.append((episode.success, episode.steps))
    finally:
        env.close()
    successes = [s for ok, s in outcomes if ok]
    return {
        "success_rate": round(len(successes) / episodes, 3),
        "successes": len(successes),
        "episodes": episodes,
        "mean_steps": round(float(np.mean([s for _, s in outcomes])), 1),
        "mean_steps_successful": round(float(np.mean(successes)), 1) if successes else None,
        "max_steps": task.max_steps,
        "failed_init_states": [i for i, (ok, _) in enumerate(outcomes) if not ok],
        "wall_time_s": round(time.perf_counter() - start, 1),
    }


def markdown(results: dict, without: list[str], episodes: int) -> str:
    lines = [f"# Scripted expert success ({episodes} initial states per task)", "",
             "| task | success | mean steps (successful) | max steps | failed init states |",
             "|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['successes']}/{r['episodes']} | {r['mean_steps_successful']} | "
                     f"{r['max_steps']} | {', '.join(map(str, r['failed_init_states'])) or '-'} |")
    total = sum(r["successes"] for r in results.values())
    count = sum(r["episodes"] for r in results.values())
    lines += ["", f"Overall: {total}/{count} episodes over {len(results)} tasks.", ""]
    lines.append("Tasks without an expert: " + (", ".join(without) if without else "none") + ".")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10, help="initial states per task (0..N-1)")
    parser.add_argument("--suites", default=",".join(SUITES), help=f"comma-separated, from {', '.join(SUITES)}")
    parser.add_argument("--tasks", default="", help="comma-separated task names (overrides --suites)")
    parser.add_argument("--out", default="results/experts/expert_success.json")
    args = parser.parse_args()

    specs, with_expert, without = select_expert_tasks(args.suites, args.tasks)

    from agentic_vla.experts import EXPERT_VERSION

    record = BenchmarkRecord("expert_success", notes="one process, one episode at a time; lowdim observations")
    record.settings = {"episodes_per_task": args.episodes, "init_states": f"0..{args.episodes - 1}",
                       "tasks": [s.name for s in specs], "max_steps": "the task's own (registry)",
                       "expert_version": EXPERT_VERSION}
    for spec in with_expert:
        record.results[spec.name] = measure(spec, args.episodes)
        r = record.results[spec.name]
        print(f"{spec.name}: {r['successes']}/{r['episodes']} mean steps {r['mean_steps']} "
              f"({r['wall_time_s']} s)", flush=True)
    record.settings["tasks_without_expert"] = without
    record.write(args.out, markdown=markdown(record.results, without, args.episodes))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
