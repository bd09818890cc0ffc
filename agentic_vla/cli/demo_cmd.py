"""``agentic-vla demo``: the main job on the embedded default (see flows/demo.py).

Pre-train on a few LIBERO-Object tasks, adapt to a new one with the full method (ARS, LGE,
Experience Memory, GRPO), and print success before -> after and where to look in the Prefect UI.
"""

from __future__ import annotations


def options():
    """The options of ``demo``, each naming the ``DemoConfig`` field it sets."""
    from agentic_vla.cli._options import Option, config_options
    from flows.demo import DemoConfig

    nested = {"pretrain_tasks": [Option("pretrain_tasks", "--pretrain-task", repeat=True, type=str)]}
    rename = {"demos_per_task": Option("demos_per_task", "--demos")}
    return DemoConfig, config_options(DemoConfig, nested, rename)


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options
    from agentic_vla.cli._options import add_command, add_options

    def build(p) -> None:
        add_options(p, *options())
        p.add_argument("--quick", action="store_true",
                       help="CI smoke: 1 pre-training task, 2 demos, 1 iteration, 16-step episodes (about a minute; "
                            "the numbers mean nothing); the options above still override it")
        add_server_options(p)

    p = add_command(subparsers, "demo", build,
                    help="the main job: pre-train, then adapt to a new task with the full method",
                    description="Collect expert demos and pre-train the small VLA on a few tasks, then adapt it to a "
                                "new task with ARS rewards, language-guided exploration and the Experience Memory "
                                "(GRPO), evaluating before and after; recorded in the local Prefect server. "
                                "docs/results.md gives its wall time on 2 cores.")
    p.set_defaults(func=run)


def config_from_args(args):
    from agentic_vla.cli._options import given

    cls, opts = options()
    overrides = given(args, opts)  # only what the command line gave: the rest is DemoConfig's (or quick's)
    return cls.quick(**overrides) if args.quick else cls(**overrides)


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
