"""``agentic-vla adapt``: online adaptation to one task (Prefect flow ``adapt``, Algorithm 1).

Every ablation and control of the paper is a switch here (see ``flows/adapt_config.py``).
"""

from __future__ import annotations

import argparse
import json

REWARDS = ["ars", "binary", "progress", "uniform", "fixed_schedule", "learning_progress"]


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


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options

    p = subparsers.add_parser("adapt", help="adapt a base policy to a task with ARS, LGE, GRPO and the memory "
                                            "(flow `adapt`)",
                              description="Decompose the instruction, warm-start from the Experience Memory, run "
                                          "GRPO iterations, evaluate, and store the adapted policy in the memory. "
                                          "Started again with the same --run-dir, a run resumes where it stopped.")
    p.add_argument("--task", required=True, help="task name (see `agentic-vla tasks`)")
    p.add_argument("--base", required=True, help="base policy folder, e.g. written by `agentic-vla sft`")
    p.add_argument("--iterations", type=int, default=10, help="GRPO iterations")
    p.add_argument("--reward", choices=REWARDS, default="ars",
                   help="ars: the method; binary: SimpleVLA-RL (ablation); progress: no sub-goal weights "
                        "(ablation); sub-goal weighting controls: uniform (equal weights), fixed_schedule "
                        "(hand-set curriculum over the iterations), learning_progress (learning-progress sampling)")
    p.add_argument("--decomposer", choices=["rule", "llm", "none", "fixed3"], default="rule",
                   help="ARS sub-goals: rule (embedded parser), llm (OpenAI-compatible server, falls back to rule "
                        "with a warning), none / fixed3 (the paper's baselines)")
    p.add_argument("--llm-url", default="http://127.0.0.1:8000/v1", help="OpenAI-compatible base URL (--decomposer llm)")
    p.add_argument("--llm-model", default="", help="model name as the LLM server knows it")
    p.add_argument("--explorer", choices=["scene", "vlm"], default="scene",
                   help="LGE critic: scene (embedded, privileged state; stand-in for a VLM) or vlm (OpenAI-compatible "
                        "vision server, e.g. Qwen3-VL, falling back to scene)")
    p.add_argument("--vlm-url", default="http://127.0.0.1:8000/v1", help="OpenAI-compatible base URL (--explorer vlm)")
    p.add_argument("--vlm-model", default="", help="model name as the VLM server knows it")
    p.add_argument("--api-key-env", default="",
                   help="NAME of the environment variable holding the model servers' API key (never the key itself)")
    p.add_argument("--no-lge", action="store_true", help="no language-guided exploration (ablation)")
    p.add_argument("--intrinsic", choices=["none", "rnd", "icm"], default="none",
                   help="exploration control in place of LGE: an RND or ICM bonus added to the trajectory "
                        "reward (needs --no-lge)")
    p.add_argument("--intrinsic-coef", type=float, default=0.1,
                   help="R = R_ext + coef x bonus (bonuses are normalised to about 1)")
    p.add_argument("--critic", default="state",
                   help="progress critic of the dense rewards: state (the privileged-state stand-in for VLAC, "
                        "default), learned (--critic-option path=DIR), http (--critic-option url=...), see "
                        "docs/critics.md; or 'package.module:Class'")
    p.add_argument("--critic-option", type=critic_option, action="append", default=[], metavar="KEY=VALUE",
                   help="a keyword option of the critic, repeatable; values are parsed as JSON where possible")
    p.add_argument("--no-em", action="store_true", help="no experience memory: no warm start, no insertion (ablation)")
    p.add_argument("--retrieval", choices=["similarity", "random"], default="similarity",
                   help="random: k random entries mixed uniformly (control)")
    p.add_argument("--memory", default="runs/memory", help="Experience Memory store folder")
    p.add_argument("--group-size", type=int, default=8, help="rollouts per initial state (GRPO group)")
    p.add_argument("--batch-size", type=int, default=32, help="rollouts per iteration")
    p.add_argument("--eval-episodes", type=int, default=50, help="evaluation episodes before and after")
    p.add_argument("--no-eval-before", action="store_true", help="skip evaluating the starting policy")
    p.add_argument("--insert-threshold", type=float, default=0.1,
                   help="store the adapted policy only if its success rate is at least this")
    p.add_argument("--workers", type=int, default=None, help="environment worker processes (default: one per core)")
    p.add_argument("--max-steps", type=int, default=None, help="override the task's episode length")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rollout-backend", choices=["local", "dask"], default="local",
                   help="local: worker processes on this machine; dask: rollout groups on a Dask cluster "
                        "(flows/dask_rollouts.py); a scaling option, not a paper control")
    p.add_argument("--dask-address", default=None,
                   help="Dask scheduler address, e.g. tcp://127.0.0.1:8786 (with --rollout-backend dask)")
    p.add_argument("--control", choices=("native", "robosuite"), default="native",
                   help="environment control step: the compiled OSC controller (default) or robosuite's own "
                        "Python step, the reference (same trajectories, ~5x slower)")
    p.add_argument("--run-dir", default=None, help="output folder (default runs/adapt-<time>); reuse it to resume")
    add_server_options(p)
    p.set_defaults(func=run)


