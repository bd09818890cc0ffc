"""Shared pieces of the CLI subcommands."""

from __future__ import annotations

import json
import logging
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
    one_line_tracebacks()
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


class _OneLineTracebacks(logging.Formatter):
    """Formats like ``inner`` but puts an exception's type and message on the record's line instead
    of its traceback (the Prefect server keeps the full record)."""

    def __init__(self, inner: logging.Formatter | None) -> None:
        super().__init__()
        self.inner = inner or logging.Formatter()

    def format(self, record: logging.LogRecord) -> str:
        saved = record.exc_info, record.exc_text, record.stack_info
        record.exc_info = record.exc_text = record.stack_info = None
        try:
            text = self.inner.format(record)
        finally:
            record.exc_info, record.exc_text, record.stack_info = saved
        if saved[0] and saved[0][1] is not None:
            error = " ".join(str(saved[0][1]).split())[:300]
            text = " ".join(text.split("\n")) + f" [{saved[0][0].__name__}: {error}; traceback hidden, AGENTIC_VLA_DEBUG=1 shows it]"
        return text


def one_line_tracebacks() -> None:
    """Prefect's console handlers print a failed run's traceback; a CLI error is one line, so they
    print the exception on the record's own line instead (unless AGENTIC_VLA_DEBUG is set)."""
    if os.environ.get("AGENTIC_VLA_DEBUG"):
        return
    from prefect.logging.handlers import PrefectConsoleHandler

    for name in ("", "prefect", *logging.root.manager.loggerDict):
        logger = logging.getLogger(name)
        for handler in getattr(logger, "handlers", []):
            if isinstance(handler, PrefectConsoleHandler) and not isinstance(handler.formatter, _OneLineTracebacks):
                handler.setFormatter(_OneLineTracebacks(handler.formatter))
