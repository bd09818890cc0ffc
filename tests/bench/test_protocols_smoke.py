"""The benchmark suite: profiles and their stated cuts, the quick profile's cost bound, censoring
in the efficiency table, and every protocol end to end at profile smoke (real envs, real Prefect
flows under the harness), checking that its JSON holds every field its README table reads.

All smoke runs share one SFT cache and demo folder (``bench_root``), so the tiny base policy
(1 demo, 50 steps) is trained once per task set for the whole session.
"""

import dataclasses
import importlib
import json
import time
from pathlib import Path

import pytest

from agentic_vla.errors import ConfigError
from ops.bench.protocols.base import (PROFILES, README_FIELDS, describe_cuts, get_profile, missing_readme_fields,
                                      plan_hours, rerender_markdown, resumed_note, summarise)

MINE = ("main", "oneshot", "cross_task", "efficiency", "ablation", "controls", "suggestions")


# ---------------------------------------------------------------------- no simulation
def test_profiles_say_what_they_cut():
    assert get_profile("paper").cuts == []
    quick = get_profile("quick", protocol="main")
    text = " ".join(quick.cuts)
    for what in ("Tasks", "GRPO iterations per adaptation: 20", "Seeds: 1", "never below 1.5x the task's scripted expert"):
        assert what in text, (what, quick.cuts)
    assert "Evaluation episodes" not in text  # quick evaluates 50 episodes per task, as the paper does
    assert get_profile("quick", seeds=3).seeds == (0, 1, 2)
    assert get_profile("paper", seeds=5, protocol="oneshot").demos_per_task == 1
    assert get_profile("paper", seeds=5, protocol="oneshot").cuts == []  # 1 demo is the paper's one-shot setting
    assert "Seeds: 3" in " ".join(get_profile("paper", seeds=3).cuts)
    with pytest.raises(ConfigError, match="unknown profile"):
        get_profile("medium")
    with pytest.raises(ConfigError, match="positive number of seeds"):
        get_profile("quick", seeds=0)
    with pytest.raises(ConfigError, match="multiple of"):
        PROFILES["quick"].__class__(name="quick", batch_size=6, group_size=4)


def _one_suite_payload(**extra) -> dict:
    """A suite table's payload with the SFT base and the full arm on libero_object only."""
    cell = {"mean": 0.5, "std": 0.0, "n": 1, "values": [0.5]}
    return {"suites": ["libero_object"], "arms": ["sft", "full"], "tasks": {"libero_object": ["libero_object/0"]},
            "rows": [{"suite": "libero_object", "arm": a, "success": cell} for a in ("sft", "full")],
            "delta_vs_sft": {"libero_object": {"full": 0.0}}, "demos_per_task": 1, "curriculum": "c",
            "full_warm_starts": {}, **extra}


def test_a_profile_may_leave_the_binary_arm_out_of_the_suite_tables():
    from ops.bench.protocols import main

    quick = get_profile("quick", protocol="oneshot")
    assert quick.suite_arms == ("full",) and any("run only full beside the SFT base" in c for c in quick.cuts)
    with pytest.raises(ConfigError, match="must hold 'full'"):
        PROFILES["quick"].__class__(name="quick", suite_arms=("binary",))
    table = main.suite_markdown(_one_suite_payload(), "t")
    assert main.ARM_LABELS["binary"] not in table and main.ARM_LABELS["full"] in table


def test_the_suite_table_says_when_the_flow_turned_lge_off():
    """The full arm asks for LGE; the adapt flow refuses it for a base not trained to follow
    suggestions. The table must say which runs explored with it, not what was asked."""
    from ops.bench.protocols import main
    from ops.bench.protocols.base import lge_ran

    off = "off: base not trained to follow suggestions"
    assert lge_ran({"lge": "on"}) and not lge_ran({"lge": off}) and not lge_ran({"lge": True})
    payload = _one_suite_payload(full_lge={"libero_object": {"on": 0, "runs": 1}}, full_lge_off_reasons=[off])
    assert f"explored with LGE: LIBERO-Object 0/1 (the others: LGE {off})." in main.suite_markdown(payload, "t")


