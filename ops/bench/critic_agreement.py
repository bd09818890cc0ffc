"""How well the learned progress critic agrees with the privileged-state critic.

    python -m ops.bench.critic_agreement [--tasks robosuite/lift,libero_object/0] [--train-demos 15]
        [--held-out 5] [--policy runs/bench-sft/demos50/seed0] [--policy-episodes 4] [--max-steps 120]

One learned critic (``agentic_vla.critics.learned_progress``) is trained on the first
``--train-demos`` expert demos of every task (``data/demos/lowdim``, collected if missing); both
critics then score the very same states, every ``--check-interval`` steps, of

* held-out expert episodes: the scripted expert run live from the initial states of the next
  ``--held-out`` demos, which the learned critic never saw;
* policy rollouts: ``--policy`` (a saved TinyVLA; an untrained one if the folder is missing, which
  the results say), from initial states no demo used (robosuite seeds 1000..; LIBERO's last fixed
  states), run by the RolloutEngine in its worker processes, with failures.

Both critics run inside the same worker through ``PairedCritic`` (the sub-goal list sent twice:
the first K answers are the state critic's, the last K the learned critic's), so they see the
same observations. Reported per task, source and sub-goal: Pearson r of the progress values, mean
absolute difference, and Pearson r of the per-check increments (the Delta_k that ARS rewards).
The state critic is exact by construction where it can ground a sub-goal: this measures how noisy
the observation-only signal is, not which is right. Writes
``results/critics/critic_agreement.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from agentic_vla.critics import CriticContext, StateProgressCritic
from agentic_vla.critics.learned_progress import LearnedCriticConfig, LearnedProgressCritic, train_progress_critic
from agentic_vla.subgoals import SubGoal
from ops.bench.common import BenchmarkRecord


class PairedCritic:
    """Benchmark-only: the state critic on the first half of the sub-goals, the learned one on the
    second half (the same sub-goals twice), so both score exactly the same states."""

    name = "paired (state | learned), benchmark only"
    requires_env = True

    def __init__(self, path: str) -> None:
        self.state = StateProgressCritic(use_text_encoder=False)
        self.learned = LearnedProgressCritic(path=path)

    def begin_episode(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> None:
        half = list(subgoals[:len(subgoals) // 2])
        self.state.begin_episode(context, half)
        self.learned.begin_episode(context, half)

    def progress(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> np.ndarray:
        half = list(subgoals[:len(subgoals) // 2])
        return np.concatenate([self.state.progress(context, half), self.learned.progress(context, half)])


def _pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 3 or a.std() < 1e-9 or b.std() < 1e-9:
        return None  # undefined when one side never moves
    return round(float(np.corrcoef(a, b)[0, 1]), 3)


def agreement(traces: list[np.ndarray], subgoals: Sequence[SubGoal]) -> dict:
    """traces: per episode (T, 2K) paired progress -> per sub-goal and overall agreement."""
    k = len(subgoals)
    values = np.concatenate(traces)
    deltas = np.concatenate([np.diff(t, axis=0) for t in traces if len(t) > 1])
    rows = {}
    for i, s in enumerate(subgoals):
        state, learned = values[:, i], values[:, k + i]
        rows[s.text] = {"pearson_r": _pearson(state, learned), "mean_abs_diff": round(float(np.abs(state - learned).mean()), 3),
                        "delta_pearson_r": _pearson(deltas[:, i], deltas[:, k + i]),
                        "state_mean": round(float(state.mean()), 3), "learned_mean": round(float(learned.mean()), 3)}
    state, learned = values[:, :k].reshape(-1), values[:, k:].reshape(-1)
    overall = {"pearson_r": _pearson(state, learned), "mean_abs_diff": round(float(np.abs(state - learned).mean()), 3),
               "delta_pearson_r": _pearson(deltas[:, :k].reshape(-1), deltas[:, k:].reshape(-1)),
               "checks": int(len(values)), "episodes": len(traces)}
    return {"overall": overall, "subgoals": rows}


def expert_traces(task: str, init_states: list[int], subgoals: list[SubGoal], critic: PairedCritic,
                  interval: int) -> tuple[list[np.ndarray], int]:
    from agentic_vla.envs import make_env
    from agentic_vla.experts import expert_for

    env = make_env(task)
    expert = expert_for(task)
    traces, successes = [], 0
    paired = subgoals + subgoals
    try:
        for index in init_states:
            obs, _ = env.reset(init_state_index=index)
            expert.reset(env, obs)
            critic.begin_episode(CriticContext.from_env(env, obs, 0), paired)
            rows, step, done = [critic.progress(CriticContext.from_env(env, obs, 0), paired)], 0, False
            while not done:
                obs, _r, terminated, truncated, _ = env.step(np.clip(expert.act(env, obs), -1, 1))
                step += 1
                done = terminated or truncated
                if step % interval == 0 or done:
                    rows.append(critic.progress(CriticContext.from_env(env, obs, step), paired))
            successes += int(terminated)
            traces.append(np.stack(rows))
    finally:
        env.close()
    return traces, successes


def policy_init_state(task: str, i: int, episodes: int) -> int:
    """Initial states no demo used: robosuite seeds from 1000, LIBERO's last fixed states."""
    from agentic_vla.envs import get_task

    n = get_task(task).n_init_states
    return 1000 + i if n is None else n - episodes + i


