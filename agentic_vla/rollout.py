"""The rollout engine: environment workers in their own processes, policy inference batched here.

Rollouts are the whole cost of online adaptation on a CPU (PLATFORM.md: 99% of a GRPO iteration),
so the engine keeps every core stepping physics:

* each worker process builds its environments itself (an EGL or MuJoCo context inherited through
  ``fork`` is not safe, so workers are started with ``spawn``) and caches one per task;
* the learner process holds the only copy of the policy and batches the observations of whichever
  workers are ready into one ``policy.act`` call; a worker that is busy resetting never stalls the
  others (dispatch is asynchronous, not lock-step). Which episodes share a batch therefore depends
  on timing, so every episode samples its actions from its own generator, seeded like its
  environment from (run seed, request index): an episode's draws do not depend on the worker
  that ran it, on its batch neighbours, or on how many workers there are;
* a worker runs a whole action chunk (``n_action_steps`` actions) per round trip;
* critics run where the simulator is: a progress critic (``critic=CriticConfig``) and an
  exploration critic (``explorer=ExplorationConfig``) are built once per worker from their
  picklable configs. The progress critic is checked every ``check_interval`` steps and its
  ``ProgressTrace`` comes back in ``Episode.progress``; the exploration critic is queried at
  steps 0, ``interval``, 2 ``interval``... (a chunk is cut short at a query step), each query acted
  on with probability p (``agentic_vla.critics.exploration.suggestion_probability``), and the
  suggestion travels back with the observation to condition the policy until the next query.
  Evaluation (``evaluation=True``) refuses every source of suggestions; ``run(evaluation=True)``
  runs one batch of episodes that way on an engine built for training (its workers keep their
  environments), with neither critic nor suggestions and its own decoding.

``workers=0`` runs the same loop in-process, which tests and debugging use.
No Ray: ``multiprocessing`` pipes are all this needs on one machine; for several machines the
Prefect flows fan out rollout *tasks* instead (see the README).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import traceback
from collections import deque
from dataclasses import dataclass, field, replace
from multiprocessing.connection import wait
from typing import Any, Callable

import numpy as np
import torch

from agentic_vla.critics.exploration import (
    ExplorationConfig,
    Suggestion,
    SuggestionSchedule,
    make_explorer,
)
from agentic_vla.critics.protocol import CriticConfig, CriticContext, ProgressMonitor, ProgressTrace, make_critic
from agentic_vla.envs.base import EnvConfig
from agentic_vla.errors import ConfigError
from agentic_vla.policy.history import ObservationHistory
from agentic_vla.policy.temporal_ensemble import TemporalEnsembler
from agentic_vla.subgoals import SubGoal


@dataclass
class EpisodeRequest:
    """One episode to run. A GRPO group is several requests with the same initial state."""

    task_name: str
    init_state_index: int | None = None
    init_state: np.ndarray | None = None  # a flattened MuJoCo state; overrides the index
    instruction: str | None = None  # defaults to the task's own instruction
    record: bool = False  # keep per-decision observations, tokens and log-probs (GRPO needs them)
    record_frames: bool = False  # keep agentview frames (camera mode) for a video
    tag: Any = None  # caller's bookkeeping (e.g. group id), returned untouched
    # What the critics score and advise on; needed when the engine has a critic or an explorer.
    subgoals: list[SubGoal] | None = None


@dataclass
class Decision:
    """One policy call: what it saw, what it sampled, how many of the chunk's actions ran."""

    obs: dict
    tokens: np.ndarray  # (H, action_dim) int64
    log_probs: np.ndarray  # (H, action_dim) float32, at the rollout temperature
    n_executed: int
    suggestion: str | None = None
    history_obs: dict | None = None  # the earlier observation it also saw (a policy's history_steps)


@dataclass
class Episode:
    request: EpisodeRequest
    instruction: str
    object_names: tuple[str, ...]
    success: bool = False  # the environment's own success check
    length: int = 0  # environment steps taken
    decisions: list[Decision] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    step_infos: list[dict] = field(default_factory=list)
    progress: ProgressTrace | None = None  # the progress critic's checks; None without a critic
    suggestions: list[tuple[int, Suggestion]] = field(default_factory=list)  # (step, one acted on)