def test_per_suite_demo_counts_reach_each_suites_base():
    """``demos_by_suite`` sets a suite's SFT demos (main's bases, the LIBERO-Long protocols,
    cross-task's sources); one-shot stays at 1 demo on every suite; the cuts name the counts."""
    from ops.bench.protocols import cross_task, main

    quick = dataclasses.replace(get_profile("quick", protocol="main"), demos_by_suite={"libero_object": 1, "libero_10": 50})
    assert quick.demos_for("libero_object") == 1 and quick.demos_for("libero_10") == 50
    assert quick.demos_for("libero_goal") == quick.demos_per_task
    assert cross_task.source_demos(quick, ["libero_10/0", "libero_10/1"]) == 50
    assert main.plan(quick) != main.plan(dataclasses.replace(quick, demos_by_suite={}))
    assert "SFT demos per task where a suite differs: libero_object 1, libero_10 50" in " ".join(describe_cuts(quick))
    assert get_profile("quick", protocol="oneshot").demos_by_suite == {}
    with pytest.raises(ConfigError, match=r"demos_by_suite\['libero_10'\] must be a positive integer"):
        PROFILES["quick"].__class__(name="quick", demos_by_suite={"libero_10": 0})
    with pytest.raises(ConfigError, match="unknown suite"):
        PROFILES["quick"].__class__(name="quick", demos_by_suite={"libero_100": 5})
    payload = _one_suite_payload(suites=["libero_object", "libero_10"], demos_by_suite={"libero_object": 1, "libero_10": 50})
    payload["tasks"]["libero_10"] = ["libero_10/0"]
    payload["rows"] += [{**r, "suite": "libero_10"} for r in payload["rows"]]
    payload["delta_vs_sft"]["libero_10"] = {"full": 0.0}
    assert "demos per task for SFT: LIBERO-Object 1, LIBERO-Long 50" in main.suite_markdown(payload, "t")


def test_one_shot_clones_its_base_from_the_whole_suite():
    """Table 2's base is one demo of every task of the suite (the paper's one-shot SFT), not of the
    one task quick adapts; Table 1's quick bases stay single-task, and its cuts say so."""
    from ops.bench.protocols import main
    from ops.bench.protocols.base import tasks_with_expert

    oneshot, quick_main = get_profile("quick", protocol="oneshot"), get_profile("quick", protocol="main")
    for suite in oneshot.suites:
        assert oneshot.tasks(suite) == tasks_with_expert(suite)[0][:1]
        assert oneshot.sft_tasks(suite) == tasks_with_expert(suite)[0] and len(oneshot.sft_tasks(suite)) >= 9
    assert quick_main.sft_tasks("libero_goal") == quick_main.tasks("libero_goal")
    assert any("cloned from the adapted tasks only" in c for c in quick_main.cuts)
    assert not any("cloned from" in c for c in oneshot.cuts)
    explicit = dataclasses.replace(oneshot, task_lists={"robosuite": ("robosuite/lift",)}, suites=("robosuite",))
    assert explicit.sft_tasks("robosuite")[0] == tasks_with_expert("robosuite")[0][0]
    assert "robosuite/lift" in explicit.sft_tasks("robosuite")
    assert main.plan(oneshot) > main.plan(dataclasses.replace(oneshot, sft_scope="adapted"))  # 10 demos, not 1
    with pytest.raises(ConfigError, match="sft_scope must be 'suite'"):
        PROFILES["quick"].__class__(name="quick", sft_scope="all")
    payload = _one_suite_payload(sft_tasks={"libero_object": ["libero_object/0", "libero_object/1"]})
    assert "cloned from: LIBERO-Object: 2 tasks (libero_object/0, libero_object/1)." in main.suite_markdown(payload, "t")
    same = _one_suite_payload(sft_tasks={"libero_object": ["libero_object/0"]})
    assert "LIBERO-Object: the adapted task(s) only." in main.suite_markdown(same, "t")


