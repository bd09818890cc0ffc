"""Stage: supervised pre-training (behaviour cloning) of the base policy on expert demos.

This is the "SFT base" the paper adapts from; ``demos_per_task=1`` is its one-shot setting.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.data import read_demos
from agentic_vla.policy import make_policy
from agentic_vla.policy.dagger import DAggerConfig, fresh_start_states
from agentic_vla.policy.training import TrainConfig, train_supervised
from tasks.artifacts import publish_media, publish_table


def load_training_demos(demo_files: dict[str, str], demos_per_task: int,
                        branch_files: dict[str, str] | None = None) -> list:
    """The first ``demos_per_task`` demos of each task's file, plus, from ``branch_files`` (perturbed
    collection, ``agentic_vla.experts.perturb``), the counterfactual branch segments cut from those
    demos: the samples that teach the policy to follow a suggestion (docs/lge.md)."""
    demos = []
    for task_name, path in demo_files.items():
        loaded = read_demos(path, limit=demos_per_task)
        if len(loaded) < demos_per_task:
            raise ValueError(f"{path} holds {len(loaded)} demos of {task_name}; {demos_per_task} were asked for")
        demos.extend(loaded)
        if branch_files and branch_files.get(task_name):
            used = {d.attrs.get("init_state_index") for d in loaded}
            demos.extend(s for s in read_demos(branch_files[task_name]) if s.attrs.get("branch_of") in used)
    return demos


_DAGGER_CACHE: dict = {}


def _dagger_episode(task_name: str, checkpoint: str, init_state_index: int, beta: float, seed: int,
                    max_steps: int | None, stop_off_plan: bool = True):
    """Runs in a worker process: one labelled episode; env and policy are cached per worker."""
    from agentic_vla.envs import EnvConfig, make_env
    from agentic_vla.experts import expert_for
    from agentic_vla.policy import load_policy
    from agentic_vla.policy.dagger import labelled_episode

    torch.set_num_threads(1)
    key = (task_name, max_steps)
    if key not in _DAGGER_CACHE:
        _DAGGER_CACHE[key] = make_env(task_name, EnvConfig(max_steps=max_steps))
    if _DAGGER_CACHE.get("checkpoint") != checkpoint:
        _DAGGER_CACHE["checkpoint"], _DAGGER_CACHE["policy"] = checkpoint, load_policy(checkpoint)
    return labelled_episode(_DAGGER_CACHE[key], expert_for(task_name), _DAGGER_CACHE["policy"],
                            init_state_index, beta, seed, stop_off_plan)


def dagger_jobs(demos: list, config: DAggerConfig, round_index: int) -> list[tuple[str, int]]:
    """(task, initial state) of each labelled episode of round ``round_index``: every expert demo's
    start state ``episodes_per_state`` times, or as many fresh placements per task."""
    jobs = [(d.task_name, int(d.attrs["init_state_index"])) for d in demos
            if d.attrs.get("source") == "scripted_expert"] * config.episodes_per_state
    if config.start_states == "demos":
        return jobs
    per_task = Counter(task_name for task_name, _ in jobs)
    return [(t, s) for t, n in per_task.items() for s in fresh_start_states(round_index, n)]


def dagger_round(checkpoint: str, demos: list, config: DAggerConfig, round_index: int, seed: int,
                 workers: int = 2) -> tuple[list, dict]:
    """Labelled policy episodes from every demo's initial state (or, with ``start_states="fresh"``,
    from as many new placements per task): (demos, per-task success of the executed episodes)."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    jobs = dagger_jobs(demos, config, round_index)
    beta = config.beta_at(round_index)
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_dagger_episode, task_name, checkpoint, state, beta,
                               seed * 1_000_003 + round_index * 10_007 + j, config.max_steps, config.stop_off_plan)
                   for j, (task_name, state) in enumerate(jobs)]
        results = [f.result() for f in futures]
    success: dict[str, list[bool]] = {}
    for (task_name, _), (_, ok) in zip(jobs, results):
        success.setdefault(task_name, []).append(ok)
    # None: the expert went off its plan on the first step, so the episode has no usable label
    return [demo for demo, _ in results if demo is not None], {t: float(np.mean(v)) for t, v in success.items()}


