"""Table 4 (sample efficiency): iterations and rollouts until a target success rate on LIBERO-Long.

    agentic-vla bench efficiency --profile quick|paper [--seeds N]

Arms, each run for the profile's iteration budget from the same SFT base: ``binary`` (GRPO,
binary reward, no LGE, no EM), ``progress`` (GRPO on the summed progress reward, no LGE, no EM)
and ``full`` (ARS + LGE + EM; the memory is a curriculum over the protocol's tasks as in ``main``).

Criterion: periodic greedy evaluation. Every ``EVAL_EVERY`` iterations (and at the last) the
run's checkpoint is evaluated greedily, instruction only, on the profile's evaluation episodes
(LIBERO's fixed states; training starts from sampled placements, so never from these), success
from the environment's own check. The target is relative to the base: halfway from the SFT
base's greedy success on the task (same states, same seed) to 1 (``target_for``), so that a
weak and a strong base are asked for the same share of what they miss. A run reaches the target
at the first evaluated iteration whose success is at least the target; iterations to target =
that iteration's number, rollouts = iterations x batch_size (evaluation episodes are not
training rollouts and are not counted). Training-rollout success is kept beside it (``curve``).

A run that never reaches the target within the budget is censored: reported as "> budget", never
as the budget. Means are over the runs that reached it; the ratio vs binary is exact only when
every run of both arms reached the target, otherwise a bound (binary censored: a lower bound
budget / mean; the arm censored: an upper bound).
"""

from __future__ import annotations

import statistics
from pathlib import Path

from prefect import flow

from ops.bench.protocols.base import (ARMS, SUITE_LABELS, BenchContext, adapt_arm, evaluate_arm, fmt, fmt_rate, RATE_CAPTION, sft_base,
                                      summarise, warm_started, write_results)

EVAL_EVERY = 5  # iterations between greedy evaluations of a run's checkpoint
EFFICIENCY_ARMS = ("binary", "progress", "full")
ARM_LABELS = {"binary": "GRPO, binary reward", "progress": "GRPO, progress reward", "full": "Agentic-VLA (full)"}
CRITERION = (f"greedy success of the checkpoint every {EVAL_EVERY} iterations (environment check, evaluation states) "
             ">= the target: the SFT base's greedy success + half of what it misses")


def target_for(base_success: float) -> float:
    """Halfway from the base's success to 1: base + (1 - base) / 2."""
    return base_success + (1.0 - base_success) / 2.0


def eval_iterations(iterations: int) -> list[int]:
    """The iterations whose checkpoints are evaluated: every ``EVAL_EVERY``, and the last."""
    points = list(range(EVAL_EVERY, iterations + 1, EVAL_EVERY))
    return points if points and points[-1] == iterations else [*points, iterations]


def plan(profile) -> int:
    steps = 0
    tasks = profile.tasks(profile.long_suite)
    for task in tasks:
        evals = 1 + len(EFFICIENCY_ARMS) * len(eval_iterations(profile.iterations))  # the base, then each arm
        per_seed = len(EFFICIENCY_ARMS) * profile.iterations * profile.batch_size + evals * profile.eval_episodes
        steps += (per_seed * len(profile.seeds) + profile.demos_for(profile.long_suite)) * profile.episode_steps(task)
    return steps


def first_reaching(curve: list[tuple[int, float]], target: float) -> int | None:
    """The first evaluated iteration (1-based count of iterations done) whose success is >= ``target``."""
    for iteration, success in curve:
        if success >= target:
            return int(iteration)
    return None


def ratio_vs_binary(binary: dict, arm: dict, budget: int) -> dict:
    """How many times fewer iterations than binary the arm needed: exact when every run of both
    reached the target, a bound when one arm never did (a censored run needed > budget)."""
    b_all, a_all = binary["n"] == len(binary["values"]), arm["n"] == len(arm["values"])
    if b_all and a_all and binary["n"] and arm["n"]:
        return {"value": binary["mean"] / arm["mean"], "bound": "exact"}
    if binary["n"] == 0 and a_all and arm["n"]:  # binary needed > budget everywhere
        return {"value": budget / arm["mean"], "bound": "lower"}
    if arm["n"] == 0 and b_all and binary["n"]:  # the arm needed > budget everywhere
        return {"value": binary["mean"] / budget, "bound": "upper"}
    return {"value": None, "bound": "unknown"}


