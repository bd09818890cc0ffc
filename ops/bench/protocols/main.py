"""Table 1 (main results): per suite, SFT base vs binary-reward GRPO vs the full method.

    agentic-vla bench main --profile quick|paper [--seeds N]

Per suite (LIBERO-Spatial, -Object, -Goal, -Long = libero_10, and the robosuite extra suite) and
seed: one SFT base trained on the suite's tasks (``demos_per_task`` expert demos each; every task
of the suite, or only the adapted ones: ``Profile.sft_scope``), then per adapted task of the suite

* ``sft``: the base, evaluated as it is;
* ``binary``: GRPO with the binary success reward, no LGE, no EM (SimpleVLA-RL's recipe);
* ``full``: ARS reward + LGE + EM.

EM needs neighbours in the memory: the ``full`` arm runs the suite's tasks as a curriculum, in
registry order, with one memory per (suite, seed) that grows as it goes, so task i warm-starts
from the adapted policies of tasks < i that passed the insertion threshold (the first task of a
suite starts cold). Success is the environment's own check on the evaluation initial states;
each row reports the mean over the suite's tasks, then mean and std over seeds.
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from ops.bench.protocols.base import (ARMS, SUITE_LABELS, BenchContext, adapt_arm, bar_plot, evaluate_arm, fmt, fmt_rate, RATE_CAPTION,
                                      lge_sentence, sft_base, summarise, tally_lge, warm_started,
                                      write_results)

TABLE_ARMS = ("sft", "binary", "full")  # the columns, in order; a profile may leave binary out (suite_arms)
ARM_LABELS = {"sft": "SFT base", "binary": "GRPO, binary reward (SimpleVLA-RL)", "full": "Agentic-VLA (ARS + LGE + EM)"}
CURRICULUM = ("full arm: the suite's tasks in registry order, one Experience Memory per (suite, seed) growing as "
              "it goes; task i warm-starts from tasks < i that passed the insertion threshold, the first starts cold")


def plan(profile) -> int:
    """Upper bound of the env steps this protocol runs under ``profile`` (failures run to the cap)."""
    steps = 0
    for suite in profile.suites:
        for task in profile.tasks(suite):
            per_seed = profile.eval_episodes + len(profile.suite_arms) * (profile.iterations * profile.batch_size
                                                                          + profile.eval_episodes)
            steps += per_seed * len(profile.seeds) * profile.episode_steps(task)
        for task in profile.sft_tasks(suite):
            steps += profile.demos_for(suite) * profile.episode_steps(task)
    return steps


def suite_table(ctx: BenchContext, demos_per_task: int | None = None) -> dict:
    """The per-suite comparison shared by ``main`` and ``oneshot``; ``demos_per_task`` None: each
    suite's count in the profile (``Profile.demos_for``)."""
    profile = ctx.profile
    runs: dict = {}  # suite -> arm -> seed -> {task: success}
    warm: dict = {}  # suite -> [warm-started full runs, full runs]
    lge: dict = {}  # suite -> [full runs that explored with LGE, full runs]
    reasons: set[str] = set()
    arms = [a for a in TABLE_ARMS if a == "sft" or a in profile.suite_arms]
    demos = {suite: demos_per_task or profile.demos_for(suite) for suite in profile.suites}
    for seed in ctx.seeds:
        for suite in profile.suites:
            tasks = profile.tasks(suite)
            base = sft_base(ctx, profile.sft_tasks(suite), demos[suite], seed)
            per_arm = runs.setdefault(suite, {a: {} for a in arms})
            per_arm["sft"][seed] = evaluate_arm(ctx, f"sft-{suite}", base, tasks, seed)["tasks"]
            for arm in arms[1:]:
                per_arm[arm][seed] = {}
            for task in tasks:  # curriculum order: the full arm's memory grows task by task
                if "binary" in arms:
                    per_arm["binary"][seed][task] = adapt_arm(ctx, "binary", task, base, seed, **ARMS["binary"])["success_after"]
                full = adapt_arm(ctx, "full", task, base, seed, memory=str(ctx.memory_dir(f"full-{suite}", seed)),
                                 **ARMS["full"])
                per_arm["full"][seed][task] = full["success_after"]
                counts = warm.setdefault(suite, [0, 0])
                counts[0] += int(warm_started(full))
                counts[1] += 1
                tally_lge(lge.setdefault(suite, [0, 0]), reasons, full)
    rows, delta = [], {}
    for suite in profile.suites:
        tasks = profile.tasks(suite)
        for arm in arms:
            per_seed = runs[suite][arm]
            rows.append({"suite": suite, "arm": arm, "label": ARM_LABELS[arm],
                         "success": summarise(sum(per_seed[s].values()) / len(tasks) for s in ctx.seeds),
                         "tasks": {t: summarise(per_seed[s][t] for s in ctx.seeds) for t in tasks}})
        by_arm = {r["arm"]: r["success"]["mean"] for r in rows if r["suite"] == suite}
        delta[suite] = {arm: round(100.0 * (by_arm[arm] - by_arm["sft"]), 2) for arm in arms[1:]}
    return {"rows": rows, "arms": arms, "delta_vs_sft": delta, "curriculum": CURRICULUM,
            "demos_per_task": demos_per_task or profile.demos_per_task, "demos_by_suite": demos,
            "suites": list(profile.suites), "tasks": {s: profile.tasks(s) for s in profile.suites},
            "sft_tasks": {s: profile.sft_tasks(s) for s in profile.suites},
            "full_warm_starts": {s: {"warm": w, "runs": n} for s, (w, n) in warm.items()},
            "full_lge": {s: {"on": o, "runs": n} for s, (o, n) in lge.items()}, "full_lge_off_reasons": sorted(reasons),
            "eval_episodes_per_task": profile.eval_episodes,
            "success_source": "environment check on evaluation initial states (greedy decoding)"}


