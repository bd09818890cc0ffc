"""``agentic-vla critic``: train the learned progress critic on demos, and score demos with it."""

from __future__ import annotations


def register(subparsers) -> None:
    p = subparsers.add_parser("critic", help="train / score the learned progress critic (observations only)",
                              description="The learned progress critic (kind 'learned'): an MLP trained on "
                                          "demonstrations, labels from the demos' gripper events and time.")
    sub = p.add_subparsers(dest="critic_command", metavar="ACTION", required=True)

    t = sub.add_parser("train", help="train a critic on robomimic/LIBERO HDF5 demos (low-dim observations)")
    t.add_argument("--demos", action="append", required=True, metavar="FILE.hdf5",
                   help="demo file (repeat for several tasks), e.g. data/demos/lowdim/robosuite__lift.hdf5")
    t.add_argument("--out", required=True, metavar="DIR", help="folder for model.safetensors + config.json")
    t.add_argument("--limit", type=int, default=None, help="use at most this many demos per file")
    t.add_argument("--held-out", type=int, default=0,
                   help="keep the last N demos of each file out of training and report the error on them")
    t.add_argument("--steps", type=int, default=None, help="training steps (default: LearnedCriticConfig's)")
    t.add_argument("--hidden", type=int, default=None, help="hidden units per layer")
    t.add_argument("--negative-fraction", type=float, default=None, help="displaced-object negatives per positive")
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(func=run_train)

    s = sub.add_parser("score", help="replay demos through a trained critic (observations only)")
    s.add_argument("--critic", required=True, metavar="DIR", help="a folder written by `critic train`")
    s.add_argument("--demos", required=True, metavar="FILE.hdf5")
    s.add_argument("--demo", type=int, action="append", default=None, help="demo index (repeatable; default 0)")
    s.add_argument("--every", type=int, default=16, help="score every N steps (the rollout check interval)")
    s.set_defaults(func=run_score)


def _read(path: str, limit: int | None = None):
    from agentic_vla.data import read_demos
    from agentic_vla.errors import AgenticVLAError

    try:
        return read_demos(path, limit=limit)
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise AgenticVLAError(f"cannot read demos from {path}: {exc} (collect some with `agentic-vla collect`)") \
            from None


def _replay(critic, demo, subgoals, every: int):
    """(steps, (T', K) progress) of one demo, the critic seeing only its recorded observations."""
    import numpy as np

    from agentic_vla.critics import CriticContext

    def context(t):
        return CriticContext(demo.instruction, tuple(demo.object_names), {k: v[t] for k, v in demo.obs.items()}, t)

    steps = sorted(set(range(0, len(demo), every)) | {len(demo) - 1})
    critic.begin_episode(context(0), subgoals)
    return steps, np.stack([critic.progress(context(t), subgoals) for t in steps])


def run_train(args) -> int:
    from dataclasses import replace

    import numpy as np

    from agentic_vla.cli._common import prepare_process, print_json
    from agentic_vla.critics.learned_progress import (LearnedCriticConfig, progress_labels, segment_boundaries,
                                                      train_progress_critic)
    from agentic_vla.decomposers import RuleBasedDecomposer
    from agentic_vla.errors import AgenticVLAError
    from agentic_vla.subgoals import SubGoal

    prepare_process()
    config = LearnedCriticConfig(seed=args.seed)
    overrides = {"train_steps": args.steps, "hidden": args.hidden, "negative_fraction": args.negative_fraction}
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    train, held_out = [], []
    for path in args.demos:
        demos = _read(path, args.limit)
        if args.held_out >= len(demos):
            raise AgenticVLAError(f"{path} has {len(demos)} demos: --held-out {args.held_out} leaves none to train on")
        cut = len(demos) - args.held_out
        train += demos[:cut]
        held_out += demos[cut:]
    critic = train_progress_critic(train, config)
    critic.save(args.out)
    report = {"out": args.out, **vars(critic.summary)}
    if held_out:
        errors = []
        for demo in held_out:
            trained = critic.summary.subgoals.get(demo.instruction)
            subgoals = ([SubGoal.from_dict(s) for s in trained] if trained
                        else RuleBasedDecomposer().decompose(demo.instruction))
            steps, values = _replay(critic, demo, subgoals, every=1)
            labels = progress_labels(len(demo), segment_boundaries(demo, subgoals, config))
            errors.append(float(np.abs(values - labels[steps]).mean()))
        report["held_out"] = {"n_demos": len(held_out), "mean_abs_error_vs_time_labels": round(float(np.mean(errors)), 4)}
    print_json(report)
    print(f"learned critic trained on {len(train)} demos in {critic.summary.wall_time_s:.1f} s; saved to {args.out} "
          f"(use it with CriticConfig('learned', {{'path': {args.out!r}}}))")
    return 0


def run_score(args) -> int:
    from agentic_vla.cli._common import prepare_process
    from agentic_vla.critics import CriticConfig, make_critic
    from agentic_vla.decomposers import RuleBasedDecomposer
    from agentic_vla.errors import AgenticVLAError

    prepare_process()
    if args.every < 1:
        raise AgenticVLAError("--every must be a positive number of steps")
    critic = make_critic(CriticConfig("learned", {"path": args.critic}))
    demos = _read(args.demos)
    for index in args.demo or [0]:
        if not 0 <= index < len(demos):
            raise AgenticVLAError(f"{args.demos} has demos 0..{len(demos) - 1}, not {index}")
        demo = demos[index]
        subgoals = RuleBasedDecomposer().decompose(demo.instruction)
        steps, values = _replay(critic, demo, subgoals, args.every)
        print(f"demo {index} of {demo.task_name}: {demo.instruction!r} ({len(demo)} steps)")
        print("step  " + "  ".join(f"{s.text[:24]:>24}" for s in subgoals))
        for step, row in zip(steps, values):
            print(f"{step:4d}  " + "  ".join(f"{v:24.2f}" for v in row))
    return 0
