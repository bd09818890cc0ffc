"""``agentic-vla memory``: inspect and maintain the Experience Memory (``memory_store``).

Every action takes ``--store`` (a folder, or a database URL together with ``--weights-dir``); the
default is ``$AGENTIC_VLA_MEMORY`` or ``runs/memory``. Actions never create a store: a mistyped path
is an error, not a new empty memory.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from typing import Any, Callable

DEFAULT_STORE = "runs/memory"
STORE_ENV = "AGENTIC_VLA_MEMORY"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "memory",
        help="inspect and maintain the Experience Memory",
        description="Inspect and maintain the Experience Memory: the bank of adapted policy weights that warm-starts new tasks.",
    )
    parser.set_defaults(func=functools.partial(_print_help, parser))
    actions = parser.add_subparsers(dest="memory_action", metavar="ACTION")

    store_options = argparse.ArgumentParser(add_help=False)
    store_options.add_argument(
        "--store", default=os.environ.get(STORE_ENV, DEFAULT_STORE),
        help=f"store folder or SQLAlchemy URL (default: ${STORE_ENV} or {DEFAULT_STORE}; now %(default)s)",
    )
    store_options.add_argument("--weights-dir", help="weights folder of a store given by database URL")
    json_option = argparse.ArgumentParser(add_help=False)
    json_option.add_argument("--json", action="store_true", help="print JSON instead of a table")

    def add(name: str, handler: Callable[[argparse.Namespace], int], description: str, tabular: bool = True) -> argparse.ArgumentParser:
        action = actions.add_parser(name, parents=[store_options] + ([json_option] if tabular else []), help=description, description=description)
        action.set_defaults(func=functools.partial(_run, handler))
        return action

    ls = add("ls", _ls, "list the entries, oldest first")
    ls.add_argument("--min-success", type=float, help="only entries with at least this success rate")
    ls.add_argument("--contains", metavar="TEXT", help="only instructions containing TEXT (case-insensitive)")
    ls.add_argument("--limit", type=int, help="at most this many entries")
    ls.add_argument("--all", action="store_true", help="include quarantined entries")

    show = add("show", _show, "show every field of one entry")
    show.add_argument("id", type=int, help="entry id")

    query = add("query", _query, "the entries nearest to an instruction, by embedding cosine")
    query.add_argument("text", help="the instruction to embed")
    query.add_argument("-k", type=int, default=3, help="how many entries (default: %(default)s)")
    query.add_argument("--encoder", help="text encoder name (default: the one the store was filled with)")

    prune = add("prune", _prune, "keep at most N entries: the successful ones that best cover the task space")
    prune.add_argument("--capacity", type=int, required=True, metavar="N", help="entries to keep")
    prune.add_argument("--dry-run", action="store_true", help="only show what would be removed and why")

    verify = add("verify", _verify, "check files, hashes and the index against the database (exit 1 on problems)")
    verify.add_argument("--repair", action="store_true", help="fix what is found (quarantine, delete, rebuild)")

    add("rebuild-index", _rebuild_index, "rebuild the FAISS index from the database", tabular=False)
    add("stats", _stats, "counts, sizes and the state of the index")


def _print_help(parser: argparse.ArgumentParser, _args: argparse.Namespace) -> int:
    parser.print_help()
    return 2


def _run(handler: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    from agentic_vla.cli import error_line
    from memory_store import MemoryStoreError

    try:
        return handler(args)
    except MemoryStoreError as exc:
        print(error_line(exc), file=sys.stderr)
        return 2


def _open(args: argparse.Namespace):
    from memory_store import MemoryStore

    return MemoryStore(args.store, args.weights_dir, create=False)


def _print_json(value: Any) -> None:
    json.dump(value, sys.stdout, indent=2, default=str)
    print()


def _print_table(headers: list[str], rows: list[list[Any]]) -> None:
    cells = [headers] + [[str(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    for row in cells:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())


def _entry_dict(entry, with_embedding: bool = False) -> dict[str, Any]:
    m, w = entry.metadata, entry.weights
    result = {
        "id": entry.id, "instruction": entry.instruction, "encoder": entry.encoder, "embedding_dim": entry.embedding_dim,
        "success_rate": m.success_rate, "iterations": m.iterations, "complexity": m.complexity,
        "created_at": m.created_at.isoformat(), "tags": m.tags,
        "weights": {"sha256": w.sha256, "path": w.path, "bytes": w.bytes, "param_count": w.param_count,
                    "dtype": w.dtype, "fingerprint": w.fingerprint, "base_model": w.base_model},
        "quarantine_reason": entry.quarantine_reason,
    }
    if with_embedding:
        result["embedding"] = entry.embedding.tolist()
    return result


def _short(text: str, width: int = 60) -> str:
    return text if len(text) <= width else text[: width - 1] + "…"


def _ls(args: argparse.Namespace) -> int:
    with _open(args) as store:
        entries = store.query(min_success=args.min_success, text=args.contains, limit=args.limit, include_quarantined=args.all)
    if args.json:
        _print_json([_entry_dict(e) for e in entries])
        return 0
    _print_table(
        ["id", "success", "iters", "subgoals", "created", "MB", "instruction"],
        [[e.id, f"{e.metadata.success_rate:.2f}", e.metadata.iterations, e.metadata.complexity,
          e.metadata.created_at.strftime("%Y-%m-%d %H:%M"), f"{e.weights.bytes / 1e6:.2f}",
          ("[quarantined] " if e.quarantine_reason else "") + _short(e.instruction)] for e in entries],
    )
    return 0


def _show(args: argparse.Namespace) -> int:
    with _open(args) as store:
        entry = store.get(args.id)
    fields = _entry_dict(entry, with_embedding=args.json)
    if args.json:
        _print_json(fields)
        return 0
    weights = fields.pop("weights")
    for key, value in list(fields.items()) + [(f"weights.{k}", v) for k, v in weights.items()]:
        print(f"{key:22} {value}")
    return 0


def _query(args: argparse.Namespace) -> int:
    from agentic_vla.text_encoder import DEFAULT_TEXT_ENCODER, get_text_encoder
    from memory_store.store import UNSPECIFIED_ENCODER

    with _open(args) as store:
        recorded = store.encoder
        name = args.encoder or (recorded if recorded not in (None, UNSPECIFIED_ENCODER) else DEFAULT_TEXT_ENCODER)
        encoder = get_text_encoder(name)
        hits = store.retrieve(encoder.encode([args.text])[0], k=args.k)
    if args.json:
        _print_json([dict(_entry_dict(h), cosine=h.cosine) for h in hits])
        return 0
    _print_table(["rank", "id", "cosine", "success", "instruction"],
                 [[rank, h.id, f"{h.cosine:.3f}", f"{h.metadata.success_rate:.2f}", _short(h.instruction)] for rank, h in enumerate(hits, 1)])
    return 0


def _prune(args: argparse.Namespace) -> int:
    with _open(args) as store:
        plan = store.prune(capacity=args.capacity, dry_run=args.dry_run)
    if args.json:
        _print_json({"dry_run": plan.dry_run, "removed": plan.removed, "kept": plan.kept, "reasons": plan.reasons})
        return 0
    verb = "would remove" if plan.dry_run else "removed"
    print(f"{verb} {len(plan.removed)} entries, keeping {len(plan.kept)}")
    _print_table(["id", "reason"], [[i, plan.reasons[i]] for i in plan.removed])
    return 0


def _verify(args: argparse.Namespace) -> int:
    with _open(args) as store:
        report = store.verify(repair=args.repair)
    if args.json:
        _print_json({"ok": report.ok, "repaired": report.repaired,
                     "problems": [{"kind": p.kind, "entry_id": p.entry_id, "path": p.path, "detail": p.detail} for p in report.problems]})
    elif report.ok:
        print("ok: no problems found")
    else:
        print(f"{len(report.problems)} problem(s) found" + (", repaired" if report.repaired else "; run with --repair to fix them"))
        _print_table(["kind", "detail"], [[p.kind, p.detail] for p in report.problems])
    return 0 if report.ok or report.repaired else 1


def _rebuild_index(args: argparse.Namespace) -> int:
    with _open(args) as store:
        count = store.rebuild_index()
    print(f"index rebuilt: {count} vectors")
    return 0


def _stats(args: argparse.Namespace) -> int:
    with _open(args) as store:
        stats = store.stats()
    if args.json:
        _print_json(stats)
    else:
        for key, value in stats.items():
            print(f"{key:16} {value}")
    return 0
