"""Greedy success of LIBERO checkpoints on the task's 50 fixed states against fresh placements.

    python -m ops.bench.state_split --task libero_goal/0 --checkpoint sft=DIR --checkpoint binary=DIR \\
        [--episodes 50] [--out results/state_split/NAME.json]

The benchmarks evaluate on LIBERO's fixed initial states while GRPO trains from placements that
LIBERO's own sampler draws (``train_states="sampled"``). This asks whether the two are
interchangeable for a given policy: each checkpoint runs greedily on the first ``--episodes``
fixed states and on as many fresh sampler placements seeded just past the training pool, so no
training group ever started from one of them. Each later checkpoint is compared with the first
(the base) on each set, with a 95% interval of the difference.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def held_out_placements(n: int) -> list[int]:
    """Sampler seeds for ``n`` fresh placements past every seed a training group may draw."""
    from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET
    from flows.adapt import SAMPLED_TRAIN_SEEDS

    start = SAMPLED_STATE_OFFSET + SAMPLED_TRAIN_SEEDS
    return list(range(start, start + n))


def compare(counts: dict[str, dict[str, int]], episodes: int) -> dict:
    """Per state set, each checkpoint's rate and its difference from the first checkpoint's."""
    from agentic_vla.stats import difference_interval, rate_summary

    names = list(counts)
    out: dict = {}
    for split in ("fixed", "sampled"):
        base = counts[names[0]][split]
        rows = {}
        for name in names:
            k = counts[name][split]
            row = rate_summary(k, episodes)
            if name != names[0]:
                low, high = difference_interval(k, episodes, base, episodes)
                row["minus_first"] = {"diff": (k - base) / episodes, "ci95": [round(low, 4), round(high, 4)],
                                      "verdict": "higher" if low > 0 else "lower" if high < 0 else "within"}
            rows[name] = row
        out[split] = rows
    return out


def markdown(results: dict) -> str:
    names = list(results["by_split"]["fixed"])
    lines = [f"# Fixed states against fresh placements: {results['task']}", "",
             f"| checkpoint | {results['episodes']} fixed states | {results['episodes']} fresh placements |",
             "|---|---|---|"]
    for name in names:
        cells = []
        for split in ("fixed", "sampled"):
            row = results["by_split"][split][name]
            cell = f"{row['successes']}/{row['episodes']} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]"
            if "minus_first" in row:
                m = row["minus_first"]
                cell += f"; {m['diff']:+.2f} [{m['ci95'][0]:+.2f}, {m['ci95'][1]:+.2f}] {m['verdict']}"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", f"Greedy; differences against `{names[0]}` on the same set. Fresh placements: LIBERO's "
              f"sampler seeded from {results['sampled_seeds'][0]} on, past the training pool. Embedded stand-in: "
              "TinyVLA on low-dim observations; success from the environment's own check."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True)
    parser.add_argument("--checkpoint", action="append", required=True, metavar="NAME=DIR",
                        help="a policy directory; repeat it, the first is the base the others are compared with")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    from agentic_vla.envs import EnvConfig, get_task
    from agentic_vla.errors import ConfigError
    from agentic_vla.policy import load_policy
    from agentic_vla.rollout import EpisodeRequest, RolloutEngine
    from ops.bench.common import BenchmarkRecord
    from tasks.evaluate import evaluation_init_states

    spec = get_task(args.task)
    if spec.n_init_states is None:
        raise SystemExit(f"state_split: {args.task} has no fixed initial states (a LIBERO task does)")
    pairs = [c.split("=", 1) for c in args.checkpoint]
    if any(len(p) != 2 or not p[0] for p in pairs):
        raise SystemExit("state_split: write each --checkpoint as NAME=DIR")
    episodes = min(args.episodes, spec.n_init_states)  # greedy on a repeated fixed state repeats its episode
    states = {"fixed": evaluation_init_states(args.task, episodes), "sampled": held_out_placements(episodes)}
    requests = [EpisodeRequest(args.task, i, tag=split) for split, indices in states.items() for i in indices]
    record = BenchmarkRecord("state_split", notes="embedded stand-in: TinyVLA, low-dim; greedy")
    record.settings.update(vars(args))
    counts: dict[str, dict[str, int]] = {}
    for name, directory in pairs:
        try:
            policy = load_policy(directory)
        except (OSError, ConfigError) as exc:
            raise SystemExit(f"state_split: cannot load {name} from {directory}: {exc}") from None
        policy.eval()
        started = time.perf_counter()
        with RolloutEngine(policy, EnvConfig(), workers=args.workers, greedy=True, seed=0, evaluation=True) as engine:
            runs = engine.run(requests)
        counts[name] = {split: sum(bool(e.success) for e in runs if e.request.tag == split) for split in states}
        print(f"{name}: {counts[name]} of {episodes} each ({time.perf_counter() - started:.0f} s)", flush=True)
    record.results.update({"task": args.task, "episodes": episodes, "checkpoints": dict(pairs),
                           "sampled_seeds": [states["sampled"][0], states["sampled"][-1]],
                           "by_split": compare(counts, episodes),
                           "stand_in": "TinyVLA (embedded, low-dim observations), not OpenVLA-OFT"})
    out = Path(args.out or f"results/state_split/{spec.slug}.json")
    record.write(out, markdown=markdown(record.results))
    print(markdown(record.results))


if __name__ == "__main__":
    main()