# Called before every decision with (episode so far, current obs); returns a suggestion or None.
SuggestionFn = Callable[[Episode, dict], "str | None"]


@dataclass
class _WorkerSetup:
    """What a worker builds once, from picklable recipes (a spawned process inherits no objects)."""

    env_config: EnvConfig
    critic: CriticConfig | None = None
    explorer: ExplorationConfig | None = None
    check_interval: int = 16
    nice: int = 5  # added to a worker process's niceness (see WORKER_NICE)


@dataclass
class RolloutStats:
    """Where a ``RolloutEngine``'s time went, summed over its ``run`` calls (``reset()`` zeroes it).

    ``policy_s``: batching observations and ``policy.act`` (and a ``suggestion_fn``) in the
    learner. ``env_s``: the learner waiting for worker replies (process workers) or running the
    workers' commands itself (``workers=0``): environment steps, resets and the critics that run
    next to them.
    ``run_s``: wall time inside ``run``; the rest of it is the engine's own bookkeeping.
    """

    run_s: float = 0.0
    policy_s: float = 0.0
    env_s: float = 0.0
    env_steps: int = 0
    decisions: int = 0
    episodes: int = 0

    def reset(self) -> None:
        self.run_s = self.policy_s = self.env_s = 0.0
        self.env_steps = self.decisions = self.episodes = 0

    def to_dict(self) -> dict:
        return {"run_s": self.run_s, "policy_s": self.policy_s, "env_s": self.env_s, "env_steps": self.env_steps,
                "decisions": self.decisions, "episodes": self.episodes}


@dataclass
class ResetReply:
    """A worker's answer to ``reset``: the first observation of an episode."""

    obs: dict
    object_names: tuple[str, ...]
    task_instruction: str
    frames: list
    info: dict
    suggestion: str | None  # the suggestion in force at the first decision (None: none)


@dataclass
class ChunkReply:
    """A worker's answer to ``step_chunk``: what the executed actions led to."""

    obs: dict
    done: bool
    infos: list[dict]  # one per executed step
    frames: list
    suggestion: str | None  # in force at the next decision (None when done)
    summary: tuple | None  # (progress trace, suggestions acted on) when done, else None


@dataclass
class _Slot:
    """What the learner holds for a worker while it runs an episode."""

    index: int  # the request's position in ``run``'s list
    episode: "Episode | None" = None  # None until the reset's reply arrives
    obs: dict | None = None
    suggestion: str | None = None
    ensembler: Any = None  # a TemporalEnsembler when the policy's config asks for one
    history: Any = None  # an ObservationHistory when the policy's config has history_steps


