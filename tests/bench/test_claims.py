"""The claims table: the paper's side comes from paper_numbers, the measured side from results JSON,
and the verdict is read from 95% intervals of the pooled evaluation episodes."""

import json

from ops.bench.claims import CLAIMS, claims_table, measured
from ops.bench.protocols.base import summarise


def _write(root, protocol, results, profile="quick", episodes=50):
    path = root / "results" / protocol / f"{protocol}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"results": results, "profile": {"name": profile, "eval_episodes": episodes}}))


def _suite_rows(suite, sft, full):
    return [{"suite": suite, "arm": "sft", "success": summarise(sft)},
            {"suite": suite, "arm": "full", "success": summarise(full)}]


def _claim(protocol):
    return next(c for c in CLAIMS if c.protocol == protocol)


def test_missing_results_say_how_to_make_them(tmp_path):
    table = claims_table(tmp_path)
    assert table.count("not measured yet") == 2 * len(CLAIMS)
    assert "+12.3 points" in table and "0.0% -> 31.2%" in table and "2.4x" in table
    assert "`agentic-vla bench efficiency --profile quick`" in table


def test_main_gain_is_judged_by_the_interval_of_the_pooled_episodes(tmp_path):
    # 2 seeds x 50 episodes: 30/100 -> 60/100 separates; 30/100 -> 40/100 does not
    _write(tmp_path, "main", {"suites": ["libero_10"], "rows": _suite_rows("libero_10", [0.2, 0.4], [0.5, 0.7])})
    result, data = measured(_claim("main"), tmp_path)
    assert result.verdict == "reproduced" and data["profile"]["name"] == "quick"
    assert result.text.startswith("+30.0 points [+16.") and "(60/100 vs 30/100 episodes)" in result.text
    _write(tmp_path, "main", {"suites": ["libero_10"], "rows": _suite_rows("libero_10", [0.2, 0.4], [0.3, 0.5])})
    assert measured(_claim("main"), tmp_path)[0].verdict == "within the intervals"
    _write(tmp_path, "main", {"suites": ["libero_10"], "rows": _suite_rows("libero_10", [0.6, 0.8], [0.2, 0.1])})
    assert measured(_claim("main"), tmp_path)[0].verdict == "not reproduced"
    # the same rates on 8 episodes per task cannot decide
    _write(tmp_path, "main", {"suites": ["libero_10"], "rows": _suite_rows("libero_10", [0.25, 0.375], [0.5, 0.625])},
           episodes=8)
    assert measured(_claim("main"), tmp_path)[0].verdict == "within the intervals"
    _write(tmp_path, "main", {"suites": ["robosuite"], "rows": _suite_rows("robosuite", [0.2], [0.9])})
    assert measured(_claim("main"), tmp_path)[0].verdict == "undetermined"  # no LIBERO-Long in the run


def test_oneshot_pools_libero_suites_and_cross_task_compares_arms(tmp_path):
    rows = _suite_rows("libero_10", [0.0, 0.0], [0.4, 0.2]) + _suite_rows("libero_object", [0.1, 0.1], [0.3, 0.5])
    # The extra robosuite suite is in the table, not in the paper's LIBERO claim.
    rows += _suite_rows("robosuite", [0.5, 0.5], [0.0, 0.0])
    _write(tmp_path, "oneshot", {"suites": ["libero_10", "libero_object", "robosuite"], "rows": rows})
    result = measured(_claim("oneshot"), tmp_path)[0]
    assert result.verdict == "reproduced" and result.text.startswith("+30.0 points")
    assert "(70/200 vs 10/200 episodes)" in result.text and "robosuite" not in result.text
    _write(tmp_path, "cross_task", {"rows": [{"arm": "direct", "success": summarise([0.0, 0.1])},
                                             {"arm": "full", "success": summarise([0.0, 0.1])}]})
    result = measured(_claim("cross_task"), tmp_path)[0]
    assert result.verdict == "within the intervals" and result.text.startswith("5.0% -> 5.0%: +0.0 points")
    _write(tmp_path, "cross_task", {"rows": [{"arm": "direct", "success": summarise([0.0, 0.0])},
                                             {"arm": "full", "success": summarise([0.3, 0.4])}]})
    assert measured(_claim("cross_task"), tmp_path)[0].verdict == "reproduced"


