"""ops.bench.bc_pairs pairs a variant with the base only on the same task, demos, seed and expert."""

import json
import subprocess
import sys

from ops.bench.bc_pairs import markdown, pair_dagger_rounds, pair_rows, pooled


def row(task, variant, k, seed=0, demos=50, version=6):
    return {"task": task, "variant": variant, "demos": demos, "seed": seed, "expert_version": version,
            "success": {"successes": k, "episodes": 50}}


def test_pairs_match_task_demos_seed_and_expert_and_pool_over_tasks():
    runs = [row("a", "base", 30), row("a", "x", 40), row("b", "base", 40), row("b", "x", 45),
            row("a", "x", 10, seed=1),  # no base at seed 1: unpaired
            row("c", "x", 50, version=5), row("c", "base", 0)]  # another expert: unpaired
    paired = pair_rows(runs, "base")
    assert list(paired) == ["x"] and [p["task"] for p in paired["x"]] == ["a", "b"]
    assert paired["x"][0]["base"] == [30, 50] and paired["x"][0]["variant"] == [40, 50]
    total = pooled(paired["x"])
    assert total["variant"] == [85, 100] and total["base"] == [70, 100]
    assert abs(total["gain"]["gain"] - 0.15) < 1e-9 and total["gain"]["verdict"] == "higher"
    table = markdown(paired, {"x": total}, "base", ["f.json"])
    assert "| `x` | **pooled (2 runs)** | | | 70/100 | 85/100 | +0.15" in table


def test_cli_refuses_a_file_from_another_benchmark(tmp_path):
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"benchmark": "efficiency", "results": {}}))
    result = subprocess.run([sys.executable, "-m", "ops.bench.bc_pairs", str(other), "--out", str(tmp_path / "o.json")],
                            capture_output=True, text=True)
    assert result.returncode == 2 and "is neither a bc_recipe nor a dagger_rounds result" in result.stderr


def rounds_file(stages, checkpoint="runs/bench-bc/robosuite_stack/bc-5000+gauss2+dagger2-d50-s1-e6-sampled"):
    return {"benchmark": "dagger_rounds", "settings": {"checkpoint": checkpoint, "task": "robosuite/stack"},
            "results": {"rows": [{"stage": label, "success": {"successes": k, "episodes": 50}}
                                 for label, k in stages]}}


def test_dagger_rounds_pair_each_stage_with_the_run_before_its_first_round():
    data = rounds_file([("before round 0", 30), ("before round 1", 35), ("after round 1 (final)", 45)])
    paired = pair_dagger_rounds(data)
    assert list(paired) == ["bc-5000+gauss2+dagger2 after round 1", "bc-5000+gauss2+dagger2 after round 2"]
    final = paired["bc-5000+gauss2+dagger2 after round 2"][0]
    assert final["base"] == [30, 50] and final["variant"] == [45, 50]
    assert (final["task"], final["demos"], final["seed"]) == ("robosuite/stack", 50, 1)
    assert final["gain"]["verdict"] == "higher"


def test_cli_names_a_dagger_checkpoint_it_cannot_read(tmp_path):
    bad = tmp_path / "rounds.json"
    bad.write_text(json.dumps(rounds_file([("before round 0", 1), ("after round 0 (final)", 2)], "runs/x/final")))
    result = subprocess.run([sys.executable, "-m", "ops.bench.bc_pairs", str(bad), "--out", str(tmp_path / "o.json")],
                            capture_output=True, text=True)
    assert result.returncode == 2 and "is not named as ops.bench.bc_recipe names them" in result.stderr


def test_cli_reports_only_the_variants_asked_for_and_names_a_missing_one(tmp_path):
    runs = tmp_path / "runs.json"
    runs.write_text(json.dumps({"benchmark": "bc_recipe", "results": {"runs": [
        row("a", "bc-5000+gauss2", 30), row("a", "x", 40), row("a", "y", 20)]}}))
    out = tmp_path / "o.json"
    cli = [sys.executable, "-m", "ops.bench.bc_pairs", str(runs), "--out", str(out), "--variants"]
    assert subprocess.run([*cli, "y"], capture_output=True, text=True).returncode == 0
    assert list(json.loads(out.read_text())["results"]["paired"]) == ["y"]
    missing = subprocess.run([*cli, "z"], capture_output=True, text=True)
    assert missing.returncode == 2 and "no pairs for z; these files pair x, y" in missing.stderr
