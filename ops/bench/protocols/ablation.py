"""Table 5 (ablation): adding and removing each component (ARS, LGE, EM) on LIBERO-Long.

    agentic-vla bench ablation --profile quick|paper [--seeds N]

Rows, all from the same SFT base per seed and the same rollout budget:

| row | reward | LGE | EM |
|---|---|---|---|
| SFT | - | - | - |
| + ARS | ars | no | no |
| + ARS + LGE | ars | yes | no |
| full | ars | yes | yes |
| full - ARS | binary | yes | yes |
| full - LGE | ars | no | yes |
| full - EM | ars | yes | no |

"full - EM" is the same configuration as "+ ARS + LGE": it is run once and shown in both rows
(marked). Arms with EM run the protocol's tasks as a curriculum with one memory per (arm, seed)
growing as it goes (task i warm-starts from tasks < i that passed the memory's insertion
threshold; the first starts cold), as in ``main``. Each EM row counts its warm starts: an EM run
that started cold ran the same computation as its EM-off counterpart (the memory only adds its
entry at the end), so where none warm-started the EM rows measure run-to-run variation, not EM. With a single task
(``quick``) every EM arm's memory is empty when its one run starts and nothing reads it after, so
its row is its EM-off twin's run, reused rather than repeated (``run_of`` names it): 3 adaptation
runs per seed instead of 5.

LGE rows need a base that follows suggestions (the adapt flow turns LGE off otherwise), so every
row, the SFT row included, starts from the suggestion recipe's base (``agentic-vla sft
--suggestions``: perturbed demos with counterfactual branches, half the samples relabelled with
their hindsight suggestion; docs/lge.md). Each LGE row counts the runs that explored with it.
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from ops.bench.protocols.base import (SUGGESTION_BASE_NOTE, SUITE_LABELS, BenchContext, adapt_arm, bar_plot,
                                      evaluate_arm, fmt, fmt_rate, RATE_CAPTION, lge_counts, lge_sentence, suggestion_base, summarise,
                                      warm_started, write_results)

# row -> (reward kind, LGE, EM); None: the SFT base itself
ROWS: dict[str, tuple[str, bool, bool] | None] = {
    "SFT": None,
    "+ ARS": ("ars", False, False),
    "+ ARS + LGE": ("ars", True, False),
    "full": ("ars", True, True),
    "full - ARS (binary reward)": ("binary", True, True),
    "full - LGE": ("ars", False, True),
    "full - EM": ("ars", True, False),
}


def arm_name(reward: str, lge: bool, em: bool) -> str:
    return f"{reward}{'+lge' if lge else ''}{'+em' if em else ''}"


def unique_arms() -> dict[str, tuple[str, bool, bool]]:
    return {arm_name(*spec): spec for spec in ROWS.values() if spec is not None}


def run_of(arm: str, single_task: bool) -> str:
    """The arm whose adaptation run ``arm``'s row reads: itself, or with a single task (an EM
    memory that is empty when its one run starts and read by no later task) its EM-off twin."""
    reward, lge, em = unique_arms()[arm]
    return arm_name(reward, lge, False) if em and single_task else arm


def runs_needed(single_task: bool) -> dict[str, tuple[str, bool, bool]]:
    """The configurations that are actually run, in ROWS order (EM arms folded into their twins)."""
    needed = {}
    for arm, (reward, lge, em) in unique_arms().items():
        needed.setdefault(run_of(arm, single_task), (reward, lge, em and not single_task))
    return needed


def plan(profile) -> int:
    tasks = profile.tasks(profile.long_suite)
    per_task = profile.eval_episodes + len(runs_needed(len(tasks) == 1)) * (profile.iterations * profile.batch_size
                                                                            + profile.eval_episodes)
    return sum((per_task * len(profile.seeds) + profile.demos_for(profile.long_suite)) * profile.episode_steps(t) for t in tasks)


def measure(ctx: BenchContext) -> dict:
    profile = ctx.profile
    tasks = profile.tasks(profile.long_suite)
    success: dict[str, dict[int, dict[str, float]]] = {}  # arm -> seed -> task -> success
    adapted: dict[str, list[dict]] = {}  # arm -> its adapt results (the EM rows count warm starts from them)
    single = len(tasks) == 1
    for seed in ctx.seeds:
        base = suggestion_base(ctx, tasks, profile.demos_for(profile.long_suite), seed)
        success.setdefault("sft", {})[seed] = evaluate_arm(ctx, "sft", base, tasks, seed)["tasks"]
        for task in tasks:  # curriculum order: the EM arms' memories grow task by task
            ran = {}
            for arm, (reward, lge, em) in runs_needed(single).items():
                overrides = {"reward": reward, "use_memory": em, "memory": str(ctx.memory_dir(arm, seed))}
                if not lge:
                    overrides["explorer"] = None
                ran[arm] = adapt_arm(ctx, arm, task, base, seed, **overrides)
            for arm in unique_arms():
                result = ran[run_of(arm, single)]
                success.setdefault(arm, {}).setdefault(seed, {})[task] = result["success_after"]
                adapted.setdefault(arm, []).append(result)
    rows, seen = [], set()
    for label, spec in ROWS.items():
        arm = "sft" if spec is None else arm_name(*spec)
        per_seed = success[arm]
        source = None if spec is None else run_of(arm, single)
        rows.append({"arm": label, "config": arm, "ars": bool(spec and spec[0] == "ars"), "lge": bool(spec and spec[1]),
                     "em": bool(spec and spec[2]), "same_run_as_above": arm in seen,
                     "run_of": source if source not in (None, arm) else None,
                     "warm_starts": ({"warm": sum(map(warm_started, adapted[arm])), "runs": len(adapted[arm])}
                                     if spec and spec[2] else None),
                     "lge_runs": lge_counts(adapted[arm]) if spec and spec[1] else None,
                     "success": summarise(sum(per_seed[s].values()) / len(tasks) for s in ctx.seeds),
                     "tasks": {t: summarise(per_seed[s][t] for s in ctx.seeds) for t in tasks}})
        seen.add(arm)
    full = next(r for r in rows if r["arm"] == "full")["success"]["mean"]
    for r in rows:
        r["delta_vs_full_points"] = round(100.0 * (r["success"]["mean"] - full), 2)
    return {"rows": rows, "tasks": tasks, "suite": profile.long_suite, "base": SUGGESTION_BASE_NOTE, "eval_episodes_per_task": profile.eval_episodes,
            "curriculum": "EM arms: the tasks in registry order, one memory per (arm, seed) growing as it goes"}


def markdown(payload: dict) -> str:
    lines = [f"# Ablation (Table 5): {SUITE_LABELS.get(payload['suite'], payload['suite'])}", "",
             "| configuration | ARS | LGE | EM | success (%) | vs full (points) | warm starts |",
             "|---|---|---|---|---|---|---|"]
    tick = {True: "✓", False: "–"}
    rate = lambda r: fmt_rate(r["success"], payload.get("eval_episodes_per_task"), r.get("tasks"))  # noqa: E731
    for r in payload["rows"]:
        note = " (same run as + ARS + LGE)" if r["same_run_as_above"] else ""
        w = r.get("warm_starts")  # absent in files written before it was recorded
        warm = f"{w['warm']}/{w['runs']}" if w else ""
        lines.append(f"| {r['arm']}{note} | {tick[r['ars']]} | {tick[r['lge']]} | {tick[r['em']]} | "
                     f"{rate(r)} | {r['delta_vs_full_points']:+.1f} | {warm} |")
    lines += ["", f"Success rate in {RATE_CAPTION}, over the tasks ({', '.join(payload['tasks'])}); the ARS column off with a reward means the binary reward. "
              f"EM curriculum: {payload['curriculum']}; warm starts: EM runs that started from memory "
              "entries rather than the SFT base."]
    if payload.get("base"):  # absent in files written before the suggestion base
        lines.append(f"Base: {payload['base']}.")
    lge_rows = [r for r in payload["rows"] if r.get("lge_runs") and not r["same_run_as_above"]]
    if lge_rows:
        reasons = sorted({why for r in lge_rows for why in r["lge_runs"]["off_reasons"]})
        lines.append(lge_sentence("; ".join(f"{r['arm']} {r['lge_runs']['on']}/{r['lge_runs']['runs']}" for r in lge_rows),
                                  reasons, subject="Runs of the LGE rows"))
    reused = [r for r in payload["rows"] if r.get("run_of")]
    if reused:
        lines.append("With one task, an EM arm's memory is empty when its only run starts and no later task reads it, "
                     "so these rows are their EM-off twin's run, reused rather than repeated: "
                     + "; ".join(f"{r['arm']} = the run of {r['run_of']}" for r in reused) + ".")
    cold = [r for r in payload["rows"] if r.get("warm_starts") and r["warm_starts"]["warm"] == 0]
    if cold:
        # The EM-off twin of a cold EM row: the first row with the same reward and LGE and no EM.
        twins = [(r, next((t for t in payload["rows"] if not t["em"] and t["config"] != "sft" and
                           (t["ars"], t["lge"]) == (r["ars"], r["lge"])), None)) for r in cold]
        pairs = "; ".join(f"{r['arm']} {rate(r)} vs {t['arm']} {rate(t)}"
                          for r, t in twins if t is not None)
        lines.append(f"No run of {', '.join(r['arm'] for r in cold)} warm-started (no earlier task's adapted "
                     "policy passed the memory's insertion threshold), so these rows ran the same computation as "
                     "the same configuration without EM: their differences from it are run-to-run variation "
                     "(same seed; docs/benchmarks.md, \"Same seed, same rollouts\", says when a seed repeats a run), "
                     "not an effect of EM"
                     + (f" ({pairs})." if pairs else "."))
    return "\n".join(lines) + "\n"


@flow(name="bench-ablation", log_prints=True, validate_parameters=False)
def ablation_flow(ctx: BenchContext) -> dict:
    payload = measure(ctx)
    rows = [r for r in payload["rows"] if not r["same_run_as_above"]]
    figure = bar_plot([r["arm"] for r in rows], {"success": [r["success"] for r in rows]},
                      ctx.work_dir / "ablation.png", "success rate (%)")
    write_results(ctx, payload, markdown(payload), {"success": Path(figure)})
    return payload


def run(ctx: BenchContext) -> dict:
    return ablation_flow(ctx)
