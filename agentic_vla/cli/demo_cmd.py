"""``agentic-vla demo``: the main job on the embedded default (see flows/demo.py).

Pre-train on a few LIBERO-Object tasks, adapt to a new one with the full method (ARS, LGE,
Experience Memory, GRPO), and print success before -> after and where to look in the Prefect UI.
"""

from __future__ import annotations


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options

    p = subparsers.add_parser("demo", help="the main job: pre-train, then adapt to a new task with the full method",
                              description="Collect expert demos and pre-train the small VLA on a few tasks, then "
                                          "adapt it to a new task with ARS rewards, language-guided exploration and "
                                          "the Experience Memory (GRPO), evaluating before and after; recorded in "
                                          "the local Prefect server. About 11-12 minutes on 2 otherwise idle cores.")
    p.add_argument("--run-dir", default=None, help="output folder (default runs/demo-<time>)")
    p.add_argument("--pretrain-task", action="append", dest="pretrain_tasks", default=None,
                   help="pre-training task (repeatable; default libero_object/0-3 and 5-9)")
    p.add_argument("--task", default=None, help="the new task to adapt to (default libero_object/4)")
    p.add_argument("--demos", type=int, default=None, help="expert demos per pre-training task")
    p.add_argument("--sft-steps", type=int, default=None, help="SFT gradient steps")
    p.add_argument("--iterations", type=int, default=None, help="GRPO iterations on the new task")
    p.add_argument("--eval-episodes", type=int, default=None, help="evaluation episodes before and after")
    p.add_argument("--max-steps", type=int, default=None, help="episode cap for rollouts and evaluation")
    p.add_argument("--workers", type=int, default=None, help="environment worker processes")
    p.add_argument("--memory", default=None, help="Experience Memory store (default: a fresh one in the run folder)")
    p.add_argument("--data-dir", default=None, help="expert demo cache (default data/demos, shared with `collect`)")
    p.add_argument("--suggestions", action="store_true", default=None,
                   help="pre-train with the suggestion recipe (perturbed demos + relabelling, docs/lge.md) so that "
                        "LGE's suggestions change the policy's actions; slower collection")
    p.add_argument("--seed", type=int, default=None, help="seed of pre-training, rollouts and evaluation (default 0)")
    p.add_argument("--temperature", type=float, default=None,
                   help="rollout sampling temperature of the GRPO iterations (default: DemoConfig's)")
    p.add_argument("--quick", action="store_true",
                   help="CI smoke: 1 pre-training task, 2 demos, 1 iteration, 16-step episodes (about a minute; "
                        "the numbers mean nothing)")
    add_server_options(p)
    p.set_defaults(func=run)


def config_from_args(args):
    from flows.demo import DemoConfig

    overrides = {name: value for name, value in (
        ("run_dir", args.run_dir), ("pretrain_tasks", args.pretrain_tasks), ("task", args.task),
        ("demos_per_task", args.demos), ("sft_steps", args.sft_steps), ("iterations", args.iterations),
        ("eval_episodes", args.eval_episodes), ("max_steps", args.max_steps), ("workers", args.workers),
        ("memory", args.memory), ("data_dir", args.data_dir), ("suggestions", args.suggestions),
        ("seed", args.seed), ("temperature", args.temperature)) if value is not None}
    return DemoConfig.quick(**overrides) if args.quick else DemoConfig(**overrides)


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process

    prepare_process()
    # The server first: Prefect reads PREFECT_API_URL once, when it is first imported, and
    # flows.demo imports it; imported earlier, the flows would run on a throw-away server.
    connect_prefect(args)
    from flows.demo import demo_flow, format_summary

    config = config_from_args(args)
    print(f"demo: pre-train on {', '.join(config.pretrain_tasks)}, then adapt to {config.task}; "
          f"run folder {config.run_dir}")
    summary = demo_flow(config)
    # Printed here as well as logged by the flow: the flow's prints are Prefect INFO logs, which the
    # quiet console settings (ops.prefect_server) keep off the terminal; the UI shows them.
    print("\n== demo finished (embedded stand-ins, not the paper's models) ==")
    print(format_summary(summary))
    return 0
