"""``agentic-vla demo``: the main job on the embedded default (see flows/demo.py)."""

from __future__ import annotations


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options

    p = subparsers.add_parser("demo", help="the main job: demos -> SFT -> evaluation, on the embedded default",
                              description="Collect expert demos, pre-train the small VLA and evaluate it, "
                                          "recorded in the local Prefect server.")
    p.add_argument("--run-dir", default=None, help="output folder (default runs/demo-<time>)")
    p.add_argument("--task", action="append", dest="tasks", default=None, help="task (repeatable)")
    p.add_argument("--demos", type=int, default=20, help="demos per task")
    p.add_argument("--steps", type=int, default=1500, help="SFT gradient steps")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task")
    p.add_argument("--workers", type=int, default=2, help="environment worker processes")
    add_server_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process
    from flows.config import default_run_dir

    prepare_process()
    api_url = connect_prefect(args)
    from flows.demo import DEMO_TASKS, demo_flow

    run_dir = args.run_dir or default_run_dir("demo")
    result = demo_flow(run_dir=run_dir, tasks=args.tasks or DEMO_TASKS, demos_per_task=args.demos,
                       sft_steps=args.steps, eval_episodes=args.episodes, workers=args.workers)
    print("\n== demo finished (embedded default: TinyVLA + scripted-expert demos; not the paper's OpenVLA-OFT) ==")
    for row in result["evaluation"]["summary"]:
        print(f"  {row['task']:<20} SFT success {row['success_rate_mean']:.2f} over {row['episodes_per_seed']} episodes"
              f"  ({row['instruction']})")
    print(f"run folder: {run_dir}")
    print(f"Prefect UI: {api_url[:-4]}  -> Runs: flow run 'demo' and its sub-flows 'sft' and 'evaluate'; "
          "Artifacts: sft-curve-seed-0, eval-summary")
    return 0