def plot_training_curve(history: list[dict], path: Path, title: str) -> Path:
    from agentic_vla.plots import saved_figure

    steps = [h["step"] for h in history]
    with saved_figure(path, figsize=(6, 3.2)) as (fig, ax):
        ax.plot(steps, [h["loss"] for h in history], label="loss", color="tab:blue")
        ax.set_xlabel("step")
        ax.set_ylabel("token cross-entropy", color="tab:blue")
        ax2 = ax.twinx()
        ax2.plot(steps, [h["token_accuracy"] for h in history], label="token accuracy", color="tab:orange")
        ax2.set_ylabel("token accuracy", color="tab:orange")
        ax2.set_ylim(0, 1)
        ax.set_title(title)
    return path


def train_base_policy(demo_files: dict[str, str], demos_per_task: int, policy_config: dict,
                      train_config: TrainConfig, checkpoint_dir: str | Path, progress: bool = True,
                      branch_files: dict[str, str] | None = None,
                      dagger: DAggerConfig | dict | None = None, workers: int = 2) -> dict:
    """Train one policy and save it (safetensors + config.json) with its training history.

    With ``dagger``, the demos' behaviour cloning is followed by ``dagger.rounds`` rounds of
    expert-labelled episodes of the policy itself, each followed by training on the aggregate
    (``agentic_vla.policy.dagger``)."""
    torch.set_num_threads(1)
    torch.manual_seed(train_config.seed)
    if isinstance(dagger, dict):
        dagger = DAggerConfig(**dagger)
    checkpoint_dir = Path(checkpoint_dir)
    demos = load_training_demos(demo_files, demos_per_task, branch_files)
    policy = make_policy(policy_config)
    start = time.perf_counter()
    history = train_supervised(policy, demos, train_config, progress=progress)
    rounds = []
    if dagger is not None:
        data = list(demos)
        for r in range(dagger.rounds):
            round_dir = checkpoint_dir / "dagger" / f"round{r}"
            policy.save(round_dir)
            labelled, success = dagger_round(str(round_dir), demos, dagger, r, train_config.seed, workers)
            data += labelled
            more = train_supervised(policy, data, replace(train_config, steps=dagger.steps_per_round,
                                                          warmup_steps=min(train_config.warmup_steps,
                                                                           dagger.steps_per_round // 10),
                                                          seed=train_config.seed + 1 + r), progress=progress)
            offset = history[-1]["step"]
            history += [{**h, "step": h["step"] + offset} for h in more]
            rounds.append({"round": r, "beta": dagger.beta_at(r), "episodes": len(labelled),
                           "labelled_steps": int(sum(len(d) for d in labelled)),
                           "executed_steps": int(sum(d.attrs["executed_steps"] for d in labelled)),
                           "executed_success": success})
    wall = time.perf_counter() - start
    policy.save(checkpoint_dir)
    summary = {
        "checkpoint": str(checkpoint_dir),
        "tasks": sorted(demo_files),
        "demos_per_task": demos_per_task,
        "n_demos": len(demos),
        "n_samples": int(sum(len(d) for d in demos)),
        "train_config": asdict(train_config),
        "dagger": dagger.to_dict() if dagger is not None else None,
        "dagger_rounds": rounds,
        "wall_time_s": wall,
        "final_loss": history[-1]["loss"],
        "final_token_accuracy": history[-1]["token_accuracy"],
        "history": history,
    }
    (checkpoint_dir / "training.json").write_text(json.dumps(summary, indent=2))
    plot_training_curve(history, checkpoint_dir / "training_curve.png",
                        f"SFT, {len(demo_files)} task(s) x {demos_per_task} demo(s), seed {train_config.seed}")
    return summary


@task(name="train-base-policy", cache_policy=NO_CACHE, task_run_name="sft seed {train_config.seed}")
def train_base_policy_task(demo_files: dict[str, str], demos_per_task: int, policy_config: dict,
                           train_config: TrainConfig, checkpoint_dir: str,
                           branch_files: dict[str, str] | None = None, dagger: dict | None = None,
                           workers: int = 2) -> dict:
    summary = train_base_policy(demo_files, demos_per_task, policy_config, train_config, checkpoint_dir,
                                branch_files=branch_files, dagger=dagger, workers=workers)
    seed = train_config.seed
    publish_media(Path(checkpoint_dir) / "training_curve.png", f"sft-curve-seed-{seed}", f"SFT training curve (seed {seed})")
    publish_table([{k: h[k] for k in ("step", "loss", "token_accuracy")} for h in summary["history"]][-20:],
                  f"sft-history-seed-{seed}", "last logged SFT steps")
    return {k: v for k, v in summary.items() if k != "history"}
