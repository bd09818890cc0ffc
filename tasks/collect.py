"""Stage: collect scripted-expert demonstrations into robomimic-layout HDF5 files.

Only successful episodes become demos; the expert's success rate over every attempted initial
state is reported alongside. Episodes run in worker processes (one per core), each of which builds
its environment itself.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

from prefect import task
from prefect.cache_policies import NO_CACHE
from agentic_vla.progress import bar as progress_bar

from agentic_vla.envs import EnvConfig, get_task
from agentic_vla.errors import AgenticVLAError


@dataclass
class CollectReport:
    task_name: str
    path: str
    requested: int
    kept: int  # successful demos written
    attempted: int  # expert episodes run
    expert_success_rate: float
    failed_init_states: list[int]
    wall_time_s: float
    # Perturbed collection with counterfactual branches: the file of branch segments (not demos).
    branches_path: str | None = None
    branches: int = 0
    expert_version: int | None = None  # agentic_vla.experts.EXPERT_VERSION of the expert that ran
    init_states: str | None = None  # "sampled" or "fixed" (INIT_STATES); None: written before the choice


# Where demos start. "sampled": fresh placements (LIBERO's own sampler, robosuite's seeds) from
# SAMPLED_STATE_OFFSET on, which no evaluation uses, so a policy is never evaluated on a scene it
# was cloned from. "fixed": LIBERO's 50 fixed states (robosuite seeds 0, 1, ...), the states that
# evaluation also uses.
INIT_STATES = ("sampled", "fixed")
ATTEMPTS_PER_DEMO = 3  # placements tried per requested demo, so that a weak expert still yields its demos


def demo_path(data_dir: str | os.PathLike, task_name: str, obs_mode: str, init_states: str = "sampled") -> Path:
    suffix = "" if init_states == "sampled" else f"-{init_states}"
    return Path(data_dir) / obs_mode / f"{get_task(task_name).slug}{suffix}.hdf5"


_WORKER_ENVS: dict = {}


def _expert_episode(task_name: str, env_config: EnvConfig, init_state_index: int, perturbation: dict | None = None):
    """Runs in a worker process: one expert episode; the environment is cached per worker.
    With ``perturbation`` (``PerturbationConfig`` fields) the expert is perturbed, seeded by the
    initial state so that a rerun collects the same demo."""
    import torch

    from agentic_vla.envs import make_env
    from agentic_vla.experts import expert_for, run_expert_episode

    torch.set_num_threads(1)
    key = (task_name, env_config.obs_mode, env_config.image_size)
    if key not in _WORKER_ENVS:
        _WORKER_ENVS[key] = make_env(task_name, env_config)
    if perturbation is None:
        episode = run_expert_episode(_WORKER_ENVS[key], expert_for(task_name), init_state_index, record=True)
        return init_state_index, (episode.to_demo() if episode.success else None), episode.steps, []
    import numpy as np

    from agentic_vla.experts.perturb import (
        PerturbationConfig, PerturbedExpert, counterfactual_branches, perturbed_demo, run_perturbed_episode,
    )

    config = PerturbationConfig.from_dict(perturbation)
    expert = PerturbedExpert(expert_for(task_name), config, seed=init_state_index)
    episode, detours = run_perturbed_episode(_WORKER_ENVS[key], expert, init_state_index, record=True)
    if not episode.success:
        return init_state_index, None, episode.steps, []
    branches = counterfactual_branches(_WORKER_ENVS[key], episode, config, np.random.default_rng(init_state_index))
    return init_state_index, perturbed_demo(episode, detours, config), episode.steps, branches


def candidate_init_states(task_name: str, n: int, offset: int = 0, init_states: str = "sampled") -> list[int]:
    """Initial states to try, in order: ``ATTEMPTS_PER_DEMO`` x the request from
    ``SAMPLED_STATE_OFFSET + offset``; with ``init_states="fixed"``, LIBERO's 50 fixed states from
    ``offset`` (robosuite seeds from ``offset``, ``ATTEMPTS_PER_DEMO`` x the request)."""
    from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET

    if init_states not in INIT_STATES:
        raise AgenticVLAError(f"init_states must be one of {', '.join(INIT_STATES)}, got {init_states!r}")
    if init_states == "sampled":
        return list(range(SAMPLED_STATE_OFFSET + offset, SAMPLED_STATE_OFFSET + offset + ATTEMPTS_PER_DEMO * n))
    spec = get_task(task_name)
    limit = spec.n_init_states if spec.n_init_states is not None else offset + ATTEMPTS_PER_DEMO * n
    return list(range(offset, limit))


class _InProcess:
    """The executor for one worker: runs each episode at ``submit`` in this process. Spawning a pool
    would cost a fresh interpreter and its robosuite/LIBERO imports (10-20 s) for nothing."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    @staticmethod
    def submit(fn, *args) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args))
        except Exception as error:  # surfaces at future.result(), as from a pool
            future.set_exception(error)
        return future


