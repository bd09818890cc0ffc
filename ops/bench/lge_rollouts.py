"""Training-rollout success of one base with LGE's suggestions acted on, against none.

    python -m ops.bench.lge_rollouts --checkpoint runs/bench/_sft/<hash>/checkpoints/seed0
                                     [--task libero_10/0] [--iterations 2] [--max-steps 397]

GRPO learns from its training rollouts; if acting on suggestions makes them fail, LGE starves
every reward of successes. This runs the adapt flow's own training draw (its sampled placements,
groups, temperature and seeds, ``flows.adapt.group_requests``) once per mode, on the same
episodes: ``off`` (instruction only), and the scene critic's suggestions acted on at every query
(p = 1, the most LGE does; the adapt flow's p = p_max exp(-lambda R_bar) is 0.70-0.80 on
LIBERO-Long) with queries every 50 steps (the default) or every 8 (a suggestion then never
outlives the 8-step horizon that relabelling trains it for), or every 50 with each suggestion
held for 8 steps (``ExplorationConfig.hold``) and the instruction alone in between. Success is
the environment's own check, with 95% Wilson intervals; the phrases acted on are tallied by
their first words.
Embedded stand-ins: TinyVLA, the scene critic (privileged state, for a VLM), the rule decomposer.
"""

from __future__ import annotations

import argparse
from collections import Counter

# mode -> (steps between queries, steps a suggestion is held; None: until the next query); None: no LGE
MODES = {"off": None, "p=1, query every 50 steps": (50, None), "p=1, query every 8 steps": (8, None),
         "p=1, query every 50 steps, each held 8": (50, 8)}


def measure(checkpoint: str, task: str, interval: int | None, iterations: int, max_steps: int, workers: int,
            seed: int, grpo=None, hold: int | None = None) -> dict:
    """One mode's row: the adapt flow's training draw of ``iterations`` iterations on ``task``,
    suggestions acted on at every query every ``interval`` steps (None: none), each for ``hold``
    steps (None: until the next query)."""
    from agentic_vla.critics.exploration import ExplorationConfig
    from agentic_vla.policy import load_policy
    from agentic_vla.policy.protocol import follows_suggestions
    from agentic_vla.rl.capability import CapabilityTracker
    from agentic_vla.errors import ConfigError
    from agentic_vla.stats import rate_summary
    from flows.adapt import group_requests, iteration_seed, make_engine
    from flows.adapt_config import AdaptRunConfig
    from tasks.decompose import decompose_task

    explorer = None if interval is None else ExplorationConfig(p_max=1.0, lam=0.0, interval=interval, hold=hold)
    extra = {} if grpo is None else {"grpo": grpo}
    config = AdaptRunConfig(task=task, base_checkpoint=checkpoint, run_dir="unused", explorer=explorer,
                            use_memory=False, workers=workers, max_steps=max_steps, seed=seed, **extra)
    policy = load_policy(config.base_checkpoint)
    if explorer is not None and not follows_suggestions(policy):
        raise ConfigError(f"{checkpoint} was not trained to follow suggestions; train it with `agentic-vla sft --suggestions`")
    tracker = CapabilityTracker(decompose_task.fn(config.instruction, config.decomposer), config.reward.alpha)
    successes, episodes, acted, heads = 0, 0, 0, Counter()
    with make_engine(policy, config) as engine:
        for iteration in range(iterations):
            draw = iteration_seed(config.seed, iteration)
            for episode in engine.run(group_requests(config, tracker, iteration, draw),
                                      recent_reward=0.0 if explorer else None, seed=draw):
                successes += int(episode.success)
                episodes += 1
                acted += len(episode.suggestions)
                heads.update(" ".join(s.text.split()[:3]) for _, s in episode.suggestions)
    return {"query_interval": interval, "hold": hold, "success": rate_summary(successes, episodes),
            "suggestions_acted_per_episode": acted / episodes, "phrases_acted_on": dict(heads.most_common(8))}


