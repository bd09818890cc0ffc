"""``agentic-vla collect``: scripted-expert demonstrations in robomimic HDF5."""

from __future__ import annotations


def register(subparsers) -> None:
    p = subparsers.add_parser("collect", help="collect scripted-expert demos (robomimic HDF5)",
                              description="Run a task's scripted expert from successive initial states and "
                                          "keep the successful episodes as demos.")
    p.add_argument("--task", required=True, help="task name, see `agentic-vla tasks`")
    p.add_argument("--episodes", type=int, default=10, help="number of successful demos to keep")
    p.add_argument("--out", default="data/demos", help="data folder; the file is <out>/<obs-mode>/<task>.hdf5")
    p.add_argument("--obs-mode", choices=["lowdim", "camera"], default="lowdim")
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--workers", type=int, default=None, help="collector processes (default: one per core)")
    p.add_argument("--overwrite", action="store_true", help="collect again even if the file has enough demos")
    p.set_defaults(func=run)


def run(args) -> int:
    from agentic_vla.cli._common import prepare_process, print_json
    from tasks.collect import collect_demos

    prepare_process()
    report = collect_demos(args.task, args.episodes, args.out, args.obs_mode, args.image_size, args.workers,
                           overwrite=args.overwrite)
    print_json(vars(report))
    print(f"expert success rate {report.expert_success_rate:.2f} over {report.attempted} initial states; "
          f"{report.kept} demos in {report.path}")
    return 0