def collect_demos(task_name: str, n_demos: int, data_dir: str | os.PathLike = "data/demos",
                  obs_mode: str = "lowdim", image_size: int = 84, workers: int | None = None,
                  init_state_offset: int = 0, progress: bool = True, overwrite: bool = False,
                  perturbation: dict | None = None, init_states: str = "sampled") -> CollectReport:
    """Collect ``n_demos`` successful expert demos of one task (reuses a file that already has them).

    ``perturbation`` (``agentic_vla.experts.perturb.PerturbationConfig`` fields; ``{}`` for its
    defaults) collects perturbed expert episodes (detours, DART noise) for learning to follow
    suggestions, into a file of their own (``<task>-perturbed-<tag>.hdf5``); its counterfactual branch
    segments, if any, go to ``<task>-perturbed-<tag>-branches.hdf5`` (``CollectReport.branches_path``).
    ``init_states`` (``INIT_STATES``) says where episodes start; the file records it, and a cached
    file from other starts is collected again."""
    from agentic_vla.data import read_demos, write_demos
    from agentic_vla.experts import EXPERT_VERSION, has_expert

    spec = get_task(task_name)
    if n_demos < 1:
        raise AgenticVLAError(f"n_demos must be at least 1, got {n_demos}")
    if not has_expert(spec):
        raise AgenticVLAError(f"{spec.name} has no scripted expert, so no demos can be collected for it "
                              "(docs/environments.md lists the tasks that have one)")
    candidates = candidate_init_states(spec.name, n_demos, init_state_offset, init_states)
    path = demo_path(data_dir, spec.name, obs_mode, init_states)
    if perturbation is not None:
        from agentic_vla.experts.perturb import PerturbationConfig

        perturbation = PerturbationConfig.from_dict(perturbation).to_dict()  # validated, in the parent
        path = path.with_name(f"{path.stem}-perturbed-{PerturbationConfig.from_dict(perturbation).tag}.hdf5")
    report_path = path.with_suffix(".json")
    if path.exists() and report_path.exists() and not overwrite:
        cached = CollectReport(**json.loads(report_path.read_text()))
        if cached.expert_version == EXPERT_VERSION and cached.init_states == init_states and cached.kept >= n_demos \
                and len(read_demos(path, limit=n_demos)) >= n_demos:
            return cached

    env_config = EnvConfig(obs_mode=obs_mode, image_size=image_size)
    workers = workers or min(os.cpu_count() or 1, n_demos)
    start = time.perf_counter()
    demos: dict[int, object] = {}
    branches: dict[int, list] = {}
    failed: list[int] = []
    attempted = 0
    bar = progress_bar(total=n_demos, desc=f"collect {spec.name}", disable=not progress, unit="demo")
    executor = (_InProcess() if workers == 1
                else ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")))
    with executor as pool:
        queue = iter(candidates)
        running = {pool.submit(_expert_episode, spec.name, env_config, i, perturbation): i
                   for i in (next(queue) for _ in range(min(workers, len(candidates))))}
        while running:
            future = next(as_completed(running))
            running.pop(future)
            index, demo, _steps, branches[index] = future.result()
            attempted += 1
            if demo is None:
                failed.append(index)
            else:
                demos[index] = demo
                bar.update(1)
            if len(demos) + len(running) < n_demos:
                nxt = next(queue, None)
                if nxt is not None:
                    running[pool.submit(_expert_episode, spec.name, env_config, nxt, perturbation)] = nxt
    bar.close()
    if not demos:
        raise AgenticVLAError(f"the expert for {spec.name} failed on all {attempted} initial states tried")
    kept = [demos[i] for i in sorted(demos)][:n_demos]
    write_demos(path, kept, env_args={"env_name": spec.name, "type": spec.family,
                                      "env_kwargs": {"obs_mode": obs_mode, "image_size": image_size}})
    segments = [b for i in sorted(demos)[:n_demos] for b in branches[i]]
    branches_path = None
    if segments:  # segments are not episodes: a file of their own, so that no reader takes them for demos
        branches_path = str(write_demos(path.with_name(f"{path.stem}-branches.hdf5"), segments,
                                        env_args={"env_name": spec.name, "type": spec.family,
                                                  "env_kwargs": {"obs_mode": obs_mode, "image_size": image_size}}))
    report = CollectReport(spec.name, str(path), n_demos, len(kept), attempted,
                           len(demos) / attempted, sorted(failed), time.perf_counter() - start,
                           branches_path, len(segments), EXPERT_VERSION, init_states)
    report_path.write_text(json.dumps(asdict(report), indent=2))
    return report


@task(name="collect-demos", cache_policy=NO_CACHE, task_run_name="collect {task_name}")
def collect_demos_task(task_name: str, n_demos: int, data_dir: str, obs_mode: str = "lowdim",
                       image_size: int = 84, workers: int | None = None,
                       perturbation: dict | None = None) -> CollectReport:
    return collect_demos(task_name, n_demos, data_dir, obs_mode, image_size, workers, perturbation=perturbation)
