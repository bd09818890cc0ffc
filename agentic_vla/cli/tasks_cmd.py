"""``agentic-vla tasks``: list the registered tasks with their instructions."""

from __future__ import annotations


def register(subparsers) -> None:
    p = subparsers.add_parser("tasks", help="list registered tasks and their instructions",
                              description="List the registered robosuite and LIBERO tasks.")
    p.add_argument("--suite", help="only this suite (robosuite, libero_spatial, libero_object, libero_goal, libero_10)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def run(args) -> int:
    from agentic_vla.cli._common import print_json
    from agentic_vla.envs import list_tasks

    specs = list_tasks(args.suite)
    if args.json:
        print_json([{"name": s.name, "suite": s.suite, "instruction": s.instruction, "max_steps": s.max_steps,
                     "objects": list(s.object_names), "init_states": s.n_init_states} for s in specs])
        return 0
    width = max(len(s.name) for s in specs)
    for s in specs:
        print(f"{s.name:<{width}}  {s.max_steps:>4} steps  {s.instruction}")
    print(f"\n{len(specs)} tasks. LIBERO tasks have 50 fixed initial states each; robosuite tasks use placement seeds.")
    return 0
