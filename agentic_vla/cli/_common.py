"""Shared pieces of the CLI subcommands."""

from __future__ import annotations

import json
import os


def add_server_options(parser) -> None:
    parser.add_argument("--port", type=int, default=int(os.environ.get("AGENTIC_VLA_PREFECT_PORT", 4200)),
                        help="port of the local Prefect server (started on 127.0.0.1 if not running)")


_server_settings = None  # the settings context connect_prefect entered, for disconnect_prefect


def connect_prefect(args) -> str:
    """Ensure a Prefect server, point this process's Prefect at it and print where its UI is.

    Prefect reads ``PREFECT_API_URL`` once, when it is first imported; a subcommand that imported a
    flow module (and so prefect) before the server was known would otherwise send its runs to a
    throw-away ephemeral server instead of the UI. Entering the settings here, for the rest of the
    process, makes the order of imports irrelevant. Returns the API URL.
    """
    global _server_settings
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from ops.prefect_server import ensure_server, ui_url

    api_url = ensure_server(port=args.port)
    disconnect_prefect()
    _server_settings = temporary_settings(updates={PREFECT_API_URL: api_url})
    _server_settings.__enter__()
    print(f"Prefect UI: {ui_url(api_url)}  (flow runs, task runs and artifacts of this command)")
    return api_url


def disconnect_prefect() -> None:
    """Undo ``connect_prefect``'s settings (tests; a CLI process simply exits)."""
    global _server_settings
    if _server_settings is not None:
        _server_settings.__exit__(None, None, None)
        _server_settings = None


def prepare_process() -> None:
    """One torch thread per process: with two threads on two busy cores MiniLM ran 10-30x slower."""
    import torch

    torch.set_num_threads(1)


def print_json(data) -> None:
    print(json.dumps(data, indent=2, default=str))
