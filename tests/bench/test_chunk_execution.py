"""``ops.bench.chunk_execution``'s modes: execN and teC, anything else refused with the forms it takes."""

import pytest

from ops.bench.chunk_execution import markdown, parse_mode


def test_modes_parse_to_their_execution_settings():
    assert parse_mode("exec8") == {"n_action_steps": 8}
    assert parse_mode("exec1") == {"n_action_steps": 1}
    assert parse_mode("te0.01") == {"temporal_ensemble": 0.01}
    assert parse_mode("te0") == {"temporal_ensemble": 0.0}


@pytest.mark.parametrize("bad", ["exec0", "exec", "te", "te-1", "ensemble", "exec4x"])
def test_unknown_modes_say_which_forms_exist(bad):
    with pytest.raises(SystemExit, match="execN"):
        parse_mode(bad)


def test_markdown_compares_each_mode_with_the_first():
    rows = [{"mode": "exec8", "success": {"successes": 20, "episodes": 50, "rate": 0.4, "ci95": [0.28, 0.54]},
             "mean_length": 300.0, "wall_time_s": 60.0},
            {"mode": "te0.01", "success": {"successes": 30, "episodes": 50, "rate": 0.6, "ci95": [0.46, 0.72]},
             "mean_length": 280.0, "wall_time_s": 90.0,
             "vs_first": {"gain": 0.2, "ci95": [0.01, 0.37], "verdict": "higher"}}]
    text = markdown(rows, "libero_10/0", 50, "ckpt")
    assert "| te0.01 | 30/50 (0.60) | 0.46-0.72 | 280 | +20 [+1, +37]: higher | 90 |" in text
