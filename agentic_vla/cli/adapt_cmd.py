"""``agentic-vla adapt``: online adaptation to one task (Prefect flow ``adapt``, Algorithm 1).

Every ablation and control of the paper is a switch here. The options are generated from
``AdaptRunConfig`` (``flows/adapt_config.py``): its plain fields in field order, with their types,
defaults, choices and docs; this module only names the flags that predate that (``--base``,
``--no-em``) and the nested fields the command line reaches (``options``).
"""

from __future__ import annotations

import argparse
import json

# A short timeout for the VLM explorer the command line builds: each query blocks one environment worker.
VLM_TIMEOUT_S = 5.0


def critic_option(text: str) -> tuple[str, object]:
    """``key=value`` -> (key, value), the value parsed as JSON where it is JSON (numbers, true,
    lists...), else kept as the string."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


def __getattr__(name: str):
    # REWARDS, the reward kinds --reward accepts, is the domain's list, imported when asked for
    # (the import costs torch, which `agentic-vla --help` must not pay).
    if name == "REWARDS":
        from agentic_vla.rl.rewards import REWARD_KINDS

        return list(REWARD_KINDS)
    raise AttributeError(name)


def options():
    """The options of ``adapt``, each naming the ``AdaptRunConfig`` field it sets."""
    from agentic_vla.cli._options import Option, config_options
    from agentic_vla.critics.exploration import EXPLORER_KINDS
    from agentic_vla.decomposers import BACKENDS
    from agentic_vla.rl.rewards import REWARD_KINDS
    from flows.adapt_config import AdaptRunConfig

    nested = {
        "grpo": [Option("grpo.group_size"), Option("grpo.batch_size")],
        "reward": [Option("reward.kind", "--reward", doc="reward", choices=REWARD_KINDS)],
        "decomposer": [Option("decomposer.backend", "--decomposer", doc="decomposer", choices=BACKENDS),
                       Option("decomposer.url", "--llm-url"), Option("decomposer.model", "--llm-model")],
        "explorer": [Option("explorer.kind", "--explorer", doc="explorer",
                            choices=[k for k in EXPLORER_KINDS if k != "none"]),  # "none" is --no-lge
                     Option("explorer.client.base_url", "--vlm-url"),
                     Option("explorer.client.model", "--vlm-model"),
                     # one key variable for both model servers
                     Option("explorer.client.api_key_env", "--api-key-env", also=("decomposer.api_key_env",)),
                     Option("explorer", "--no-lge", const=None)],
        "critic": [Option("critic.kind", "--critic", doc="critic"),
                   Option("critic.options", "--critic-option", type=critic_option, repeat=True, metavar="KEY=VALUE")],
    }
    rename = {"base_checkpoint": Option("base_checkpoint", "--base"), "use_memory": Option("use_memory", "--no-em")}
    return AdaptRunConfig, config_options(AdaptRunConfig, nested, rename)


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options
    from agentic_vla.cli._options import add_command, add_options

    def build(p) -> None:
        add_options(p, *options())
        add_server_options(p)

    p = add_command(subparsers, "adapt", build,
                    help="adapt a base policy to a task with ARS, LGE, GRPO and the memory (flow `adapt`)",
                    description="Decompose the instruction, warm-start from the Experience Memory, run GRPO "
                                "iterations, evaluate, and store the adapted policy in the memory. Started again "
                                "with the same --run-dir, a run resumes where it stopped.")
    p.set_defaults(func=run)


def config_from_args(args):
    """The ``AdaptRunConfig`` the command line asks for (validated: a bad switch fails here)."""
    from agentic_vla.cli._options import given
    from agentic_vla.config import from_dict, nest

    cls, opts = options()
    values = given(args, opts)
    if "critic.options" in values:
        values["critic.options"] = dict(values["critic.options"])
    if "explorer" in values:  # --no-lge: no explorer, whatever else was said about one
        values = {k: v for k, v in values.items() if not k.startswith("explorer.")}
    elif values.get("explorer.kind") == "vlm":
        values["explorer.client.timeout_s"] = VLM_TIMEOUT_S
    else:  # the VLM's server settings mean nothing to the scene critic
        values = {k: v for k, v in values.items() if not k.startswith("explorer.client.")}
    return from_dict(cls, nest(values))


def preflight(config) -> None:
    """What the flow would only find out inside a Prefect run (where a failure is a logged
    traceback and a failed run): the run folder belongs to this run, the base checkpoint loads,
    and the model servers' keys are there."""
    from agentic_vla.clients.transport import read_key
    from agentic_vla.policy import load_policy
    from flows.run_folder import check_run_dir

    check_run_dir(config)
    load_policy(config.base_checkpoint)
    for name, option in config.api_key_envs():
        read_key(name, option)


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process

    prepare_process()
    config = config_from_args(args)
    preflight(config)  # every refusal happens here, as one line, before a flow run or a file exists
    connect_prefect(args)
    from flows.dask_rollouts import run_adapt

    run_adapt(config)  # on a Dask task runner (one cluster for the run) with --rollout-backend dask; the flow
    return 0           # prints its closing summary
