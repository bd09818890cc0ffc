"""``agentic-vla evaluate``: success rate of checkpoints (Prefect flow ``evaluate``)."""

from __future__ import annotations


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options

    p = subparsers.add_parser("evaluate", help="success rate per task over fixed initial states (flow `evaluate`)",
                              description="Evaluate one checkpoint per seed; success comes from the environment's "
                                          "own check. Reports mean and std over checkpoints.")
    p.add_argument("--checkpoint", action="append", required=True, dest="checkpoints",
                   help="policy folder (config.json + model.safetensors); repeat for several seeds")
    p.add_argument("--task", action="append", required=True, dest="tasks")
    p.add_argument("--episodes", type=int, default=50, help="episodes per task and checkpoint (paper: 50)")
    p.add_argument("--workers", type=int, default=0, help="environment worker processes (0 = in-process)")
    p.add_argument("--sample", action="store_true", help="sample actions (T=1) instead of greedy decoding")
    p.add_argument("--obs-mode", choices=["lowdim", "camera"], default="lowdim")
    p.add_argument("--max-steps", type=int, default=None, help="override the tasks' episode length")
    p.add_argument("--run-dir", default=None)
    add_server_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process
    from flows.config import EvalRunConfig

    prepare_process()
    kwargs = {"run_dir": args.run_dir} if args.run_dir else {}
    config = EvalRunConfig(checkpoints=args.checkpoints, tasks=args.tasks, episodes=args.episodes,
                           workers=args.workers, greedy=not args.sample, obs_mode=args.obs_mode,
                           max_steps=args.max_steps, **kwargs)
    connect_prefect(args)
    from flows.evaluate import evaluate_flow

    result = evaluate_flow(config)
    print(f"mean success rate {result['mean_success_rate']:.3f}; details in {result['run_dir']}/eval_result.json")
    return 0
