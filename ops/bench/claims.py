"""The paper's stated claims next to what this project measured, read from ``results/``.

    python -m ops.bench.claims          # prints the Markdown table

One row per number the paper states (``ops.bench.paper_numbers``). The measured side is computed
from the protocol's results JSON, never typed: a missing file reads "not measured yet" with the
command that writes it.

The verdict is read from 95% intervals, so that a difference the evaluation cannot resolve is said
to be one:

- a success gain (points) pools each arm's evaluation episodes over seeds and tasks (and, for a
  mean over suites, over those suites) and takes Newcombe's interval of the difference of the two
  pooled rates (``agentic_vla.stats``): "reproduced" when the interval lies on the paper's side of
  zero, "not reproduced" when it lies on the other side, "within the intervals" when it holds zero.
  The arms run on the same evaluation states, so treating them as independent samples makes the
  interval wider than a paired one: a verdict it gives is conservative;
- cross-task transfer is the same comparison of the full method against direct transfer;
- the efficiency speed-up (binary's iterations to the target over the full method's) gets a
  seeded bootstrap interval over runs when every run of both arms reached the target; a censored
  arm gives a bound, judged by its side of 1x;
- an ordering (ablation: the full method above each configuration missing one component;
  controls: each component above its generic alternatives) is judged per comparison as a gain, and
  is "reproduced" only when every comparison is. A comparison through the Experience Memory is
  "undetermined" when no run of the EM arm warm-started: it then ran the same computation as its
  EM-off twin, and the difference is run-to-run variation; one through LGE likewise when no run of
  the full method explored with it (the flow turns LGE off for a base not trained to follow
  suggestions).

Measurements here run on embedded stand-ins at reduced profiles, so only the direction of an
effect can carry over to the paper's setting; the magnitude is shown, not judged.
"""

from __future__ import annotations

import json
import random
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from agentic_vla.stats import gain_summary
from ops.bench.paper_numbers import paper_numbers
from ops.bench.protocols.base import success_counts


@dataclass(frozen=True)
class Measured:
    text: str  # what the table shows
    verdict: str  # reproduced | not reproduced | within the intervals | mixed | not measured yet | undetermined
    short: str | None = None  # a compact form of text for the README (None: text itself)


@dataclass(frozen=True)
class Claim:
    protocol: str
    statement: str
    paper: Callable[[dict], str]  # paper_numbers(protocol) -> the paper's side, so the two cannot drift
    # (results JSON's "results" payload, evaluation episodes per task and seed) -> the measured side
    measure: Callable[[dict, int | None], Measured]


VERDICTS = {"higher": "reproduced", "lower": "not reproduced", "within": "within the intervals"}


def _counts(row: dict, episodes: int | None) -> tuple[int, int] | None:
    """(successes, episodes) of one arm's row, pooled over its tasks and seeds; None without the
    evaluation size. Rates are per task and seed, each over ``episodes`` evaluation episodes."""
    return success_counts(row["success"], episodes, row.get("tasks") if isinstance(row.get("tasks"), dict) else None)


def _pool(counts: list[tuple[int, int] | None]) -> tuple[int, int] | None:
    if not counts or any(c is None for c in counts):
        return None
    return sum(k for k, _ in counts), sum(n for _, n in counts)


def _gain(better: tuple[int, int] | None, worse: tuple[int, int] | None) -> tuple[str, str]:
    """("+x.x points [lo, hi]", verdict) of ``better``'s pooled rate over ``worse``'s."""
    if better is None or worse is None:
        return "n/a", "undetermined"
    g = gain_summary(better[0], better[1], worse[0], worse[1])
    low, high = g["ci95"]
    text = (f"{100 * g['gain']:+.1f} points [{100 * low:+.1f}, {100 * high:+.1f}] "
            f"({better[0]}/{better[1]} vs {worse[0]}/{worse[1]} episodes)")
    return text, VERDICTS[g["verdict"]]


