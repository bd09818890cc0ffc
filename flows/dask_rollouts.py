"""Rollouts as Prefect tasks, one per GRPO group, for a Dask cluster (``rollout_backend="dask"``).

On one machine the adapt flow's ``RolloutEngine`` keeps every core busy with worker processes
(``agentic_vla.rollout``). Past one machine, the same flow fans its rollouts out as tasks instead:
``submit_rollouts`` submits one ``rollout_group_task`` per group to the flow's task runner, and
under Prefect's ``DaskTaskRunner`` those run on the Dask workers, wherever they are. A task
carries no weights: it loads the policy from ``policy_dir``, the current checkpoint on the shared
weights storage (``run_dir`` on a filesystem every worker mounts), and builds an in-process
engine (``workers=0``) with the settings ``flows.adapt.make_engine`` uses (environment, rollout
temperature, progress critic, explorer), so a group runs as it would on the learner.

Each group draws from its own seed, derived from (``config.seed``, iteration, group), so the
results do not depend on which worker ran which group or in what order. GRPO's update, the
rewards, the memory and evaluation stay on the learner (the flow's own process).

``run_adapt`` / ``run_curriculum`` run the flows with the task runner the configuration asks for:
``dask_address`` names a running scheduler (``tcp://host:8786``); without one, a ``LocalCluster``
of ``LOCAL_CLUSTER_KWARGS`` is started for the run and closed after it.
"""

from __future__ import annotations

import copy
import os
import socket
import time
from dataclasses import dataclass, field

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.rollout import Episode, EpisodeRequest
from tasks.artifacts import publish_table

# One simulation per worker process and one torch thread each: physics is single-threaded, and
# threads sharing a process would contend for the GIL and torch's pool (PLATFORM.md).
LOCAL_CLUSTER_KWARGS = {"n_workers": 2, "threads_per_worker": 1, "processes": True,
                        "host": "127.0.0.1", "dashboard_address": None}


@dataclass
class GroupRollout:
    """What one ``rollout_group_task`` sends back: the group's episodes and where they ran."""

    group: int
    episodes: list[Episode]
    worker: str  # the Dask worker's name, or "local" outside a Dask worker
    host: str
    pid: int
    seconds: float
    seeds: dict = field(default_factory=dict)


def group_seed(seed: int, iteration: int, group: int) -> int:
    """The seed of one group's sampling and exploration draws: (run seed, iteration, group)."""
    return int(np.random.SeedSequence([seed, iteration, group]).generate_state(1)[0])


def split_groups(requests: list[EpisodeRequest], group_size: int) -> list[list[EpisodeRequest]]:
    """Consecutive ``group_size`` requests form a group (``flows.adapt.group_requests`` lays them out so)."""
    if group_size < 1:
        raise ValueError(f"group_size must be positive, got {group_size}")
    return [requests[i:i + group_size] for i in range(0, len(requests), group_size)]


def _where() -> tuple[str, str, int]:
    try:
        from distributed import get_worker

        name = str(get_worker().name)
    except (ImportError, ValueError):  # not inside a Dask worker: a thread of the flow's process
        name = "local"
    return name, socket.gethostname(), os.getpid()


def run_group(policy_dir: str, requests: list[EpisodeRequest], config, previous_rewards: list[float] | None,
              iteration: int, group: int) -> GroupRollout:
    """Run one group where this function is called; the body of ``rollout_group_task``."""
    import torch

    from agentic_vla.policy import load_policy
    from flows.adapt import make_engine  # here, not at the top: flows.adapt imports this module
    from tasks.explore import explore_rollouts

    torch.set_num_threads(1)
    start = time.perf_counter()
    seed = group_seed(config.seed, iteration, group)
    policy = load_policy(policy_dir)
    # make_engine itself, so the settings cannot drift from the in-process path; a shallow copy
    # because re-validating the config here would check learner-side paths on a worker machine.
    local = copy.copy(config)
    local.workers, local.seed = 0, seed
    with make_engine(policy, local) as engine:
        if engine.explorer is not None:
            episodes = explore_rollouts(engine, requests, previous_rewards, seed)
        else:
            episodes = engine.run(requests, seed=seed)
    worker, host, pid = _where()
    return GroupRollout(group, episodes, worker, host, pid, time.perf_counter() - start, {"group_seed": seed})


@task(name="rollout-group", cache_policy=NO_CACHE, task_run_name="rollout group {group} ({iteration})")
def rollout_group_task(policy_dir: str, requests: list[EpisodeRequest], config, previous_rewards: list[float] | None,
                       iteration: int, group: int) -> GroupRollout:
    return run_group(policy_dir, requests, config, previous_rewards, iteration, group)


