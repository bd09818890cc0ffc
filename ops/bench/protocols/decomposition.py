"""Table 7 (decomposition strategies): how each decomposer splits the LIBERO-Long and LIBERO-Goal
instructions, and what that does to adaptation.

    agentic-vla bench decomposition --profile smoke|quick|paper [--seeds N]
    python -m ops.bench.protocols.decomposition --profile quick [--llm-url URL --llm-model NAME]

Decomposers: ``none`` (the whole instruction as one sub-goal), ``fixed3`` (approach, manipulate,
complete), ``rule`` (the embedded grammar) and, only when an LLM server is given
(``--llm-url`` or the environment variable ``AGENTIC_VLA_LLM_URL``, model name from
``--llm-model`` / ``AGENTIC_VLA_LLM_MODEL``), ``llm`` on that OpenAI-compatible server, without
the rule-based fallback: a failed answer counts as a failure, not as the rule parser's plan.

1. Sub-goal quality, no simulation: each decomposer on all 20 instructions of libero_10 and
   libero_goal, scored against the hand-written oracle (ops/bench/oracle_subgoals.yaml) with
   ``ops.bench.decomposition_metrics``: sub-goal count, coverage (order-free and order-aware),
   precision and exact-sequence match.
2. Downstream success: per seed, an SFT base on the profile's LIBERO-Long tasks (those with a
   scripted expert; robosuite/lift at profile smoke), evaluated as it is, then one ``adapt`` run
   per (decomposer, task) with the ARS reward and LGE (both read the sub-goals) and the
   Experience Memory off, so that tasks do not warm-start each other and the decomposer is the
   only difference between arms. Success is the environment's own check; mean and std over
   seeds of the mean over tasks.

Caveat written into the results: the rule grammar was developed on instructions like these, and
the oracle follows the project's sub-goal schema (reach, grasp, lift, place per pick-and-place),
so the rule decomposer's scores here are in-distribution, not a test of generalisation.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from prefect import flow

from agentic_vla.decomposers import DecomposerConfig, make_decomposer
from agentic_vla.errors import AgenticVLAError
from ops.bench.decomposition_metrics import ORACLE_PATH, aggregate, load_oracle, score_task
from ops.bench.protocols.base import (BenchContext, adapt_arm, bar_plot, evaluate_arm, fmt, fmt_rate, RATE_CAPTION, get_profile, sft_base,
                                      summarise, write_results)

BASELINES = ("none", "fixed3", "rule")
LLM_URL_ENV, LLM_MODEL_ENV = "AGENTIC_VLA_LLM_URL", "AGENTIC_VLA_LLM_MODEL"
LABELS = {"none": "no decomposition", "fixed3": "fixed 3-step", "rule": "rule grammar (embedded)",
          "llm": "LLM (OpenAI-compatible server)"}
# The JSON keys (inside "results") the README table reads; base.README_FIELDS["decomposition"]
# should list the same (the smoke test checks both).
README_FIELDS = ["rows", "rows[].decomposer", "rows[].n_subgoals", "rows[].coverage", "rows[].coverage_ordered",
                 "rows[].precision", "rows[].exact_sequence", "rows[].success", "rows[].success.mean",
                 "rows[].success.std", "sft_success", "downstream_tasks", "instructions", "llm"]
DOWNSTREAM = {"reward": "ars", "use_memory": False}  # LGE stays on (default explorer): it reads the sub-goals too
CAVEAT = ("The rule grammar was developed on instructions like these and the oracle follows the project's sub-goal "
          "schema (reach, grasp, lift, place per pick-and-place), so the rule decomposer's scores are "
          "in-distribution, not a test of generalisation.")


def llm_settings(url: str | None = None, model: str | None = None) -> dict | None:
    """The LLM server to include, from the arguments or the environment; None: no ``llm`` arm."""
    url = url or os.environ.get(LLM_URL_ENV) or None
    if not url:
        return None
    return {"url": url, "model": model or os.environ.get(LLM_MODEL_ENV, "")}


def decomposer_config(kind: str, llm: dict | None = None) -> DecomposerConfig:
    if kind == "llm":
        if llm is None:
            raise AgenticVLAError(f"the llm decomposer needs a server: pass --llm-url or set {LLM_URL_ENV}")
        return DecomposerConfig(backend="llm", url=llm["url"], model=llm["model"], fallback=False)
    return DecomposerConfig(backend=kind)


def decomposers(llm: dict | None) -> list[str]:
    return [*BASELINES, *(["llm"] if llm else [])]


def downstream_tasks(profile) -> list[str]:
    """The profile's LIBERO-Long tasks with a scripted expert (robosuite/lift at smoke)."""
    return profile.tasks(profile.long_suite)