def test_efficiency_bounds_decide_the_verdict(tmp_path):
    def write(value, bound):
        _write(tmp_path, "efficiency", {"rows": [{"arm": "full", "ratio_vs_binary": {"value": value, "bound": bound}}]})
        return measured(_claim("efficiency"), tmp_path)[0]

    assert write(2.0, "exact").verdict == "reproduced"
    assert write(0.8, "exact").verdict == "not reproduced"
    assert write(0.5, "upper").verdict == "not reproduced" and "upper bound" in write(0.5, "upper").text
    assert write(None, "unknown").verdict == "undetermined"
    # every run of both arms reached the target: a bootstrap interval of the ratio decides
    def runs(binary, full):
        rows = [{"arm": "binary", "iterations_to_target": summarise(binary)},
                {"arm": "full", "iterations_to_target": summarise(full),
                 "ratio_vs_binary": {"value": sum(binary) / sum(full), "bound": "exact"}}]
        _write(tmp_path, "efficiency", {"rows": rows})
        return measured(_claim("efficiency"), tmp_path)[0]

    assert runs([10, 12, 11], [4, 5, 4]).verdict == "reproduced"
    assert runs([4, 5, 4], [10, 12, 11]).verdict == "not reproduced"
    spread = runs([3, 20, 6], [20, 4, 6])
    assert spread.verdict == "within the intervals" and "(3 runs per arm)" in spread.text
    _write(tmp_path, "efficiency", {"budget_iterations": 25, "rows": [
        {"arm": "binary", "reached": {"runs": 0, "of": 2}, "ratio_vs_binary": {"value": None, "bound": "unknown"}},
        {"arm": "full", "reached": {"runs": 1, "of": 2}, "ratio_vs_binary": {"value": None, "bound": "unknown"}}]})
    result = measured(_claim("efficiency"), tmp_path)[0]
    assert result.verdict == "undetermined" and "within 25 iterations: binary 0/2, full 1/2" in result.text


def test_ablation_ordering_needs_every_removal_to_hurt_and_em_to_have_acted(tmp_path):
    def write(full, warm, minus_ars=(0.1, 0.1), minus_lge=(0.1, 0.1), minus_em=(0.1, 0.1)):
        rows = [{"arm": "full", "ars": True, "lge": True, "em": True, "success": summarise(full),
                 "warm_starts": {"warm": warm, "runs": 4}},
                {"arm": "full - ARS (binary reward)", "ars": False, "lge": True, "em": True, "success": summarise(minus_ars)},
                {"arm": "full - LGE", "ars": True, "lge": False, "em": True, "success": summarise(minus_lge)},
                {"arm": "full - EM", "ars": True, "lge": True, "em": False, "success": summarise(minus_em)}]
        _write(tmp_path, "ablation", {"rows": rows})
        return measured(_claim("ablation"), tmp_path)[0]

    assert write([0.5, 0.4], warm=2).verdict == "reproduced"
    result = write([0.5, 0.4], warm=0)  # EM never acted: its comparison cannot count
    assert result.verdict == "mixed" and "undetermined: no full-method run warm-started (0/4)" in result.text
    assert "+35.0 points [" in result.text and "vs full - ARS (reproduced)" in result.text
    assert result.text.endswith("2 seed(s), 50 episodes per task")
    assert write([0.0, 0.0], warm=2, minus_ars=(0.4, 0.4), minus_lge=(0.4, 0.4), minus_em=(0.4, 0.4)).verdict == "not reproduced"
    assert write([0.12, 0.1], warm=2).verdict == "within the intervals"
    assert write([0.5, 0.4], warm=2, minus_lge=(0.4, 0.5)).verdict == "mixed"