def suite_markdown(payload: dict, title: str) -> str:
    arms = payload.get("arms", TABLE_ARMS)
    lines = [f"# {title}", "",
             "| suite | " + " | ".join(ARM_LABELS[a] for a in arms) + " | full − SFT (points) |",
             "|---|" + "---|" * (len(arms) + 1)]
    for suite in payload["suites"]:
        cells = {r["arm"]: fmt_rate(r["success"], payload.get("eval_episodes_per_task"), r.get("tasks")) for r in payload["rows"] if r["suite"] == suite}
        lines.append(f"| {SUITE_LABELS.get(suite, suite)} | " + " | ".join(cells[a] for a in arms)
                     + f" | {payload['delta_vs_sft'][suite]['full']:+.1f} |")
    warm = "; ".join(f"{SUITE_LABELS.get(s, s)} {v['warm']}/{v['runs']}" for s, v in payload["full_warm_starts"].items())
    by_suite = payload.get("demos_by_suite") or {}
    same = set(by_suite.values()) or {payload["demos_per_task"]}  # files before demos_by_suite have only the one count
    demos = (f"{same.pop()} demo(s) per task for SFT" if len(same) == 1 else
             "demos per task for SFT: " + ", ".join(f"{SUITE_LABELS.get(s, s)} {n}" for s, n in by_suite.items()))
    lines += ["", f"Success rate in {RATE_CAPTION} ({demos}). Tasks: "
              + "; ".join(f"{SUITE_LABELS.get(s, s)}: {', '.join(t)}" for s, t in payload["tasks"].items()) + ".",
              f"EM curriculum: {payload['curriculum']}. Full-method runs that warm-started from the memory: {warm}."]
    if "sft_tasks" in payload:  # files before Profile.sft_scope cloned each base from its adapted tasks only
        lines.insert(-1, "Each suite's SFT base is cloned from: " + "; ".join(
            f"{SUITE_LABELS.get(s, s)}: {_task_span(t, payload['tasks'][s])}" for s, t in payload["sft_tasks"].items()) + ".")
    if "full_lge" in payload:  # the full arm asks for LGE; the flow refuses it for a base not trained to follow suggestions
        on = "; ".join(f"{SUITE_LABELS.get(s, s)} {v['on']}/{v['runs']}" for s, v in payload["full_lge"].items())
        lines.append(lge_sentence(on, payload.get("full_lge_off_reasons")))
    if payload.get("eval_episodes_per_task"):  # how coarse a cell is: one episode's share of a suite's score
        per = payload["eval_episodes_per_task"]
        points = sorted({100.0 / (per * len(t)) for t in payload["tasks"].values()})
        lines.append(f"Resolution: {per} evaluation episodes per task, so one episode moves a suite's score by "
                     + " or ".join(f"{x:.1f}" for x in points) + " points (per seed).")
    return "\n".join(lines) + "\n"


def _task_span(sft: list[str], adapted: list[str]) -> str:
    if sft == adapted:
        return "the adapted task(s) only"
    return f"{len(sft)} tasks ({', '.join(sft)})"


def plot(payload: dict, path: Path) -> Path:
    suites = payload["suites"]
    series = {ARM_LABELS[a]: [next(r["success"] for r in payload["rows"] if r["suite"] == s and r["arm"] == a)
                              for s in suites] for a in payload.get("arms", TABLE_ARMS)}
    return bar_plot([SUITE_LABELS.get(s, s) for s in suites], series, path, "success rate (%)")


def markdown(payload: dict) -> str:
    return suite_markdown(payload, "Main results (Table 1): success rate per suite")


@flow(name="bench-main", log_prints=True, validate_parameters=False)
def main_flow(ctx: BenchContext) -> dict:
    payload = suite_table(ctx)
    figure = plot(payload, ctx.work_dir / "main_success.png")
    write_results(ctx, payload, markdown(payload), {"success": figure})
    return payload


def run(ctx: BenchContext) -> dict:
    return main_flow(ctx)