class _EnvRunner:
    """Executes episode commands on cached environments; lives in a worker process or in-process.

    ``reset`` returns (obs, object names, task instruction, frames, info, suggestion) and
    ``step_chunk`` (obs, done, infos, frames, suggestion, summary): the suggestion text the next
    decision acts on (None: the instruction alone) and, once done, the episode's
    (progress trace, suggestions acted on).
    """

    def __init__(self, setup: _WorkerSetup) -> None:
        self.env_config = setup.env_config
        self.setup = setup
        self.envs: dict[str, Any] = {}
        self.env = None
        self.record_frames = False
        self.critic = make_critic(setup.critic) if setup.critic is not None else None
        self.explorer = make_explorer(setup.explorer) if setup.explorer is not None else None
        self.monitor: ProgressMonitor | None = None
        self.schedule: SuggestionSchedule | None = None
        self.instruction = ""
        self.subgoals: tuple[SubGoal, ...] = ()
        self.steps = 0
        self.active: Suggestion | None = None
        self.suggestions: list[tuple[int, Suggestion]] = []

    def reset(self, request: EpisodeRequest, suggestion_p: float, seed: int, plain: bool = False):
        """``plain``: the instruction alone and no critic for this episode (an evaluation)."""
        from agentic_vla.envs import make_env

        if request.task_name not in self.envs:
            self.envs[request.task_name] = make_env(request.task_name, self.env_config)
        self.env = self.envs[request.task_name]
        self.record_frames = request.record_frames and self.env_config.use_camera
        obs, info = self.env.reset(init_state_index=request.init_state_index, init_state=request.init_state)
        frames = [obs["agentview_image"]] if self.record_frames else []
        self.instruction = request.instruction or self.env.task.instruction
        self.subgoals = tuple(request.subgoals or ())
        self.steps, self.active, self.suggestions = 0, None, []
        context = self._context(obs)
        self.monitor = None
        if self.critic is not None and not plain:
            self.monitor = ProgressMonitor(self.critic, self.subgoals, self.setup.check_interval)
            self.monitor.start(context)
        self.schedule = None
        if self.explorer is not None and not plain:
            self.explorer.begin_episode(context, self.subgoals)
            self.schedule = SuggestionSchedule(suggestion_p, self.setup.explorer.interval, np.random.default_rng(seed))
        return ResetReply(obs, tuple(self.env.object_names), self.env.task.instruction, frames, info,
                          self._suggestion(context))

    def step_chunk(self, actions: np.ndarray):
        obs, done, infos, frames = None, False, [], []
        for action in actions:
            obs, _reward, terminated, truncated, info = self.env.step(action)
            self.steps += 1
            infos.append(info)
            if self.record_frames:
                frames.append(obs["agentview_image"])
            if self.monitor is not None:
                self.monitor.after_step(self._context(obs), success=bool(info["success"]))
            if terminated or truncated:
                done = True
                break
            if self.schedule is not None and (self.schedule.due(self.steps) or self._hold_ends()):
                break  # the next decision is the first to see what is suggested (or no longer) at this step
        if done:
            trace = self.monitor.finish(self._context(obs)) if self.monitor is not None else None
            return ChunkReply(obs, done, infos, frames, None, (trace, self.suggestions))
        return ChunkReply(obs, done, infos, frames, self._suggestion(self._context(obs)), None)

    def _context(self, obs: dict) -> CriticContext:
        return CriticContext(self.instruction, tuple(self.env.object_names), obs, self.steps, self.env)

    def _suggestion(self, context: CriticContext) -> str | None:
        """The suggestion the next decision acts on: a fresh one at a query step (if the draw says
        so), else the one in force since the last query."""
        if self.schedule is None or not self.schedule.due(self.steps):
            if self._hold_ends():
                self.active = None
            return None if self.active is None else self.active.text
        self.active = None
        if self.schedule.draw():
            self.active = self.explorer.suggest(context, self.subgoals, self._current_subgoal())
            if self.active is not None:
                self.suggestions.append((self.steps, self.active))
        return None if self.active is None else self.active.text

    def _hold_ends(self) -> bool:
        """Whether the suggestion in force has been held for ``ExplorationConfig.hold`` steps now."""
        hold = self.setup.explorer.hold if self.setup.explorer is not None else None
        # an active suggestion is always the last one acted on, so its step is the last entry's
        return hold is not None and self.active is not None and self.steps - self.suggestions[-1][0] >= hold

    def _current_subgoal(self) -> int | None:
        """The first sub-goal the progress critic has not yet seen achieved (at any check so far);
        None without a progress critic (the exploration critic then judges by itself)."""
        if self.monitor is None:
            return None
        achieved = (self.monitor.trace.array() >= self.setup.explorer.achieved_threshold).any(axis=0)
        pending = np.flatnonzero(~achieved)
        return int(pending[0]) if len(pending) else len(self.subgoals)

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


# Worker processes run at a lower CPU priority than the learner: every worker waits on the
# learner's next batch of actions, so the learner must get a core the moment a reply arrives.
WORKER_NICE = 5