def test_ablation_lge_comparison_is_undetermined_when_lge_never_ran(tmp_path):
    rows = [{"arm": "full", "ars": True, "lge": True, "em": True, "success": summarise([0.5, 0.4]),
             "warm_starts": {"warm": 2, "runs": 2}, "lge_runs": {"on": 0, "runs": 2, "off_reasons": ["off: x"]}},
            {"arm": "full - ARS (binary reward)", "ars": False, "lge": True, "em": True, "success": summarise([0.1, 0.1])},
            {"arm": "full - LGE", "ars": True, "lge": False, "em": True, "success": summarise([0.1, 0.1])},
            {"arm": "full - EM", "ars": True, "lge": True, "em": False, "success": summarise([0.1, 0.1])}]
    _write(tmp_path, "ablation", {"rows": rows})
    result = measured(_claim("ablation"), tmp_path)[0]
    assert result.verdict == "mixed" and "undetermined: no full-method run explored with LGE (0/2)" in result.text
    rows[0]["lge_runs"]["on"] = 2
    _write(tmp_path, "ablation", {"rows": rows})
    assert measured(_claim("ablation"), tmp_path)[0].verdict == "reproduced"


def test_controls_compare_each_reference_with_its_group(tmp_path):
    def row(group, arm, values, reference=False, warm=None):
        return {"group": group, "arm": arm, "reference": reference, "success": summarise(values), "warm_starts": warm}

    rows = [row("reward", "ars", [0.6, 0.6], True), row("reward", "uniform", [0.1, 0.2]),
            row("exploration", "lge", [0.6, 0.7], True), row("exploration", "rnd", [0.2, 0.2]),
            row("retrieval", "similarity", [0.8, 0.8], True, warm=4), row("retrieval", "random", [0.3, 0.3], warm=4)]
    _write(tmp_path, "controls", {"rows": rows})
    result = measured(_claim("controls"), tmp_path)[0]
    assert result.verdict == "reproduced" and "ars vs uniform (reproduced)" in result.text
    rows[4]["warm_starts"] = 0
    _write(tmp_path, "controls", {"rows": rows})
    result = measured(_claim("controls"), tmp_path)[0]
    assert result.verdict == "mixed" and "undetermined: no similarity run warm-started" in result.text
    # one neighbour task stored per seed: random and similarity retrieval pick the same single entry
    rows[4]["warm_starts"] = 4
    seeding = {"per_seed": {"0": {"runs": [{"memory_entry": 1}]}, "1": {"runs": [{"memory_entry": 1}]}}}
    _write(tmp_path, "controls", {"rows": rows, "memory_seeding": seeding})
    result = measured(_claim("controls"), tmp_path)[0]
    assert "similarity vs random (undetermined: the seeded memory held 1 entry per seed" in result.text
    assert result.verdict == "mixed"
    seeding["per_seed"]["0"]["runs"].append({"memory_entry": 2})
    _write(tmp_path, "controls", {"rows": rows, "memory_seeding": seeding})
    assert "similarity vs random (reproduced)" in measured(_claim("controls"), tmp_path)[0].text


def test_controls_lge_comparisons_are_undetermined_when_lge_never_ran(tmp_path):
    rows = [{"group": "exploration", "arm": "lge", "reference": True, "success": summarise([0.6, 0.7]),
             "warm_starts": None, "lge_runs": 0, "runs": 2},
            {"group": "exploration", "arm": "rnd", "reference": False, "success": summarise([0.1, 0.1]),
             "warm_starts": None, "lge_runs": None, "runs": 2}]
    _write(tmp_path, "controls", {"rows": rows})
    result = measured(_claim("controls"), tmp_path)[0]
    assert result.verdict == "undetermined" and "lge vs rnd (undetermined: no lge run explored with LGE (0/2))" in result.text
    rows[0]["lge_runs"] = 1
    _write(tmp_path, "controls", {"rows": rows})
    assert measured(_claim("controls"), tmp_path)[0].verdict == "reproduced"
