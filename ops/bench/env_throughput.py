"""Environment steps per second, raw robosuite/LIBERO stepping against the project's interface.

    python -m ops.bench.env_throughput [--steps 300]

Both are measured in the same process, same task, same actions, one after the other, so the
difference is the interface's own cost (observation building and the success check per step).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from agentic_vla.envs import EnvConfig, make_env
from ops.bench.common import BenchmarkRecord

LOWDIM_TASKS = ["robosuite/lift", "robosuite/stack", "robosuite/pick_place_can", "robosuite/nut_assembly_square",
                "robosuite/door", "libero_spatial/0", "libero_object/0", "libero_goal/0", "libero_10/0"]
CAMERA_TASKS = ["robosuite/lift", "libero_object/0"]


def measure(task: str, config: EnvConfig, steps: int, rounds: int = 3, seed: int = 0) -> dict:
    """Median steps/s over ``rounds`` alternating raw/interface rounds of ``steps`` steps each.

    Alternating (raw, interface, raw, ...) from the same reset keeps warm-up and the other core's
    load from favouring whichever is measured second.
    """
    env = make_env(task, config)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.3, 0.3, size=(steps, 7))
    raw_rates, interface_rates = [], []
    try:
        env.reset(init_state_index=0)
        for a in actions[:20]:  # warm-up: first steps allocate caches and render contexts
            env.step(a)
        for _ in range(rounds):
            env.reset(init_state_index=0)
            start = time.perf_counter()
            for a in actions:
                env.raw.step(a)
            raw_rates.append(steps / (time.perf_counter() - start))
            env.reset(init_state_index=0)
            start = time.perf_counter()
            for a in actions:
                env.step(a)
            interface_rates.append(steps / (time.perf_counter() - start))
        start = time.perf_counter()
        env.reset(init_state_index=1)
        reset_s = time.perf_counter() - start
    finally:
        env.close()
    raw, wrapped = float(np.median(raw_rates)), float(np.median(interface_rates))
    return {"raw_steps_per_s": round(raw, 1), "interface_steps_per_s": round(wrapped, 1),
            "interface_overhead_pct": round(100 * (raw / wrapped - 1), 1), "reset_s": round(reset_s, 2),
            "raw_rounds": [round(r, 1) for r in raw_rates], "interface_rounds": [round(r, 1) for r in interface_rates]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=200, help="steps per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default="results/env_throughput/env_throughput.json")
    args = parser.parse_args()
    import torch
    torch.set_num_threads(1)

    record = BenchmarkRecord("env_throughput", notes="one process, one core; the other core may be busy")
    record.settings = {"steps_per_round": args.steps, "rounds": args.rounds, "statistic": "median", "actions": "uniform(-0.3, 0.3)", "camera_size": 84,
                       "controller": "OSC_POSE", "control_freq_hz": 20}
    rows = []
    for mode, tasks in (("lowdim", LOWDIM_TASKS), ("camera", CAMERA_TASKS)):
        for task in tasks:
            result = measure(task, EnvConfig(obs_mode=mode, image_size=84), args.steps, args.rounds)
            record.results[f"{mode}:{task}"] = result
            rows.append(f"| {task} | {mode} | {result['raw_steps_per_s']} | {result['interface_steps_per_s']} | "
                        f"{result['interface_overhead_pct']} | {result['reset_s']} |")
            print(rows[-1], flush=True)
    table = ("| task | obs | raw steps/s | interface steps/s | overhead % | reset s |\n"
             "|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n")
    record.write(args.out, markdown=table)


if __name__ == "__main__":
    main()