def _seeds(row: dict) -> int:
    return len([v for v in row["success"]["values"] if v is not None])


def _suite_gain(results: dict, suites: list[str], episodes: int | None, where: str) -> Measured:
    by = {(r.get("suite"), r["arm"]): r for r in results["rows"]}
    pairs = [(by[(s, "full")], by[(s, "sft")]) for s in suites if (s, "full") in by and (s, "sft") in by]
    if not pairs:
        return Measured("n/a", "undetermined")
    text, verdict = _gain(_pool([_counts(f, episodes) for f, _ in pairs]),
                          _pool([_counts(b, episodes) for _, b in pairs]))
    return Measured(f"{text} ({where}; {_seeds(pairs[0][0])} seed(s))", verdict)


def _main(results: dict, episodes: int | None) -> Measured:
    if "libero_10" not in results.get("suites", []):
        return Measured("LIBERO-Long not in this run", "undetermined")
    return _suite_gain(results, ["libero_10"], episodes, "LIBERO-Long")


def _oneshot(results: dict, episodes: int | None) -> Measured:
    # The paper's +28.5 is over LIBERO suites: the extra robosuite suite is reported in the table
    # but kept out of the claim. Pooling weights every suite equally (same tasks and episodes each).
    suites = [s for s in results.get("suites", []) if s.startswith("libero")]
    return _suite_gain(results, suites, episodes, "pooled over " + ", ".join(suites))


def _cross_task(results: dict, episodes: int | None) -> Measured:
    by = {r["arm"]: r for r in results["rows"]}
    direct, full = by.get("direct"), by.get("full")
    if not direct or not full or direct["success"]["mean"] is None or full["success"]["mean"] is None:
        return Measured("n/a", "undetermined")
    text, verdict = _gain(_counts(full, episodes), _counts(direct, episodes))
    return Measured(f"{100 * direct['success']['mean']:.1f}% -> {100 * full['success']['mean']:.1f}%: {text} "
                    f"({_seeds(full)} seed(s))", verdict)


