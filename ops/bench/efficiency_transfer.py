"""Table 4's criterion in the main job's setting, where the recipe is known to learn.

    python -m ops.bench.efficiency_transfer [--seeds 0 1 2] [--arms binary full]
                                            [--work-dir runs/bench-efficiency-transfer]
                                            [--out results/efficiency/efficiency_transfer.json]
                                            [--grpo FIELD=VALUE ...] [--reward FIELD=VALUE ...]

The efficiency protocol (``agentic-vla bench efficiency``) runs on LIBERO-Long, where 20
iterations of 32 rollouts move no arm's greedy success by what 50 episodes resolve, so no run
reaches its target and the claim stays undetermined. This benchmark asks the same question where
adaptation does move the policy: the ``agentic-vla demo`` setting (``flows.demo.DemoConfig``:
a base pre-trained on libero_object tasks 0-3 and 5-9, 5 demos each, adapted to libero_object/4,
whose demos it never saw; 20 iterations of 32 rollouts at T = 0.5, groups from sampled placements).

Per seed: one base (the demo's pre-training at that seed), its greedy success on the 50 fixed
evaluation states, and the target halfway from it to 1 (``efficiency.target_for``). Each arm
adapts that base; its checkpoints are evaluated greedily every ``EVAL_EVERY`` iterations on the
same 50 states (success from the environment's check), and a run reaches the target at the first
evaluated iteration at or above it; censoring and the ratio follow ``efficiency``. Arms: ``binary``
(GRPO on the binary reward, no LGE, no EM) and ``full`` (the demo's adapt stage: ARS, LGE when
the base follows suggestions, EM retrieval from a memory that is empty when each seed's run starts).
``--grpo`` sets ``GRPOConfig`` fields for every arm (e.g. ``adv_std_floor=0.35``) and ``--reward``
the full arm's ``RewardConfig`` fields (e.g. ``kind=uniform``), to measure a recipe choice in this
setting; the record names them.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from agentic_vla.cli._common import add_server_options, connect_prefect, prepare_process
from ops.bench.common import BenchmarkRecord
from ops.bench.protocols.base import (ARMS, RATE_CAPTION, _read_json, _write_json, settings_hash, summarise,
                                      warm_started)
from ops.bench.protocols.efficiency import (ARM_LABELS, CRITERION, eval_iterations, first_reaching, markdown,
                                            plot, ratio_vs_binary, target_for)

STAND_INS = ("embedded stand-ins, not the paper's models: TinyVLA policy (not OpenVLA-OFT), rule decomposer "
             "(not an LLM), privileged-state progress critic (stand-in for VLAC), scene critic (stand-in for a VLM)")


def evaluate(checkpoint: str, task: str, episodes: int, max_steps: int | None, workers: int, run_dir: Path) -> float:
    """Greedy success of ``checkpoint`` on the task's first ``episodes`` fixed states (cached in ``run_dir``)."""
    from flows.config import EvalRunConfig
    from flows.evaluate import evaluate_flow

    cached = _read_json(run_dir / "success.json")
    if cached is not None and cached.get("checkpoint") == checkpoint:
        return cached["success_rate"]
    config = EvalRunConfig(checkpoints=[checkpoint], tasks=[task], episodes=episodes, run_dir=str(run_dir),
                           workers=workers, max_steps=max_steps)
    success = float(evaluate_flow(config)["summary"][0]["success_rate_mean"])
    _write_json(run_dir / "success.json", {"checkpoint": checkpoint, "success_rate": success})
    return success


def arm_config(demo, arm: str, base: str, run_dir: Path, grpo: dict | None = None, reward: dict | None = None):
    """The demo's adapt stage for ``arm``: ``full`` as the demo runs it, ``binary`` with the
    binary reward and neither LGE nor EM (``protocols.base.ARMS``); the base is evaluated apart.
    ``grpo``: GRPOConfig fields to change for this measurement; ``reward``: the full arm's
    RewardConfig fields (binary's reward is the arm)."""
    from flows.adapt_config import RewardConfig

    config = dataclasses.replace(demo.adapt_config(base), run_dir=str(run_dir), eval_before=False,
                                 memory=str(run_dir.parent / f"memory-{arm}"))
    if grpo:
        config = dataclasses.replace(config, grpo=dataclasses.replace(config.grpo, **grpo))
    if reward and arm == "full":
        config = dataclasses.replace(config, reward=dataclasses.replace(config.reward, **reward))
    if arm == "binary":
        overrides = dict(ARMS["binary"])
        config = dataclasses.replace(config, reward=RewardConfig(kind=overrides.pop("reward")), **overrides)
    return config


