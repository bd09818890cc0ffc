"""Suggestion following: does a suggestion in the prompt move the policy's next action its way?

    agentic-vla bench suggestions --profile quick|paper [--seeds N]

LGE only helps if the policy acts on the exploration critic's words. This protocol wraps
``ops.bench.suggestion_direction.measure_suggestion_following`` (see its docstring for the probe):
per seed, three SFT bases that differ only in how their demos teach suggestions (``plain``: no
suggestion ever; ``relabel``: ``RELABEL_FRACTION`` of the samples carry a hindsight suggestion;
``recipe``: the same relabelling over perturbed demos with counterfactual branches, the recipe of
docs/lge.md and ``agentic-vla sft --suggestions``) are probed on held-out initial states of the
protocol's tasks (LIBERO-Long) and on the states their own greedy instruction-only rollouts reach.
The metric is the share of first actions whose translation has a positive projection on the
suggested direction, under four prompts (instruction only, the suggestion, the opposite
suggestion, perpendicular ones), pooled over the
six directions; ``gain`` = suggested - instruction only. Mean and std over seeds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from ops.bench.protocols.base import (SUITE_LABELS, BenchContext, _read_json, _write_json, bar_plot, sft_base,
                                      summarise, write_results)

RELABEL_FRACTION = 0.5
RECIPE_BRANCHES = 2  # branch points per perturbed demo, as `agentic-vla sft --suggestions` uses


@dataclass(frozen=True)
class Variant:
    """How an SFT base learns (or not) to follow suggestions."""
    suggestion_fraction: float
    perturbation: dict | None = None  # PerturbationConfig fields; None: the plain expert's demos


VARIANTS = {"plain": Variant(0.0),
            "relabel": Variant(RELABEL_FRACTION),
            "recipe": Variant(RELABEL_FRACTION, {"branches": RECIPE_BRANCHES})}
CONDITIONS = ("instruction_only", "suggested", "opposite", "orthogonal", "gain")
METRIC = "follow_first"
ROLLOUT_STEPS = (8, 24)


def plan(profile) -> int:
    tasks = profile.tasks(profile.long_suite)
    probe = profile.eval_episodes * max(ROLLOUT_STEPS) * len(tasks)  # instruction-only probe rollouts
    demos = profile.demos_for(profile.long_suite) * sum(profile.episode_steps(t) for t in tasks)
    # the recipe's perturbed demos: the expert's episode plus RECIPE_BRANCHES counterfactual branches each
    return probe * len(VARIANTS) * len(profile.seeds) + demos * (2 + RECIPE_BRANCHES)


def rollout_steps(max_steps: int | None) -> tuple[int, ...]:
    """The probe's rollout depths that fit the episode cap (the cap itself when none does)."""
    return tuple(s for s in ROLLOUT_STEPS if max_steps is None or s <= max_steps) or (max_steps,)


@task(name="suggestion-following", cache_policy=NO_CACHE, task_run_name="suggestion following {checkpoint}")
def suggestion_following_task(checkpoint: str, tasks: list[str], n_states: int, max_steps: int | None) -> dict:
    import torch

    from agentic_vla.envs import EnvConfig
    from agentic_vla.policy import load_policy
    from ops.bench.suggestion_direction import measure_suggestion_following

    torch.set_num_threads(1)
    return measure_suggestion_following(load_policy(checkpoint), list(tasks), n_states=n_states,
                                        rollout_steps=rollout_steps(max_steps), env_config=EnvConfig(max_steps=max_steps))


def measure(ctx: BenchContext) -> dict:
    profile = ctx.profile
    tasks = profile.tasks(profile.long_suite)
    cap = min((c for c in (profile.step_cap(t) for t in tasks) if c is not None), default=None)
    overall: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for seed in ctx.seeds:
        for variant, spec in VARIANTS.items():
            base = sft_base(ctx, tasks, profile.demos_for(profile.long_suite), seed,
                            train={"suggestion_fraction": spec.suggestion_fraction} if spec.suggestion_fraction else None,
                            perturbation=spec.perturbation)
            path = ctx.work_dir / "following" / variant / f"seed{seed}.json"
            settings = {"checkpoint": base, "tasks": tasks, "n_states": profile.eval_episodes, "max_steps": cap}
            cached = _read_json(path)
            if cached is None or cached.get("settings") != settings:
                cached = {"settings": settings,
                          "following": suggestion_following_task(base, tasks, profile.eval_episodes, cap)}
                _write_json(path, cached)
            overall[variant].append(cached["following"]["all"]["overall"])
    rows = []
    for variant in VARIANTS:
        for condition in CONDITIONS:
            rows.append({"variant": variant, **asdict(VARIANTS[variant]), "condition": condition,
                         "value": summarise(o[condition][METRIC] for o in overall[variant])})
    return {"rows": rows, "metric": f"{METRIC}: share of first actions whose translation has a positive projection "
                                    "on the suggested direction (gain: suggested - instruction only)",
            "tasks": tasks, "suite": profile.long_suite, "rollout_steps": list(rollout_steps(cap))}


