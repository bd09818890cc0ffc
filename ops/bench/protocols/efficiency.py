"""Table 4 (sample efficiency): iterations and rollouts until a target success rate on LIBERO-Long.

    agentic-vla bench efficiency --profile quick|paper [--seeds N]

Arms, each run for the profile's iteration budget from the same SFT base: ``binary`` (GRPO,
binary reward, no LGE, no EM), ``progress`` (GRPO on the summed progress reward, no LGE, no EM)
and ``full`` (ARS + LGE + EM; the memory is a curriculum over the protocol's tasks as in ``main``).

Criterion: the *training-rollout* success rate (``rollout/success_rate`` of each iteration's
``batch_size`` rollouts, the environment's own check), no separate periodic evaluation: it costs
nothing extra and is what a practitioner watching training sees. A run reaches the target at the
first iteration whose training-rollout success rate is at least ``TARGET_SUCCESS``; iterations
to target = that iteration's number (1-based), rollouts = iterations x batch_size. For the full
method those rollouts include LGE's suggestions (that is the method's training signal), so its
criterion is met under guidance; the adapted policy's instruction-only success is reported
next to it (``success_after``).

A run that never reaches the target within the budget is censored: reported as "> budget", never
as the budget. Means are over the runs that reached it; the ratio vs binary is exact only when
every run of both arms reached the target, otherwise a bound (binary censored: a lower bound
budget / mean; the arm censored: an upper bound).
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from ops.bench.protocols.base import (ARMS, SUITE_LABELS, BenchContext, adapt_arm, fmt, sft_base, summarise,
                                      warm_started, write_results)

TARGET_SUCCESS = 0.5
EFFICIENCY_ARMS = ("binary", "progress", "full")
ARM_LABELS = {"binary": "GRPO, binary reward", "progress": "GRPO, progress reward", "full": "Agentic-VLA (full)"}
CRITERION = ("training-rollout success rate (rollout/success_rate of one iteration's rollouts, environment check) "
             f">= {TARGET_SUCCESS}; no periodic evaluation")


def plan(profile) -> int:
    steps = 0
    tasks = profile.tasks(profile.long_suite)
    for task in tasks:
        per_seed = len(EFFICIENCY_ARMS) * (profile.iterations * profile.batch_size + profile.eval_episodes)
        steps += (per_seed * len(profile.seeds) + profile.demos_per_task) * profile.episode_steps(task)
    return steps


def first_reaching(metrics: list[dict], target: float) -> int | None:
    """1-based iteration at which the training-rollout success rate first reaches ``target``."""
    for row in metrics:
        if row.get("rollout/success_rate", 0.0) >= target:
            return int(row["iteration"]) + 1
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


def measure(ctx: BenchContext) -> dict:
    profile = ctx.profile
    tasks = profile.tasks(profile.long_suite)
    runs = {arm: [] for arm in EFFICIENCY_ARMS}  # one entry per (seed, task)
    for seed in ctx.seeds:
        base = sft_base(ctx, tasks, profile.demos_per_task, seed)
        for task in tasks:
            for arm in EFFICIENCY_ARMS:
                extra = {"memory": str(ctx.memory_dir("full", seed))} if arm == "full" else {}
                result = adapt_arm(ctx, arm, task, base, seed, **ARMS[arm], **extra)
                reached = first_reaching(result["metrics"], TARGET_SUCCESS)
                runs[arm].append({"seed": seed, "task": task, "iterations_to_target": reached,
                                  "warm_started": warm_started(result),
                                  "success_after": result["success_after"],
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
    return {"rows": rows, "target_success": TARGET_SUCCESS, "criterion": CRITERION, "budget_iterations": budget,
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
                     f"{ratio_text} | {fmt(r['success_after'])} |")
    lines += ["", f"Target: {payload['criterion']}. Budget {budget} iterations x {payload['batch_size']} rollouts; runs "
              "that never reach the target are censored (\"> budget\"), and means are over the runs that reached it. "
              f"Tasks: {', '.join(payload['tasks'])}. Success after budget: instruction-only evaluation, percent.",
              f"EM curriculum: {payload['curriculum']}; full-method runs that warm-started: "
              f"{payload['full_warm_starts']['warm']}/{payload['full_warm_starts']['runs']}."]
    return "\n".join(lines) + "\n"


def plot(payload: dict, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for r in payload["rows"]:
        curves = [c["curve"] for c in r["runs"] if c["curve"]]
        if not curves:
            continue
        n = min(len(c) for c in curves)
        mean = np.mean([c[:n] for c in curves], axis=0)
        ax.plot(np.arange(1, n + 1) * payload["batch_size"], mean, marker="o", ms=3, label=r["label"])
    ax.axhline(payload["target_success"], color="grey", ls="--", lw=1, label="target")
    ax.set(xlabel="training rollouts", ylabel="training-rollout success", ylim=(0, 1))
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@flow(name="bench-efficiency", log_prints=True, validate_parameters=False)
def efficiency_flow(ctx: BenchContext) -> dict:
    payload = measure(ctx)
    figure = plot(payload, ctx.work_dir / "efficiency_curves.png")
    write_results(ctx, payload, markdown(payload), {"curves": figure})
    return payload


def run(ctx: BenchContext) -> dict:
    return efficiency_flow(ctx)
