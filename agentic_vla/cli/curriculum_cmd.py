"""``agentic-vla curriculum``: adapt to a list of tasks from a YAML file, once, now (flow ``curriculum``)."""

from __future__ import annotations


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options
    from agentic_vla.cli._options import Option, add_command, add_options

    def build(p) -> None:
        from flows.curriculum_config import CurriculumConfig

        p.add_argument("file", help="curriculum YAML file, e.g. ops/curricula/libero_object_quick.yaml")
        # replaces the file's run_dir; its help is CurriculumConfig.run_dir's doc
        add_options(p, CurriculumConfig, [Option("run_dir")])
        add_server_options(p)

    p = add_command(subparsers, "curriculum", build,
                    help="adapt to the tasks of a YAML curriculum in order, the memory growing as it goes "
                         "(flow `curriculum`)",
                    description="Run the adapt flow for every task of a curriculum file (schema: docs/curriculum.md, "
                                "examples: ops/curricula/), all tasks reading from and writing to the same Experience "
                                "Memory. Started again with the same run folder, finished tasks are skipped and an "
                                "unfinished one resumes from its last checkpoint. `agentic-vla serve` runs a "
                                "curriculum on a schedule instead.")
    p.set_defaults(func=run)


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process
    from flows.curriculum_config import CurriculumConfig

    prepare_process()
    # a bad file fails before the server starts; --run-dir, when given, replaces the file's
    config = CurriculumConfig.from_yaml(args.file, run_dir=getattr(args, "run_dir", None))
    connect_prefect(args)  # points the already imported Prefect at the server
    from flows.dask_rollouts import run_curriculum

    summary = run_curriculum(config)
    for row in summary["tasks"]:
        before, after = row["success_before"], row["success_after"]
        print(f"  {row['position']:02d} {row['task']:<24} {'-' if before is None else f'{before:.2f}'} -> "
              f"{after:.2f}  ({row['status']}; {row['memory']})")
    print(f"memory {summary['memory']}: {summary['store_entries']} entries; "
          f"details in {summary['run_dir']}/curriculum_result.json")
    return 0