def policy_traces(policy, tasks: list[str], subgoals: dict, critic_dir: str, episodes: int, max_steps: int,
                  interval: int, workers: int) -> dict:
    from agentic_vla.critics import CriticConfig
    from agentic_vla.envs import EnvConfig
    from agentic_vla.rollout import EpisodeRequest, RolloutEngine

    config = CriticConfig(f"{__name__}:PairedCritic", {"path": critic_dir})
    requests = [EpisodeRequest(task, init_state_index=policy_init_state(task, i, episodes), tag=task,
                               subgoals=subgoals[task] * 2) for task in tasks for i in range(episodes)]
    with RolloutEngine(policy, EnvConfig(max_steps=max_steps), workers=workers, seed=0, critic=config,
                       check_interval=interval) as engine:
        done = engine.run(requests)
    out = {task: ([], 0) for task in tasks}
    for episode in done:
        traces, successes = out[episode.request.tag]
        traces.append(episode.progress.array())
        out[episode.request.tag] = (traces, successes + int(episode.success))
    return out


def markdown(results: dict, settings: dict) -> str:
    lines = ["| task | episodes | sub-goal | Pearson r | mean abs diff | r of increments | state mean | learned mean |",
             "|---|---|---|---|---|---|---|---|"]
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    for task, sources in results.items():
        for source, r in sources.items():
            o = r["overall"]
            label = f"{source}: {r['episodes']} ({r['successes']} succeeded)"
            lines.append(f"| {task} | {label} | **all** | {fmt(o['pearson_r'])} | {fmt(o['mean_abs_diff'])} | "
                         f"{fmt(o['delta_pearson_r'])} | | |")
            for text, s in r["subgoals"].items():
                lines.append(f"| | | {text} | {fmt(s['pearson_r'])} | {fmt(s['mean_abs_diff'])} | "
                             f"{fmt(s['delta_pearson_r'])} | {s['state_mean']:.2f} | {s['learned_mean']:.2f} |")
    lines += ["", f"Learned critic (demo-trained, observations only) vs the privileged-state critic (stand-in for "
              f"VLAC) on the same states, every {settings['check_interval']} steps. Trained on "
              f"{settings['train_demos']} expert demos per task; expert episodes from held-out initial states; "
              f"policy: {settings['policy']}. n/a: one critic constant on that sub-goal."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="robosuite/lift,libero_object/0")
    parser.add_argument("--train-demos", type=int, default=15)
    parser.add_argument("--held-out", type=int, default=5)
    parser.add_argument("--policy", default="runs/bench-sft/demos50/seed0")
    parser.add_argument("--policy-episodes", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--check-interval", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--demo-dir", default="data/demos")
    parser.add_argument("--out", default="results/critics/critic_agreement.json")
    args = parser.parse_args()

    import torch

    from agentic_vla.data import read_demos
    from agentic_vla.decomposers import RuleBasedDecomposer
    from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy, load_policy
    from tasks.collect import collect_demos

    torch.set_num_threads(1)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    record = BenchmarkRecord("critic_agreement", notes="learned (observations only) vs state (privileged) critic")
    n = args.train_demos + args.held_out
    train, held_out, subgoals = [], {}, {}
    for task in tasks:
        report = collect_demos(task, n, args.demo_dir, workers=1, progress=False)
        demos = read_demos(report.path, limit=n)
        train += demos[:args.train_demos]
        held_out[task] = [int(d.attrs["init_state_index"]) for d in demos[args.train_demos:]]
        subgoals[task] = RuleBasedDecomposer().decompose(demos[0].instruction)
    critic = train_progress_critic(train, LearnedCriticConfig())
    if Path(args.policy, "config.json").is_file():
        policy, policy_label = load_policy(args.policy).eval(), f"saved TinyVLA at {args.policy}"
    else:
        torch.manual_seed(0)
        policy, policy_label = TinyVLAPolicy(TinyVLAConfig()).eval(), "untrained TinyVLA (no saved policy found)"
    record.settings = {"tasks": tasks, "train_demos": args.train_demos, "held_out_expert_episodes": args.held_out,
                       "policy": policy_label, "policy_episodes": args.policy_episodes, "max_steps": args.max_steps,
                       "check_interval": args.check_interval, "learned_training": vars(critic.summary) | {"subgoals": None},
                       "learned_config": critic.config.to_dict(),
                       "policy_init_states": {t: [policy_init_state(t, i, args.policy_episodes)
                                                  for i in range(args.policy_episodes)] for t in tasks}}
    with tempfile.TemporaryDirectory() as tmp:
        critic_dir = str(critic.save(Path(tmp) / "critic"))
        paired = PairedCritic(critic_dir)
        results = {}
        for task in tasks:
            traces, ok = expert_traces(task, held_out[task], subgoals[task], paired, args.check_interval)
            results[task] = {"expert (held-out)": {**agreement(traces, subgoals[task]), "episodes": len(traces),
                                                   "successes": ok}}
        rollouts = policy_traces(policy, tasks, subgoals, critic_dir, args.policy_episodes, args.max_steps,
                                 args.check_interval, args.workers)
        for task, (traces, ok) in rollouts.items():
            results[task]["policy"] = {**agreement(traces, subgoals[task]), "episodes": len(traces), "successes": ok}
    record.results = results
    record.write(args.out, markdown=markdown(results, record.settings))
    print(markdown(results, record.settings))


if __name__ == "__main__":
    main()
