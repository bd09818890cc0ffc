"""The base policy's behaviour-cloning recipe, one ingredient at a time (issue #20).

    python -m ops.bench.bc_recipe [--tasks robosuite/lift libero_object/0] [--variants bc-1500 bc-5000 ...]
                                  [--demo-counts 50] [--episodes 50] [--seeds 0] [--workers 2]
                                  [--obs-mode lowdim|camera]

Each (task, variant, demo count, seed) trains one TinyVLA on that task's scripted-expert demos
(collected from sampled placements, ``tasks.collect.INIT_STATES``) and evaluates it greedily on
``--episodes`` episodes from states no demo starts from: robosuite placement seeds from 100000,
LIBERO's fixed states. Success is the environment's own check, with a 95% Wilson interval.
Embedded stand-in throughout: TinyVLA on low-dim observations, not OpenVLA-OFT.

Variants (``VARIANTS``): training steps and learning rate, receding-horizon execution
(``n_action_steps`` of the 8-step chunk run before the policy is asked again), and DAgger rounds
(``agentic_vla.policy.dagger``: the expert labels the policy's own states), and DART noise in
the demos (``agentic_vla.experts.perturb``: noisy execution, the expert's clean action recorded),
Gaussian bin targets, the position noise and a scene shift (``TrainConfig.position_noise``,
``scene_shift``), a moving average of the weights
(``TrainConfig.ema_decay``), and TinyVLA config overrides
(``policy``: a wider or deeper trunk, the relative positions' scale, dropout, objects without
their table positions, per-dimension action and state normalisation, observation history). ``--obs-mode camera`` runs
demos, training (``use_images``) and evaluation with camera images as well.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from ops.bench.protocols.base import CACHED_BASES_POSITION_NOISE

# A checkpoint folder's name, and the pattern that reads it back (ops.bench.bc_pairs).
CHECKPOINT_NAME = re.compile(r"^(?P<variant>.+)-d(?P<demos>\d+)-s(?P<seed>\d+)-e(?P<expert>\d+)-")


def checkpoint_name(variant: str, n_demos: int, seed: int, expert_version: int, camera: bool = False) -> str:
    return f"{variant}-d{n_demos}-s{seed}-e{expert_version}-sampled{'-camera' if camera else ''}"


# The training position noise of every variant that names none: the value its rows in results/ were
# trained with (the protocols' cached bases too), kept whatever TrainConfig's default becomes.
VARIANT_POSITION_NOISE = CACHED_BASES_POSITION_NOISE


def variant_train_config(spec: dict, seed: int):
    """The ``TrainConfig`` a variant trains with: its own fields, else the values its rows were
    measured with (not TrainConfig's defaults, which may move)."""
    from agentic_vla.policy import training

    return training.TrainConfig(steps=spec["steps"], lr=spec.get("lr", 1e-3), seed=seed,
                                target_sigma_bins=spec.get("target_sigma_bins", 0.0),
                                scene_shift=spec.get("scene_shift", 0.0),
                                position_noise=spec.get("position_noise", VARIANT_POSITION_NOISE),
                                ema_decay=spec.get("ema_decay"), history_dropout=spec.get("history_dropout", 0.0))


VARIANTS: dict[str, dict] = {
    "bc-1500": {"steps": 1500},  # the previous sft_bench setting
    "bc-5000": {"steps": 5000},
    "bc-5000-exec4": {"steps": 5000, "n_action_steps": 4, "checkpoint_of": "bc-5000"},
    "bc-1500-lr3e-3": {"steps": 1500, "lr": 3e-3},
    "bc-3000-lr2e-3": {"steps": 3000, "lr": 2e-3},
    "bc-1500+dagger2": {"steps": 1500, "dagger": {"rounds": 2, "steps_per_round": 1000}},
    # DART: demos whose executed translation carries Gaussian noise while the expert's own action is
    # recorded, so they hold the expert's corrections from states off its path (no detours).
    "bc-5000+dart0.15": {"steps": 5000, "perturbation": {"detour_rate": 0.0, "start_detour": 0.0,
                                                         "action_noise": 0.15}},
    "bc-5000+dart0.3": {"steps": 5000, "perturbation": {"detour_rate": 0.0, "start_detour": 0.0,
                                                        "action_noise": 0.3}},
    # DART on the current recipe (Gaussian targets), at a smaller noise than the two above.
    "bc-5000+gauss2+dart0.1": {"steps": 5000, "target_sigma_bins": 2.0,
                               "perturbation": {"detour_rate": 0.0, "start_detour": 0.0, "action_noise": 0.1}},
    "bc-5000+gauss2+dart0.1+offsets": {"steps": 5000, "target_sigma_bins": 2.0,
                                       "perturbation": {"detour_rate": 0.0, "start_detour": 0.0, "action_noise": 0.1},
                                       "policy": {"object_world_positions": False}},
    # HL-Gauss targets: a Gaussian over the bins around the expert's bin (std in bins) instead of one-hot.
    "bc-5000+gauss2": {"steps": 5000, "target_sigma_bins": 2.0},
    "bc-5000+gauss6": {"steps": 5000, "target_sigma_bins": 6.0},
    # Long demos (LIBERO-Long: 265-280 steps each) give 5000 steps only ~23-24 epochs of 50 demos, Lift ~180.
    "bc-20000+gauss2": {"steps": 20000, "target_sigma_bins": 2.0},
    # DAgger on the current recipe, with enough steps per round for long demos.
    "bc-5000+gauss2+dagger2": {"steps": 5000, "target_sigma_bins": 2.0,
                               "dagger": {"rounds": 2, "steps_per_round": 3000}},
    # DAgger whose rounds start from new placements, not the demos' own (``DAggerConfig.start_states``).
    "bc-5000+gauss2+dagger2-fresh": {"steps": 5000, "target_sigma_bins": 2.0,
                                     "dagger": {"rounds": 2, "steps_per_round": 3000, "start_states": "fresh"}},
    # DAgger's schedule with the expert driving every chunk (beta 1): its rounds relabel the demos'
    # own trajectories, so this changes the training schedule and nothing the labels say.
    "bc-5000+gauss2+dagger2-beta1": {"steps": 5000, "target_sigma_bins": 2.0,
                                     "dagger": {"rounds": 2, "steps_per_round": 3000, "beta": 1.0, "beta_decay": 1.0}},
    # As many steps on the demos alone as the DAgger run has trained after one and two rounds.
    "bc-8000+gauss2": {"steps": 8000, "target_sigma_bins": 2.0},
    "bc-11000+gauss2": {"steps": 11000, "target_sigma_bins": 2.0},
    "bc-5000+gauss2+dagger3": {"steps": 5000, "target_sigma_bins": 2.0,
                               "dagger": {"rounds": 3, "steps_per_round": 3000}},
    # The whole scene shifted per sample by up to 5 cm horizontally (``TrainConfig.scene_shift``):
    # traced failures of pick-and-place bases close the gripper 3-4 cm off the object at new placements.
    "bc-5000+gauss2+shift5": {"steps": 5000, "target_sigma_bins": 2.0, "scene_shift": 0.05},
    # Object-minus-gripper positions at 5x the other positions' scale (1 cm -> 0.5): a 4 cm object
    # shift moved the version-4 milk base's chunk-mean y action by 0.08 at the hover.
    "bc-5000+gauss2+rel50": {"steps": 5000, "target_sigma_bins": 2.0, "policy": {"relative_position_scale": 50.0}},
    "bc-5000+gauss2+shift5+rel50": {"steps": 5000, "target_sigma_bins": 2.0, "scene_shift": 0.05,
                                    "policy": {"relative_position_scale": 50.0}},
    # Object tokens without their table positions, only their offsets from the gripper.
    "bc-5000+gauss2+offsets": {"steps": 5000, "target_sigma_bins": 2.0, "policy": {"object_world_positions": False}},
    # Labels to the end of every episode, as DAgger ran before ``DAggerConfig.stop_off_plan``.
    "bc-5000+gauss2+dagger3-allsteps": {"steps": 5000, "target_sigma_bins": 2.0,
                                        "dagger": {"rounds": 3, "steps_per_round": 3000, "stop_off_plan": False}},
    # Fewer steps, and dropout in the trunk: 20000 steps lowered held-out stack success (overfitting).
    "bc-2500+gauss2": {"steps": 2500, "target_sigma_bins": 2.0},
    "bc-5000+gauss2+drop0.1": {"steps": 5000, "target_sigma_bins": 2.0, "policy": {"dropout": 0.1}},
    # The policy ends with an exponential moving average of its weights (``TrainConfig.ema_decay``).
    "bc-5000+gauss2+ema999": {"steps": 5000, "target_sigma_bins": 2.0, "ema_decay": 0.999},
    # Per-dimension normalisation fitted to the demos (agentic_vla.policy.normalize): the action bins
    # over each dimension's demo range (min-max), the positions standardised (mean-std), or both.
    "bc-5000+gauss2+anorm": {"steps": 5000, "target_sigma_bins": 2.0, "policy": {"action_normalization": "min_max"}},
    "bc-5000+gauss2+snorm": {"steps": 5000, "target_sigma_bins": 2.0, "policy": {"state_normalization": "mean_std"}},
    "bc-5000+gauss2+norm": {"steps": 5000, "target_sigma_bins": 2.0,
                            "policy": {"action_normalization": "min_max", "state_normalization": "mean_std"}},
    # Standardised positions on object tokens without their table positions: which positions the
    # standardisation's loss on pick-and-place came from.
    "bc-5000+gauss2+snorm+offsets": {"steps": 5000, "target_sigma_bins": 2.0,
                                     "policy": {"state_normalization": "mean_std", "object_world_positions": False}},
    # A wider, deeper trunk (``policy``: TinyVLAConfig overrides), at the base's steps or twice them.
    "bc-5000+gauss2+d256l3": {"steps": 5000, "target_sigma_bins": 2.0,
                              "policy": {"d_model": 256, "ff_dim": 512, "n_layers": 3}},
    "bc-5000+gauss2+d256l3+offsets": {"steps": 5000, "target_sigma_bins": 2.0,
                                      "policy": {"d_model": 256, "ff_dim": 512, "n_layers": 3,
                                                 "object_world_positions": False}},
    # Observation history (``TinyVLAConfig.history_steps``): the motion since the previous chunk's
    # observation, 8 steps earlier, beside the current one.
    "bc-5000+gauss2+hist8": {"steps": 5000, "target_sigma_bins": 2.0, "policy": {"history_steps": 8}},
    # The same with half the samples trained without their history (``TrainConfig.history_dropout``).
    "bc-5000+gauss2+hist8+hdrop50": {"steps": 5000, "target_sigma_bins": 2.0, "history_dropout": 0.5,
                                     "policy": {"history_steps": 8}},
    # The training position noise (``VARIANT_POSITION_NOISE`` in every other variant) off, and at 1 cm.
    "bc-5000+gauss2+pnoise0": {"steps": 5000, "target_sigma_bins": 2.0, "position_noise": 0.0},
    "bc-5000+gauss2+pnoise10": {"steps": 5000, "target_sigma_bins": 2.0, "position_noise": 0.01},
    # Both small gains on pick-and-place together: no position noise, object tokens as offsets only.
    "bc-5000+gauss2+pnoise0+offsets": {"steps": 5000, "target_sigma_bins": 2.0, "position_noise": 0.0,
                                       "policy": {"object_world_positions": False}},
    "bc-10000+gauss2+d256l3": {"steps": 10000, "target_sigma_bins": 2.0,
                               "policy": {"d_model": 256, "ff_dim": 512, "n_layers": 3}},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["robosuite/lift"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--demo-counts", type=int, nargs="+", default=[50])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work-dir", default="runs/bench-bc")
    parser.add_argument("--out", default="results/bc_recipe/bc_recipe.json")
    parser.add_argument("--obs-mode", choices=("lowdim", "camera"), default="lowdim",
                        help="camera: demos, policy (use_images) and evaluation with camera images too")
    args = parser.parse_args()
    camera = args.obs_mode == "camera"
    import torch

    from agentic_vla.envs import EnvConfig
    from agentic_vla.experts import EXPERT_VERSION
    from agentic_vla.policy import load_policy
    from agentic_vla.policy.protocol import reconfigure
    from agentic_vla.stats import rate_summary
    from ops.bench.common import BenchmarkRecord
    from tasks.collect import collect_demos
    from tasks.evaluate import evaluate_policy
    from tasks.sft import train_base_policy

    torch.set_num_threads(1)
    record = BenchmarkRecord("bc_recipe", notes=f"embedded stand-in: TinyVLA + scripted-expert demos, {args.obs_mode}, "
                                                "not OpenVLA-OFT; success from the environment's check, greedy")
    record.settings = vars(args) | {"variants_defined": {v: VARIANTS[v] for v in args.variants},
                                    "expert_version": EXPERT_VERSION, "decoding": "greedy"}
    out = Path(args.out)
    previous = json.loads(out.read_text())["results"].get("runs", []) if out.is_file() else []
    done = {(r["task"], r["variant"], r["demos"], r["seed"]): r for r in previous
            if r.get("expert_version") == EXPERT_VERSION and r.get("demo_states") == "sampled"
            and r.get("obs_mode", "lowdim") == args.obs_mode}
    runs = list(done.values())
    work = Path(args.work_dir)
    for task in args.tasks:
        reports = {}
        for n_demos in args.demo_counts:
            for variant in args.variants:
                for seed in args.seeds:
                    if (task, variant, n_demos, seed) in done:
                        continue
                    spec = VARIANTS[variant]
                    key = json.dumps(spec.get("perturbation"), sort_keys=True)
                    if key not in reports:
                        reports[key] = collect_demos(task, max(args.demo_counts), "data/demos", progress=False,
                                                     perturbation=spec.get("perturbation"), obs_mode=args.obs_mode)
                    report = reports[key]
                    # execution-only variants evaluate the checkpoint of the variant they name
                    trained_as = spec.get("checkpoint_of", variant)
                    checkpoint = work / task.replace("/", "_") / checkpoint_name(trained_as, n_demos, seed, EXPERT_VERSION, camera)
                    if (checkpoint / "training.json").is_file():
                        summary = json.loads((checkpoint / "training.json").read_text())
                    else:
                        train = variant_train_config(spec, seed)
                        policy_config = {"use_images": True, **spec.get("policy", {})} if camera else spec.get("policy", {})
                        summary = train_base_policy({task: report.path}, n_demos, policy_config, train,
                                                    checkpoint, progress=False, dagger=spec.get("dagger"),
                                                    workers=args.workers)
                    policy = load_policy(checkpoint)
                    if "n_action_steps" in spec:
                        policy = reconfigure(policy, n_action_steps=spec["n_action_steps"])
                    evaluation = evaluate_policy(policy, [task], args.episodes, EnvConfig(obs_mode=args.obs_mode),
                                                 workers=args.workers,
                                                 seed=seed, progress=False)
                    t = evaluation.tasks[0]
                    row = {"task": task, "variant": variant, "demos": n_demos, "seed": seed,
                           "expert_version": EXPERT_VERSION, "demo_states": report.init_states,
                           "obs_mode": args.obs_mode,
                           "success": rate_summary(int(sum(t.successes)), len(t.successes)),
                           "mean_length": float(sum(t.lengths) / len(t.lengths)),
                           "sft_wall_time_s": round(summary["wall_time_s"], 1),
                           "final_loss": round(summary["final_loss"], 4),
                           "final_token_accuracy": round(summary["final_token_accuracy"], 4),
                           "dagger_rounds": summary.get("dagger_rounds", []),
                           "demo_perturbation": spec.get("perturbation")}
                    runs.append(row)
                    print(f"{task} {variant} demos={n_demos} seed={seed}: {row['success']['rate']:.2f} "
                          f"{row['success']['ci95']} (loss {row['final_loss']}, acc {row['final_token_accuracy']})",
                          flush=True)
                    record.results["runs"] = runs
                    record.write(out, markdown=markdown(runs, args.episodes, EXPERT_VERSION))


def markdown(runs: list[dict], episodes: int, expert_version: int) -> str:
    modes = sorted({r.get("obs_mode", "lowdim") for r in runs}) or ["lowdim"]
    lines = [f"# Behaviour-cloning recipe of the base policy (embedded TinyVLA, {', '.join(modes)})", "",
             f"Greedy success on {episodes} evaluation episodes per row, from states no demo starts from; "
             f"95% Wilson interval. Demos from scripted expert version {expert_version} "
             "(`agentic_vla.experts.EXPERT_VERSION`). Variants: `bc-N` N SFT steps on one-hot bin targets, "
             "`+gaussS` Gaussian bin targets of std S bins, `+dartX` demos with DART noise of std X on the "
             "executed translation, `-exec4` 4 actions of each 8-step chunk run before the next query, "
             "`+daggerR` R DAgger rounds, `+shift5` the scene shifted up to 5 cm per sample, `+rel50` "
             "object-minus-gripper positions at scale 50, `+anorm` / `+snorm` / `+norm` per-dimension "
             "action bounds, standardised positions, or both, fitted to the demos, `+hist8` the motion since "
             "the observation 8 steps earlier as well (`+hdrop50`: half the samples trained without it).", "",
             "| task | variant | demos | seed | success | 95% CI | token acc. | SFT s |",
             "|---|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["task"], r["demos"], r["variant"], r["seed"])):
        s = r["success"]
        lines.append(f"| {r['task']} | {r['variant']} | {r['demos']} | {r['seed']} | {s['successes']}/{s['episodes']} "
                     f"({s['rate']:.2f}) | {s['ci95'][0]:.2f}-{s['ci95'][1]:.2f} | {r['final_token_accuracy']:.2f} | "
                     f"{r['sft_wall_time_s']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
