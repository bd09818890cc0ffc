"""The rollout engine: environment workers in their own processes, policy inference batched here.

Rollouts are the whole cost of online adaptation on a CPU (PLATFORM.md: 99% of a GRPO iteration),
so the engine keeps every core stepping physics:

* each worker process builds its environments itself (an EGL or MuJoCo context inherited through
  ``fork`` is not safe, so workers are started with ``spawn``) and caches one per task;
* the learner process holds the only copy of the policy and batches the observations of whichever
  workers are ready into one ``policy.act`` call; a worker that is busy resetting never stalls the
  others (dispatch is asynchronous, not lock-step);
* a worker runs a whole action chunk (``n_action_steps`` actions) per round trip.

``workers=0`` runs the same loop in-process, which tests and debugging use.
No Ray: ``multiprocessing`` pipes are all this needs on one machine; for several machines the
Prefect flows fan out rollout *tasks* instead (see the README).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from typing import Any, Callable

import numpy as np
import torch

from agentic_vla.envs.base import EnvConfig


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


@dataclass
class Decision:
    """One policy call: what it saw, what it sampled, how many of the chunk's actions ran."""

    obs: dict
    tokens: np.ndarray  # (H, action_dim) int64
    log_probs: np.ndarray  # (H, action_dim) float32, at the rollout temperature
    n_executed: int
    suggestion: str | None = None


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


# Called before every decision with (episode so far, current obs); returns a suggestion or None.
SuggestionFn = Callable[[Episode, dict], "str | None"]


class _EnvRunner:
    """Executes episode commands on cached environments; lives in a worker process or in-process."""

    def __init__(self, env_config: EnvConfig) -> None:
        self.env_config = env_config
        self.envs: dict[str, Any] = {}
        self.env = None
        self.record_frames = False

    def reset(self, task_name: str, init_state_index, init_state, record_frames: bool):
        from agentic_vla.envs import make_env

        if task_name not in self.envs:
            self.envs[task_name] = make_env(task_name, self.env_config)
        self.env = self.envs[task_name]
        self.record_frames = record_frames and self.env_config.use_camera
        obs, info = self.env.reset(init_state_index=init_state_index, init_state=init_state)
        frames = [obs["agentview_image"]] if self.record_frames else []
        return obs, self.env.object_names, self.env.task.instruction, frames, info

    def step_chunk(self, actions: np.ndarray):
        obs, done, infos, frames = None, False, [], []
        for action in actions:
            obs, _reward, terminated, truncated, info = self.env.step(action)
            infos.append(info)
            if self.record_frames:
                frames.append(obs["agentview_image"])
            if terminated or truncated:
                done = True
                break
        return obs, done, infos, frames

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def _worker_main(conn, env_config: EnvConfig) -> None:
    torch.set_num_threads(1)
    runner = _EnvRunner(env_config)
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
    def __init__(self, env_config: EnvConfig) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, env_config), daemon=True)
        self.process.start()
        child.close()
        self._result = None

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

    def __init__(self, env_config: EnvConfig) -> None:
        self.runner = _EnvRunner(env_config)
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
    """

    def __init__(self, policy, env_config: EnvConfig | None = None, *, workers: int = 0,
                 temperature: float = 1.0, greedy: bool = False, seed: int = 0,
                 suggestion_fn: SuggestionFn | None = None) -> None:
        self.policy = policy
        self.env_config = env_config or EnvConfig()
        self.temperature = temperature
        self.greedy = greedy
        self.generator = torch.Generator().manual_seed(seed)
        self.suggestion_fn = suggestion_fn
        n = max(1, workers)
        self.workers = [(_ProcessWorker if workers > 0 else _LocalWorker)(self.env_config) for _ in range(n)]

    def __enter__(self) -> "RolloutEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for worker in self.workers:
            worker.close()
        self.workers = []

    def run(self, requests: list[EpisodeRequest], progress: Callable[[Episode], None] | None = None) -> list[Episode]:
        """Run every request; episodes come back in request order."""
        from agentic_vla.policy import collate

        pending = deque(enumerate(requests))
        results: list[Episode | None] = [None] * len(requests)
        # worker -> (request index, episode, last obs) while it runs an episode
        active: dict[int, tuple[int, Episode, dict | None]] = {}
        awaiting: dict[int, str] = {}  # worker -> "reset" | "chunk": a reply it still owes

        def start_next(w: int) -> None:
            if not pending:
                return
            index, request = pending.popleft()
            worker = self.workers[w]
            worker.send("reset", request.task_name, request.init_state_index, request.init_state,
                        request.record_frames)
            active[w] = (index, None, None)
            awaiting[w] = "reset"

        for w in range(len(self.workers)):
            start_next(w)

        while active:
            ready = self._ready(awaiting)
            needs_action = []
            for w in ready:
                kind = awaiting.pop(w)
                payload = self.workers[w].receive()
                index, episode, _ = active[w]
                request = requests[index]
                if kind == "reset":
                    obs, object_names, task_instruction, frames, _info = payload
                    episode = Episode(request, request.instruction or task_instruction, tuple(object_names))
                    episode.frames.extend(frames)
                    active[w] = (index, episode, obs)
                    needs_action.append(w)
                else:
                    obs, done, infos, frames = payload
                    episode.length += len(infos)
                    episode.step_infos.extend(infos)
                    episode.frames.extend(frames)
                    if episode.decisions:
                        episode.decisions[-1].n_executed = len(infos)
                    if done:
                        episode.success = bool(infos[-1]["success"])
                        results[index] = episode
                        del active[w]
                        if progress is not None:
                            progress(episode)
                        start_next(w)
                    else:
                        active[w] = (index, episode, obs)
                        needs_action.append(w)
            if needs_action:
                self._act(needs_action, active, awaiting, collate)
        return results  # type: ignore[return-value]

    def _ready(self, awaiting: dict[int, str]) -> list[int]:
        local = [w for w in awaiting if isinstance(self.workers[w], _LocalWorker)]
        if local:
            return local
        conns = {self.workers[w].conn: w for w in awaiting}
        return [conns[c] for c in wait(list(conns))]

    @torch.no_grad()
    def _act(self, worker_ids, active, awaiting, collate) -> None:
        episodes = [active[w][1] for w in worker_ids]
        observations = [active[w][2] for w in worker_ids]
        suggestions = None
        if self.suggestion_fn is not None:
            suggestions = [self.suggestion_fn(ep, obs) for ep, obs in zip(episodes, observations)]
        batch = collate(observations, [list(ep.object_names) for ep in episodes],
                        [ep.instruction for ep in episodes], suggestions)
        out = self.policy.act(batch, temperature=self.temperature, greedy=self.greedy, generator=self.generator)
        n_steps = int(getattr(self.policy.config, "n_action_steps", out.actions.shape[1]))
        actions = out.actions[:, :n_steps].cpu().numpy()
        tokens = out.tokens.cpu().numpy()
        log_probs = out.log_probs.cpu().numpy()
        for i, w in enumerate(worker_ids):
            episode = episodes[i]
            if episode.request.record:
                episode.decisions.append(Decision(
                    obs=observations[i], tokens=tokens[i], log_probs=log_probs[i], n_executed=0,
                    suggestion=None if suggestions is None else suggestions[i],
                ))
            self.workers[w].send("step_chunk", actions[i])
            awaiting[w] = "chunk"
