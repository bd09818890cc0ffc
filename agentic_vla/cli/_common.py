"""Shared pieces of the CLI subcommands."""

from __future__ import annotations

import json
import os


def add_server_options(parser) -> None:
    parser.add_argument("--port", type=int, default=int(os.environ.get("AGENTIC_VLA_PREFECT_PORT", 4200)),
                        help="port of the local Prefect server (started on 127.0.0.1 if not running)")


def connect_prefect(args) -> str:
    """Ensure a Prefect server and print where its UI is; returns the API URL."""
    from ops.prefect_server import ensure_server, ui_url

    api_url = ensure_server(port=args.port)
    print(f"Prefect UI: {ui_url(api_url)}  (flow runs, task runs and artifacts of this command)")
    return api_url


def prepare_process() -> None:
    """One torch thread per process: with two threads on two busy cores MiniLM ran 10-30x slower."""
    import torch

    torch.set_num_threads(1)


def print_json(data) -> None:
    print(json.dumps(data, indent=2, default=str))