def submit_rollout_groups(policy_dir: str, requests: list[EpisodeRequest], config,
                          previous_rewards: list[float] | None, iteration: int) -> list[GroupRollout]:
    """Submit one task per group to the current flow's task runner (or, for a ``rollout_backend="dask"``
    config in a flow not on Dask, to a Dask runner opened here); the groups in request order."""
    groups = split_groups(requests, config.grpo.group_size)
    parameters = [{"policy_dir": str(policy_dir), "requests": [_untagged(r) for r in g], "config": config,
                   "previous_rewards": previous_rewards, "iteration": iteration, "group": k}
                  for k, g in enumerate(groups)]
    if uses_dask(config) and not _flow_runs_on_dask():
        # The flow was started plainly (`adapt_flow(config)`, not `run_adapt`): connect to the
        # cluster for this iteration's groups. Cheap with a dask_address; without one this starts
        # (and stops) a local cluster every iteration, hence the warning.
        if not getattr(config, "dask_address", None):
            _logger().warning("rollout_backend='dask' without dask_address in a flow not started by "
                                     "flows.dask_rollouts.run_adapt: starting a local Dask cluster for this "
                                     "iteration only; run the flow with run_adapt(config) to keep one")
        with dask_task_runner(getattr(config, "dask_address", None)) as runner:
            futures = [runner.submit(rollout_group_task, p) for p in parameters]
            results = [f.result() for f in futures]
    else:  # the flow's own task runner: Dask under run_adapt, threads in a plain flow
        futures = [rollout_group_task.submit(**p) for p in parameters]
        results = [f.result() for f in futures]
    # The requests went to the workers as copies: hand the caller's own objects (and tags) back.
    for g, result in zip(groups, results):
        if len(result.episodes) != len(g):
            raise RuntimeError(f"rollout group {result.group} returned {len(result.episodes)} episodes "
                               f"for {len(g)} requests")
        for request, episode in zip(g, result.episodes):
            episode.request = request
    return results


def submit_rollouts(policy_dir: str, requests: list[EpisodeRequest], config, previous_rewards: list[float] | None,
                    iteration: int) -> list[Episode]:
    """The adapt flow's rollouts with ``rollout_backend="dask"``: episodes in request order.

    ``policy_dir`` is the policy to roll out, saved where every worker can read it."""
    from tasks.explore import lge_probability, suggestion_rows

    results = submit_rollout_groups(policy_dir, requests, config, previous_rewards, iteration)
    publish_table([{"group": r.group, "init_state": r.episodes[0].request.tag if r.episodes else None,
                    "worker": r.worker, "host": r.host, "pid": r.pid, "episodes": len(r.episodes),
                    "successes": sum(e.success for e in r.episodes), "seconds": round(r.seconds, 2)}
                   for r in results], f"rollout-groups-{iteration}",
                  f"iteration {iteration}: where each rollout group ran")
    episodes = [e for r in results for e in r.episodes]
    if config.explorer is not None:  # the table explore_rollouts_task shows on the in-process path
        p = lge_probability(config.explorer, requests, previous_rewards, config.reward.needs_critic)
        publish_table(suggestion_rows(episodes), f"suggestions-{iteration}",
                      f"iteration {iteration}: suggestions acted on (p = {p:.2f})")
    return episodes


def _logger():
    """The run's logger (its lines show in the UI), or this module's outside a run."""
    import logging

    from prefect.exceptions import MissingContextError
    from prefect.logging import get_run_logger

    try:
        return get_run_logger()
    except MissingContextError:
        return logging.getLogger(__name__)


def _flow_runs_on_dask() -> bool:
    from prefect.context import FlowRunContext
    from prefect_dask import DaskTaskRunner

    context = FlowRunContext.get()
    return context is not None and isinstance(context.task_runner, DaskTaskRunner)


def _untagged(request: EpisodeRequest) -> EpisodeRequest:
    """The tag is the caller's bookkeeping and need not pickle; the original comes back in place."""
    from dataclasses import replace

    return replace(request, tag=None) if request.tag is not None else request


# ---------------------------------------------------------------------- choosing the task runner
def dask_task_runner(address: str | None = None, cluster_kwargs: dict | None = None):
    """A ``DaskTaskRunner`` on the scheduler at ``address``, or on a local cluster started for the run."""
    from prefect_dask import DaskTaskRunner

    if address:
        return DaskTaskRunner(address=address)
    return DaskTaskRunner(cluster_class="distributed.LocalCluster",
                          cluster_kwargs=dict(cluster_kwargs or LOCAL_CLUSTER_KWARGS))


def uses_dask(config) -> bool:
    return getattr(config, "rollout_backend", "local") == "dask"


def adapt_flow_for(config):
    """``adapt_flow``, on a Dask task runner when the config asks for Dask rollouts."""
    from flows.adapt import adapt_flow

    if not uses_dask(config):
        return adapt_flow
    return adapt_flow.with_options(task_runner=dask_task_runner(getattr(config, "dask_address", None)))


def run_adapt(config) -> dict:
    """Run the adapt flow with the task runner ``config`` asks for."""
    return adapt_flow_for(config)(config)


def run_curriculum(config, **parameters) -> dict:
    """Run the curriculum flow; each task's adapt sub-flow picks its task runner (``adapt_flow_for``)."""
    from flows.curriculum import curriculum_flow

    return curriculum_flow(config, **parameters)
