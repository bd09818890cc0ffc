"""The ``agentic-vla`` command line.

Each subcommand lives in its own module of this package and exposes ``register(subparsers)``.
Modules import their heavy dependencies (torch, robosuite, prefect) inside the handler, so that
``agentic-vla --help`` answers in well under a second.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from agentic_vla.errors import AgenticVLAError

# Module names (inside agentic_vla.cli) in the order their subcommands appear in --help.
SUBCOMMAND_MODULES = [
    "tasks_cmd",
    "collect_cmd",
    "sft_cmd",
    "evaluate_cmd",
    "demo_cmd",
    "ui_cmd",
    "memory_cmd",
    "decompose_cmd",
    "critic_cmd",
    "adapt_cmd",
    "curriculum_cmd",
    "serve_cmd",
    "bench_cmd",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="agentic-vla",
        description="Online adaptation of VLA policies (ARS, LGE, Experience Memory, GRPO) on robosuite and LIBERO.",
    )
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="show Prefect's INFO lines (task runs finished, flow runs started) and dependencies' "
                             "deprecation warnings on the console; without it the Prefect UI and each run "
                             "folder's run.log keep them")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(f"agentic_vla.cli.{name}")
        except ModuleNotFoundError as exc:  # a subcommand still being built must not break the others
            if exc.name == f"agentic_vla.cli.{name}":
                continue
            raise
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    # Before the handler imports Prefect: its console handler's level is read at that import.
    from agentic_vla.progress import quiet_console

    quiet_console(verbose=args.verbose)
    try:
        result = args.func(args)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        sys.stderr.close()
        return 0
    except Exception as exc:  # noqa: BLE001 - every failure is one line; AGENTIC_VLA_DEBUG=1 shows the traceback
        if os.environ.get(DEBUG_ENV):
            raise
        print(error_line(exc), file=sys.stderr)
        return 2
    return int(result or 0)


DEBUG_ENV = "AGENTIC_VLA_DEBUG"


def error_line(exc: BaseException) -> str:
    """``error: <message>`` on one line. Errors raised on purpose (AgenticVLAError, the memory
    store's MemoryStoreError) say what to change; anything else is named by its type, with where
    to find the traceback."""
    store_errors = sys.modules.get("memory_store.errors")
    expected = isinstance(exc, AgenticVLAError) or (store_errors is not None and isinstance(exc, store_errors.MemoryStoreError))
    message = " ".join(str(exc).split()) or type(exc).__name__
    if not expected:
        message = f"{type(exc).__name__}: {message} (unexpected; {DEBUG_ENV}=1 shows the traceback)"
    return f"error: {message[:2000]}"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