def _worker_main(conn, setup: _WorkerSetup) -> None:
    torch.set_num_threads(1)
    try:
        os.nice(setup.nice)
    except OSError:  # a platform or sandbox that forbids it: same results, less overlap
        pass
    runner = _EnvRunner(setup)
    try:
        while True:
            command, *args = conn.recv()
            if command == "close":
                break
            try:
                conn.send(("ok", getattr(runner, command)(*args)))
            except Exception:  # report, don't die: the learner decides what to do with the episode
                conn.send(("error", traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        runner.close()
        conn.close()


class _ProcessWorker:
    def __init__(self, setup: _WorkerSetup) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, setup), daemon=True)
        self.process.start()
        child.close()

    def send(self, command: str, *args) -> None:
        self.conn.send((command, *args))

    def receive(self):
        try:
            status, payload = self.conn.recv()
        except (EOFError, ConnectionError) as exc:
            code = self.process.exitcode
            raise RuntimeError(f"rollout worker {self.process.pid} died (exit code {code}); "
                               "its stderr above says why") from exc
        if status == "error":
            raise RuntimeError(f"rollout worker {self.process.pid} failed:\n{payload}")
        return payload

    def close(self) -> None:
        try:
            self.conn.send(("close",))
        except (BrokenPipeError, OSError):
            pass
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()


class _LocalWorker:
    """Same interface, no process: the command runs at ``send`` and its result waits for ``receive``."""

    def __init__(self, setup: _WorkerSetup) -> None:
        self.runner = _EnvRunner(setup)
        self._result = None

    def send(self, command: str, *args) -> None:
        self._result = getattr(self.runner, command)(*args)

    def receive(self):
        result, self._result = self._result, None
        return result

    def close(self) -> None:
        self.runner.close()


def default_workers() -> int:
    """One environment worker per core: the learner's batched inference is cheap next to physics."""
    return max(1, os.cpu_count() or 1)


