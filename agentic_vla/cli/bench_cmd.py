"""``agentic-vla bench``: run a benchmark protocol (a Prefect flow ``bench-<protocol>``).

Results go to ``<out>/<protocol>/<protocol>.{json,md}`` (+ PNG plots); checkpoints and per-arm
JSON to ``<work-dir>/<protocol>/<profile>/``, so that running the same command again skips the
arms that finished and resumes the one that was interrupted.
"""

from __future__ import annotations

from ops.bench.protocols.base import PROFILES, PROTOCOLS

ORDER = PROTOCOLS  # the protocols registry's order is the order `bench all` runs them in


def register(subparsers) -> None:
    from agentic_vla.cli._common import add_server_options

    p = subparsers.add_parser("bench", help=f"run a benchmark protocol: {', '.join(ORDER)}, or all",
                              description="Run one protocol of the benchmark suite (docs/benchmarks.md) as a Prefect "
                                          "flow over the sft, adapt and evaluate flows. Resumable: the same command "
                                          "again skips finished arms.")
    p.add_argument("protocol", choices=[*ORDER, "all"], help="the protocol (table) to run, or all of them in order")
    p.add_argument("--profile", choices=list(PROFILES), default="quick",
                   help="smoke: CI check (one task, one seed, one iteration); quick: ~2 h per protocol on 2 cores "
                        "(says what it cuts); paper: the paper's settings")
    p.add_argument("--seeds", type=int, default=None, help="number of seeds (0..N-1), overriding the profile's")
    p.add_argument("--out", default="results", help="results root: writes <out>/<protocol>/<protocol>.json")
    p.add_argument("--work-dir", default="runs/bench",
                   help="work root: checkpoints under <work-dir>/<protocol>/<profile>/, SFT cache in <work-dir>/_sft")
    p.add_argument("--render-only", action="store_true",
                   help="measure nothing: rewrite <out>/<protocol>/<protocol>.md from its JSON with the protocol's "
                        "current table code (after a change of presentation only)")
    add_server_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import importlib
    import shlex
    import time
    import sys
    from pathlib import Path

    from agentic_vla.cli._common import connect_prefect, prepare_process
    from agentic_vla.errors import ConfigError

    prepare_process()
    if not args.render_only:  # rendering runs no flow, so it needs no server
        connect_prefect(args)  # before the flows are imported: Prefect reads its API URL at import
    from ops.bench.protocols.base import BenchContext, get_profile

    protocols = list(ORDER) if args.protocol == "all" else [args.protocol]
    modules = {}
    for name in protocols:
        try:
            modules[name] = importlib.import_module(f"ops.bench.protocols.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"ops.bench.protocols.{name}":
                raise
            raise ConfigError(f"protocol {name!r} is not available (ops/bench/protocols/{name}.py is missing)") from None
    if args.render_only:
        from ops.bench.protocols.base import rerender_markdown

        for name, module in modules.items():
            path = Path(args.out) / name / f"{name}.json"
            if args.protocol == "all" and not path.exists():
                print(f"bench {name}: skipped, {path} is missing (not measured yet)")
                continue
            print(f"bench {name}: rewrote {rerender_markdown(path, module.markdown)}")
        return 0
    command = "agentic-vla " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    work_root = Path(args.work_dir)
    for name, module in modules.items():
        profile = get_profile(args.profile, seeds=args.seeds, protocol=name)
        ctx = BenchContext(name, profile, out_dir=Path(args.out) / name, work_dir=work_root / name / profile.name,
                           sft_cache=work_root / "_sft", command=command)
        print(f"bench {name} (profile {profile.name}, seeds {list(profile.seeds)}): results -> {ctx.out_dir}, "
              f"work -> {ctx.work_dir}")
        started = time.perf_counter()
        module.run(ctx)
        print(bench_closing(name, profile.name, ctx, time.perf_counter() - started))
    return 0


def bench_closing(name: str, profile: str, ctx, wall_s: float) -> str:
    """The closing summary of one protocol: its claims rows as measured, wall time, where it wrote."""
    import json

    from agentic_vla.progress import closing_summary
    from ops.bench.claims import CLAIMS, judge

    path = ctx.out_dir / f"{name}.json"
    data = json.loads(path.read_text())
    lines = [f"{c.statement}: {m.text} ({m.verdict})" for c in CLAIMS if c.protocol == name for m in [judge(c, data)]]
    runs = ctx.runs
    return closing_summary(
        f"bench {name} (profile {profile}, embedded stand-ins)", success=lines or [f"results: {path}"],
        stages={"protocol": wall_s, "adaptation runs": runs["adapt_wall_s"]}, run_dir=ctx.work_dir,
        context=[f"runs: {runs['adapt_ran']} adaptation(s) run, {runs['adapt_reused']} read back; "
                 f"{runs['eval_ran']} evaluation(s) run, {runs['eval_reused']} read back"],
        extra=[f"results: {path} and {path.with_suffix('.md')}"])