def config_from_args(args):
    """The ``AdaptRunConfig`` the command line asks for (validated: a bad switch fails here)."""
    from agentic_vla.clients import ChatClientConfig
    from agentic_vla.critics import CriticConfig, ExplorationConfig
    from agentic_vla.decomposers import DecomposerConfig
    from agentic_vla.rollout import default_workers
    from flows.adapt_config import AdaptRunConfig
    from agentic_vla.rl.rewards import RewardConfig
    from agentic_vla.rl.update import GRPOConfig

    kwargs = {"run_dir": args.run_dir} if args.run_dir else {}
    if args.no_lge:
        kwargs["explorer"] = None
    elif args.explorer == "vlm":
        # A short timeout: the query blocks one environment worker.
        kwargs["explorer"] = ExplorationConfig(kind="vlm", client=ChatClientConfig(
            base_url=args.vlm_url, model=args.vlm_model, timeout_s=5.0, api_key_env=args.api_key_env))
    return AdaptRunConfig(task=args.task, base_checkpoint=args.base, memory=args.memory, iterations=args.iterations,
                          grpo=GRPOConfig(group_size=args.group_size, batch_size=args.batch_size),
                          reward=RewardConfig(kind=args.reward), use_memory=not args.no_em,
                          decomposer=DecomposerConfig(backend=args.decomposer, url=args.llm_url, model=args.llm_model,
                                                      api_key_env=args.api_key_env),
                          retrieval=args.retrieval, eval_episodes=args.eval_episodes,
                          eval_before=not args.no_eval_before, insert_threshold=args.insert_threshold,
                          workers=default_workers() if args.workers is None else args.workers,
                          max_steps=args.max_steps, control=args.control, seed=args.seed,
                          critic=CriticConfig(args.critic, dict(args.critic_option)), intrinsic=args.intrinsic,
                          intrinsic_coef=args.intrinsic_coef, rollout_backend=args.rollout_backend,
                          dask_address=args.dask_address, **kwargs)


def preflight(config) -> None:
    """What the flow would only find out inside a Prefect run (where a failure is a logged
    traceback and a failed run): the run folder belongs to this run, the base checkpoint loads,
    and the model servers' keys are there."""
    from agentic_vla.clients.transport import read_key
    from agentic_vla.policy import load_policy
    from flows.run_folder import check_run_dir

    check_run_dir(config)
    load_policy(config.base_checkpoint)
    if config.decomposer.backend == "llm":
        read_key(config.decomposer.api_key_env, "--api-key-env")
    if config.explorer is not None and config.explorer.kind == "vlm":
        read_key(config.explorer.client.api_key_env, "--api-key-env")
    if config.critic.kind == "http":
        read_key(config.critic.options.get("api_key_env"), "--critic-option api_key_env")


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process

    prepare_process()
    config = config_from_args(args)
    preflight(config)  # every refusal happens here, as one line, before a flow run or a file exists
    connect_prefect(args)
    from flows.dask_rollouts import run_adapt

    result = run_adapt(config)  # on a Dask task runner (one cluster for the run) with --rollout-backend dask
    before = result.get("success_before")
    print(f"success {'-' if before is None else f'{before:.2f}'} -> {result['success_after']:.2f}; "
          f"memory: {result['memory']}; details in {result['run_dir']}/adapt_result.json")
    return 0
