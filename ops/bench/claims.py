"""The paper's stated claims next to what this project measured, read from ``results/``.

    python -m ops.bench.claims          # prints the Markdown table

One row per number the paper states (``ops.bench.paper_numbers``). The measured side is computed
from the protocol's results JSON, never typed: a missing file reads "not measured yet" with the
command that writes it. The verdict compares directions, not magnitudes, because the measurements
here run on embedded stand-ins at reduced profiles and only the direction of an effect can carry
over to the paper's setting:

- a gain (points, a speed-up) is "reproduced" when its per-seed values are all on the paper's side
  (> 0 points, > 1x), "not reproduced" when all are on the other side or zero, "mixed" otherwise;
- cross-task transfer is "reproduced" when the full method's success exceeds direct transfer's;
- an ordering (ablation: the full method above each configuration missing one component;
  controls: each component above its generic alternatives) is judged per comparison as a gain in
  points, and is "reproduced" only when every comparison is. A comparison through the Experience
  Memory is "undetermined" when no run of the EM arm warm-started: it then ran the same
  computation as its EM-off twin, and the difference is run-to-run variation.
"""

from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ops.bench.paper_numbers import paper_numbers


@dataclass(frozen=True)
class Measured:
    text: str  # what the table shows
    verdict: str  # reproduced | not reproduced | mixed | not measured yet | undetermined


@dataclass(frozen=True)
class Claim:
    protocol: str
    statement: str
    paper: Callable[[dict], str]  # paper_numbers(protocol) -> the paper's side, so the two cannot drift
    measure: Callable[[dict], Measured]  # results JSON ("results" payload) -> the measured side


def _gain_verdict(per_seed: list[float], neutral: float) -> str:
    if not per_seed:
        return "undetermined"
    if all(v > neutral for v in per_seed):
        return "reproduced"
    if all(v <= neutral for v in per_seed):
        return "not reproduced"
    return "mixed"


def _paired_points(rows: list[dict], suite: str | None, arm: str, base: str = "sft") -> list[float]:
    """Per-seed success differences arm - base in points (seeds paired by position), for one suite
    or, with ``suite=None``, averaged over the suites in ``rows``."""
    by = {(r.get("suite"), r["arm"]): r["success"]["values"] for r in rows}
    suites = sorted({r.get("suite") for r in rows}) if suite is None else [suite]
    per_suite = []
    for s in suites:
        if (s, arm) not in by or (s, base) not in by:
            continue
        per_suite.append([100.0 * (a - b) for a, b in zip(by[(s, arm)], by[(s, base)]) if a is not None and b is not None])
    if not per_suite:
        return []
    return [statistics.fmean(vals) for vals in zip(*per_suite)]


def _points_measured(per_seed: list[float], where: str) -> Measured:
    """Per-seed gains in points as the table shows them, judged against 0."""
    if not per_seed:
        return Measured("n/a", "undetermined")
    mean = statistics.fmean(per_seed)
    std = statistics.pstdev(per_seed) if len(per_seed) > 1 else 0.0
    return Measured(f"{mean:+.1f} ± {std:.1f} points ({where}; {len(per_seed)} seed(s))", _gain_verdict(per_seed, 0.0))


def _main(results: dict) -> Measured:
    if "libero_10" not in results.get("suites", []):
        return Measured("LIBERO-Long not in this run", "undetermined")
    return _points_measured(_paired_points(results["rows"], "libero_10", "full"), "LIBERO-Long")


def _oneshot(results: dict) -> Measured:
    # The paper's +28.5 is over LIBERO suites: the extra robosuite suite is reported in the table
    # but kept out of the claim's mean.
    suites = [s for s in results.get("suites", []) if s.startswith("libero")]
    gains = _paired_points([r for r in results["rows"] if r.get("suite") in suites], None, "full")
    return _points_measured(gains, "mean over " + ", ".join(suites))


def _cross_task(results: dict) -> Measured:
    by = {r["arm"]: r["success"] for r in results["rows"]}
    direct, full = by.get("direct"), by.get("full")
    if not direct or not full or direct["mean"] is None or full["mean"] is None:
        return Measured("n/a", "undetermined")
    pairs = [(d, f) for d, f in zip(direct["values"], full["values"]) if d is not None and f is not None]
    verdict = _gain_verdict([f - d for d, f in pairs], 0.0)
    return Measured(f"{100 * direct['mean']:.1f}% -> {100 * full['mean']:.1f}% ({len(pairs)} seed(s))", verdict)


def _efficiency(results: dict) -> Measured:
    rows = {r["arm"]: r for r in results["rows"]}
    full = rows.get("full")
    if full is None or full["ratio_vs_binary"]["value"] is None:
        # Say how far each arm got, so "n/a" reads as "nobody reached it" or "one arm did".
        reached = [f"{arm} {rows[arm]['reached']['runs']}/{rows[arm]['reached']['of']}"
                   for arm in ("binary", "full") if arm in rows and "reached" in rows[arm]]
        within = f" within {results['budget_iterations']} iterations" if "budget_iterations" in results else ""
        detail = (f"runs that reached the target{within}: {', '.join(reached)}" if reached
                  else "an arm has runs that never reached the target")
        return Measured(f"n/a ({detail})", "undetermined")
    ratio = full["ratio_vs_binary"]
    bound = {"exact": "", "lower": " (lower bound: binary never reached the target)",
             "upper": " (upper bound: the full method never reached the target)"}.get(ratio["bound"], "")
    faster = ratio["bound"] != "upper" and ratio["value"] > 1.0
    return Measured(f"{ratio['value']:.2f}x{bound}", "reproduced" if faster else "not reproduced")