def demo_config(seed: int, work: Path, quick: bool = False):
    from flows.demo import DemoConfig

    settings = {"seed": seed, "run_dir": str(work / f"seed{seed}"), "data_dir": str(work / "demos")}
    return DemoConfig.quick(**settings) if quick else DemoConfig(**settings)


def parse_grpo(items: list[str]) -> dict:
    from agentic_vla.rl.update import GRPOConfig

    return parse_fields(items, GRPOConfig, "--grpo")


def parse_reward(items: list[str]) -> dict:
    from flows.adapt_config import RewardConfig

    return parse_fields(items, RewardConfig, "--reward")


def parse_fields(items: list[str], cls, flag: str) -> dict:
    """``FIELD=VALUE`` pairs as ``cls``'s fields, each value read as JSON (``0.35``, ``null``, ``"token"``)
    or, failing that, as a string; an unknown field is refused with the known ones."""
    import json

    known = {f.name for f in dataclasses.fields(cls)}
    fields = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in known:
            raise SystemExit(f"{flag} takes FIELD=VALUE with FIELD one of {', '.join(sorted(known))}; got {item!r}")
        try:
            fields[name] = json.loads(text)
        except ValueError:
            fields[name] = text
    return fields


def run_seed(demo, arms: list[str], grpo: dict | None = None, reward: dict | None = None) -> list[dict]:
    from flows.adapt import adapt_flow
    from flows.sft import sft_flow

    seed, seed_dir = demo.seed, Path(demo.run_dir)
    key = settings_hash(demo.to_dict())  # cached runs belong to these settings only
    sft = _read_json(seed_dir / "sft.json")
    if sft is None or sft.get("settings_hash") != key:
        sft = {"settings_hash": key, "checkpoint": sft_flow(demo.sft_config())["checkpoints"][0]}
        _write_json(seed_dir / "sft.json", sft)
    base = sft["checkpoint"]
    base_success = evaluate(base, demo.task, demo.eval_episodes, demo.max_steps, demo.workers, seed_dir / "eval-base")
    target = target_for(base_success)
    runs = []
    for arm in arms:
        run_dir = seed_dir / arm
        config = arm_config(demo, arm, base, run_dir, grpo, reward)
        key = settings_hash(config.to_dict())
        result = _read_json(run_dir / "bench_arm.json")
        cached = result is not None and result.get("settings_hash") == key
        if not cached:
            result = dict(adapt_flow(config))
            result["settings_hash"] = key
            result["metrics"] = _read_json(run_dir / "metrics.json") or []
            _write_json(run_dir / "bench_arm.json", result)
        curve = []
        for k in eval_iterations(demo.iterations):
            if k == demo.iterations:
                curve.append((k, float(result["success_after"])))
                continue
            checkpoint = str(run_dir / "iterations" / f"{k:04d}" / "policy")
            curve.append((k, evaluate(checkpoint, demo.task, demo.eval_episodes, demo.max_steps, demo.workers,
                                      seed_dir / f"eval-{arm}-it{k:04d}")))
        runs.append({"arm": arm, "seed": seed, "task": demo.task, "base_success": base_success, "target": target,
                     "iterations_to_target": first_reaching(curve, target), "greedy_curve": curve,
                     "success_after": result["success_after"], "lge": result.get("lge", "not recorded"),
                     "warm_started": warm_started(result), "cached": cached,
                     "curve": [row.get("rollout/success_rate") for row in result["metrics"]]})
    return runs


