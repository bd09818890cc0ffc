"""``agentic-vla sft``: pre-train the base policy (Prefect flow ``sft``)."""

from __future__ import annotations


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options

    p = subparsers.add_parser("sft", help="pre-train the base policy on expert demos (flow `sft`)",
                              description="Collect demos for each task (reused when present) and train one "
                                          "policy per seed by behaviour cloning.")
    p.add_argument("--task", action="append", required=True, dest="tasks", help="task name; repeat for several")
    p.add_argument("--demos", type=int, default=50, help="demos per task (1 = the paper's one-shot setting)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--steps", type=int, default=None, help="gradient steps (default: TrainConfig.steps)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--obs-mode", choices=["lowdim", "camera"], default="lowdim")
    p.add_argument("--run-dir", default=None, help="output folder (default runs/sft-<time>)")
    p.add_argument("--data-dir", default="data/demos")
    p.add_argument("--suggestions", action="store_true",
                   help="learn to follow LGE suggestions: perturbed demos with counterfactual branches, hindsight "
                        "relabelled (docs/lge.md); without it the policy ignores suggestions")
    p.add_argument("--branches", type=int, default=2, help="with --suggestions: branch points per demo")
    p.add_argument("--suggestion-fraction", type=float, default=0.5,
                   help="with --suggestions: share of samples given their hindsight suggestion")
    add_server_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process
    from agentic_vla.policy.training import TrainConfig
    from flows.config import SFTRunConfig

    prepare_process()
    kwargs = {"run_dir": args.run_dir} if args.run_dir else {}
    if args.suggestions:
        kwargs["perturbation"] = {"branches": args.branches}
    fraction = args.suggestion_fraction if args.suggestions else 0.0
    config = SFTRunConfig(tasks=args.tasks, demos_per_task=args.demos, seeds=args.seeds, data_dir=args.data_dir,
                          obs_mode=args.obs_mode, train=TrainConfig(**({} if args.steps is None else {"steps": args.steps}),
                                                                    batch_size=args.batch_size, lr=args.lr,
                                                                    suggestion_fraction=fraction),
                          **kwargs)
    connect_prefect(args)
    from flows.sft import sft_flow

    result = sft_flow(config)
    print("checkpoints:", *result["checkpoints"], sep="\n  ")
    return 0
