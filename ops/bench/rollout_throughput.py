"""Rollout throughput: the rollout engine (1 and 2 workers) on both control paths against the
old single raw environment, and where the wall time of a small ``adapt`` run goes.

    python -m ops.bench.rollout_throughput [--episodes 8] [--adapt-iterations 3]

Part 1, per task (robosuite/lift and a LIBERO task) and observation mode (low-dimensional,
camera), in one run: the old single raw environment (robosuite's own ``env.step`` on the raw
robosuite env, one process: what every rollout used to cost), then the ``RolloutEngine`` with 1
and 2 worker processes on each control path (``EnvConfig.control``: "robosuite" and "native"),
running a freshly initialised TinyVLA for ``episodes`` full-length low-dim episodes (camera:
short ones), ``--rounds`` times in one engine (the median is reported: one run of 8 episodes
lasts a few seconds, too short to resolve a ratio on a shared machine). Engine steps/s are env
steps over the wall time of ``engine.run`` and so include
resets, policy inference in the learner and the pipes; worker start-up (spawn, imports, building
the env) is measured apart, on a warm-up episode. ``RolloutEngine.stats`` splits the run into
policy inference and waiting for the workers.

Part 2: the same small ``adapt`` run (``--adapt-iterations`` iterations on ``--adapt-task``) under a
real local Prefect server (``ops.prefect_server.ensure_server``), once per control path: the
ratio of their per-iteration wall times (metrics.json ``charts/iteration_s``, the first iteration
left out: it includes the workers' start-up) and, for the native run, the share of its wall time
per stage, from the durations Prefect recorded for the flow run's task runs (rollouts split into
policy inference and env by the engine's counters), the engine's start-up from a timer, and the
rest as orchestration: flow and task bookkeeping, loading the policy and optimizer between stages.

The machine is shared: ``os.getloadavg()`` is recorded before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ops.bench.common import BenchmarkRecord

DEFAULT_OUT = Path("results/rollout_throughput/rollout_throughput.json")
TASKS = ("robosuite/lift", "libero_object/0")
MODES = ("lowdim", "camera")
CONTROLS = ("robosuite", "native")
# Prefect task names of the adapt flow -> the stage they belong to in the breakdown.
STAGES = {"rollouts": "rollouts", "explore": "rollouts", "compute-rewards": "reward",
          "update-capabilities": "reward", "intrinsic-bonus": "reward", "grpo-update": "update",
          "checkpoint": "checkpointing", "resume": "checkpointing", "evaluate-policy": "evaluation",
          "decompose": "decomposition", "retrieve": "memory", "memorize": "memory", "report": "report"}


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def fresh_policy(camera: bool, seed: int = 0):
    """An untrained TinyVLA: throughput does not depend on what the weights know."""
    import torch

    from agentic_vla.policy import TinyVLAConfig, make_policy

    torch.manual_seed(seed)
    return make_policy(TinyVLAConfig(use_images=camera))


def raw_robosuite(task: str, mode: str, steps: int, rounds: int, seed: int = 0) -> dict:
    """Steps/s of the old single raw environment: robosuite's ``env.step`` on the raw robosuite env
    (no project interface, no policy), median of ``rounds`` rounds from one reset each."""
    from agentic_vla.envs import EnvConfig, make_env

    env = make_env(task, EnvConfig(obs_mode=mode, image_size=84, control="robosuite", fast_reset=False))
    actions = np.random.default_rng(seed).uniform(-0.3, 0.3, size=(steps, 7))
    rates = []
    try:
        env.reset(init_state_index=0)
        for a in actions[:10]:
            env.raw.step(a)
        for _ in range(rounds):
            env.reset(init_state_index=0)
            start = time.perf_counter()
            for a in actions:
                env.raw.step(a)
            rates.append(steps / (time.perf_counter() - start))
    finally:
        env.close()
    return {"steps_per_s": round(float(np.median(rates)), 1), "rounds": [round(r, 1) for r in rates]}


def engine_throughput(tasks, mode: str, workers: int, episodes: int, max_steps: int | None, image_size: int = 84,
                      control: str = "native", rounds: int = 1) -> dict:
    """Steps/s of ``RolloutEngine.run`` over ``episodes`` episodes per task, the median of
    ``rounds`` runs of the same episodes, one engine for all ``tasks`` (its workers cache one env
    per task). Before each task's measurement, a warm-up run of one episode per worker builds that
    task's env; its wall time (spawning the workers included, for the first task) is ``startup_s``.
    The shares are over all rounds. ``max_steps`` None: each task's own limit."""
    from agentic_vla.envs import EnvConfig
    from agentic_vla.rollout import EpisodeRequest, RolloutEngine

    config = EnvConfig(obs_mode=mode, image_size=image_size, max_steps=max_steps, control=control)
    rounds = max(1, rounds)
    policy = fresh_policy(mode == "camera")
    out = {}
    start = time.perf_counter()
    with RolloutEngine(policy, config, workers=workers, temperature=1.0, seed=0) as engine:
        for task in tasks:
            engine.run([EpisodeRequest(task, init_state_index=i) for i in range(max(1, workers))])
            startup_s = time.perf_counter() - start
            engine.stats.reset()
            rates, run_s = [], 0.0
            for _ in range(rounds):
                before = engine.stats.to_dict()["run_s"]
                episodes_run = engine.run([EpisodeRequest(task, init_state_index=i) for i in range(episodes)])
                steps = sum(e.length for e in episodes_run)
                run_s = engine.stats.to_dict()["run_s"] - before
                rates.append(steps / run_s)
            stats = engine.stats.to_dict()
            out[task] = {"control": control, "workers": workers, "episodes": episodes, "env_steps": steps,
                         "steps_per_s": round(float(np.median(rates)), 1), "rounds": [round(r, 1) for r in rates],
                         "run_s": round(run_s, 2), "policy_share": round(stats["policy_s"] / stats["run_s"], 3),
                         "env_wait_share": round(stats["env_s"] / stats["run_s"], 3),
                         "decisions": stats["decisions"] // rounds, "startup_s": round(startup_s, 2)}
            start = time.perf_counter()
    return out


def measure_mode(tasks, mode: str, raw_steps: int, rounds: int, episodes: int, max_steps: int | None,
                 worker_counts=(1, 2), controls=CONTROLS) -> dict:
    """Per task: the old raw env, then the engine on each control path with each of
    ``worker_counts`` (0: in-process)."""
    out = {task: {"raw_robosuite": raw_robosuite(task, mode, raw_steps, rounds)} for task in tasks}
    for control in controls:
        for w in worker_counts:
            for task, result in engine_throughput(tasks, mode, w, episodes, max_steps, control=control,
                                                  rounds=rounds).items():
                out[task].setdefault(control, {})[f"workers_{w}"] = result
    for task, r in out.items():
        raw = r["raw_robosuite"]["steps_per_s"]
        for control in controls:
            runs = r[control]
            best = max(v["steps_per_s"] for v in runs.values())
            runs["vs_raw_robosuite"] = round(best / raw, 3)  # the most workers measured, against one raw env
            if "workers_1" in runs and "workers_2" in runs:
                runs["speedup_2_vs_1_workers"] = round(runs["workers_2"]["steps_per_s"] /
                                                       runs["workers_1"]["steps_per_s"], 3)
    return out


@contextmanager
def capture_engines():
    """Keep every engine ``flows.adapt.make_engine`` builds, and how long building it took (a
    benchmark harness: the flow runs unchanged, its factory is wrapped)."""
    import flows.adapt as adapt_module

    original = adapt_module.make_engine
    built: list[tuple[object, float]] = []

    def make_engine(policy, config):
        start = time.perf_counter()
        engine = original(policy, config)
        built.append((engine, time.perf_counter() - start))
        return engine

    adapt_module.make_engine = make_engine
    try:
        yield built
    finally:
        adapt_module.make_engine = original


def small_adapt_config(base: str, run_dir: Path, iterations: int, task: str = "robosuite/lift",
                       max_steps: int = 40, workers: int = 2, seed: int = 0, batch_size: int = 8,
                       group_size: int = 4, eval_episodes: int = 2, control: str = "native"):
    """The small adapt run both benchmarks (this one and orchestration_overhead) time."""
    from flows.adapt_config import AdaptRunConfig
    from agentic_vla.rl.rewards import RewardConfig
    from agentic_vla.rl.update import GRPOConfig

    return AdaptRunConfig(task=task, base_checkpoint=base, run_dir=str(run_dir), memory=str(run_dir / "memory"),
                          iterations=iterations, grpo=GRPOConfig(group_size=group_size, batch_size=batch_size,
                                                                 epochs=1),
                          reward=RewardConfig(kind="ars"), eval_episodes=eval_episodes, eval_before=False,
                          insert_threshold=0.0, workers=workers, max_steps=max_steps, seed=seed, control=control)


def save_fresh_policy(directory: Path) -> str:
    fresh_policy(False).save(directory)
    return str(directory)


def task_names() -> dict[str, str]:
    """Prefect task key -> task name, for every task the adapt flow can call (a task run records
    its key and its run name, "rewards (ars)", not the task's name)."""
    import sys

    import flows.adapt  # noqa: F401  (imports the tasks.* modules it calls)
    from prefect import Task

    names = {}
    for name, module in list(sys.modules.items()):
        if name == "flows.adapt" or name.startswith("tasks."):
            for obj in vars(module).values():
                if isinstance(obj, Task):
                    names[obj.task_key] = obj.name
    return names


def task_run_durations(flow_run_id) -> list[dict]:
    """Name, run name and seconds of every task run of a flow run, from the Prefect API."""
    import asyncio

    from prefect import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    async def read():
        async with get_client() as client:
            return await client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])))

    names = task_names()
    return [{"name": names.get(r.task_key, r.task_key), "run_name": r.name,
             "seconds": round(r.total_run_time.total_seconds(), 4), "state": r.state_name}
            for r in asyncio.run(read())]