def payload_for(runs: list[dict], arms: list[str], demo) -> dict:
    """The efficiency protocol's payload shape, so that its table and plot render this run too."""
    budget = demo.iterations
    summaries = {arm: summarise(r["iterations_to_target"] for r in runs if r["arm"] == arm) for arm in arms}
    rows = []
    for arm in arms:
        its = summaries[arm]
        arm_runs = [r for r in runs if r["arm"] == arm]
        rows.append({"arm": arm, "label": ARM_LABELS[arm], "iterations_to_target": its,
                     "rollouts_to_target": summarise(None if v is None else v * demo.batch_size for v in its["values"]),
                     "reached": {"runs": its["n"], "of": len(its["values"])},
                     "ratio_vs_binary": (ratio_vs_binary(summaries["binary"], its, budget) if "binary" in summaries
                                         else {"value": None, "bound": "unknown"}),
                     "success_after": summarise(r["success_after"] for r in arm_runs), "runs": arm_runs})
    binary_like = [r for r in runs if r["arm"] == arms[0]]
    return {"rows": rows, "target_success": sum(r["target"] for r in binary_like) / len(binary_like),
            "targets": {f"{r['task']} seed {r['seed']}": round(r["target"], 4) for r in binary_like},
            "eval_every": eval_iterations(budget)[0], "eval_episodes": demo.eval_episodes, "criterion": CRITERION,
            "budget_iterations": budget, "budget_rollouts": budget * demo.batch_size, "batch_size": demo.batch_size,
            "tasks": [demo.task], "suite": f"the main job's setting ({demo.task}, base pre-trained on the other "
                                          "libero_object tasks)",
            "full_warm_starts": {"warm": sum(r["warm_started"] for r in runs if r["arm"] == "full"),
                                 "runs": sum(r["arm"] == "full" for r in runs)},
            "curriculum": "full arm: each seed's memory is empty when its run starts (one new task), as in the demo",
            "lge": sorted({str(r["lge"]) for r in runs if r["arm"] == "full"}),
            "setting": {k: v for k, v in dataclasses.asdict(demo).items() if k not in ("run_dir", "data_dir", "seed")}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--arms", nargs="+", default=["binary", "full"], choices=["binary", "full"])
    parser.add_argument("--work-dir", default="runs/bench-efficiency-transfer")
    parser.add_argument("--out", default="results/efficiency/efficiency_transfer.json")
    add_server_options(parser)
    parser.add_argument("--grpo", nargs="+", default=[], metavar="FIELD=VALUE",
                        help="GRPOConfig fields for every arm, e.g. adv_std_floor=0.35")
    parser.add_argument("--reward", nargs="+", default=[], metavar="FIELD=VALUE",
                        help="the full arm's RewardConfig fields, e.g. kind=uniform")
    parser.add_argument("--quick", action="store_true",
                        help="the demo's CI-smoke settings (DemoConfig.quick): every stage runs, the numbers mean nothing")
    args = parser.parse_args()
    prepare_process()
    connect_prefect(args)
    record = BenchmarkRecord("efficiency_transfer", notes=STAND_INS)
    work = Path(args.work_dir)
    demos = [demo_config(seed, work, args.quick) for seed in args.seeds]
    grpo, reward = parse_grpo(args.grpo), parse_reward(args.reward)
    runs = [run for demo in demos for run in run_seed(demo, args.arms, grpo, reward)]
    payload = payload_for(runs, args.arms, demos[0])
    out = Path(args.out)
    figure = plot(payload, out.with_name(out.stem + "_curves.png"))
    record.settings = {"seeds": args.seeds, "arms": args.arms, "work_dir": str(work), "quick": args.quick, "grpo": grpo,
                       "reward": reward,
                       "plot": figure.name}
    record.results = payload
    reused = sum(r["cached"] for r in runs)
    cache_note = (f" {reused} of {len(runs)} arm runs were read from {work}'s cache, written by earlier "
                  f"invocations, so this record's wall time does not include them." if reused else "")
    record.notes += f"; {cache_note.strip()}" if cache_note else ""
    body = markdown(payload).split("\n", 1)[1]
    text = (f"# Sample efficiency (Table 4's criterion) in the main job's setting\n\n"
            f"Seeds {', '.join(map(str, args.seeds))}; full-method LGE: {'; '.join(payload['lge'])}. "
            + (f"GRPOConfig changed for every arm: {', '.join(f'{k}={v!r}' for k, v in grpo.items())}. " if grpo else "")
            + (f"RewardConfig changed for the full arm: {', '.join(f'{k}={v!r}' for k, v in reward.items())}. "
               if reward else "")
            + f"Success in {RATE_CAPTION}; curves in `{figure.name}`. {STAND_INS}.{cache_note}\n" + body)
    record.write(out, markdown=text)
    print(text)


if __name__ == "__main__":
    main()