def bootstrap_ratio(binary: list[float], full: list[float], resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of mean(binary) / mean(full), resampling the runs of each arm."""
    rng = random.Random(seed)
    ratios = sorted(statistics.fmean(rng.choices(binary, k=len(binary))) / statistics.fmean(rng.choices(full, k=len(full)))
                    for _ in range(resamples))
    return ratios[int(0.025 * resamples)], ratios[int(0.975 * resamples) - 1]


def _efficiency(results: dict, episodes: int | None = None) -> Measured:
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
    binary = rows.get("binary", {}).get("iterations_to_target", {}).get("values", [])
    full_runs = full.get("iterations_to_target", {}).get("values", [])
    if ratio["bound"] == "exact" and len(binary) > 1 and len(full_runs) > 1 and None not in binary + full_runs:
        low, high = bootstrap_ratio(binary, full_runs)
        verdict = "reproduced" if low > 1.0 else "not reproduced" if high < 1.0 else "within the intervals"
        return Measured(f"{ratio['value']:.2f}x [{low:.2f}, {high:.2f}] ({len(full_runs)} runs per arm)", verdict)
    faster = ratio["bound"] != "upper" and ratio["value"] > 1.0
    return Measured(f"{ratio['value']:.2f}x{bound}", "reproduced" if faster else "not reproduced")


def _verdict_of_all(verdicts: list[str]) -> str:
    if verdicts and all(v == verdicts[0] for v in verdicts):
        return verdicts[0]
    return "mixed" if verdicts else "undetermined"


def _ordering(comparisons: list[tuple[str, dict | None, dict | None, str | None]], episodes: int | None) -> Measured:
    """(label, better row, worse row, why undetermined or None) -> one verdict over all of them."""
    parts, verdicts = [], []
    for label, better, worse, undetermined in comparisons:
        if better is None or worse is None:
            continue
        text, verdict = _gain(_counts(better, episodes), _counts(worse, episodes))
        verdict = "undetermined" if undetermined else verdict
        parts.append(f"{text.split(' (')[0]} {label} ({undetermined or verdict})")
        verdicts.append(verdict)
    if not parts:
        return Measured("n/a", "undetermined")
    seeds = max(_seeds(c[1]) for c in comparisons if c[1] is not None)
    tally = ", ".join(f"{verdicts.count(v)} {v}" for v in dict.fromkeys(verdicts))
    return Measured(f"{'; '.join(parts)}; {seeds} seed(s), {episodes} episodes per task", _verdict_of_all(verdicts),
                    short=f"{len(verdicts)} comparisons: {tally}; {seeds} seed(s), {episodes} episodes per task")


def _ablation(results: dict, episodes: int | None) -> Measured:
    def row(ars: bool, lge: bool, em: bool) -> dict | None:  # by the components on, not the row's label
        return next((r for r in results["rows"] if (r["ars"], r["lge"], r["em"]) == (ars, lge, em)), None)

    full = row(True, True, True)
    warm = (full or {}).get("warm_starts")
    no_em = (f"undetermined: no full-method run warm-started ({warm['warm']}/{warm['runs']})"
             if warm and warm["warm"] == 0 else None)
    lge = (full or {}).get("lge_runs")  # absent in files written before it was recorded
    no_lge = (f"undetermined: no full-method run explored with LGE ({lge['on']}/{lge['runs']})"
              if lge and lge["on"] == 0 else None)
    return _ordering([("vs full - ARS", full, row(False, True, True), None),
                      ("vs full - LGE", full, row(True, False, True), no_lge),
                      ("vs full - EM", full, row(True, True, False), no_em)], episodes)


def single_entry_seeded_memory(results: dict) -> int | None:
    """The entries each seed's seeded memory held (controls), when none held more than one, else
    None. Similarity and random retrieval then warm-start from that entry with weight 1, i.e. from
    the same weights, and their comparison says nothing."""
    per_seed = results.get("memory_seeding", {}).get("per_seed", {})
    sizes = [sum(run.get("memory_entry") is not None for run in seeding.get("runs", [])) for seeding in per_seed.values()]
    return max(sizes) if sizes and max(sizes) <= 1 else None


def _controls(results: dict, episodes: int | None) -> Measured:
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
        if group == "exploration" and reference.get("lge_runs") == 0:  # absent in files before it was recorded
            cold = f"undetermined: no {reference['arm']} run explored with LGE (0/{reference['runs']})"
        if group == "retrieval" and cold is None and (size := single_entry_seeded_memory(results)) is not None:
            cold = (f"undetermined: the seeded memory held {size} entry per seed, so both retrievals started "
                    "from the same weights")
        comparisons += [(f"{reference['arm']} vs {name}", reference, row, cold)
                        for name, row in arms.items() if row is not reference]
    return _ordering(comparisons, episodes)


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
    return judge(claim, data), data


def judge(claim: Claim, data: dict) -> Measured:
    """The measured side of ``claim`` from a protocol's whole results file."""
    results = data["results"]
    episodes = results.get("eval_episodes_per_task") or (data.get("profile") or {}).get("eval_episodes")
    return claim.measure(results, episodes)


def claims_table(root: Path = Path("."), compact: bool = False) -> str:
    """The Markdown table; ``compact`` shows orderings as a tally of their comparisons' verdicts."""
    lines = ["| claim | paper | this project (embedded stand-ins) | verdict (95% intervals) | profile |", "|---|---|---|---|---|"]
    for claim in CLAIMS:
        result, data = measured(claim, root)
        profile = data["profile"]["name"] if data else "-"
        text = result.short if compact and result.short else result.text
        lines.append(f"| {claim.statement} | {claim.paper(paper_numbers(claim.protocol))} | {text} | {result.verdict} | {profile} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(claims_table(), end="")