def test_quick_demo_counts_follow_the_measured_bc_curves():
    """Each suite's quick base gets the fewest demos whose measured base (results/bc_recipe, the
    SFT recipe quick runs; the mean over its seeds) reached the band's floor: fewer would start
    below the band."""
    from ops.bench.bc_recipe import VARIANTS
    from ops.bench.protocols.base import BASE_BAND

    root = Path(__file__).resolve().parents[2]

    quick = get_profile("quick", protocol="main")
    variant = "bc-5000+gauss2"
    assert quick.sft_steps == VARIANTS[variant]["steps"], "the curves were measured at another number of SFT steps"
    rates: dict[tuple[str, int], list[float]] = {}
    for path in sorted((root / "results" / "bc_recipe").glob("bc_v4*.json")):
        for run in json.loads(path.read_text())["results"].get("runs", []):
            if run["variant"] == variant and run.get("demo_states") == "sampled":
                rates.setdefault((run["task"], run["demos"]), []).append(run["success"]["rate"])
    measured = {key: sum(r) / len(r) for key, r in rates.items()}  # the mean over the seeds measured
    for suite in quick.suites:
        task, n = quick.tasks(suite)[0], quick.demos_for(suite)
        counts = sorted(c for t, c in measured if t == task)
        assert (task, n) in measured, f"{task}: no measured base with {n} demos (measured: {counts})"
        reaching = [c for c in counts if measured[(task, c)] >= BASE_BAND[0]]
        assert reaching and n == reaching[0], f"{task}: {n} demos, but the fewest reaching {BASE_BAND[0]} is {reaching[:1]}"


def test_quick_profile_is_sized_for_a_few_hours_on_two_cores():
    for name in MINE:
        module = importlib.import_module(f"ops.bench.protocols.{name}")
        quick = plan_hours(module.plan(get_profile("quick", protocol=name)))
        paper = plan_hours(module.plan(get_profile("paper", protocol=name)))
        # an upper bound (every episode runs to its cap); efficiency's 3 seeds make the largest
        assert quick <= 3.25, f"{name}: quick profile bound {quick:.2f} h exceeds about three hours"
        assert paper > quick, name


def test_quick_cap_never_cuts_a_task_below_its_experts_length():
    """A cap the scripted expert cannot finish within makes every arm fail: quick's 240-step cap
    stretches to 1.5x the expert's mean successful length (libero_10/0 needs ~265 steps)."""
    from agentic_vla.envs import get_task
    from ops.bench.protocols.base import measured_expert_steps

    quick, expert = get_profile("quick", protocol="main"), measured_expert_steps()
    assert quick.step_cap("libero_10/0") == 397 and expert["libero_10/0"] > 240  # ceil(1.5 x 264.6)
    assert quick.step_cap("libero_10/5") == 240  # a 134-step expert: the plain cap
    assert quick.step_cap("libero_spatial/0") is None  # the task's own limit (220) is below the cap
    for task, steps in expert.items():
        cap = quick.step_cap(task) or get_task(task).max_steps
        assert cap >= min(1.5 * steps, get_task(task).max_steps), task
    assert get_profile("smoke").step_cap("robosuite/lift") == 12  # smoke keeps its tiny episodes


def test_summarise_and_readme_field_paths():
    s = summarise([0.2, 0.4, None])
    assert s["n"] == 2 and s["mean"] == pytest.approx(0.3) and s["std"] == pytest.approx(0.1)
    assert s["values"] == [0.2, 0.4, None]
    assert summarise([None])["mean"] is None
    data = {"results": {"rows": [{"arm": "a", "success": {"mean": 1, "std": 0}}, {"arm": "b"}]}}
    assert "rows[].success" in missing_readme_fields("ablation", data)
    assert set(README_FIELDS) >= set(MINE) | {"decomposition"}