@contextmanager
def prefect_server(api_url: str | None = None):
    """Point this process's Prefect at ``api_url``, or at the local server ``ensure_server``
    starts or finds. Prefect reads PREFECT_API_URL once, at import, so an environment variable
    set later would be ignored (and a throw-away ephemeral server used): set it in Prefect's
    settings instead. Yields the API URL."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from ops.prefect_server import ensure_server

    api_url = api_url or ensure_server()
    with temporary_settings(updates={PREFECT_API_URL: api_url}):
        yield api_url


def adapt_breakdown(base: str, run_dir: Path, iterations: int, workers: int = 2, max_steps: int = 40,
                    prefect_api_url: str | None = None, task: str = "robosuite/lift", control: str = "native",
                    **sizes) -> dict:
    """Where the wall time of one small ``adapt`` run under a real Prefect server goes (``sizes``:
    batch_size, group_size, eval_episodes of ``small_adapt_config``)."""
    from flows.adapt import adapt_flow

    config = small_adapt_config(base, run_dir, iterations, task=task, workers=workers, max_steps=max_steps,
                                control=control, **sizes)
    with prefect_server(prefect_api_url) as api, capture_engines() as built:
        start = time.perf_counter()
        state = adapt_flow(config, return_state=True)
        wall = time.perf_counter() - start
        result = state.result()
        runs = task_run_durations(state.state_details.flow_run_id)
    stages: dict[str, float] = {}
    for run in runs:
        stage = STAGES.get(run["name"], "other tasks")
        stages[stage] = stages.get(stage, 0.0) + run["seconds"]
    engine, startup = built[0]
    stats = engine.stats.to_dict()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    training_steps = sum(m["charts/env_steps"] for m in metrics)
    rollout_s = stages.get("rollouts", 0.0)
    # The evaluations run on the loop's engine too, so its counters hold their steps as well: the
    # rollouts' share of them is taken in proportion to env steps. What the counters leave of the
    # rollout tasks' time is the engine's own bookkeeping plus the task's.
    share = training_steps / stats["env_steps"] if stats["env_steps"] else 1.0
    policy_s, env_s = share * stats["policy_s"], share * stats["env_s"]
    split = {"rollouts: policy inference": policy_s, "rollouts: env (waiting for workers)": env_s,
             "rollouts: engine bookkeeping": max(0.0, rollout_s - policy_s - env_s)}
    # Process workers import torch and build their env on their first command, so that start-up
    # lands in the first rollout task: the later iterations show the steady state.
    per_iteration = [r["seconds"] for r in sorted((r for r in runs if STAGES.get(r["name"]) == "rollouts"),
                                                  key=lambda r: r["run_name"])]
    seconds = {**split, **{k: v for k, v in stages.items() if k != "rollouts"},
               "engine construction (spawning workers)": startup}
    seconds["orchestration (remainder)"] = wall - sum(seconds.values())
    iteration_s = [m["charts/iteration_s"] for m in metrics]
    return {"prefect_api": api, "task": config.task, "control": control, "iteration_s": iteration_s, "iterations": iterations, "batch_size": config.grpo.batch_size,
            "group_size": config.grpo.group_size, "max_steps": max_steps, "workers": workers,
            "eval_episodes": config.eval_episodes, "wall_s": round(wall, 2), "env_steps": training_steps,
            "lge": result.get("lge"),
            "engine_env_steps_with_evaluation": stats["env_steps"],
            "seconds": {k: round(v, 3) for k, v in seconds.items()},
            "share": {k: round(v / wall, 4) for k, v in seconds.items()},
            "rollout_task_s_per_iteration": per_iteration, "task_runs": runs,
            "success_after": result["success_after"]}


def steady_iteration_s(adapt: dict) -> float:
    """Median wall time of an iteration after the first (which includes the workers' start-up)."""
    times = adapt["iteration_s"][1:] or adapt["iteration_s"]
    return float(np.median(times))


def markdown(results: dict) -> str:
    lines = ["**Rollout engine on both control paths against the old single raw environment** (env steps/s; "
             "engine figures include resets and policy inference)", "",
             "| task | obs | raw robosuite env | path | engine, 1 worker | engine, 2 workers | 2 vs 1 | "
             "engine / raw env | policy share (1 w) |", "|---|---|---|---|---|---|---|---|---|"]

    def cell(r: dict, key: str, field: str) -> str:
        return str(r[key][field]) if key in r else "-"

    for key, r in results["engine"].items():
        mode, task = key.split(":", 1)
        for control in CONTROLS:
            if control not in r:
                continue
            c = r[control]
            speedup = f"{c['speedup_2_vs_1_workers']}x" if "speedup_2_vs_1_workers" in c else "-"
            share = next((f"{100 * c[k]['policy_share']:.1f}%" for k in ("workers_1", "workers_0") if k in c), "-")
            lines.append(f"| {task} | {mode} | {r['raw_robosuite']['steps_per_s']} | {control} | "
                         f"{cell(c, 'workers_1', 'steps_per_s')} | {cell(c, 'workers_2', 'steps_per_s')} | {speedup} | "
                         f"{c['vs_raw_robosuite']}x | {share} |")
    first = next(iter(results["engine"].values()))
    sample = next(v for k, v in first.items() if k in CONTROLS)
    run = next(v for k, v in sample.items() if k.startswith("workers_"))
    rounds = len(run.get("rounds", [None]))
    lines += ["", f"Engine runs: {run['episodes']} episodes per measurement, low-dim ones at the task's own length "
                  "(an untrained policy runs them to the limit), camera ones shortened; a reset per episode is "
                  f"included; the median of {rounds} round(s) of the same episodes in one engine. Raw env: "
                  "robosuite's own step on the raw robosuite env in one process, medians of rounds. Engine / raw "
                  "env uses the most workers measured. One run on a shared 2-core machine."]
    if "adapt_robosuite" in results and "adapt" in results:
        ref, nat = results["adapt_robosuite"], results["adapt"]
        lines += ["", f"**An adapt iteration on both paths** ({nat['task']}, {nat['batch_size']} rollouts of <= "
                      f"{nat['max_steps']} steps, {nat['workers']} workers, ARS rewards with the state critic, LGE "
                      f"{nat.get('lge') or 'as configured'}): {steady_iteration_s(ref):.2f} s (robosuite) -> {steady_iteration_s(nat):.2f} s (native) "
                      f"per iteration, **{results['adapt_iteration_speedup']}x**; median over iterations 2..."
                      f"{nat['iterations']} (metrics.json `charts/iteration_s`; the first includes worker start-up)."]
    adapt = results.get("adapt")
    if adapt:
        lines += ["", f"**Where an adapt run's wall time goes** ({adapt['task']}, native path, {adapt['iterations']} "
                      f"iterations x {adapt['batch_size']} rollouts of <= {adapt['max_steps']} steps, "
                      f"{adapt['workers']} workers, {adapt['eval_episodes']} evaluation episodes; {adapt['wall_s']} s "
                      "under a local Prefect server)", "", "| stage | s | share |", "|---|---|---|"]
        for name, seconds in sorted(adapt["seconds"].items(), key=lambda kv: -kv[1]):
            lines.append(f"| {name} | {seconds:.2f} | {100 * adapt['share'][name]:.1f}% |")
        lines += ["", "Rollout task per iteration (s): " + ", ".join(f"{s:.1f}" for s in adapt["rollout_task_s_per_iteration"])
                  + " (the first includes the workers' imports and env builds). Stage times are Prefect's task-run "
                  "durations; orchestration is the flow's wall time minus all of them."]
    lines += ["", f"Load average before/after: {results['loadavg_before']} / {results['loadavg_after']} "
                  "(2 cores shared with other processes)."]
    return "\n".join(lines) + "\n"


def run(out: Path = DEFAULT_OUT, tasks=TASKS, modes=MODES, raw_steps: int = 200, rounds: int = 3, episodes: int = 8,
        max_steps: int | None = None, adapt_iterations: int = 3, adapt_max_steps: int = 100,
        camera_scale: float = 0.25, camera_max_steps: int = 40, prefect_api_url: str | None = None,
        worker_counts=(1, 2), adapt_workers: int = 2, adapt_sizes: dict | None = None,
        adapt_task: str = "libero_object/0", controls=CONTROLS) -> dict:
    """Measure everything and write ``out`` (+ ``.md``); returns the written record. Camera
    measurements run ``camera_scale`` times the raw steps and episodes (at least 2 episodes: one
    per worker) of at most ``camera_max_steps`` steps, since a rendered frame costs ~20x a step."""
    import torch

    torch.set_num_threads(1)
    record = BenchmarkRecord("rollout_throughput", notes="2-core machine shared with other processes; "
                                                         "TinyVLA freshly initialised (embedded, not OpenVLA-OFT)")
    record.settings = {"tasks": list(tasks), "modes": list(modes), "controls": list(controls),
                       "raw_steps_per_round": raw_steps, "raw_rounds": rounds, "engine_episodes": episodes,
                       "engine_max_steps": max_steps or "the task's own", "camera_max_steps": camera_max_steps,
                       "adapt_task": adapt_task, "adapt_iterations": adapt_iterations,
                       "adapt_max_steps": adapt_max_steps, "camera_size": 84, "camera_scale": camera_scale,
                       "worker_counts": list(worker_counts), "adapt_workers": adapt_workers}
    results: dict = {"loadavg_before": loadavg(), "engine": {}}
    for mode in modes:
        scale = camera_scale if mode == "camera" else 1.0
        measured = measure_mode(list(tasks), mode, max(1, int(raw_steps * scale)), rounds,
                                max(min(2, episodes), int(episodes * scale)),
                                camera_max_steps if mode == "camera" else max_steps, tuple(worker_counts),
                                tuple(controls))
        for task, result in measured.items():
            results["engine"][f"{mode}:{task}"] = result
            print(f"{mode}:{task}", result, flush=True)
    if adapt_iterations > 0:
        with tempfile.TemporaryDirectory(prefix="rollout-throughput-") as tmp:
            base = save_fresh_policy(Path(tmp) / "base")
            for control in controls:
                key = "adapt" if control == "native" else f"adapt_{control}"
                results[key] = adapt_breakdown(base, Path(tmp) / f"adapt-{control}", adapt_iterations,
                                               workers=adapt_workers, max_steps=adapt_max_steps,
                                               prefect_api_url=prefect_api_url, task=adapt_task, control=control,
                                               **(adapt_sizes or {}))
                print(key, results[key]["iteration_s"], flush=True)
        if "adapt" in results and "adapt_robosuite" in results:
            results["adapt_iteration_speedup"] = round(steady_iteration_s(results["adapt_robosuite"]) /
                                                       steady_iteration_s(results["adapt"]), 2)
    results["loadavg_after"] = loadavg()
    record.results = results
    return record.write(out, markdown=markdown(results))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    parser.add_argument("--controls", nargs="+", default=list(CONTROLS), choices=CONTROLS)
    parser.add_argument("--raw-steps", type=int, default=200, help="steps per round of the raw env")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=8, help="episodes per engine measurement")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="low-dim episode length of the engine measurements (default: the task's own)")
    parser.add_argument("--camera-scale", type=float, default=0.25, help="camera runs take this share of the steps")
    parser.add_argument("--camera-max-steps", type=int, default=40)
    parser.add_argument("--adapt-task", default="libero_object/0")
    parser.add_argument("--adapt-iterations", type=int, default=3, help="0 skips the adapt runs")
    parser.add_argument("--adapt-max-steps", type=int, default=100)
    args = parser.parse_args()
    run(args.out, args.tasks, args.modes, args.raw_steps, args.rounds, args.episodes, args.max_steps,
        args.adapt_iterations, args.adapt_max_steps, args.camera_scale, args.camera_max_steps,
        adapt_task=args.adapt_task, controls=args.controls)


if __name__ == "__main__":
    main()
