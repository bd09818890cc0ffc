"""Environment steps per second: robosuite's Python step, the native step, and the bare physics.

    python -m ops.bench.env_throughput [--steps 200] [--rounds 5]

For every task, in one process and from the same initial state with the same actions:
* ``robosuite``: the project's env with ``EnvConfig(control="robosuite", fast_reset=False)``,
  robosuite's own step (the reference);
* ``native``: the default ``EnvConfig()``, the compiled controller (agentic_vla/envs/native);
* ``bare``: ``mj_step(m, d, nstep=25)`` per control step on the native env's model and data, with
  ``ctrl`` held at the native controller's last command of that step: the physics alone, the
  ceiling any control path can reach.
Rounds alternate the three in a rotating order and every ratio is a median of per-round ratios,
so the other core's load affects each side alike. Both step rates include the project's own
observation and success check; reset times include the 10 settling steps.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from agentic_vla.envs import EnvConfig, make_env
from ops.bench.common import BenchmarkRecord

LOWDIM_TASKS = ["robosuite/lift", "robosuite/stack", "robosuite/pick_place_can", "robosuite/nut_assembly_square",
                "robosuite/door", "libero_spatial/0", "libero_object/0", "libero_goal/0", "libero_10/0"]
CAMERA_TASKS = ["robosuite/lift", "libero_object/0"]


def _episode(env, actions: np.ndarray, record_ctrl: list | None = None) -> float:
    env.reset(init_state_index=0)
    start = time.perf_counter()
    for a in actions:
        env.step(a)
        if record_ctrl is not None:
            record_ctrl.append(np.array(env.raw.sim.data.ctrl))
    return len(actions) / (time.perf_counter() - start)


def _bare(env, ctrls: list[np.ndarray]) -> float:
    import mujoco

    env.reset(init_state_index=0)
    m, d = env.raw.sim.model._model, env.raw.sim.data._data
    nstep = int(env.raw.control_timestep / env.raw.model_timestep)
    start = time.perf_counter()
    for ctrl in ctrls:
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d, nstep=nstep)
    return len(ctrls) / (time.perf_counter() - start)


def _reset_s(env, indices=(1, 2, 3)) -> float:
    times = []
    for i in indices:
        start = time.perf_counter()
        env.reset(init_state_index=i)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def measure(task: str, obs_mode: str, steps: int, rounds: int, seed: int = 0) -> dict:
    actions = np.random.default_rng(seed).uniform(-0.3, 0.3, size=(steps, 7))
    reference = make_env(task, EnvConfig(obs_mode=obs_mode, image_size=84, control="robosuite", fast_reset=False,
                                         max_steps=10**6))
    native = make_env(task, EnvConfig(obs_mode=obs_mode, image_size=84, max_steps=10**6))
    if native.control != "native":
        raise SystemExit(f"the native step is unavailable here; {task} would measure robosuite twice")
    rates: dict[str, list[float]] = {"robosuite": [], "native": [], "bare": []}
    try:
        for env in (reference, native):  # warm-up: first steps allocate caches and render contexts
            _episode(env, actions[:20])
        ctrls: list[np.ndarray] = []
        _episode(native, actions, ctrls)
        runs = {"robosuite": lambda: _episode(reference, actions), "native": lambda: _episode(native, actions)}
        if obs_mode == "lowdim":
            runs["bare"] = lambda: _bare(native, ctrls)
        order = list(runs)
        for r in range(rounds):
            for name in order[r % len(order):] + order[:r % len(order)]:
                rates[name].append(runs[name]())
        reset = {"robosuite": _reset_s(reference), "native": _reset_s(native)}
    finally:
        reference.close()
        native.close()
    out = {f"{k}_steps_per_s": round(float(np.median(v)), 1) for k, v in rates.items() if v}
    out["native_over_robosuite"] = round(float(np.median(np.divide(rates["native"], rates["robosuite"]))), 2)
    if rates["bare"]:
        out["native_over_bare"] = round(float(np.median(np.divide(rates["native"], rates["bare"]))), 3)
    out["reset_s"] = {k: round(v, 3) for k, v in reset.items()}
    out["reset_speedup"] = round(reset["robosuite"] / reset["native"], 2)
    out["rounds"] = {k: [round(x, 1) for x in v] for k, v in rates.items() if v}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200, help="control steps per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--camera-rounds", type=int, default=3)
    parser.add_argument("--out", default="results/env_throughput/env_throughput.json")
    args = parser.parse_args()
    import torch
    torch.set_num_threads(1)

    record = BenchmarkRecord("env_throughput", notes="one process, one core; the other core may be busy")
    record.settings = {"steps_per_round": args.steps, "rounds": args.rounds, "camera_rounds": args.camera_rounds,
                       "statistic": "median of per-round rates and of per-round ratios",
                       "actions": "uniform(-0.3, 0.3), seed 0", "camera_size": 84, "controller": "OSC_POSE",
                       "control_freq_hz": 20, "substeps_per_control_step": 25,
                       "reset": "median of 3 resets (init states 1-3), settling steps included; native resets "
                                "LIBERO scenes in place (fast_reset), robosuite rebuilds them"}
    record.results["loadavg_before"] = [round(x, 2) for x in os.getloadavg()]
    rows = []
    for mode, tasks, rounds in (("lowdim", LOWDIM_TASKS, args.rounds), ("camera", CAMERA_TASKS, args.camera_rounds)):
        for task in tasks:
            r = measure(task, mode, args.steps if mode == "lowdim" else min(args.steps, 60), rounds)
            record.results[f"{mode}:{task}"] = r
            rows.append(f"| {task} | {mode} | {r['robosuite_steps_per_s']} | {r['native_steps_per_s']} | "
                        f"{r.get('bare_steps_per_s', '-')} | {r['native_over_robosuite']}x | "
                        f"{r.get('native_over_bare', '-')} | {r['reset_s']['robosuite']} -> {r['reset_s']['native']} "
                        f"({r['reset_speedup']}x) |")
            print(rows[-1], flush=True)
    record.results["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    table = ("| task | obs | robosuite steps/s | native steps/s | bare mj_step steps/s | native / robosuite | "
             "native / bare | reset s (robosuite -> native) |\n|---|---|---|---|---|---|---|---|\n"
             + "\n".join(rows) + "\n\nLoad average before/after: "
             f"{record.results['loadavg_before']} / {record.results['loadavg_after']} (2 cores, shared).\n")
    record.write(args.out, markdown=table)


if __name__ == "__main__":
    main()
