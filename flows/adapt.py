"""Flow ``adapt``: Algorithm 1 of the paper on one task, every stage a Prefect task.

    decompose -> warm start from the memory -> N x (rollouts -> rewards -> GRPO update ->
    capability update) -> evaluate -> insert into the memory

Checkpoints (``run_dir/iterations/NNNN``, the state after NNNN iterations; ``0000`` is the
starting policy, after the warm start):

* ``policy/``: ``policy.save``;
* ``optimizer.safetensors``: the AdamW state tensors, flattened to ``"<param index>.<name>"``
  (no pickle); the hyper-parameters are not saved, they come from the run's ``GRPOConfig``;
* ``intrinsic.safetensors``: with ``intrinsic="rnd"|"icm"``, the bonus module's networks, Adam
  state and running statistics (``tasks/intrinsic.py``);
* ``state.json``: iterations done, capability tracker, the rewards of the last iteration (R_bar
  for LGE), the metrics so far (one row per iteration, with the seed it ran on), and what happened
  before the loop (sub-goals, retrieval, success before).

A checkpoint is written to a temporary folder (``state.json`` fsynced) and renamed, so the newest
complete one is the state to resume from: a run killed at iteration k, started again with the
same ``run_dir``, carries on with iteration k (a ``NNNN.partial`` folder the kill left behind is
removed on resume). A checkpoint that cannot be read (a truncated ``state.json``, damaged weights)
is skipped with a warning and the newest intact one before it is used. Each iteration draws its
initial states, environment and exploration draws, action sampling noise and minibatch order from
a seed derived from (``seed``, iteration), so a resumed iteration runs the rollouts an
uninterrupted one would.

A run folder knows what it belongs to: ``adapt_config.json``. Started again with settings that
differ in anything but ``iterations`` (more, to continue) and where the rollouts run, the run is
refused with a ConfigError that names the differences, before anything in the folder is written
(``flows/run_folder.py``).
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from safetensors.torch import load_file, save_file

from agentic_vla.envs import get_task
from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET
from agentic_vla.errors import ConfigError
from agentic_vla.progress import RunProgress, adapt_closing
from agentic_vla.policy import load_policy
from agentic_vla.rl.capability import CapabilityTracker
from agentic_vla.rl.update import make_optimizer
from agentic_vla.rollout import Episode, EpisodeRequest, RolloutEngine
from flows.adapt_config import AdaptRunConfig
from flows.run_folder import fsync_dir, prepare_run_dir, write_durably
from tasks.artifacts import publish_media, publish_progress, publish_table
from tasks.decompose import decompose_task, subgoal_rows
from tasks.evaluate import ROBOSUITE_EVAL_SEED_OFFSET, evaluate_policy_task, evaluation_init_states
from tasks.explore import explore_rollouts_task, lge_explorer, lge_probability, suggestion_rows
from tasks.intrinsic import CHECKPOINT_FILE as INTRINSIC_FILE
from tasks.intrinsic import intrinsic_config, intrinsic_rewards_task, load_intrinsic
from tasks.memorize import memorize_policy_task
from tasks.retrieve import retrieve_warm_start_task
from tasks.reward import compute_rewards_task, plot_capability_curves, update_capabilities_task
from tasks.update import grpo_update_task

logger = logging.getLogger("flows.adapt")
# LIBERO training seeds: SAMPLED_STATE_OFFSET onwards, this many (a draw rarely repeats one).
SAMPLED_TRAIN_SEEDS = 100_000
METRICS_SHOWN = ("rollout/reward_mean", "rollout/success_rate", "losses/clipfrac", "losses/approx_kl",
                 "losses/entropy", "groups/kept")


@flow(name="adapt", log_prints=True)
def adapt_flow(config: AdaptRunConfig) -> dict:
    run_dir = prepare_run_dir(config)
    shown = RunProgress("adapt", run_dir)  # the terminal's bar or lines, TensorBoard, run.log

    policy, state = resume_task(run_dir)
    evaluate_first = state is None and config.eval_before
    if state is None:
        # ARS, step 1: instruction -> sub-goals (tasks/decompose.py).
        subgoals = decompose_task(config.instruction, config.decomposer)
        # Experience Memory: theta_init = sum_j softmax_j(cos(e, e_j) / tau) theta_j (tasks/retrieve.py).
        policy = load_policy(config.base_checkpoint)
        retrieval = (retrieve_warm_start_task(policy, config.instruction, config.memory, config.k, config.tau,
                                              config.retrieval, config.seed) if config.use_memory else None)
        state = LoopState(0, CapabilityTracker(subgoals, config.reward.alpha), [], None,
                          {"retrieval": retrieval.to_dict() if retrieval else "disabled (--no-em)"})
        checkpoint_task(run_dir, policy, None, state)  # iterations/0000: what evaluation and a resume read
    shown.stage("setup")  # resume, or decompose + warm start
    if state.iteration > config.iterations:
        raise ConfigError(f"{run_dir} already holds {state.iteration} iterations: pass iterations >= "
                          f"{state.iteration} to continue it, or a new run_dir for a shorter run")
    tracker = state.tracker
    optimizer = load_optimizer(make_optimizer(policy, config.grpo), run_dir, state.iteration)
    intrinsic = load_intrinsic(intrinsic_config(config.intrinsic, policy, config.seed),
                               checkpoint_dir(run_dir, state.iteration))  # None without --intrinsic
    reference = load_policy(checkpoint_dir(run_dir, 0) / "policy") if config.grpo.kl_coef > 0 else None
    progress = publish_progress(100.0 * state.iteration / config.iterations, "adapt-iterations",
                                f"GRPO iterations on {config.task}")
    episodes: list[Episode] = []
    explorer, lge = lge_explorer(policy, config.explorer)  # LGE only for a base trained to follow suggestions
    config = replace(config, explorer=explorer)
    with make_engine(policy, config) as engine:
        # Evaluations run on the loop's workers, whose environments stay built (Dask: the engine is
        # an idle in-process one, so they get workers of their own).
        evaluator = engine if config.rollout_backend == "local" else None
        if evaluate_first:
            state.start["success_before"] = _success(evaluate_checkpoint(config, run_dir, 0, "before", evaluator))
            checkpoint_task(run_dir, policy, None, state)
            shown.evaluation(state.start["success_before"], 0)
            shown.stage("eval_before")
        shown.start_iterations(config.iterations, state.iteration, f"adapt {config.task}")
        for i in range(state.iteration, config.iterations):
            started = time.perf_counter()
            seed = iteration_seed(config.seed, i)
            requests = group_requests(config, tracker, i, seed)
            lge_p = lge_probability(engine.explorer, requests, state.rewards,  # shown with the iteration's line
                                    engine.critic is not None)
            # LGE: suggestions with p = p_max exp(-lambda R_bar) (agentic_vla/critics/exploration.py).
            episodes = rollouts(engine, config, run_dir, requests, state.rewards, i, seed)
            # ARS: R = sum_k w_k Delta_k, w_k = 1 - c_k, or a control's weights (agentic_vla/rl/rewards.py).
            batch = compute_rewards_task([e.success for e in episodes],
                                         [e.progress for e in episodes] if config.reward.needs_critic else None,
                                         config.reward, tracker, i, config.iterations)
            # Controls for LGE: R <- R + coef * (RND or ICM bonus) (tasks/intrinsic.py).
            rewards, bonus_metrics = batch.rewards, {}
            if intrinsic is not None:
                bonus = intrinsic_rewards_task(intrinsic, episodes, batch.rewards, config.intrinsic_coef, seed, i)
                rewards, bonus_metrics = bonus.rewards, bonus.metrics
            # GRPO: group-relative advantages, clipped objective (agentic_vla/rl/update.py).
            metrics = grpo_update_task(policy, episodes, rewards.tolist(), [r.tag for r in requests],
                                       replace(config.grpo, seed=seed),
                                       successes=batch.successes.tolist() if success_filter(config) else None,
                                       optimizer=optimizer, reference=reference)
            # Capabilities: c_k <- alpha c_k + (1 - alpha) s_k, after the update (agentic_vla/rl/capability.py).
            if config.reward.needs_critic:
                update_capabilities_task(tracker, batch)
            # R_bar for LGE is the paper's reward, without the recipe's success term
            recent = batch.dense_rewards if batch.dense_rewards is not None else batch.rewards
            state.iteration, state.rewards = i + 1, recent.tolist()
            seconds, env_steps = time.perf_counter() - started, sum(e.length for e in episodes)
            state.metrics.append({"iteration": i, "seed": seed, **metrics, **bonus_metrics,
                                  "charts/iteration_s": seconds, "charts/env_steps": env_steps,
                                  "charts/SPS": env_steps / seconds})
            checkpoint_task(run_dir, policy, optimizer, state, intrinsic)
            progress(100.0 * (i + 1) / config.iterations)
            shown.iteration(state.metrics[-1], lge_p)
        shown.end_iterations()
        success_after = _success(evaluate_checkpoint(config, run_dir, config.iterations, "after", evaluator))
        shown.evaluation(success_after, config.iterations)
        shown.stage("eval_after")

    insertion = (memorize_policy_task(policy, config.instruction, config.memory, success_after, config.iterations,
                                      len(tracker.subgoals), memory_tags(config), config.insert_threshold)
                 if config.use_memory else None)
    shown.stage("memory")
    report_task(run_dir, tracker, state.metrics, episodes)
    shown.stage("report")
    result = {"task": config.task, "instruction": config.instruction, "run_dir": str(run_dir),
              "iterations": config.iterations, "subgoals": [s.to_dict() for s in tracker.subgoals], "lge": lge,
              **state.start, "success_after": success_after, **training_states_record(config),
              "memory_entry": insertion.entry_id if insertion else None,
              "memory": insertion.reason if insertion else "disabled (--no-em)",
              "capabilities": tracker.capabilities.tolist()}
    (run_dir / "adapt_result.json").write_text(json.dumps(result, indent=2))
    before = result.get("success_before")
    print(f"adapt {config.task}: success {'not evaluated' if before is None else f'{before:.2f}'} -> "
          f"{success_after:.2f}; memory: {result['memory']}")
    shown.finish(adapt_closing(config, result, shown))  # printed when not a sub-flow
    return result


# ---------------------------------------------------------------------- the loop's pieces
@dataclass
class LoopState:
    iteration: int  # iterations done
    tracker: CapabilityTracker
    metrics: list[dict]  # one row per iteration
    rewards: list[float] | None  # the last iteration's rewards: R_bar for the next one's LGE
    start: dict  # what happened before the loop: retrieval, success_before

    def to_dict(self) -> dict:
        return {"iteration": self.iteration, "tracker": self.tracker.state_dict(), "metrics": self.metrics,
                "rewards": self.rewards, "start": self.start}

    @classmethod
    def from_dict(cls, data: dict) -> "LoopState":
        return cls(data["iteration"], CapabilityTracker.from_state_dict(data["tracker"]), data["metrics"],
                   data["rewards"], data["start"])


def iteration_seed(seed: int, iteration: int) -> int:
    return int(np.random.SeedSequence([seed, iteration]).generate_state(1)[0])


def make_engine(policy, config: AdaptRunConfig) -> RolloutEngine:
    """One engine for the whole loop: its workers keep their environments between iterations.
    With the Dask backend the rollouts run on the cluster and this engine stays in-process and
    idle (an in-process worker builds nothing until it runs an episode)."""
    workers = 0 if config.rollout_backend == "dask" else config.workers
    return RolloutEngine(policy, config.env_config(), workers=workers, temperature=config.grpo.temperature,
                         seed=config.seed, critic=config.critic if config.reward.needs_critic else None,
                         explorer=config.explorer, check_interval=config.reward.check_interval)


def success_filter(config: AdaptRunConfig) -> bool:
    """SimpleVLA-RL's success-rate filter applies to the binary reward alone: dense rewards, an
    intrinsic bonus included, rank the groups it would drop (all-fail groups only with
    ``GRPOConfig.all_fail_groups="keep"``)."""
    return not config.reward.needs_critic and config.intrinsic == "none"


def group_requests(config: AdaptRunConfig, tracker: CapabilityTracker, iteration: int, seed: int) -> list[EpisodeRequest]:
    """``batch_size / group_size`` groups, each ``group_size`` episodes from one initial state (its
    group id)."""
    return [EpisodeRequest(config.task, s, record=True, tag=s, subgoals=list(tracker.subgoals))
            for s in group_init_states(config, seed) for _ in range(config.grpo.group_size)]


def group_init_states(config: AdaptRunConfig, seed: int) -> list[int]:
    """The initial state of each GRPO group of one iteration. Robosuite placements are drawn below
    the evaluation seeds (never shared with evaluation). LIBERO's are fresh placements from LIBERO's
    own sampler, seeded from a range no evaluation uses (``train_states="sampled"``), or among its
    50 fixed states: all of them (``"all"``, as in SimpleVLA-RL, where the 50 evaluation trials use
    every state) or those the evaluation does not use (``"held_out"``)."""
    spec = get_task(config.task)
    if spec.n_init_states is None:
        pool = np.arange(ROBOSUITE_EVAL_SEED_OFFSET)
    elif config.train_states == "sampled":
        pool = np.arange(SAMPLED_STATE_OFFSET, SAMPLED_STATE_OFFSET + SAMPLED_TRAIN_SEEDS)
    elif config.train_states == "held_out":
        pool = np.setdiff1d(np.arange(spec.n_init_states), evaluation_init_states(config.task, config.eval_episodes))
    else:
        pool = np.arange(spec.n_init_states)
    n_groups = config.grpo.n_groups
    return [int(s) for s in np.random.default_rng(seed).choice(pool, size=n_groups, replace=n_groups > len(pool))]


def training_init_states(config: AdaptRunConfig) -> list[list[int]]:
    """The initial state of each GRPO group, per iteration, as the loop draws them (the same seeded
    draw): LIBERO fixed-state indices 0..49, sampled-placement seeds from ``SAMPLED_STATE_OFFSET``
    on, or robosuite placement seeds."""
    return [group_init_states(config, iteration_seed(config.seed, i)) for i in range(config.iterations)]


def training_states_record(config: AdaptRunConfig) -> dict:
    """What training started from and which of those states the evaluation also uses (empty unless
    ``train_states="all"``), for the result files."""
    train = training_init_states(config)
    evaluated = set(evaluation_init_states(config.task, config.eval_episodes))
    return {"train_states": config.train_states, "train_init_states": train,
            "eval_init_states": sorted(evaluated),
            "train_eval_overlap": sorted({s for states in train for s in states} & evaluated)}


def rollouts(engine: RolloutEngine, config: AdaptRunConfig, run_dir: Path, requests: list[EpisodeRequest],
             previous_rewards: list[float] | None, iteration: int, seed: int) -> list[Episode]:
    if config.rollout_backend == "dask":
        try:  # imported here: the Dask stack is needed only by runs that ask for it
            from flows.dask_rollouts import submit_rollouts
        except ImportError as exc:
            raise ConfigError(f"rollout_backend='dask' needs flows/dask_rollouts.py and prefect-dask ({exc}); "
                              "use rollout_backend='local'") from exc
        # Iteration i's checkpoint holds the current policy: the loop checkpoints after each iteration.
        return submit_rollouts(policy_dir=str(checkpoint_dir(run_dir, iteration) / "policy"), requests=requests,
                               config=config, previous_rewards=previous_rewards, iteration=iteration)
    if engine.explorer is not None:
        return explore_rollouts_task(engine, requests, previous_rewards, iteration, seed)
    return rollouts_task(engine, requests, iteration, seed)


def evaluate_checkpoint(config: AdaptRunConfig, run_dir: Path, iteration: int, when: str,
                        engine: RolloutEngine | None = None) -> dict:
    """Success of the checkpoint after ``iteration`` iterations, greedy, on the evaluation states;
    on ``engine``'s workers when given (the loop's), else on new ones."""
    return evaluate_policy_task(str(checkpoint_dir(run_dir, iteration) / "policy"), [config.task],
                                config.eval_episodes, config.env_config(), config.workers,
                                str(run_dir / f"eval_{when}.json"), seed=config.seed, engine=engine)


def _success(evaluation: dict) -> float:
    return evaluation["tasks"][0]["success_rate"]


def memory_tags(config: AdaptRunConfig) -> dict:
    return {"task": config.task, "reward": config.reward.kind, "base_checkpoint": config.base_checkpoint,
            "lge": config.explorer is not None, "retrieval": config.retrieval, "intrinsic": config.intrinsic,
            "critic": config.critic.kind if config.reward.needs_critic else None,
            "run_dir": str(Path(config.run_dir).resolve())}


# ---------------------------------------------------------------------- checkpoints
def checkpoint_dir(run_dir: Path, iteration: int) -> Path:
    return run_dir / "iterations" / f"{iteration:04d}"


def save_checkpoint(run_dir: Path, policy, optimizer: torch.optim.Optimizer | None, state: LoopState,
                    intrinsic=None) -> Path:
    final = checkpoint_dir(run_dir, state.iteration)
    partial = final.with_name(final.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    policy.save(partial / "policy")
    if intrinsic is not None:
        intrinsic.save(partial / INTRINSIC_FILE)  # writes nothing before the module's first batch
    if optimizer is not None:
        save_file({f"{index}.{name}": value.detach().contiguous()
                   for index, values in optimizer.state_dict()["state"].items() for name, value in values.items()},
                  partial / "optimizer.safetensors")
    write_durably(partial / "state.json", json.dumps(state.to_dict(), indent=2))
    shutil.rmtree(final, ignore_errors=True)
    partial.rename(final)
    fsync_dir(final.parent)
    return final


def latest_checkpoint(run_dir: Path) -> Path | None:
    done = sorted(p for p in (run_dir / "iterations").glob("[0-9][0-9][0-9][0-9]") if (p / "state.json").is_file())
    return done[-1] if done else None


def read_checkpoint_state(path: Path) -> LoopState:
    """The loop state in checkpoint ``path``; ValueError (and the like) when it is damaged."""
    state = LoopState.from_dict(json.loads((path / "state.json").read_text()))
    if state.iteration != int(path.name):
        raise ValueError(f"state.json says {state.iteration} iterations, the folder {path.name}")
    if not (path / "policy").is_dir():
        raise ValueError("no policy folder")
    return state


def newest_intact_checkpoint(run_dir: Path, load: bool = False) -> tuple[Path, LoopState, object] | None:
    """(folder, loop state, policy or None) of the newest checkpoint that reads (with ``load``,
    whose policy also loads); each damaged newer one is skipped with a warning."""
    done = sorted(p for p in (run_dir / "iterations").glob("[0-9][0-9][0-9][0-9]") if p.is_dir())
    for path in reversed(done):
        try:
            state = read_checkpoint_state(path)
            policy = load_policy(path / "policy") if load else None
        except Exception as exc:  # noqa: BLE001 - any damage: fall back to the checkpoint before
            message = " ".join(str(exc).split())[:200]
            logger.warning("checkpoint %s cannot be read (%s: %s); using the one before it", path,
                           type(exc).__name__, message)
            if load:
                print(f"warning: checkpoint {path} cannot be read ({type(exc).__name__}: {message}); "
                      "resuming from the one before it")
            continue
        return path, state, policy
    return None


def load_optimizer(optimizer: torch.optim.Optimizer, run_dir: Path, iteration: int) -> torch.optim.Optimizer:
    """``optimizer`` with the AdamW state saved after ``iteration`` iterations, where there is one."""
    path = checkpoint_dir(run_dir, iteration) / "optimizer.safetensors"
    if path.is_file():
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in load_file(path).items():
            index, name = key.split(".", 1)
            state.setdefault(int(index), {})[name] = value
        optimizer.load_state_dict({"state": state, "param_groups": optimizer.state_dict()["param_groups"]})
    return optimizer


def plot_training_curves(metrics: Sequence[dict], path: Path) -> Path:
    """Mean reward and success rate of the training rollouts per iteration."""
    from agentic_vla.plots import saved_figure

    iterations = [m["iteration"] for m in metrics]
    with saved_figure(path, 1, 2, figsize=(9, 3.2), sharex=True) as (fig, (ax_r, ax_s)):
        ax_r.plot(iterations, [m["rollout/reward_mean"] for m in metrics], marker="o")
        ax_s.plot(iterations, [m["rollout/success_rate"] for m in metrics], marker="o")
        ax_r.set(xlabel="iteration", ylabel="mean reward")
        ax_s.set(xlabel="iteration", ylabel="rollout success rate", ylim=(0, 1))
    return path


# ---------------------------------------------------------------------- thin Prefect tasks
@task(name="resume", cache_policy=NO_CACHE)
def resume_task(run_dir: Path) -> tuple[object | None, LoopState | None]:
    """(policy, loop state) of the newest checkpoint in ``run_dir``, or (None, None) for a new run."""
    for partial in sorted((run_dir / "iterations").glob("*.partial")):  # what a kill mid-checkpoint left
        print(f"removing {partial}: an incomplete checkpoint of a run that was stopped")
        shutil.rmtree(partial)
    found = newest_intact_checkpoint(run_dir, load=True)
    if found is None:
        return None, None
    _, state, policy = found
    print(f"resuming {run_dir} after {state.iteration} iteration(s)")
    return policy, state


@task(name="rollouts", cache_policy=NO_CACHE, task_run_name="rollouts ({iteration})")
def rollouts_task(engine: RolloutEngine, requests: list[EpisodeRequest], iteration: int = 0,
                  seed: int | None = None) -> list[Episode]:
    return engine.run(requests, seed=seed)


@task(name="checkpoint", cache_policy=NO_CACHE, task_run_name="checkpoint {state.iteration}")
def checkpoint_task(run_dir: Path, policy, optimizer: torch.optim.Optimizer | None, state: LoopState,
                    intrinsic=None) -> str:
    path = save_checkpoint(run_dir, policy, optimizer, state, intrinsic)
    (run_dir / "metrics.json").write_text(json.dumps(state.metrics, indent=2))
    publish_table([{"iteration": m["iteration"], **{k: round(m[k], 4) if k in m else None for k in METRICS_SHOWN}}
                   for m in state.metrics], "adapt-metrics", "per iteration: reward, success, GRPO losses, entropy")
    return str(path)


@task(name="report", cache_policy=NO_CACHE)
def report_task(run_dir: Path, tracker: CapabilityTracker, metrics: list[dict], episodes: list[Episode]) -> None:
    """The run's figures and tables for the UI: sub-goals, Figure 3's curves, training curves, and
    the suggestions of the last iteration run."""
    publish_table(subgoal_rows(list(tracker.subgoals)), "adapt-subgoals", "sub-goals the rewards score")
    if tracker.history:
        publish_media(plot_capability_curves(tracker, run_dir / "capability_curves.png"), "capability-curves",
                      "Capabilities c_k and weights w_k per sub-goal")
    if metrics:
        publish_media(plot_training_curves(metrics, run_dir / "training_curves.png"), "training-curves",
                      "Reward and success of the training rollouts")
    publish_table(suggestion_rows(episodes), "suggestions-sample", "a sample of the suggestions acted on")