def _verdict_of_all(verdicts: list[str]) -> str:
    if verdicts and all(v == verdicts[0] for v in verdicts):
        return verdicts[0]
    return "mixed" if verdicts else "undetermined"


def _ordering(comparisons: list[tuple[str, dict | None, dict | None, str | None]]) -> Measured:
    """(label, better row, worse row, why undetermined or None) -> one verdict over all of them."""
    parts, verdicts = [], []
    for label, better, worse, undetermined in comparisons:
        if better is None or worse is None:
            continue
        per_seed = [100.0 * (a - b) for a, b in zip(better["success"]["values"], worse["success"]["values"])
                    if a is not None and b is not None]
        mean = f"{statistics.fmean(per_seed):+.1f}" if per_seed else "n/a"
        verdict = "undetermined" if undetermined else _gain_verdict(per_seed, 0.0)
        parts.append(f"{mean} points {label} ({undetermined or verdict})")
        verdicts.append(verdict)
    if not parts:
        return Measured("n/a", "undetermined")
    seeds = max(len(c[1]["success"]["values"]) for c in comparisons if c[1] is not None)
    return Measured(f"{'; '.join(parts)}; {seeds} seed(s)", _verdict_of_all(verdicts))


def _ablation(results: dict) -> Measured:
    def row(ars: bool, lge: bool, em: bool) -> dict | None:  # by the components on, not the row's label
        return next((r for r in results["rows"] if (r["ars"], r["lge"], r["em"]) == (ars, lge, em)), None)

    full = row(True, True, True)
    warm = (full or {}).get("warm_starts")
    no_em = (f"undetermined: no full-method run warm-started ({warm['warm']}/{warm['runs']})"
             if warm and warm["warm"] == 0 else None)
    return _ordering([("vs full - ARS", full, row(False, True, True), None),
                      ("vs full - LGE", full, row(True, False, True), None),
                      ("vs full - EM", full, row(True, True, False), no_em)])


def single_entry_seeded_memory(results: dict) -> int | None:
    """The entries each seed's seeded memory held (controls), when none held more than one, else
    None. Similarity and random retrieval then warm-start from that entry with weight 1, i.e. from
    the same weights, and their comparison says nothing."""
    per_seed = results.get("memory_seeding", {}).get("per_seed", {})
    sizes = [sum(run.get("memory_entry") is not None for run in seeding.get("runs", [])) for seeding in per_seed.values()]
    return max(sizes) if sizes and max(sizes) <= 1 else None


def _controls(results: dict) -> Measured:
    by_group: dict[str, dict[str, dict]] = {}
    for r in results["rows"]:
        by_group.setdefault(r["group"], {})[r["arm"]] = r
    comparisons = []
    for group, arms in by_group.items():
        reference = next((r for r in arms.values() if r.get("reference")), None)
        if reference is None:
            continue
        # warm_starts is a count only in the retrieval group (None elsewhere)
        cold = f"undetermined: no {reference['arm']} run warm-started" if reference.get("warm_starts") == 0 else None
        if group == "retrieval" and cold is None and (size := single_entry_seeded_memory(results)) is not None:
            cold = (f"undetermined: the seeded memory held {size} entry per seed, so both retrievals started "
                    "from the same weights")
        comparisons += [(f"{reference['arm']} vs {name}", reference, row, cold)
                        for name, row in arms.items() if row is not reference]
    return _ordering(comparisons)


CLAIMS = (
    Claim("main", "LIBERO-Long: full method over the SFT base",
          lambda n: f"{n['libero_10_full_minus_sft_points']:+.1f} points", _main),
    Claim("oneshot", "One-shot SFT (1 demo per task): full method over its SFT base",
          lambda n: f"{n['full_minus_sft_points']:+.1f} points", _oneshot),
    Claim("cross_task", "SFT on LIBERO-Long, adapted to LIBERO-Object without its demos: direct -> full",
          lambda n: f"{100 * n['direct_transfer_success']:.1f}% -> {100 * n['full_success']:.1f}%", _cross_task),
    Claim("efficiency", "Convergence speed-up of the full method over binary-reward GRPO",
          lambda n: f"{n['speedup_vs_binary']}x", _efficiency),
    # The paper states these orderings, not numbers this project could quote (paper_numbers: None).
    Claim("ablation", "Ablation: the full method above each configuration missing one of ARS, LGE, EM",
          lambda n: "each removal lowers success", _ablation),
    Claim("controls", "Controls at a matched budget: ARS, LGE and similarity retrieval above their alternatives",
          lambda n: "each component above its alternatives", _controls),
)


def measured(claim: Claim, root: Path = Path(".")) -> tuple[Measured, dict | None]:
    path = root / "results" / claim.protocol / f"{claim.protocol}.json"
    if not path.is_file():
        return Measured(f"not measured yet: `agentic-vla bench {claim.protocol} --profile quick` writes it",
                        "not measured yet"), None
    data = json.loads(path.read_text())
    return claim.measure(data["results"]), data


def claims_table(root: Path = Path(".")) -> str:
    lines = ["| claim | paper | this project (embedded stand-ins) | direction | profile |", "|---|---|---|---|---|"]
    for claim in CLAIMS:
        result, data = measured(claim, root)
        profile = data["profile"]["name"] if data else "-"
        lines.append(f"| {claim.statement} | {claim.paper(paper_numbers(claim.protocol))} | {result.text} | {result.verdict} | {profile} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(claims_table(), end="")
