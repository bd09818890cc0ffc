"""``agentic-vla serve``: run curricula on a cron schedule through a Prefect deployment (``ops/deployment.py``)."""

from __future__ import annotations

DEFAULT_CRON = "0 3 * * *"  # ops.deployment.DEFAULT_CRON, repeated so that --help imports nothing heavy


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options

    p = subparsers.add_parser("serve", help="run curricula on a cron schedule (Prefect deployment, blocks)",
                              description="Register one Prefect deployment of the `curriculum` flow per file, on a "
                                          "cron schedule, and execute its runs in this process until Ctrl-C or "
                                          "SIGTERM (on shutdown the deployments are paused; serving again "
                                          "un-pauses them). Each run re-reads its file and "
                                          "writes under <run_dir>/<scheduled time>; the memory is shared across "
                                          "runs. Runs can also be started from the UI or with `prefect deployment "
                                          "run curriculum/NAME`.")
    p.add_argument("files", nargs="+", metavar="FILE", help="curriculum YAML file(s), e.g. ops/curricula/smoke.yaml")
    p.add_argument("--cron", default=DEFAULT_CRON,
                   help=f"cron schedule, minute hour day month weekday, UTC (default {DEFAULT_CRON!r}: 03:00 daily)")
    p.add_argument("--name", default=None, help="deployment name (default: the file name without .yaml; one file only)")
    p.add_argument("--run-now", action="store_true", help="also start one run of each deployment now")
    p.add_argument("--run-dir", default=None, help="root output folder, replacing the files' run_dir")
    add_server_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from agentic_vla.cli._common import connect_prefect, prepare_process
    from agentic_vla.errors import ConfigError
    from ops.deployment import build_deployment, deployment_full_name, serve_curricula

    prepare_process()
    if args.name and len(args.files) > 1:
        raise ConfigError("--name names one deployment: pass one FILE, or drop --name to name each after its file")
    deployments = [build_deployment(f, cron=args.cron, name=args.name, run_dir=args.run_dir) for f in args.files]
    connect_prefect(args)  # points the already imported Prefect at the server
    for deployment in deployments:
        print(f"serving {deployment_full_name(deployment)} on cron {args.cron!r}")
    serve_curricula(deployments, run_now=args.run_now)
    return 0