class RolloutEngine:
    """Runs episodes of a ``VLAPolicy`` on a pool of environment workers.

    The engine keeps its workers (and their cached environments) between ``run`` calls; close it,
    or use it as a context manager, to stop them.

    ``critic`` and ``explorer`` are built inside every worker (see the module docstring);
    requests then need ``subgoals``. ``evaluation=True`` marks a success-rate run, which must
    measure the policy on the instruction alone: it refuses an explorer and a ``suggestion_fn``.
    """

    def __init__(self, policy, env_config: EnvConfig | None = None, *, workers: int = 0,
                 temperature: float = 1.0, greedy: bool = False, seed: int = 0,
                 suggestion_fn: SuggestionFn | None = None, critic: CriticConfig | None = None,
                 explorer: ExplorationConfig | None = None, check_interval: int = 16,
                 evaluation: bool = False, worker_nice: int = WORKER_NICE) -> None:
        if explorer is not None and explorer.kind == "none":
            explorer = None
        if evaluation and (explorer is not None or suggestion_fn is not None):
            raise ConfigError("evaluation never explores: success rates are measured on the instruction alone, "
                              "so an evaluation engine takes no explorer and no suggestion_fn")
        if explorer is not None and suggestion_fn is not None:
            raise ConfigError("give the engine an explorer or a suggestion_fn, not both: one source of suggestions")
        if check_interval < 1:
            raise ConfigError(f"check_interval must be a positive number of steps, got {check_interval}")
        self.policy = policy
        self.env_config = env_config or EnvConfig()
        self.temperature = temperature
        self.greedy = greedy
        self.seed = seed
        self.suggestion_fn = suggestion_fn
        self.critic = critic
        self.explorer = explorer
        self.evaluation = evaluation
        self._runs = 0  # run calls so far: without a run seed, each run's draws differ, reproducibly
        self.stats = RolloutStats()  # timing counters, read by ops/bench/rollout_throughput.py
        setup = _WorkerSetup(self.env_config, critic, explorer, check_interval, worker_nice)
        n = max(1, workers)
        self.workers = [(_ProcessWorker if workers > 0 else _LocalWorker)(setup) for _ in range(n)]

    def __enter__(self) -> "RolloutEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for worker in self.workers:
            worker.close()
        self.workers = []

    def run(self, requests: list[EpisodeRequest], progress: Callable[[Episode], None] | None = None,
            recent_reward: float | None = None, seed: int | None = None, *, evaluation: bool = False,
            greedy: bool | None = None, temperature: float | None = None) -> list[Episode]:
        """Run every request; episodes come back in request order.

        ``evaluation=True`` runs these episodes as an evaluation engine would: no critic, no
        explorer or ``suggestion_fn`` (the instruction alone), requests need no sub-goals.
        ``greedy`` and ``temperature`` override the engine's decoding for this call.

        ``recent_reward`` is R_bar, the mean reward of the previous iteration (None before the
        first): with an explorer, it sets how often suggestions are acted on.

        ``seed`` is this run's seed: request ``i``'s environment, exploration and action draws all
        derive from (``seed``, ``i``), so the same seed gives the same episodes whatever ran before
        (a resumed training loop passes its iteration's seed). Without it, the engine's seed and
        the number of earlier ``run`` calls stand in.
        """
        from agentic_vla.policy import collate

        started = time.perf_counter()
        decoding = (self.greedy if greedy is None else greedy, self.temperature if temperature is None else temperature)
        if not evaluation and (self.critic is not None or self.explorer is not None):
            missing = [r.task_name for r in requests if r.subgoals is None]
            if missing:
                raise ConfigError(f"this engine runs a critic or an explorer, which score and advise per sub-goal, "
                                  f"but {len(missing)} request(s) ({missing[0]}, ...) have no subgoals")
        p = self.explorer.probability(recent_reward) if self.explorer is not None and not evaluation else 0.0
        ensemble = self._temporal_ensemble(evaluation or self.evaluation)
        history_steps = int(getattr(self.policy.config, "history_steps", 0))
        run_id, self._runs = self._runs, self._runs + 1
        run_key = [seed] if seed is not None else [self.seed, run_id]
        pending = deque(enumerate(requests))
        generators: dict[int, torch.Generator] = {}  # request index -> its action-sampling generator
        results: list[Episode | None] = [None] * len(requests)
        active: dict[int, _Slot] = {}  # worker -> the episode it runs
        awaiting: dict[int, str] = {}  # worker -> "reset" | "chunk": a reply it still owes

        def start_next(w: int) -> None:
            if not pending:
                return
            index, request = pending.popleft()
            # One seed per (run, request): draws do not depend on which worker runs it.
            env_seed = int(np.random.SeedSequence([*run_key, index]).generate_state(1)[0])
            action_seed = int(np.random.SeedSequence([*run_key, index, 1]).generate_state(1)[0])
            generators[index] = torch.Generator().manual_seed(action_seed)
            # The tag stays here: it is the caller's, and need not be picklable.
            self._send(w, "reset", replace(request, tag=None), p, env_seed, evaluation)
            active[w] = _Slot(index, ensembler=None if ensemble is None else TemporalEnsembler(ensemble),
                              history=None if history_steps == 0 else ObservationHistory(history_steps))
            awaiting[w] = "reset"

        for w in range(len(self.workers)):
            start_next(w)

        while active:
            t0 = time.perf_counter()
            ready = self._ready(awaiting)
            self.stats.env_s += time.perf_counter() - t0
            needs_action = []
            for w in ready:
                kind = awaiting.pop(w)
                reply = self.workers[w].receive()
                slot = active[w]
                request = requests[slot.index]
                if kind == "reset":
                    slot.episode = Episode(request, request.instruction or reply.task_instruction, reply.object_names)
                    slot.episode.frames.extend(reply.frames)
                    slot.obs, slot.suggestion = reply.obs, reply.suggestion
                    needs_action.append(w)
                else:
                    episode = slot.episode
                    episode.length += len(reply.infos)
                    self.stats.env_steps += len(reply.infos)
                    episode.step_infos.extend(reply.infos)
                    episode.frames.extend(reply.frames)
                    if episode.decisions:
                        episode.decisions[-1].n_executed = len(reply.infos)
                    if reply.done:
                        episode.success = bool(reply.infos[-1]["success"])
                        episode.progress, episode.suggestions = reply.summary
                        results[slot.index] = episode
                        self.stats.episodes += 1
                        del active[w]
                        if progress is not None:
                            progress(episode)
                        start_next(w)
                    else:
                        slot.obs, slot.suggestion = reply.obs, reply.suggestion
                        needs_action.append(w)
            if needs_action:
                self._act(needs_action, active, awaiting, collate, generators, decoding, evaluation)
        self.stats.run_s += time.perf_counter() - started
        return results  # type: ignore[return-value]

    def _temporal_ensemble(self, evaluation: bool) -> float | None:
        """The policy's temporal-ensembling coefficient (None: chunks run as they come), checked."""
        coeff = getattr(self.policy.config, "temporal_ensemble_coeff", None)
        if coeff is None:
            return None
        if not evaluation:
            raise ConfigError("temporal ensembling executes a mean of several chunks' actions, which no sampled "
                              "token describes, so GRPO cannot credit it: evaluate with it (evaluation=True), and "
                              "adapt with the policy's temporal_ensemble_coeff=None")
        if int(getattr(self.policy.config, "n_action_steps", 0)) != 1:
            raise ConfigError(f"temporal_ensemble_coeff={coeff} needs the policy's n_action_steps=1 (asked every "
                              f"step), got {self.policy.config.n_action_steps}")
        return coeff

    def _send(self, w: int, command: str, *args) -> None:
        # An in-process worker runs the command inside send: that is environment time.
        t0 = time.perf_counter()
        self.workers[w].send(command, *args)
        self.stats.env_s += time.perf_counter() - t0

    def _ready(self, awaiting: dict[int, str]) -> list[int]:
        local = [w for w in awaiting if isinstance(self.workers[w], _LocalWorker)]
        if local:
            return local
        conns = {self.workers[w].conn: w for w in awaiting}
        return [conns[c] for c in wait(list(conns))]

    @torch.no_grad()
    def _act(self, worker_ids, active: dict[int, _Slot], awaiting, collate, generators: dict[int, torch.Generator],
             decoding: tuple[bool, float], plain: bool = False) -> None:
        t0 = time.perf_counter()
        episodes = [active[w].episode for w in worker_ids]
        episode_generators = [generators[active[w].index] for w in worker_ids]
        observations = [active[w].obs for w in worker_ids]
        history = None
        if active[worker_ids[0]].history is not None:
            for w, episode, obs in zip(worker_ids, episodes, observations):
                active[w].history.push(episode.length, obs)
            history = [active[w].history.earlier(episode.length) for w, episode in zip(worker_ids, episodes)]
        suggestions = None  # and always so in an evaluation (plain): the instruction alone
        if not plain and self.explorer is not None:  # computed in the worker, next to the scene
            suggestions = [active[w].suggestion for w in worker_ids]
        elif not plain and self.suggestion_fn is not None:
            suggestions = [self.suggestion_fn(ep, obs) for ep, obs in zip(episodes, observations)]
        greedy, temperature = decoding
        # One forward per episode: batched, a sample's logits round differently (~1e-7) with other
        # samples beside it, and which replies share a batch depends on worker timing, so two runs
        # of one seed drifted apart. Replies rarely arrive together, so this adds few forwards.
        outs = [self.policy.act(collate([observations[i]], [list(episodes[i].object_names)], [episodes[i].instruction],
                                        None if suggestions is None else [suggestions[i]],
                                        history=None if history is None else [history[i]]),
                                temperature=temperature, greedy=greedy, generator=[episode_generators[i]])
                for i in range(len(worker_ids))]
        n_steps = int(getattr(self.policy.config, "n_action_steps", outs[0].actions.shape[1]))
        actions = torch.cat([o.actions[:, :n_steps] for o in outs]).cpu().numpy()
        for i, w in enumerate(worker_ids):
            if active[w].ensembler is not None:  # n_steps is 1: the mean of the chunks covering this step
                actions[i, 0] = active[w].ensembler(episodes[i].length, outs[i].actions[0].cpu().numpy())
        tokens = torch.cat([o.tokens for o in outs]).cpu().numpy()
        log_probs = torch.cat([o.log_probs for o in outs]).cpu().numpy()
        self.stats.policy_s += time.perf_counter() - t0
        self.stats.decisions += len(worker_ids)
        for i, w in enumerate(worker_ids):
            episode = episodes[i]
            if episode.request.record:
                episode.decisions.append(Decision(
                    obs=observations[i], tokens=tokens[i], log_probs=log_probs[i], n_executed=0,
                    suggestion=None if suggestions is None else suggestions[i],
                    history_obs=None if history is None else history[i],
                ))
            self._send(w, "step_chunk", actions[i])
            awaiting[w] = "chunk"
