"""Stage: evaluate a policy's success rate over fixed initial states.

Success is always the environment's own check, never a critic. LIBERO tasks are evaluated on
their fixed initial states 0..M-1 (all 50 by default, as in the paper); robosuite tasks on
placement seeds from 100000 on, disjoint from the seeds demos are collected on. LIBERO training
starts from sampled placements (``init_state_index >= SAMPLED_STATE_OFFSET``), which no
evaluation uses.
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from prefect import task
from prefect.cache_policies import NO_CACHE
from agentic_vla.envs import EnvConfig, get_task
from agentic_vla.errors import ConfigError
from agentic_vla.progress import bar as progress_bar
from agentic_vla.rollout import EpisodeRequest, RolloutEngine
from tasks.artifacts import publish_media, publish_table

ROBOSUITE_EVAL_SEED_OFFSET = 100_000


@dataclass
class TaskEvaluation:
    task_name: str
    instruction: str
    init_states: list[int]
    successes: list[bool]
    lengths: list[int]
    video: str | None = None

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0


@dataclass
class Evaluation:
    checkpoint: str
    tasks: list[TaskEvaluation] = field(default_factory=list)
    wall_time_s: float = 0.0
    env_steps: int = 0

    def to_dict(self) -> dict:
        return {"checkpoint": self.checkpoint, "wall_time_s": self.wall_time_s, "env_steps": self.env_steps,
                "tasks": [dict(asdict(t), success_rate=t.success_rate) for t in self.tasks]}

    @classmethod
    def from_dict(cls, data: dict) -> "Evaluation":
        """The inverse of ``to_dict`` (what a Prefect task returns and eval JSON files hold)."""
        names = ("task_name", "instruction", "init_states", "successes", "lengths", "video")
        return cls(data["checkpoint"], [TaskEvaluation(**{n: t[n] for n in names}) for t in data["tasks"]],
                   data["wall_time_s"], data["env_steps"])


def evaluation_init_states(task_name: str, n_episodes: int) -> list[int]:
    spec = get_task(task_name)
    if spec.n_init_states is None:
        return list(range(ROBOSUITE_EVAL_SEED_OFFSET, ROBOSUITE_EVAL_SEED_OFFSET + n_episodes))
    return [i % spec.n_init_states for i in range(n_episodes)]


def write_gif(frames: list[np.ndarray], path: Path, fps: int = 20) -> Path:
    import imageio.v2 as imageio
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [np.asarray(f) for f in frames[::2]], duration=2.0 / fps, loop=0)
    return path


def evaluate_policy(policy, task_names: list[str], n_episodes: int = 50, env_config: EnvConfig | None = None,
                    workers: int = 0, greedy: bool = True, temperature: float = 1.0, seed: int = 0,
                    video_dir: str | Path | None = None, checkpoint: str = "", progress: bool = True,
                    engine: RolloutEngine | None = None, desc: str = "evaluate",
                    init_states: dict[str, list[int]] | None = None) -> Evaluation:
    """Run ``n_episodes`` per task and report success per episode (greedy decoding by default,
    as OpenVLA's LIBERO evaluation does). Never with language-guided exploration: the engine is an
    evaluation engine, which refuses explorers and suggestions, and this function takes none.

    ``engine``: run on that live engine's workers (and the environments they keep) instead of
    starting new ones, ``policy`` standing in for its own for this call; its critic and explorer
    sit out (``RolloutEngine.run(evaluation=True)``). Greedy episodes are the same either way;
    sampled ones draw from (``seed``, request) there, from (``seed``, 0, request) on a new engine.

    ``init_states``: task -> the initial states to run instead of its held-out evaluation states
    (``n_episodes`` is then ignored for it). A diagnostic, e.g. a base on its demos' own start
    states (``ops.bench.bc_generalisation``); a protocol's evaluation never passes it."""
    torch.set_num_threads(1)
    env_config = env_config or EnvConfig()
    record_video = video_dir is not None and env_config.use_camera
    requests = []
    for name in task_names:
        indices = (init_states or {}).get(name) or evaluation_init_states(name, n_episodes)
        for k, index in enumerate(indices):
            requests.append(EpisodeRequest(name, index, record_frames=record_video and k == 0, tag=name))
    start = time.perf_counter()
    bar = progress_bar(total=len(requests), desc=desc, disable=not progress, unit="episode")
    # policies behind the protocol need only eval(); torch modules also carry a training mode
    was_training = getattr(policy, "training", None)
    policy.eval()
    if engine is None:
        with RolloutEngine(policy, env_config, workers=workers, temperature=temperature, greedy=greedy, seed=seed,
                           evaluation=True) as fresh:
            episodes = fresh.run(requests, progress=lambda ep: bar.update(1))
    else:
        if engine.env_config != env_config:
            raise ConfigError(f"evaluate_policy: the engine's environments are built with {engine.env_config}, "
                              f"not the {env_config} asked for")
        own = engine.policy
        engine.policy = policy
        try:
            episodes = engine.run(requests, progress=lambda ep: bar.update(1), seed=seed, evaluation=True,
                                  greedy=greedy, temperature=temperature)
        finally:
            engine.policy = own
            # A caller may pass the learner's own policy: it must find its mode as it left it.
            if was_training is not None:
                policy.train(was_training)
    bar.close()
    result = Evaluation(checkpoint=checkpoint, wall_time_s=time.perf_counter() - start,
                        env_steps=int(sum(e.length for e in episodes)))
    for name in task_names:
        mine = [e for e in episodes if e.request.tag == name]
        evaluation = TaskEvaluation(name, get_task(name).instruction, [e.request.init_state_index for e in mine],
                                    [e.success for e in mine], [e.length for e in mine])
        if record_video and mine[0].frames:
            evaluation.video = str(write_gif(mine[0].frames, Path(video_dir) / f"{get_task(name).slug}.gif"))
        result.tasks.append(evaluation)
    return result


def summarize_over_seeds(evaluations: list[Evaluation]) -> list[dict]:
    """Per task: success rate of each seed, then mean and (population) std over seeds."""
    rows = []
    for i, first in enumerate(evaluations[0].tasks):
        rates = [ev.tasks[i].success_rate for ev in evaluations]
        rows.append({
            "task": first.task_name,
            "instruction": first.instruction,
            "episodes_per_seed": len(first.successes),
            "seeds": len(rates),
            "success_rate_mean": statistics.fmean(rates),
            "success_rate_std": statistics.pstdev(rates) if len(rates) > 1 else 0.0,
            "per_seed": rates,
        })
    return rows


@task(name="evaluate-policy", cache_policy=NO_CACHE, task_run_name="evaluate {checkpoint}")
def evaluate_policy_task(checkpoint: str, task_names: list[str], n_episodes: int, env_config: EnvConfig,
                         workers: int, output_path: str, greedy: bool = True, seed: int = 0,
                         engine: RolloutEngine | None = None, temporal_ensemble: float | None = None) -> dict:
    """``evaluate_policy`` of the checkpoint, written to ``output_path`` and published; ``engine``:
    a live engine to run on (``workers`` is then the engine's); ``temporal_ensemble``: ACT's
    coefficient, the policy asked every step (None: its chunks as trained)."""
    from agentic_vla.policy import load_policy
    from agentic_vla.policy.temporal_ensemble import ask_every_step

    policy = ask_every_step(load_policy(checkpoint), temporal_ensemble)
    video_dir = Path(output_path).parent / "videos" if env_config.use_camera else None
    evaluation = evaluate_policy(policy, task_names, n_episodes, env_config, workers, greedy=greedy,
                                 seed=seed, video_dir=video_dir, checkpoint=checkpoint, engine=engine,
                                 desc=f"evaluate {Path(output_path).stem.removeprefix('eval_')}")  # e.g. "evaluate before"
    Path(output_path).parent.mkdir(parents=True, exist_ok=True)
    Path(output_path).write_text(json.dumps(evaluation.to_dict(), indent=2))
    publish_table([{"task": t.task_name, "success_rate": t.success_rate, "episodes": len(t.successes),
                    "mean_length": float(np.mean(t.lengths))} for t in evaluation.tasks],
                  f"eval-{Path(checkpoint).name}", f"success per task, {checkpoint}")
    for t in evaluation.tasks:
        if t.video:
            publish_media(t.video, f"video-{get_task(t.task_name).slug}", f"rollout: {t.instruction}", mime="image/gif")
    return evaluation.to_dict()
