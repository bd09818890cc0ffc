"""``evaluate_policy(init_states=...)`` runs the states it is given, and ``ops.bench.bc_generalisation``
refuses a checkpoint that does not say what it was trained on. robosuite/lift, 4 steps, an
untrained TinyVLA."""

import subprocess
import sys

import torch

from agentic_vla.envs import EnvConfig
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from ops.bench.bc_generalisation import markdown
from tasks.evaluate import evaluate_policy, evaluation_init_states


def test_evaluate_policy_runs_the_given_start_states_instead_of_the_held_out_ones():
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig(d_model=32, n_heads=2, ff_dim=32, n_layers=1)).eval()
    given = evaluate_policy(policy, ["robosuite/lift"], 5, EnvConfig(max_steps=4), progress=False,
                            init_states={"robosuite/lift": [1_000_003, 1_000_007]})
    assert given.tasks[0].init_states == [1_000_003, 1_000_007]
    held_out = evaluate_policy(policy, ["robosuite/lift"], 2, EnvConfig(max_steps=4), progress=False)
    assert held_out.tasks[0].init_states == evaluation_init_states("robosuite/lift", 2)


def test_markdown_states_the_gap_and_its_verdict():
    rows = {"demo start states": {"success": {"successes": 50, "episodes": 50, "rate": 1.0, "ci95": [0.93, 1.0]},
                                  "mean_length": 180.0},
            "held-out states": {"success": {"successes": 35, "episodes": 50, "rate": 0.7, "ci95": [0.56, 0.81]},
                                "mean_length": 220.0}}
    from agentic_vla.stats import gain_summary

    table = markdown({"rows": rows, "held_out_vs_demo_starts": gain_summary(35, 50, 50, 50)}, "robosuite/lift", "base")
    assert "| demo start states | 50/50 (1.00) | 0.93-1.00 | 180 |" in table
    assert "Held-out minus demo start states: -0.30" in table and ": lower." in table


def test_cli_refuses_a_checkpoint_without_its_training_summary(tmp_path):
    result = subprocess.run([sys.executable, "-m", "ops.bench.bc_generalisation", "--checkpoint", str(tmp_path),
                             "--task", "robosuite/lift", "--out", str(tmp_path / "o.json")],
                            capture_output=True, text=True)
    assert result.returncode == 2 and "does not say how many demos it was trained on" in result.stderr