def test_efficiency_censors_runs_that_never_reach_the_target():
    from ops.bench.protocols.efficiency import _cell, eval_iterations, first_reaching, ratio_vs_binary, target_for

    curve = [(5, 0.2), (10, 0.6), (12, 0.7)]
    assert first_reaching(curve, 0.5) == 10 and first_reaching(curve, 0.7) == 12 and first_reaching(curve, 0.9) is None
    assert eval_iterations(12) == [5, 10, 12] and eval_iterations(10) == [5, 10] and eval_iterations(1) == [1]
    assert target_for(0.2) == pytest.approx(0.6) and target_for(0.0) == 0.5 and target_for(1.0) == 1.0
    never, fast = summarise([None, None]), summarise([2, 4])
    assert _cell(never, 30) == "> 30 (not reached)"
    assert ratio_vs_binary(summarise([6, 6]), fast, 30) == {"value": 2.0, "bound": "exact"}
    assert ratio_vs_binary(never, fast, 30) == {"value": 10.0, "bound": "lower"}
    assert ratio_vs_binary(fast, never, 30) == {"value": 0.1, "bound": "upper"}
    assert ratio_vs_binary(summarise([None, 6]), fast, 30)["value"] is None


def test_ablation_counts_warm_starts_and_says_when_em_never_acted():
    from ops.bench.protocols.ablation import markdown

    def row(arm, em, warm, runs=4):
        return {"arm": arm, "config": arm, "ars": True, "lge": arm != "full - LGE", "em": em, "same_run_as_above": False,
                "success": summarise([0.0, 0.1]), "delta_vs_full_points": 0.0,
                "warm_starts": {"warm": warm, "runs": runs} if em else None}

    payload = {"suite": "libero_10", "tasks": ["libero_10/0", "libero_10/1"], "curriculum": "in order",
               "rows": [row("full", True, 0), row("full - LGE", True, 2), row("full - EM", False, 0)]}
    text = markdown(payload)
    assert "| 0/4 |" in text and "| 2/4 |" in text
    assert "No run of full warm-started" in text and "full - LGE" not in text.split("No run of")[1]
    assert "(full 5.0 ± 5.0 vs full - EM 5.0 ± 5.0)." in text  # the cold EM row next to its EM-off twin
    payload["rows"][0]["warm_starts"]["warm"] = 1
    assert "No run of" not in markdown(payload)


def test_ablation_runs_a_single_tasks_em_arms_once_as_their_twins_and_counts_lge():
    """With one task an EM arm's memory is empty when its only run starts and nothing reads it
    after: its row must be its EM-off twin's run (3 runs instead of 5), and the table must say so
    and count the runs that explored with LGE."""
    from ops.bench.protocols.ablation import markdown, run_of, runs_needed, unique_arms

    assert list(runs_needed(True)) == ["ars", "ars+lge", "binary+lge"]
    assert runs_needed(True)["binary+lge"] == ("binary", True, False)
    assert runs_needed(False) == unique_arms()  # a curriculum: every EM arm runs, its memory grows
    assert run_of("ars+lge+em", True) == "ars+lge" and run_of("ars+lge+em", False) == "ars+lge+em"
    assert run_of("ars", True) == "ars"

    cell = summarise([0.3])
    rows = [{"arm": "full", "config": "ars+lge+em", "ars": True, "lge": True, "em": True, "same_run_as_above": False,
             "run_of": "ars+lge", "success": cell, "delta_vs_full_points": 0.0, "warm_starts": {"warm": 0, "runs": 1},
             "lge_runs": {"on": 0, "runs": 1, "off_reasons": ["off: base not trained to follow suggestions"]}},
            {"arm": "full - LGE", "config": "ars+em", "ars": True, "lge": False, "em": True, "same_run_as_above": False,
             "run_of": "ars", "success": cell, "delta_vs_full_points": 0.0, "warm_starts": {"warm": 0, "runs": 1},
             "lge_runs": None}]
    text = markdown({"suite": "libero_10", "tasks": ["libero_10/0"], "curriculum": "c", "rows": rows, "base": "b"})
    assert "full = the run of ars+lge; full - LGE = the run of ars." in text
    assert "Runs of the LGE rows that explored with LGE: full 0/1 (the others: LGE off: base not trained" in text
    assert "Base: b." in text


