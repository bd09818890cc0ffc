"""Table 6 (controls), at a matched rollout budget: is each component better than its obvious
alternative?

    agentic-vla bench controls --profile quick|paper [--seeds N]

Every arm runs the same iterations x batch rollouts from the same SFT base per seed, on the
protocol's target tasks (LIBERO-Long):

* reward (no LGE, no EM, so that only the reward differs): ``ars`` vs ``uniform`` sub-goal
  weights, a ``fixed_schedule`` curriculum and ``learning_progress`` weights;
* exploration (ARS reward, no EM): LGE (``scene`` critic suggestions) vs an RND or ICM intrinsic
  bonus in its place, and vs none (the ``ars`` arm of the reward group);
* retrieval (ARS + LGE + EM): ``similarity`` vs ``random`` warm-start retrieval. Retrieval needs a
  memory with entries: per seed, the memory is first seeded by adapting (ARS + LGE) on neighbour
  tasks of the same suite (the suite's next tasks after the targets; with the paper profile,
  whose targets would be the whole suite, its last ``SEED_TASKS`` tasks), stored with
  ``insert_threshold=0`` so that short runs that never succeeded are stored too; each retrieval
  arm then adapts each target from its own copy of that seeded memory (arms never see each other's
  insertions, and a target never retrieves itself).

Every arm starts from the suggestion recipe's base (``agentic-vla sft --suggestions``), as in the
ablation: LGE needs a base that follows suggestions (the adapt flow turns it off otherwise), and
one base for every arm keeps the groups comparable. The LGE arms count the runs that explored.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from prefect import flow

from ops.bench.claims import single_entry_seeded_memory
from ops.bench.protocols.base import (SUGGESTION_BASE_NOTE, SUITE_LABELS, BenchContext, adapt_arm, bar_plot, fmt, fmt_rate, RATE_CAPTION,
                                      lge_counts, lge_sentence, suggestion_base, summarise, tasks_with_expert,
                                      warm_started, write_results)

# group -> arm -> AdaptRunConfig overrides (explorer default: scene critic; memory default: on)
GROUPS: dict[str, dict[str, dict]] = {
    "reward": {
        "ars": {"reward": "ars", "explorer": None, "use_memory": False},
        "uniform": {"reward": "uniform", "explorer": None, "use_memory": False},
        "fixed_schedule": {"reward": "fixed_schedule", "explorer": None, "use_memory": False},
        "learning_progress": {"reward": "learning_progress", "explorer": None, "use_memory": False},
    },
    "exploration": {
        "lge": {"reward": "ars", "use_memory": False},
        "rnd": {"reward": "ars", "explorer": None, "intrinsic": "rnd", "use_memory": False},
        "icm": {"reward": "ars", "explorer": None, "intrinsic": "icm", "use_memory": False},
        "none": {"reward": "ars", "explorer": None, "use_memory": False},  # = the reward group's ars arm
    },
    "retrieval": {
        "similarity": {"reward": "ars", "retrieval": "similarity"},
        "random": {"reward": "ars", "retrieval": "random"},
    },
}
REFERENCE = {"reward": "ars", "exploration": "lge", "retrieval": "similarity"}  # the method's choice per group
# Neighbour tasks that seed the retrieval memory. Similarity and random retrieval can differ in
# which entries they mix only when the memory holds more than the warm start's k (3); smoke and
# quick seed one (their budget), so there both warm-start from that one entry (Table 6 says so).
SEED_TASKS = {"smoke": 1, "quick": 1, "paper": 5}


def split_tasks(profile) -> tuple[list[str], list[str]]:
    """(target tasks, neighbour tasks that seed the retrieval memory), both of the protocol's suite
    and disjoint: the neighbours are the suite's next tasks after the targets; where the targets
    are the whole suite (paper), its last ``SEED_TASKS`` tasks become the neighbours instead."""
    have, _ = tasks_with_expert(profile.long_suite)
    targets, n = profile.tasks(profile.long_suite), SEED_TASKS[profile.name]
    rest = [t for t in have if t not in targets]
    if not rest:
        targets, rest = targets[:-n], targets[-n:]
    return targets, rest[:n]


def uses_lge(group: str, arm: str) -> bool:
    """Whether an arm explores with LGE (its overrides keep the default scene critic)."""
    return "explorer" not in GROUPS[group][arm]


def _arm_key(group: str, arm: str) -> str:
    """The run directory of an arm; the exploration group's "none" has the reward group's ars
    settings, so both name that one run."""
    return "reward-ars" if (group, arm) == ("exploration", "none") else f"{group}-{arm}"


def plan(profile) -> int:
    targets, neighbours = split_tasks(profile)
    runs = len({_arm_key(g, a) for g, arms in GROUPS.items() for a in arms})
    per_arm = profile.iterations * profile.batch_size + profile.eval_episodes
    steps = sum(runs * per_arm * profile.episode_steps(t) for t in targets)
    steps += sum(per_arm * profile.episode_steps(t) for t in neighbours)
    return steps * len(profile.seeds) + profile.demos_for(profile.long_suite) * sum(
        profile.episode_steps(t) for t in targets + neighbours)


def seed_memory(ctx: BenchContext, neighbours: list[str], base: str, seed: int) -> dict:
    """Adapt on the neighbour tasks into one memory (every run stored); returns what was stored."""
    memory = ctx.memory_dir("seeded", seed)
    stored = []
    for task in neighbours:
        result = adapt_arm(ctx, "memory-seeding", task, base, seed, reward="ars", memory=str(memory),
                           insert_threshold=0.0)
        stored.append({"task": task, "memory_entry": result["memory_entry"], "success_after": result["success_after"]})
    return {"memory": str(memory), "runs": stored}


def _copy_memory(source: Path, target: Path) -> None:
    """A private copy of the seeded memory for one retrieval arm (made once: a resumed run keeps
    the copy it has already written into)."""
    if target.exists():
        return
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    if source.exists():
        shutil.copytree(source, partial)
    else:
        partial.mkdir(parents=True)
    partial.rename(target)


def measure(ctx: BenchContext) -> dict:
    from agentic_vla.envs import get_task

    profile = ctx.profile
    targets, neighbours = split_tasks(profile)
    results: dict[str, dict[int, dict[str, dict]]] = {}  # arm key -> seed -> task -> result
    seeding = {}
    for seed in ctx.seeds:
        base = suggestion_base(ctx, targets + neighbours, profile.demos_for(profile.long_suite), seed)
        seeding[seed] = seed_memory(ctx, neighbours, base, seed)
        for task in targets:
            for group, arms in GROUPS.items():
                for arm, overrides in arms.items():
                    key = _arm_key(group, arm)
                    if key in results and seed in results[key] and task in results[key][seed]:
                        continue  # the exploration group's "none" is the reward group's "ars" run
                    overrides = dict(overrides)
                    if group == "retrieval":
                        memory = ctx.memory_dir(key, seed) / get_task(task).slug
                        _copy_memory(Path(seeding[seed]["memory"]), memory)
                        overrides["memory"] = str(memory)
                    result = adapt_arm(ctx, key, task, base, seed, **overrides)
                    results.setdefault(key, {}).setdefault(seed, {})[task] = result
    rows = []
    for group, arms in GROUPS.items():
        for arm in arms:
            per_seed = results[_arm_key(group, arm)]
            runs = [per_seed[s][t] for s in ctx.seeds for t in targets]
            lge = lge_counts(runs) if uses_lge(group, arm) else None
            rows.append({"group": group, "arm": arm, "reference": arm == REFERENCE[group],
                         "success": summarise(sum(per_seed[s][t]["success_after"] for t in targets) / len(targets)
                                              for s in ctx.seeds),
                         "rollouts": runs[0]["rollouts"],
                         "warm_starts": sum(warm_started(r) for r in runs) if group == "retrieval" else None,
                         "lge_runs": None if lge is None else lge["on"],
                         "lge_off_reasons": None if lge is None else lge["off_reasons"],
                         "runs": len(runs)})
    return {"rows": rows, "tasks": targets, "suite": profile.long_suite, "base": SUGGESTION_BASE_NOTE, "eval_episodes_per_task": ctx.profile.eval_episodes,
            "memory_seeding": {"neighbour_tasks": neighbours, "insert_threshold": 0.0,
                               "per_seed": {str(s): v for s, v in seeding.items()},
                               "how": "adapt (ARS + LGE) on neighbour tasks into one memory per seed, every run "
                                      "stored; each retrieval arm and target adapts from its own copy"}}


def markdown(payload: dict) -> str:
    lines = [f"# Controls (Table 6): {SUITE_LABELS.get(payload['suite'], payload['suite'])}, matched rollout budget",
             "", "| group | arm | success (%) | rollouts per run | warm starts |", "|---|---|---|---|---|"]
    for r in payload["rows"]:
        name = f"**{r['arm']}** (method)" if r["reference"] else r["arm"]
        warm = "" if r["warm_starts"] is None else f"{r['warm_starts']}/{r['runs']}"
        cell = fmt_rate(r['success'], payload.get('eval_episodes_per_task'), n_tasks=len(payload['tasks']))
        lines.append(f"| {r['group']} | {name} | {cell} | {r['rollouts']} | {warm} |")
    seeding = payload["memory_seeding"]
    lines += ["", f"Success rate in {RATE_CAPTION}, over the target tasks ({', '.join(payload['tasks'])}). Reward arms run without LGE and EM; exploration arms with the ARS "
              "reward and without EM (\"none\" has the reward group's ars settings); retrieval arms with ARS + LGE + EM. "
              f"Retrieval memory: {seeding['how']} (neighbour tasks: {', '.join(seeding['neighbour_tasks']) or 'none'})."]
    if (size := single_entry_seeded_memory(payload)) is not None:
        lines[-1] += (f" Each seed's memory held {size} entry, so random and similarity retrieval warm-started "
                      "from the same weights: this profile cannot tell them apart.")
    if payload.get("base"):  # absent in files written before the suggestion base
        lines.append(f"Base: {payload['base']}.")
    lge_rows = [r for r in payload["rows"] if r.get("lge_runs") is not None]
    if lge_rows:
        reasons = sorted({why for r in lge_rows for why in r["lge_off_reasons"]})
        lines.append(lge_sentence("; ".join(f"{r['group']} {r['arm']} {r['lge_runs']}/{r['runs']}" for r in lge_rows),
                                  reasons, subject="Runs of the LGE arms"))
    return "\n".join(lines) + "\n"


@flow(name="bench-controls", log_prints=True, validate_parameters=False)
def controls_flow(ctx: BenchContext) -> dict:
    payload = measure(ctx)
    rows = payload["rows"]
    figure = bar_plot([f"{r['group']}: {r['arm']}" for r in rows], {"success": [r["success"] for r in rows]},
                      ctx.work_dir / "controls.png", "success rate (%)")
    write_results(ctx, payload, markdown(payload), {"success": figure})
    return payload


def run(ctx: BenchContext) -> dict:
    return controls_flow(ctx)