def greedy_curve(ctx: BenchContext, arm: str, task: str, seed: int, result: dict) -> list[tuple[int, float]]:
    """(iterations done, greedy success) at ``eval_iterations``; the last is the run's own final evaluation."""
    curve = []
    for k in eval_iterations(ctx.profile.iterations):
        if k == ctx.profile.iterations:
            curve.append((k, float(result["success_after"])))
            continue
        checkpoint = str(Path(result["run_dir"]) / "iterations" / f"{k:04d}" / "policy")
        curve.append((k, evaluate_arm(ctx, f"{arm}-it{k:04d}", checkpoint, [task], seed)["tasks"][task]))
    return curve


def measure(ctx: BenchContext) -> dict:
    profile = ctx.profile
    tasks = profile.tasks(profile.long_suite)
    runs = {arm: [] for arm in EFFICIENCY_ARMS}  # one entry per (seed, task)
    for seed in ctx.seeds:
        base = sft_base(ctx, tasks, profile.demos_for(profile.long_suite), seed)
        base_success = evaluate_arm(ctx, "sft", base, tasks, seed)["tasks"]
        for task in tasks:
            target = target_for(base_success[task])
            for arm in EFFICIENCY_ARMS:
                extra = {"memory": str(ctx.memory_dir("full", seed))} if arm == "full" else {}
                result = adapt_arm(ctx, arm, task, base, seed, **ARMS[arm], **extra)
                curve = greedy_curve(ctx, arm, task, seed, result)
                runs[arm].append({"seed": seed, "task": task, "base_success": base_success[task], "target": target,
                                  "iterations_to_target": first_reaching(curve, target),
                                  "warm_started": warm_started(result),
                                  "success_after": result["success_after"], "greedy_curve": curve,
                                  "curve": [row.get("rollout/success_rate") for row in result["metrics"]]})
    budget = profile.iterations
    rows = []
    summaries = {arm: summarise(r["iterations_to_target"] for r in runs[arm]) for arm in EFFICIENCY_ARMS}
    for arm in EFFICIENCY_ARMS:
        its = summaries[arm]
        rollouts = summarise(None if v is None else v * profile.batch_size for v in its["values"])
        rows.append({"arm": arm, "label": ARM_LABELS[arm], "iterations_to_target": its,
                     "rollouts_to_target": rollouts, "reached": {"runs": its["n"], "of": len(its["values"])},
                     "ratio_vs_binary": ratio_vs_binary(summaries["binary"], its, budget),
                     "success_after": summarise(r["success_after"] for r in runs[arm]), "runs": runs[arm]})
    targets = [r["target"] for r in runs["binary"]]
    return {"rows": rows, "target_success": statistics.fmean(targets) if targets else None,
            "targets": {f"{r['task']} seed {r['seed']}": round(r["target"], 4) for r in runs["binary"]},
            "eval_every": EVAL_EVERY, "eval_episodes": profile.eval_episodes,
            "criterion": CRITERION, "budget_iterations": budget,
            "budget_rollouts": budget * profile.batch_size, "batch_size": profile.batch_size, "tasks": tasks,
            "suite": profile.long_suite,
            "full_warm_starts": {"warm": sum(r["warm_started"] for r in runs["full"]), "runs": len(runs["full"])},
            "curriculum": "full arm: the tasks in registry order, one memory per seed growing as it goes (task i "
                          "warm-starts from tasks < i; with a single task the memory stays empty)"}