# Pooled over the six directions, each action is scored along d and -d alike, so these columns
# carry no information: instruction_only and orthogonal are 0.50, opposite is 1 - suggested.
FIXED_BY_CONSTRUCTION = ("instruction_only", "opposite", "orthogonal")
SHOWN = tuple(c for c in CONDITIONS if c not in FIXED_BY_CONSTRUCTION)


def markdown(payload: dict) -> str:
    lines = [f"# Suggestion following: {SUITE_LABELS.get(payload['suite'], payload['suite'])}", "",
             "| SFT variant | " + " | ".join(SHOWN) + " |", "|---|" + "---|" * len(SHOWN)]
    for variant in dict.fromkeys(r["variant"] for r in payload["rows"]):
        cells = {r["condition"]: r["value"] for r in payload["rows"] if r["variant"] == variant}
        lines.append(f"| {variant} | " + " | ".join(
            "n/a" if cells[c]["mean"] is None else f"{cells[c]['mean']:+.2f} ± {cells[c]['std']:.2f}"
            if c == "gain" else f"{cells[c]['mean']:.2f} ± {cells[c]['std']:.2f}" for c in SHOWN) + " |")
    lines += ["", "Not shown, fixed by construction when pooled over the six directions (each action is scored "
              "along d and along -d): instruction_only and orthogonal are 0.50 and opposite is 1 - suggested, so "
              "gain is suggested - 0.50 (the JSON keeps all four)."]
    lines += ["", f"Metric: {payload['metric']}; mean ± std over seeds, pooled over six directions, held-out initial "
              f"states and the states the policy's own rollout reaches after {payload['rollout_steps']} steps, on "
              f"{', '.join(payload['tasks'])}. plain: SFT on the expert's demos, no suggestion; relabel: the same demos with "
              f"{RELABEL_FRACTION} of the samples carrying a hindsight suggestion; recipe: relabelled perturbed demos "
              f"with {RECIPE_BRANCHES} counterfactual branch points each (docs/lge.md). 0.5 is chance for a policy that "
              "ignores the suggestion's direction."]
    return "\n".join(lines) + "\n"


def plot(payload: dict, path: Path) -> Path:
    """Bars of the one informative share, ``suggested``, per SFT variant; the columns fixed by
    construction are left out as in the table (0.50 is chance)."""
    shown = [c for c in SHOWN if c != "gain"]  # gain is a difference, on another scale
    variants = list(dict.fromkeys(r["variant"] for r in payload["rows"]))
    series = {c: [next(r["value"] for r in payload["rows"] if r["variant"] == v and r["condition"] == c)
                  for v in variants] for c in shown}
    return bar_plot(variants, series, path, "share of first actions following (%)",
                    title="suggested direction, per SFT variant (50% is chance)")


@flow(name="bench-suggestions", log_prints=True, validate_parameters=False)
def suggestions_flow(ctx: BenchContext) -> dict:
    payload = measure(ctx)
    figure = plot(payload, ctx.work_dir / "suggestions.png")
    write_results(ctx, payload, markdown(payload), {"following": figure})
    return payload


def run(ctx: BenchContext) -> dict:
    return suggestions_flow(ctx)


if __name__ == "__main__":  # re-plot a results file without measuring again
    import argparse
    import json

    parser = argparse.ArgumentParser(description="Re-plot the suggestions protocol's figure from its JSON.")
    parser.add_argument("json", nargs="?", default="results/suggestions/suggestions.json")
    parser.add_argument("--out", default="results/suggestions/suggestions_following.png")
    args = parser.parse_args()
    print(plot(json.loads(Path(args.json).read_text())["results"], Path(args.out)))
