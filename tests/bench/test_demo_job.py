"""ops.bench.demo_job's seed table names the demo flags its runs shared."""

import json

from ops.bench.demo_job import combine, demo_flags


def run_record(path, seed, flags):
    demo = {"seed": seed, "success_before": 0.1, "success_before_ci95": [0.04, 0.21], "success_after": 0.6,
            "success_after_ci95": [0.46, 0.72], "gain": 0.5, "gain_ci95": [0.33, 0.63], "gain_verdict": "higher",
            "eval_episodes": 50, "lge": "off"}
    command = f"python -m ops.bench.demo_job --out {path} -- {flags} --seed {seed} --port 4240"
    path.write_text(json.dumps({"command": command, "results": {"demo": demo, "wall_time_s": 700.0}}))
    return path


def test_flags_drop_seed_and_port_and_keep_the_rest():
    assert demo_flags("python -m ops.bench.demo_job --out x.json -- --position-noise 0 --seed 2 --port 4242") \
        == "--position-noise 0"
    assert demo_flags("python -m ops.bench.demo_job --out x.json") == ""


def test_combine_writes_where_told_and_titles_the_shared_flags(tmp_path):
    paths = [run_record(tmp_path / f"s{s}.json", s, "--position-noise 0") for s in (0, 1)]
    out = tmp_path / "seeds.json"
    combine(paths, out)
    assert [r["seed"] for r in json.loads(out.read_text())["runs"]] == [0, 1]
    assert out.with_suffix(".md").read_text().startswith(
        "# The main job over seeds (`agentic-vla demo --position-noise 0 --seed N`")