def _cell(summary: dict, budget: int) -> str:
    if summary["n"] == 0:
        return f"> {budget} (not reached)"
    text = f"{summary['mean']:.1f} ± {summary['std']:.1f}"
    censored = len(summary["values"]) - summary["n"]
    return text + (f" ({censored} run(s) > {budget})" if censored else "")


def markdown(payload: dict) -> str:
    budget, rollout_budget = payload["budget_iterations"], payload["budget_rollouts"]
    lines = [f"# Sample efficiency (Table 4): {SUITE_LABELS.get(payload['suite'], payload['suite'])}", "",
             "| arm | iterations to target | rollouts to target | reached | speed-up vs binary | success after budget |",
             "|---|---|---|---|---|---|"]
    for r in payload["rows"]:
        ratio = r["ratio_vs_binary"]
        ratio_text = ("n/a" if ratio["value"] is None else
                      f"{ratio['value']:.2f}x" if ratio["bound"] == "exact" else
                      f"{'≥' if ratio['bound'] == 'lower' else '≤'} {ratio['value']:.2f}x")
        lines.append(f"| {r['label']} | {_cell(r['iterations_to_target'], budget)} | "
                     f"{_cell(r['rollouts_to_target'], rollout_budget)} | {r['reached']['runs']}/{r['reached']['of']} | "
                     f"{ratio_text} | {fmt_rate(r['success_after'], payload.get('eval_episodes') or payload.get('eval_episodes_per_task'), n_tasks=len(payload['tasks']))} |")
    targets = ", ".join(f"{k}: {v:.2f}" for k, v in payload.get("targets", {}).items())
    lines += ["", f"Target: {payload['criterion']} ({targets}; {payload.get('eval_episodes')} evaluation episodes "
              f"per point). Budget {budget} iterations x {payload['batch_size']} rollouts; runs "
              "that never reach the target are censored (\"> budget\"), and means are over the runs that reached it. "
              f"Tasks: {', '.join(payload['tasks'])}. Success after budget: instruction-only evaluation, in {RATE_CAPTION}.",
              f"EM curriculum: {payload['curriculum']}; full-method runs that warm-started: "
              f"{payload['full_warm_starts']['warm']}/{payload['full_warm_starts']['runs']}."]
    return "\n".join(lines) + "\n"


def plot(payload: dict, path: Path) -> Path:
    from agentic_vla.plots import saved_figure
    import numpy as np

    with saved_figure(path, 1, 2, figsize=(10, 3.4), sharey=True) as (fig, (ax_eval, ax_train)):
        for r in payload["rows"]:
            evals = [c["greedy_curve"] for c in r["runs"] if c.get("greedy_curve")]
            if evals:
                n = min(len(c) for c in evals)
                xs = [evals[0][i][0] * payload["batch_size"] for i in range(n)]
                ax_eval.plot(xs, np.mean([[p[1] for p in c[:n]] for c in evals], axis=0), marker="o", ms=3, label=r["label"])
            curves = [c["curve"] for c in r["runs"] if c["curve"]]
            if curves:
                n = min(len(c) for c in curves)
                ax_train.plot(np.arange(1, n + 1) * payload["batch_size"], np.mean([c[:n] for c in curves], axis=0),
                              marker="o", ms=3, label=r["label"])
        if payload.get("target_success") is not None:
            ax_eval.axhline(payload["target_success"], color="grey", ls="--", lw=1, label="target (mean over runs)")
        ax_eval.set(xlabel="training rollouts", ylabel="success", ylim=(0, 1), title="greedy evaluation (the criterion)")
        ax_train.set(xlabel="training rollouts", title="training rollouts (sampled)")
        ax_eval.legend(fontsize=8)
    return path


@flow(name="bench-efficiency", log_prints=True, validate_parameters=False)
def efficiency_flow(ctx: BenchContext) -> dict:
    payload = measure(ctx)
    figure = plot(payload, ctx.work_dir / "efficiency_curves.png")
    write_results(ctx, payload, markdown(payload), {"curves": figure})
    return payload


def run(ctx: BenchContext) -> dict:
    return efficiency_flow(ctx)
