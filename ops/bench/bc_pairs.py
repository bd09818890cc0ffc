"""Each behaviour-cloning ingredient against the base recipe, paired on the same task, demos and seed.

    python -m ops.bench.bc_pairs results/bc_recipe/bc_v6_offsets_*.json ... [--base bc-5000+gauss2]
                                 --out results/bc_recipe/bc_v6_ingredients.json

Reads rows that ``ops.bench.bc_recipe`` wrote (any number of its files) and, for every variant other
than ``--base``, lists its success next to the base's on the same (task, demos, seed, expert
version), with Newcombe's 95% interval of the difference, then pools each variant over its paired
runs. A file of ``ops.bench.dagger_rounds`` pairs each stage of one DAgger run with that run's own
policy before its first round (the demos' BC: same demos, seed and weights up to the first round).
Nothing is trained or evaluated here: the numbers are the files' own.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ops.bench.bc_recipe import CHECKPOINT_NAME


def pair_rows(runs: list[dict], base: str) -> dict[str, list[dict]]:
    """variant -> one entry per (task, demos, seed, expert_version) it shares with ``base``."""
    from agentic_vla.stats import gain_summary

    key = lambda r: (r["task"], r["demos"], r["seed"], r.get("expert_version"))  # noqa: E731
    bases = {key(r): r for r in runs if r["variant"] == base}
    paired: dict[str, list[dict]] = {}
    for r in runs:
        if r["variant"] == base or key(r) not in bases:
            continue
        b, s = bases[key(r)]["success"], r["success"]
        paired.setdefault(r["variant"], []).append({
            "task": r["task"], "demos": r["demos"], "seed": r["seed"],
            "base": [b["successes"], b["episodes"]], "variant": [s["successes"], s["episodes"]],
            "gain": gain_summary(s["successes"], s["episodes"], b["successes"], b["episodes"]),
        })
    return {v: sorted(rows, key=lambda p: p["task"]) for v, rows in sorted(paired.items())}


def pair_dagger_rounds(data: dict) -> dict[str, list[dict]]:
    """"<variant> after round R" -> one entry pairing that stage of a dagger_rounds file with its
    stage "before round 0"."""
    from agentic_vla.stats import gain_summary

    settings, rows = data["settings"], data["results"]["rows"]
    name = CHECKPOINT_NAME.match(Path(settings["checkpoint"]).name)
    if name is None:
        raise ValueError(f"checkpoint {settings['checkpoint']!r} is not named as ops.bench.bc_recipe names them")
    base = rows[0]["success"]
    paired = {}
    for done, r in enumerate(rows[1:], start=1):  # row R: the policy after R rounds
        s = r["success"]
        paired[f"{name['variant']} after round {done}"] = [{
            "task": settings["task"], "demos": int(name["demos"]), "seed": int(name["seed"]),
            "base": [base["successes"], base["episodes"]], "variant": [s["successes"], s["episodes"]],
            "gain": gain_summary(s["successes"], s["episodes"], base["successes"], base["episodes"]),
        }]
    return paired


def pooled(rows: list[dict]) -> dict:
    from agentic_vla.stats import gain_summary

    k, n = sum(p["variant"][0] for p in rows), sum(p["variant"][1] for p in rows)
    kb, nb = sum(p["base"][0] for p in rows), sum(p["base"][1] for p in rows)
    return {"variant": [k, n], "base": [kb, nb], "gain": gain_summary(k, n, kb, nb)}


def markdown(paired: dict[str, list[dict]], totals: dict[str, dict], base: str, sources: list[str]) -> str:
    def gain(g: dict) -> str:
        lo, hi = g["ci95"]
        return f"{g['gain']:+.2f} [{lo:+.2f}, {hi:+.2f}]: {g['verdict']}"

    lines = [f"# Behaviour-cloning ingredients against `{base}` (embedded TinyVLA, low-dim)", "",
             "Each row pairs a variant with the base recipe on the same task, demos, training seed and "
             "expert version (the same demos), both evaluated greedily on the same held-out states; "
             "an `after round R` row's base is the same DAgger run before its first round. "
             "Gains with Newcombe's 95% interval; a verdict only when it excludes zero. From: "
             + ", ".join(f"`{s}`" for s in sources) + ".", "",
             "| variant | task | demos | seed | base | variant | gain [95%] |", "|---|---|---|---|---|---|---|"]
    for variant, rows in paired.items():
        for p in rows:
            lines.append(f"| `{variant}` | {p['task']} | {p['demos']} | {p['seed']} | {p['base'][0]}/{p['base'][1]} "
                         f"| {p['variant'][0]}/{p['variant'][1]} | {gain(p['gain'])} |")
        if len(rows) > 1:
            total = totals[variant]
            lines.append(f"| `{variant}` | **pooled ({len(rows)} runs)** | | | {total['base'][0]}/{total['base'][1]} "
                         f"| {total['variant'][0]}/{total['variant'][1]} | {gain(total['gain'])} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", help="JSON files written by ops.bench.bc_recipe or ops.bench.dagger_rounds")
    parser.add_argument("--base", default="bc-5000+gauss2")
    parser.add_argument("--variants", nargs="+", help="report only these variants (a DAgger stage as "
                                                      "'<variant> after round R'; default: all)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    from ops.bench.common import BenchmarkRecord

    runs, rounds = [], {}
    for name in args.files:
        data = json.loads(Path(name).read_text())
        if data.get("benchmark") == "dagger_rounds":
            try:
                stages = pair_dagger_rounds(data)
            except ValueError as error:
                parser.error(f"{name}: {error}")
            for variant, entries in stages.items():
                rounds.setdefault(variant, []).extend(entries)
        elif data.get("benchmark") == "bc_recipe":
            runs += data["results"].get("runs", [])
        else:
            parser.error(f"{name} is neither a bc_recipe nor a dagger_rounds result "
                         f"(benchmark={data.get('benchmark')!r})")
    paired = pair_rows(runs, args.base)
    paired |= {v: sorted(rows, key=lambda p: p["task"]) for v, rows in sorted(rounds.items())}
    if args.variants:
        missing = sorted(set(args.variants) - set(paired))
        if missing:
            parser.error(f"no pairs for {', '.join(missing)}; these files pair {', '.join(paired) or 'nothing'}")
        paired = {v: paired[v] for v in args.variants}
    if not paired:
        parser.error(f"no variant shares a task, demo count and seed with {args.base!r} in these files")
    record = BenchmarkRecord("bc_pairs", notes="embedded stand-in: TinyVLA; pairs of ops.bench.bc_recipe rows, "
                                               "nothing re-run")
    record.settings = {"files": args.files, "base": args.base, "variants": args.variants}
    totals = {v: pooled(rows) for v, rows in paired.items()}
    record.results = {"paired": paired, "pooled": totals}
    record.write(Path(args.out), markdown=markdown(paired, totals, args.base, args.files))


if __name__ == "__main__":
    main()
