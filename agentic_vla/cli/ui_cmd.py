"""``agentic-vla ui``: start (or point at) the local Prefect server and print the UI address."""

from __future__ import annotations


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options

    p = subparsers.add_parser("ui", help="start or point at the local Prefect server (UI address)",
                              description="Ensure a Prefect server on 127.0.0.1 and print its UI address. "
                                          "Set PREFECT_API_URL to use another server.")
    p.add_argument("--stop", action="store_true", help="stop every Prefect server agentic-vla started (servers outlive the commands that start them, so the UI stays up)")
    add_server_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if args.stop:
        from ops.prefect_server import stop_server
        print("stopped" if stop_server() else "no server started by agentic-vla is running")
        return 0
    from agentic_vla.cli._common import connect_prefect
    connect_prefect(args)
    return 0