def test_controls_says_when_a_single_entry_memory_cannot_separate_the_retrievals():
    from ops.bench.protocols.controls import markdown

    rows = [{"group": "retrieval", "arm": arm, "reference": arm == "similarity", "success": summarise([0.0, 0.0]),
             "rollouts": 48, "warm_starts": 2, "runs": 2} for arm in ("similarity", "random")]
    seeding = {"neighbour_tasks": ["libero_10/1"], "how": "adapt on neighbour tasks",
               "per_seed": {"0": {"runs": [{"task": "libero_10/1", "memory_entry": 1}]},
                            "1": {"runs": [{"task": "libero_10/1", "memory_entry": 1}]}}}
    payload = {"suite": "libero_10", "tasks": ["libero_10/0"], "rows": rows, "memory_seeding": seeding}
    assert "memory held 1 entry, so random and similarity retrieval warm-started from the same weights" in markdown(payload)
    seeding["per_seed"]["1"]["runs"].append({"task": "libero_10/2", "memory_entry": 2})
    assert "cannot tell them apart" not in markdown(payload)


def test_controls_marks_the_lge_arms_and_counts_their_lge_runs():
    """The arms that keep the scene critic are the LGE arms (lge, and retrieval's ARS + LGE + EM);
    the table counts their runs that explored, and names the suggestion base every arm starts from."""
    from ops.bench.protocols.controls import GROUPS, markdown, uses_lge

    assert {(g, a) for g, arms in GROUPS.items() for a in arms if uses_lge(g, a)} == {
        ("exploration", "lge"), ("retrieval", "similarity"), ("retrieval", "random")}
    rows = [{"group": "exploration", "arm": "lge", "reference": True, "success": summarise([0.2]), "rollouts": 48,
             "warm_starts": None, "lge_runs": 0, "lge_off_reasons": ["off: base not trained to follow suggestions"],
             "runs": 1},
            {"group": "exploration", "arm": "rnd", "reference": False, "success": summarise([0.2]), "rollouts": 48,
             "warm_starts": None, "lge_runs": None, "lge_off_reasons": None, "runs": 1}]
    payload = {"suite": "libero_10", "tasks": ["libero_10/0"], "rows": rows, "base": "b",
               "memory_seeding": {"neighbour_tasks": [], "how": "h", "per_seed": {}}}
    text = markdown(payload)
    assert "Base: b." in text
    assert "Runs of the LGE arms that explored with LGE: exploration lge 0/1 (the others: LGE off: base not" in text


def test_paper_numbers_only_where_stated():
    from ops.bench.paper_numbers import paper_numbers

    assert paper_numbers("main")["libero_10_full_minus_sft_points"] == 12.3
    assert paper_numbers("oneshot")["full_minus_sft_points"] == 28.5
    assert paper_numbers("cross_task")["full_success"] == 0.312
    assert paper_numbers("efficiency")["speedup_vs_binary"] == 2.4
    for name in ("ablation", "controls", "suggestions"):
        assert paper_numbers(name) is None


def test_cli_parses_bench():
    from agentic_vla.cli import build_parser

    args = build_parser().parse_args(["bench", "all", "--profile", "smoke", "--seeds", "2", "--out", "o"])
    assert (args.protocol, args.profile, args.seeds, args.out) == ("all", "smoke", 2, "o")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "main", "--profile", "huge"])
    assert build_parser().parse_args(["bench", "main", "--render-only"]).render_only


