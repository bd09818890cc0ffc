"""Table 3 (cross-task transfer): SFT on LIBERO-Long only, adapt to LIBERO-Object without its demos.

    agentic-vla bench cross_task --profile quick|paper [--seeds N]

Per seed, one SFT base trained on LIBERO-Long (libero_10) demos only; then on each LIBERO-Object
target task (no LIBERO-Object demo is ever used):

* ``direct``: the base evaluated as it is (direct transfer);
* ``progress``: GRPO on the summed progress reward (state critic), no LGE, no EM;
* ``full``: ARS + LGE + EM; its memory starts empty and grows over the target tasks in registry
  order (target i warm-starts from targets < i), as in ``main``.

Each policy (the base, and each arm's adapted policy) is evaluated once more with the progress
critic attached: success (the environment's check) and final progress, the mean over the task's
sub-goals of the state critic's progress p_k at the episode's last step, on the same greedy
evaluation initial states as ``evaluate``. Both are averaged over the targets, then mean and std
over seeds.
"""

from __future__ import annotations

import statistics
from pathlib import Path

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from ops.bench.protocols.base import (ARMS, BenchContext, _read_json, _write_json, adapt_arm, bar_plot, fmt, fmt_rate, RATE_CAPTION,
                                      lge_sentence, sft_base, summarise, tally_lge,
                                      warm_started, write_results)

SOURCE_SUITE, TARGET_SUITE = "libero_10", "libero_object"
CROSS_ARMS = ("direct", "progress", "full")
ARM_LABELS = {"direct": "direct transfer (SFT base)", "progress": "progress-reward GRPO",
              "full": "Agentic-VLA (ARS + LGE + EM)"}


def source_and_targets(profile) -> tuple[list[str], list[str]]:
    """(SFT tasks, target tasks): the profile's explicit pair, else its LIBERO-Long and -Object tasks."""
    if profile.cross_tasks is not None:
        return list(profile.cross_tasks[0]), list(profile.cross_tasks[1])
    return profile.tasks(SOURCE_SUITE), profile.tasks(TARGET_SUITE)


def plan(profile) -> int:
    sources, targets = source_and_targets(profile)
    per_target = 3 * profile.eval_episodes + 2 * (profile.iterations * profile.batch_size + profile.eval_episodes)
    steps = sum(per_target * profile.episode_steps(t) for t in targets) * len(profile.seeds)
    return steps + source_demos(profile, sources) * sum(profile.episode_steps(t) for t in sources)


def source_demos(profile, sources: list[str]) -> int:
    """Demos per source task: the profile's count for the sources' suite (the largest, if they mix)."""
    from agentic_vla.envs import get_task

    return max(profile.demos_for(get_task(task).suite) for task in sources)


def evaluate_with_progress(checkpoint: str, task_name: str, episodes: int, max_steps: int | None, workers: int,
                           seed: int) -> dict:
    """Greedy evaluation with the state progress critic attached: success and final progress per
    episode (the mean over sub-goals of p_k at the last step)."""
    import numpy as np
    import torch

    from agentic_vla.critics import CriticConfig
    from agentic_vla.envs import EnvConfig, get_task
    from agentic_vla.policy import load_policy
    from agentic_vla.rollout import EpisodeRequest, RolloutEngine
    from tasks.decompose import decompose_instruction
    from tasks.evaluate import evaluation_init_states

    torch.set_num_threads(1)
    subgoals = decompose_instruction(get_task(task_name).instruction)
    policy = load_policy(checkpoint)
    policy.eval()
    requests = [EpisodeRequest(task_name, i, tag=task_name, subgoals=list(subgoals))
                for i in evaluation_init_states(task_name, episodes)]
    with RolloutEngine(policy, EnvConfig(max_steps=max_steps), workers=workers, greedy=True, seed=seed,
                       critic=CriticConfig("state"), evaluation=True) as engine:
        result = engine.run(requests)
    finals = [float(np.mean(e.progress.array()[-1])) if e.progress is not None and e.progress.values else 0.0
              for e in result]
    return {"checkpoint": checkpoint, "task": task_name, "successes": [bool(e.success) for e in result],
            "final_progress": finals, "success_rate": float(np.mean([e.success for e in result])),
            "final_progress_mean": float(np.mean(finals)), "subgoals": [s.to_dict() for s in subgoals]}


@task(name="evaluate-with-progress", cache_policy=NO_CACHE, task_run_name="evaluate+progress {task_name}")
def evaluate_with_progress_task(checkpoint: str, task_name: str, episodes: int, max_steps: int | None,
                                workers: int, seed: int) -> dict:
    return evaluate_with_progress(checkpoint, task_name, episodes, max_steps, workers, seed)