def plan(profile, n_decomposers: int = len(BASELINES)) -> int:
    """Upper bound of the env steps of the downstream part (failures run to the cap)."""
    steps = 0
    for task in downstream_tasks(profile):
        per_seed = profile.eval_episodes + n_decomposers * (profile.iterations * profile.batch_size
                                                             + profile.eval_episodes)
        steps += per_seed * profile.episode_steps(task) * len(profile.seeds)
    return steps


# ---------------------------------------------------------------------- 1. sub-goal quality
def subgoal_quality(kinds: list[str], llm: dict | None = None, oracle_path: Path = ORACLE_PATH) -> dict:
    """Every decomposer on every oracle instruction: per-instruction scores and their means."""
    from tasks.decompose import decompose_instruction

    oracle = load_oracle(oracle_path)
    per_instruction, summary = [], {}
    for kind in kinds:
        decomposer = make_decomposer(decomposer_config(kind, llm))
        scores, errors = [], 0
        for name, entry in oracle.items():
            error = None
            try:
                predicted = decompose_instruction(entry.instruction, decomposer)
            except AgenticVLAError as exc:  # a server down or a garbage answer (no fallback), or no plan at all
                predicted, error = [], f"{type(exc).__name__}: {exc}"
                errors += 1
            result = score_task(predicted, entry)
            scores.append(result)
            per_instruction.append({"decomposer": kind, "task": name, "instruction": entry.instruction, **result,
                                    "predicted": [s.to_dict() for s in predicted], "error": error})
        summary[kind] = {**aggregate(scores), "errors": errors}
    return {"per_instruction": per_instruction, "summary": summary, "instructions": len(oracle),
            "oracle_subgoals": sum(len(e.subgoals) for e in oracle.values())}


# ---------------------------------------------------------------------- 2. downstream success
def downstream(ctx: BenchContext, kinds: list[str], llm: dict | None = None) -> dict:
    tasks = downstream_tasks(ctx.profile)
    success = {kind: {} for kind in kinds}  # kind -> seed -> {task: success_after}
    used = {kind: {} for kind in kinds}  # kind -> task -> sub-goal count the adapt run used
    sft = {}
    for seed in ctx.seeds:
        base = sft_base(ctx, tasks, ctx.profile.demos_for(ctx.profile.long_suite), seed)
        sft[seed] = evaluate_arm(ctx, "sft", base, tasks, seed)["tasks"]
        for kind in kinds:
            success[kind][seed] = {}
            for task in tasks:
                result = adapt_arm(ctx, f"decomposer-{kind}", task, base, seed,
                                   decomposer=decomposer_config(kind, llm), **DOWNSTREAM)
                success[kind][seed][task] = result["success_after"]
                used[kind][task] = len(result["subgoals"])

    def over_seeds(per_seed: dict) -> dict:
        return summarise(sum(per_seed[s].values()) / len(tasks) for s in ctx.seeds)

    return {"tasks": tasks, "sft": over_seeds(sft), "eval_episodes": ctx.profile.eval_episodes,
            "sft_tasks": {t: summarise(sft[s][t] for s in ctx.seeds) for t in tasks},
            "success": {k: over_seeds(success[k]) for k in kinds},
            "per_task": {k: {t: summarise(success[k][s][t] for s in ctx.seeds) for t in tasks} for k in kinds},
            "subgoals_used": used}


# ---------------------------------------------------------------------- the protocol
def build_payload(quality: dict, down: dict, kinds: list[str], llm: dict | None) -> dict:
    rows = []
    for kind in kinds:
        q = quality["summary"][kind]
        s = down["success"][kind]
        rows.append({"decomposer": kind, "label": LABELS[kind], "n_subgoals": q["n_predicted_mean"],
                     "coverage": q["coverage"], "coverage_ordered": q["coverage_ordered"],
                     "precision": q["precision"], "precision_ordered": q["precision_ordered"],
                     "exact_sequence": q["exact_sequence"], "errors": q["errors"], "success": s,
                     "delta_vs_sft_points": (None if s["mean"] is None or down["sft"]["mean"] is None
                                             else round(100.0 * (s["mean"] - down["sft"]["mean"]), 2)),
                     "tasks": down["per_task"][kind], "subgoals_used": down["subgoals_used"][kind]})
    return {"rows": rows, "sft_success": down["sft"], "sft_tasks": down["sft_tasks"],
            "downstream_tasks": down["tasks"], "instructions": quality["instructions"],
            "oracle": {"path": "ops/bench/oracle_subgoals.yaml", "subgoals": quality["oracle_subgoals"],
                       "suites": ["libero_10", "libero_goal"]},
            "oracle_n_subgoals": quality["oracle_subgoals"] / quality["instructions"],
            "llm": llm if llm else f"not run: no LLM server given ({LLM_URL_ENV} or --llm-url)",
            "downstream_settings": {"reward": "ars", "lge": True, "em": False,
                                    "why": "EM off so that tasks of one arm do not warm-start each other"},
            "per_instruction": quality["per_instruction"], "caveat": CAVEAT,
            "eval_episodes_per_task": down.get("eval_episodes")}