def following(checkpoint: str, task: str, max_steps: int, n_states: int = 10) -> dict:
    """Share of first actions that move the suggested way (and with no or the opposite suggestion)."""
    from agentic_vla.envs import EnvConfig
    from agentic_vla.policy import load_policy
    from ops.bench.suggestion_direction import measure_suggestion_following

    overall = measure_suggestion_following(load_policy(checkpoint), [task], n_states=n_states,
                                           env_config=EnvConfig(max_steps=max_steps))["all"]["overall"]
    return {"suggested": overall["suggested"]["follow_first"], "opposite": overall["opposite"]["follow_first"],
            "instruction_only": overall["instruction_only"]["follow_first"], "n": overall["suggested"]["n"],
            "n_states": n_states}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a base trained with `agentic-vla sft --suggestions`")
    parser.add_argument("--task", default="libero_10/0")
    parser.add_argument("--iterations", type=int, default=2, help="training draws to run (32 episodes each)")
    parser.add_argument("--max-steps", type=int, default=397, help="the quick profile's cap on libero_10/0")
    parser.add_argument("--temperature", type=float, default=None, help="default: the recipe's")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/lge_rollouts/lge_rollouts.json")
    args = parser.parse_args()
    import dataclasses

    import torch

    from agentic_vla.rl.update import GRPOConfig
    from ops.bench.common import BenchmarkRecord

    torch.set_num_threads(1)
    record = BenchmarkRecord("lge_rollouts", notes="embedded stand-ins: TinyVLA (low-dim), scene critic, rule decomposer")
    record.settings = vars(args)
    grpo = GRPOConfig() if args.temperature is None else dataclasses.replace(GRPOConfig(), temperature=args.temperature)
    rows = []
    for mode, schedule in MODES.items():  # written after each mode, so a cut-off run keeps what it measured
        interval, hold = schedule or (None, None)
        rows.append({"mode": mode, **measure(args.checkpoint, args.task, interval, args.iterations, args.max_steps,
                                             args.workers, args.seed, grpo, hold)})
        print(rows[-1]["mode"], rows[-1]["success"], flush=True)
        record.results["rows"] = rows
        record.write(args.out, markdown=markdown(args, grpo.batch_size, rows, None))
    # the same base's following of suggested directions, beside its rollouts
    record.results["following"] = following(args.checkpoint, args.task, args.max_steps)
    record.write(args.out, markdown=markdown(args, grpo.batch_size, rows, record.results["following"]))


def markdown(args, batch_size: int, rows: list[dict], follow: dict | None) -> str:
    table = ["| mode | success | 95% CI | suggestions acted on per episode |", "|---|---|---|---|"]
    table += [f"| {r['mode']} | {r['success']['successes']}/{r['success']['episodes']} | "
              f"{r['success']['ci95'][0]:.2f}-{r['success']['ci95'][1]:.2f} | {r['suggestions_acted_per_episode']:.1f} |"
              for r in rows]
    phrases = [f"- {r['mode']}: " + ", ".join(f"\"{k} ...\" {v}" for k, v in r["phrases_acted_on"].items())
               for r in rows if r["phrases_acted_on"]]
    follow_line = ("" if follow is None else
                   f"\n\nThe same base's next action moves the suggested way on {follow['suggested']:.2f} of "
                   f"{follow['n']} probes (instruction only {follow['instruction_only']:.2f}, opposite "
                   f"{follow['opposite']:.2f}; `ops.bench.suggestion_direction.measure_suggestion_following`, "
                   f"{follow['n_states']} held-out initial states and their rollouts after 8 and 24 steps, six "
                   "directions, greedy).")
    return (f"# Training rollouts with and without LGE on {args.task} (embedded stand-ins)\n\n"
            + "\n".join(table) + "\n\nThe same episodes in every mode: the adapt flow's training draw "
            f"({args.iterations} iterations x {batch_size}), its temperature and seeds; base `{args.checkpoint}`.\n\n"
            "Phrases acted on (first three words):\n\n" + "\n".join(phrases) + follow_line + "\n")

if __name__ == "__main__":
    main()