def _evaluate_cached(ctx: BenchContext, arm: str, checkpoint: str, task_name: str, seed: int) -> dict:
    from agentic_vla.envs import get_task

    path = ctx.work_dir / "progress_eval" / arm / get_task(task_name).slug / f"seed{seed}.json"
    settings = {"checkpoint": checkpoint, "episodes": ctx.profile.eval_episodes,
                "max_steps": ctx.profile.step_cap(task_name), "seed": seed}
    cached = _read_json(path)
    if cached is not None and cached.get("settings") == settings:
        return cached
    result = evaluate_with_progress_task(checkpoint, task_name, ctx.profile.eval_episodes,
                                         ctx.profile.step_cap(task_name), ctx.profile.resolved_workers(), seed)
    result["settings"] = settings
    _write_json(path, result)
    return result


def adapted_checkpoint(result: dict) -> str:
    return str(Path(result["run_dir"]) / "iterations" / f"{result['iterations']:04d}" / "policy")


def measure(ctx: BenchContext) -> dict:
    profile = ctx.profile
    sources, targets = source_and_targets(profile)
    evals: dict[str, dict[int, list[dict]]] = {arm: {} for arm in CROSS_ARMS}
    warm, lge, lge_off = 0, [0, 0], set()
    for seed in ctx.seeds:
        base = sft_base(ctx, sources, source_demos(profile, sources), seed)
        for target in targets:  # curriculum order for the full arm's memory
            evals["direct"].setdefault(seed, []).append(_evaluate_cached(ctx, "direct", base, target, seed))
            for arm in ("progress", "full"):
                extra = {"memory": str(ctx.memory_dir("full", seed))} if arm == "full" else {}
                result = adapt_arm(ctx, arm, target, base, seed, **ARMS[arm], **extra)
                warm += int(arm == "full" and warm_started(result))
                if arm == "full":
                    tally_lge(lge, lge_off, result)
                evals[arm].setdefault(seed, []).append(_evaluate_cached(ctx, arm, adapted_checkpoint(result),
                                                                        target, seed))
    rows = []
    for arm in CROSS_ARMS:
        per_seed = evals[arm]
        rows.append({"arm": arm, "label": ARM_LABELS[arm],
                     "success": summarise(statistics.fmean(e["success_rate"] for e in per_seed[s]) for s in ctx.seeds),
                     "final_progress": summarise(statistics.fmean(e["final_progress_mean"] for e in per_seed[s])
                                                 for s in ctx.seeds),
                     "tasks": {t: {"success": summarise(per_seed[s][i]["success_rate"] for s in ctx.seeds),
                                   "final_progress": summarise(per_seed[s][i]["final_progress_mean"] for s in ctx.seeds)}
                               for i, t in enumerate(targets)}})
    return {"rows": rows, "source_tasks": sources, "target_tasks": targets, "full_warm_starts": {"warm": warm, "runs": len(targets) * len(ctx.seeds)},
            "full_lge": {"on": lge[0], "runs": lge[1]}, "eval_episodes_per_task": ctx.profile.eval_episodes, "full_lge_off_reasons": sorted(lge_off),
            "final_progress_definition": "mean over the task's sub-goals of the state critic's progress at the last "
                                         "step, averaged over evaluation episodes (greedy)"}


def markdown(payload: dict) -> str:
    lines = ["# Cross-task transfer (Table 3): SFT on one set of tasks, adapted to others without their demos", "",
             "| arm | success (%) | final progress (%) |", "|---|---|---|"]
    for r in payload["rows"]:
        n_tasks = len(payload['target_tasks'])
        lines.append(f"| {r['label']} | {fmt_rate(r['success'], payload.get('eval_episodes_per_task'), n_tasks=n_tasks)} | "
                     f"{fmt(r['final_progress'])} |")
    w = payload["full_warm_starts"]
    lines += ["", f"Success rate in {RATE_CAPTION}, over the target tasks ({', '.join(payload['target_tasks'])}); "
              "final progress: mean ± std over seeds; "
              f"SFT on {', '.join(payload['source_tasks'])} only. Final progress: "
              f"{payload['final_progress_definition']} (state critic, the stand-in for VLAC). The full method's "
              "memory starts empty and grows over the targets in order: target i warm-starts from the adapted "
              "policies of targets < i that passed the memory's insertion threshold (a minimum success rate), the "
              f"first starts cold; warm starts: {w['warm']}/{w['runs']}."]
    if "full_lge" in payload:
        on = payload["full_lge"]
        lines.append(lge_sentence(f"{on['on']}/{on['runs']}", payload.get("full_lge_off_reasons")))
    return "\n".join(lines) + "\n"


@flow(name="bench-cross_task", log_prints=True, validate_parameters=False)
def cross_task_flow(ctx: BenchContext) -> dict:
    payload = measure(ctx)
    labels = [r["label"] for r in payload["rows"]]
    figure = bar_plot(labels, {"success": [r["success"] for r in payload["rows"]],
                               "final progress": [r["final_progress"] for r in payload["rows"]]},
                      ctx.work_dir / "cross_task.png", "percent")
    write_results(ctx, payload, markdown(payload), {"transfer": figure})
    return payload


def run(ctx: BenchContext) -> dict:
    return cross_task_flow(ctx)

