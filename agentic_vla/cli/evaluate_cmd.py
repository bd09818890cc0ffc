"""``agentic-vla evaluate``: success rate of checkpoints (Prefect flow ``evaluate``).

The options are generated from ``EvalRunConfig`` (``flows/config.py``).
"""

from __future__ import annotations


def options():
    """The options of ``evaluate``, each naming the ``EvalRunConfig`` field it sets."""
    from agentic_vla.cli._options import Option, config_options
    from flows.config import EvalRunConfig

    nested = {"checkpoints": [Option("checkpoints", "--checkpoint", repeat=True, type=str)],
              "tasks": [Option("tasks", "--task", repeat=True, type=str)]}
    return EvalRunConfig, config_options(EvalRunConfig, nested, rename={"greedy": Option("greedy", "--sample")})


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options
    from agentic_vla.cli._options import add_command, add_options

    def build(p) -> None:
        add_options(p, *options())
        add_server_options(p)

    p = add_command(subparsers, "evaluate", build,
                    help="success rate per task over fixed initial states (flow `evaluate`)",
                    description="Evaluate one checkpoint per seed; success comes from the environment's own check. "
                                "Reports mean and std over checkpoints.")
    p.set_defaults(func=run)


def config_from_args(args):
    from agentic_vla.cli._options import given
    from agentic_vla.config import from_dict

    cls, opts = options()
    return from_dict(cls, given(args, opts))


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process

    prepare_process()
    config = config_from_args(args)
    connect_prefect(args)
    from flows.evaluate import evaluate_flow

    evaluate_flow(config)  # prints its closing summary
    return 0
