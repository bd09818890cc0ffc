"""Rollout groups as Prefect tasks on a real local Dask cluster (2 worker processes, 1 thread each):
episodes pickle, a group gives the same episodes wherever it runs, and the adapt flow with
rollout_backend="dask" runs its rollout tasks on the workers."""

import asyncio
import json
import os
import pickle

import numpy as np
import pytest

from agentic_vla.critics.exploration import ExplorationConfig, Suggestion
from agentic_vla.rl.update import GRPOConfig
from flows.adapt_config import AdaptRunConfig

TASK = "robosuite/lift"


@pytest.fixture(scope="module")
def cluster():
    """2 worker processes, 1 thread each, on 127.0.0.1; closed after the module."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as local, Client(local) as client:
        # The workers import torch, robosuite and the flows once, before the first test times them.
        pids = client.run(os.getpid)
        yield local.scheduler_address, set(pids.values())


def tiny_config(base: str, tmp_path, **overrides) -> AdaptRunConfig:
    settings = dict(task=TASK, base_checkpoint=base, run_dir=str(tmp_path / "run"), memory=str(tmp_path / "memory"),
                    iterations=1, grpo=GRPOConfig(group_size=2, batch_size=4, epochs=1), eval_episodes=1,
                    eval_before=False, use_memory=False, workers=0, max_steps=8,
                    # Suggestions at every query step (p_max 1, R_bar 0): the episodes then carry them.
                    explorer=ExplorationConfig(p_max=1.0, interval=4))
    return AdaptRunConfig(**{**settings, **overrides})


def requests_for(config: AdaptRunConfig):
    from flows.adapt import group_requests, iteration_seed
    from tasks.decompose import decompose_instruction
    from agentic_vla.rl.capability import CapabilityTracker

    tracker = CapabilityTracker(decompose_instruction(config.instruction))
    return group_requests(config, tracker, 0, iteration_seed(config.seed, 0))


def test_a_group_run_in_process_pickles_whole(base_checkpoint, tmp_path):
    from flows.dask_rollouts import run_group, split_groups

    config = tiny_config(base_checkpoint, tmp_path)
    group = split_groups(requests_for(config), config.grpo.group_size)[0]
    result = run_group(base_checkpoint, group, config, None, 0, 0)
    assert result.worker == "local" and result.pid == os.getpid() and len(result.episodes) == 2
    episode = result.episodes[0]
    assert episode.decisions and episode.progress is not None and episode.suggestions
    assert isinstance(episode.suggestions[0][1], Suggestion)
    copy = pickle.loads(pickle.dumps(result))
    again = copy.episodes[0]
    assert again.progress.critic == episode.progress.critic
    assert np.array_equal(again.progress.array(), episode.progress.array())
    assert [s.text for _, s in again.suggestions] == [s.text for _, s in episode.suggestions]
    assert np.array_equal(again.decisions[-1].tokens, episode.decisions[-1].tokens)


@pytest.mark.slow
def test_submit_rollouts_runs_each_group_on_a_dask_worker(prefect_harness, cluster, base_checkpoint, tmp_path):
    from prefect import flow

    from flows.dask_rollouts import dask_task_runner, run_group, split_groups, submit_rollout_groups

    address, worker_pids = cluster
    config = tiny_config(base_checkpoint, tmp_path)
    requests = requests_for(config)

    @flow(task_runner=dask_task_runner(address))
    def on_dask():
        return submit_rollout_groups(base_checkpoint, requests, config, [0.2, 0.4], 3)

    groups = on_dask()
    assert [g.group for g in groups] == [0, 1]
    assert {g.pid for g in groups} <= worker_pids and os.getpid() not in {g.pid for g in groups}
    assert all(g.worker != "local" for g in groups)
    episodes = [e for g in groups for e in g.episodes]
    # In request order, and with the caller's own request objects (tags included) back in place.
    assert all(e.request is r for e, r in zip(episodes, requests)) and len(episodes) == len(requests)
    # A group's draws come from (seed, iteration, group), not from the worker: the same group run
    # here gives the same actions.
    here = run_group(base_checkpoint, split_groups(requests, 2)[1], config, [0.2, 0.4], 3, 1)
    for there, local in zip(groups[1].episodes, here.episodes):
        assert [d.tokens.tolist() for d in there.decisions] == [d.tokens.tolist() for d in local.decisions]

    # A flow started plainly (default thread-pool runner, as `agentic-vla adapt` starts adapt) with
    # rollout_backend="dask" still sends its groups to the cluster at dask_address.
    @flow
    def plain():
        return submit_rollout_groups(base_checkpoint, requests, dask_config, None, 0)

    dask_config = tiny_config(base_checkpoint, tmp_path, rollout_backend="dask", dask_address=address)
    assert {g.pid for g in plain()} <= worker_pids


@pytest.mark.slow
def test_adapt_with_the_dask_backend_runs_its_rollout_tasks_on_the_workers(prefect_harness, cluster,
                                                                           base_checkpoint, tmp_path):
    from prefect import get_client

    from flows.dask_rollouts import run_adapt

    address, worker_pids = cluster
    config = tiny_config(base_checkpoint, tmp_path, rollout_backend="dask", dask_address=address)
    result = run_adapt(config)
    assert 0.0 <= result["success_after"] <= 1.0
    assert (tmp_path / "run" / "iterations" / "0001" / "policy" / "config.json").is_file()

    async def records():
        async with get_client() as client:
            return await client.read_flow_runs(), await client.read_task_runs(), await client.read_artifacts()

    flow_runs, task_runs, artifacts = asyncio.run(records())
    flow_run_id, = [r.id for r in flow_runs if isinstance(r.parameters.get("config"), dict)
                    and r.parameters["config"].get("run_dir") == config.run_dir]
    groups = [t for t in task_runs if t.name.startswith("rollout group ") and t.flow_run_id == flow_run_id]
    assert sorted(t.name for t in groups) == ["rollout group 0 (0)", "rollout group 1 (0)"]
    assert all(t.state_type.value == "COMPLETED" for t in groups)
    table, = [a for a in artifacts if a.key == "rollout-groups-0" and a.flow_run_id == flow_run_id]
    rows = table.data if isinstance(table.data, list) else json.loads(table.data)
    assert len(rows) == 2 and {row["pid"] for row in rows} <= worker_pids