def test_resumed_note_names_what_was_read_back():
    fresh = {"adapt_ran": 2, "adapt_reused": 0, "eval_ran": 1, "eval_reused": 0, "sft_ran": 1, "sft_reused": 0,
             "adapt_wall_s": 50.0}
    assert resumed_note(fresh) == ""
    note = resumed_note({**fresh, "adapt_reused": 2, "sft_reused": 1, "adapt_wall_s": 120.0})
    assert note.startswith("resumed: 2 of 4 adaptation runs, 1 of 2 SFT bases read back") and "120 s in all" in note
    probe_only = resumed_note({"adapt_ran": 0, "adapt_reused": 0, "sft_ran": 0, "sft_reused": 3, "adapt_wall_s": 0.0})
    assert probe_only == "resumed: 3 of 3 SFT bases read back from earlier invocations, whose time the wall time leaves out"
    # files written before SFT bases were counted read the same as before
    assert "sft" not in resumed_note({"adapt_ran": 1, "adapt_reused": 1, "eval_ran": 0, "eval_reused": 0,
                                      "adapt_wall_s": 9.0})


def test_render_only_needs_a_results_file(tmp_path):
    from ops.bench.protocols import main

    with pytest.raises(ConfigError, match="does not exist: run the protocol first"):
        rerender_markdown(tmp_path / "main" / "main.json", main.markdown)
    (tmp_path / "main.json").write_text("{\"rows\": []}")  # JSON, but not a results file
    with pytest.raises(ConfigError, match="not a benchmark results file"):
        rerender_markdown(tmp_path / "main.json", main.markdown)


# ---------------------------------------------------------------------- smoke runs
@pytest.mark.slow
@pytest.mark.parametrize("protocol", MINE)
def test_protocol_smoke_writes_every_readme_field(prefect_harness, make_ctx, protocol):
    module = importlib.import_module(f"ops.bench.protocols.{protocol}")
    ctx = make_ctx(protocol)
    start = time.perf_counter()
    payload = module.run(ctx)
    data = json.loads((ctx.out_dir / f"{protocol}.json").read_text())
    assert missing_readme_fields(protocol, data) == []
    from ops.bench.claims import CLAIMS, judge  # the claims table reads the same file
    for claim in (c for c in CLAIMS if c.protocol == protocol):
        assert judge(claim, data).verdict in ("reproduced", "not reproduced", "within the intervals", "mixed",
                                              "undetermined")
    if protocol == "suggestions":  # the recipe that works (docs/lge.md) is measured next to the two that do not
        assert [r["variant"] for r in data["results"]["rows"][::5]] == ["plain", "relabel", "recipe"]
    if protocol == "controls":  # exploration "none" has reward "ars"'s settings, so it is that run, not a second one
        rows = {(r["group"], r["arm"]): r for r in data["results"]["rows"]}
        assert rows["exploration", "none"]["success"] == rows["reward", "ars"]["success"]
        assert sorted(p.name for p in (ctx.work_dir / "arms").iterdir()) == sorted(
            {"memory-seeding"} | {module._arm_key(g, a) for g, arms in module.GROUPS.items() for a in arms})
        assert len(list((ctx.work_dir / "arms").iterdir())) == 10
    assert data["results"] == json.loads(json.dumps(payload, default=float))
    for key in ("command", "versions", "machine", "wall_time_s", "profile", "cuts", "backends", "paper", "plots",
                "runs", "resumed"):
        assert key in data, key
    assert data["profile"]["name"] == "smoke" and data["cuts"], "smoke must say what it cut"
    assert "stand-in for VLAC" in data["backends"]["progress_critic"]
    for name in data["plots"].values():
        assert (ctx.out_dir / name).stat().st_size > 0
    table = (ctx.out_dir / f"{protocol}.md").read_text()
    assert "|---" in table and "cut from the paper's settings" in table
    if protocol in ("main", "oneshot", "cross_task"):  # what the flow did with the full arm's LGE, not what was asked
        assert "Full-method runs that explored with LGE: " in table
    # --render-only rebuilds the same Markdown from the JSON alone (presentation changes re-measure nothing)
    (ctx.out_dir / f"{protocol}.md").write_text("stale")
    rerender_markdown(ctx.out_dir / f"{protocol}.json", module.markdown)
    assert (ctx.out_dir / f"{protocol}.md").read_text() == table
    print(f"{protocol}: {time.perf_counter() - start:.1f} s")


