"""``agentic-vla sft``: pre-train the base policy (Prefect flow ``sft``).

The options are generated from ``SFTRunConfig`` (``flows/config.py``) and the ``TrainConfig`` it
holds; ``--suggestions`` switches on the suggestion recipe, whose two numbers live beside it.
"""

from __future__ import annotations


def options():
    """The options of ``sft``, each naming the ``SFTRunConfig`` field it sets."""
    from agentic_vla.cli._options import Option, config_options
    from flows.config import SFTRunConfig

    nested = {
        "tasks": [Option("tasks", "--task", repeat=True, type=str)],
        "seeds": [Option("seeds", nargs="+", type=int)],
        "train": [Option("train.steps", doc="train"), Option("train.batch_size", doc="train"),
                  Option("train.lr", doc="train"), Option("train.position_noise"),
                  Option("train.history_dropout")],
    }
    rename = {"demos_per_task": Option("demos_per_task", "--demos")}
    return SFTRunConfig, config_options(SFTRunConfig, nested, rename)


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options
    from agentic_vla.cli._options import add_command, add_options

    def build(p) -> None:
        from flows.config import SUGGESTION_BRANCHES, SUGGESTION_FRACTION

        add_options(p, *options())
        p.add_argument("--policy", default=None, metavar="JSON|FILE",
                       help="the policy's config (SFTRunConfig.policy): a JSON object or a .json file of it, e.g. "
                            "'{\"type\": \"hf_vla\", \"base_path\": \"/models/openvla-7b\"}' (docs/policies.md); "
                            "default: TinyVLA's defaults")
        p.add_argument("--suggestions", action="store_true",
                       help="learn to follow LGE suggestions: perturbed demos with counterfactual branches, hindsight "
                            "relabelled (docs/lge.md); without it the policy ignores suggestions")
        p.add_argument("--branches", type=int, default=SUGGESTION_BRANCHES,
                       help="with --suggestions: branch points per demo (default: %(default)s)")
        p.add_argument("--suggestion-fraction", type=float, default=SUGGESTION_FRACTION,
                       help="with --suggestions: share of samples given their hindsight suggestion "
                            "(default: %(default)s)")
        p.add_argument("--dagger-rounds", type=int, default=0,
                       help="after cloning the demos, this many DAgger rounds: the expert labels the policy's own "
                            "episodes from the demos' start states, then training goes on over demos and labels "
                            "(SFTRunConfig.dagger; docs/recipe.md). Supervision beyond the demos: off by default")
        p.add_argument("--dagger-steps", type=int, default=None,
                       help="with --dagger-rounds: training steps after each round (default: DAggerConfig's)")
        p.add_argument("--dagger-fresh", action="store_true",
                       help="with --dagger-rounds: start each round's episodes from new placements instead of the "
                            "demos' start states (DAggerConfig.start_states='fresh': more scenes than demos)")
        add_server_options(p)

    p = add_command(subparsers, "sft", build, help="pre-train the base policy on expert demos (flow `sft`)",
                    description="Collect demos for each task (reused when present) and train one policy per seed "
                                "by behaviour cloning.")
    p.set_defaults(func=run)


def config_from_args(args):
    """The ``SFTRunConfig`` the command line asks for (validated)."""
    from agentic_vla.cli._options import given
    from agentic_vla.config import from_dict, nest
    from agentic_vla.errors import ConfigError

    cls, opts = options()
    values = given(args, opts)
    if args.policy is not None:
        values["policy"] = policy_option(args.policy)
    if args.suggestions:
        values["perturbation"] = {"branches": args.branches}
        values["train.suggestion_fraction"] = args.suggestion_fraction
    for flag, value in (("--dagger-steps", args.dagger_steps is not None), ("--dagger-fresh", args.dagger_fresh)):
        if value and not args.dagger_rounds:
            raise ConfigError(f"{flag} changes the DAgger rounds: give --dagger-rounds too")
    if args.dagger_rounds:
        values["dagger"] = {"rounds": args.dagger_rounds,
                            **({} if args.dagger_steps is None else {"steps_per_round": args.dagger_steps}),
                            **({"start_states": "fresh"} if args.dagger_fresh else {})}
    return from_dict(cls, nest(values))


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process

    prepare_process()
    config = config_from_args(args)
    connect_prefect(args)
    from flows.sft import sft_flow

    sft_flow(config)  # prints its closing summary
    return 0


def policy_option(text: str) -> dict:
    """``--policy``: a JSON object, or the path of a file holding one."""
    import json
    from pathlib import Path

    from agentic_vla.errors import ConfigError

    source = text
    if not text.lstrip().startswith("{"):
        path = Path(text)
        if not path.is_file():
            raise ConfigError(f"--policy {text!r} is neither a JSON object nor a file")
        try:
            source = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"--policy {text}: cannot be read ({type(exc).__name__})") from None
    try:
        value = json.loads(source)
    except ValueError as exc:
        raise ConfigError(f"--policy is not valid JSON: {exc}") from None
    if not isinstance(value, dict):
        raise ConfigError(f"--policy must be a JSON object of policy config fields, got {type(value).__name__}")
    return value