def markdown(payload: dict) -> str:
    lines = ["# Decomposition strategies (Table 7)", "",
             "| decomposer | sub-goals | coverage | coverage (ordered) | precision | exact sequence | "
             "success after adapt | vs SFT (points) |", "|---|---|---|---|---|---|---|---|"]
    rate = lambda s, per_task: fmt_rate(s, payload.get("eval_episodes_per_task"), per_task)  # noqa: E731
    for r in payload["rows"]:
        delta = "n/a" if r["delta_vs_sft_points"] is None else f"{r['delta_vs_sft_points']:+.1f}"
        lines.append(f"| {r['label']} | {r['n_subgoals']:.1f} | {100 * r['coverage']:.0f}% | "
                     f"{100 * r['coverage_ordered']:.0f}% | {100 * r['precision']:.0f}% | "
                     f"{100 * r['exact_sequence']:.0f}% | {rate(r['success'], r.get('tasks'))} | {delta} |")
    llm = payload["llm"]
    lines += ["", f"Sub-goal columns: the {payload['instructions']} instructions of libero_10 and libero_goal against "
                  f"hand-written oracle sub-goals (`{payload['oracle']['path']}`, {payload['oracle_n_subgoals']:.1f} "
                  "per instruction on average); a match needs the same skill, object and target after name "
                  "normalisation. Success: the SFT base scored "
                  f"{rate(payload['sft_success'], payload.get('sft_tasks'))} on {', '.join(payload['downstream_tasks'])}; each decomposer then "
                  f"drove one adapt run per task (ARS reward, LGE on, EM off). Success rate in {RATE_CAPTION}.",
              "LLM: " + (f"{llm['url']} (model {llm['model'] or 'server default'}), no rule fallback."
                         if isinstance(llm, dict) else llm + "."),
              payload["caveat"]]
    return "\n".join(lines) + "\n"


def plot(payload: dict, path: Path) -> Path:
    rows = payload["rows"]
    fixed = lambda value: {"mean": value, "std": 0.0}  # noqa: E731  (one value, no spread)
    return bar_plot([r["label"] for r in rows],
                    {"coverage (oracle)": [fixed(r["coverage"]) for r in rows],
                     "coverage, ordered": [fixed(r["coverage_ordered"]) for r in rows],
                     "success after adapt": [r["success"] for r in rows]}, path, "percent")


@flow(name="bench-decomposition", log_prints=True, validate_parameters=False)
def decomposition_flow(ctx: BenchContext, llm: dict | None = None) -> dict:
    kinds = decomposers(llm)
    quality = subgoal_quality(kinds, llm)
    down = downstream(ctx, kinds, llm)
    payload = build_payload(quality, down, kinds, llm)
    figure = plot(payload, Path(ctx.work_dir) / "decomposition.png")
    write_results(ctx, payload, markdown(payload), {"coverage_success": figure})
    return payload


def run(ctx: BenchContext, llm_url: str | None = None, llm_model: str | None = None) -> dict:
    return decomposition_flow(ctx, llm_settings(llm_url, llm_model))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", default="quick", choices=("smoke", "quick", "paper"))
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--work-dir", type=Path, default=None)
    parser.add_argument("--llm-url", default=None, help=f"OpenAI-compatible server (default: ${LLM_URL_ENV})")
    parser.add_argument("--llm-model", default=None, help=f"model name (default: ${LLM_MODEL_ENV})")
    args = parser.parse_args()
    import torch

    from ops.bench.rollout_throughput import prefect_server

    torch.set_num_threads(1)
    ctx = BenchContext("decomposition", get_profile(args.profile, args.seeds, protocol="decomposition"),
                       out_dir=args.out, work_dir=args.work_dir)
    with prefect_server():  # a real local server (Prefect read its settings at import: set them here)
        run(ctx, args.llm_url, args.llm_model)


if __name__ == "__main__":
    main()