@pytest.mark.slow
def test_rerun_skips_finished_arms(prefect_harness, make_ctx):
    """Resumable: a second run of a finished protocol reads every arm back instead of running it."""
    from ops.bench.protocols import efficiency

    ctx = make_ctx("efficiency")
    first = efficiency.run(ctx)
    arm_files = sorted(ctx.work_dir.glob("arms/*/*/*/bench_arm.json"))
    assert len(arm_files) == 3
    stamps = [p.stat().st_mtime_ns for p in arm_files]
    ctx = make_ctx("efficiency")
    second = efficiency.run(ctx)
    assert [p.stat().st_mtime_ns for p in arm_files] == stamps
    data = json.loads((ctx.out_dir / "efficiency.json").read_text())
    assert data["runs"]["adapt_ran"] == 0 and data["runs"]["adapt_reused"] == 3  # and the results say so
    assert data["resumed"].startswith("resumed: 3 of 3 adaptation runs") and data["runs"]["adapt_wall_s"] > 0
    assert "resumed: 3 of 3" in (ctx.out_dir / "efficiency.md").read_text()
    assert [r["iterations_to_target"] for r in second["rows"]] == [r["iterations_to_target"] for r in first["rows"]]


def test_tasks_whose_expert_cannot_supply_the_demos_are_left_out_and_named():
    from agentic_vla.envs import get_task
    from ops.bench.protocols.base import EXPERT_MARGIN, SUITES, measured_expert_success
    from tasks.collect import ATTEMPTS_PER_DEMO

    rates = measured_expert_success()
    assert rates, "results/experts/*.json should hold the measured expert success rates"
    paper = get_profile("paper", protocol="main")
    left_out = paper.tasks_left_out()
    for suite in SUITES:
        for task in paper.tasks(suite):
            assert task not in left_out
            spec = get_task(task)
            if task in rates:
                assert rates[task] * ATTEMPTS_PER_DEMO >= EXPERT_MARGIN, task
    # Demos come from sampled placements, so asking for more demos than LIBERO has fixed states
    # leaves no task out that fewer demos keep.
    many = dataclasses.replace(paper, demos_per_task=50, demos_by_suite={"libero_10": 60})
    assert many.tasks_left_out() == left_out
    assert many.tasks("libero_10") == paper.tasks("libero_10")
    for task, why in left_out.items():
        assert why and task not in paper.tasks(get_task(task).suite)
    assert get_profile("smoke").tasks_left_out() == left_out  # 1 demo or 30: the same attempts per demo


def test_a_moved_position_noise_default_keeps_the_recorded_bases_meaning(monkeypatch):
    """bc_recipe's variants train with the noise their rows were measured with, and an SFT base at
    another default gets its own cache entry; at the old default the cached bases' keys stay."""
    from agentic_vla.policy import training
    from ops.bench.bc_recipe import VARIANT_POSITION_NOISE, VARIANTS, variant_train_config
    from ops.bench.protocols.base import CACHED_BASES_POSITION_NOISE, sft_base_settings

    def settings(**train):
        return sft_base_settings(["robosuite/lift"], 10, 5000, 0, train or None)

    assert "position_noise" not in settings() and training.TrainConfig.position_noise == CACHED_BASES_POSITION_NOISE

    @dataclasses.dataclass
    class Flipped(training.TrainConfig):
        position_noise: float = 0.0

    monkeypatch.setattr(training, "TrainConfig", Flipped)
    assert variant_train_config(VARIANTS["bc-5000+gauss2"], 0).position_noise == VARIANT_POSITION_NOISE == 0.003
    assert variant_train_config(VARIANTS["bc-5000+gauss2+pnoise0"], 0).position_noise == 0.0
    assert settings()["position_noise"] == 0.0
    assert "position_noise" not in settings(position_noise=0.003)  # named in "train" already
