"""The command line: every subcommand answers --help, errors are one clear line and exit code 2."""

import json
import subprocess
import sys

import pytest

from agentic_vla.cli import build_parser, main


def _subcommands():
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return sorted(action.choices)


def test_core_subcommands_exist():
    assert {"tasks", "collect", "sft", "evaluate", "demo", "ui", "memory"} <= set(_subcommands())


@pytest.mark.parametrize("name", _subcommands())
def test_every_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([name, "--help"])
    assert exit_.value.code == 0
    assert "usage: agentic-vla " + name in capsys.readouterr().out


def test_tasks_json_lists_every_task(capsys):
    assert main(["tasks", "--json"]) == 0
    tasks = json.loads(capsys.readouterr().out)
    assert len(tasks) == 49
    lift = next(t for t in tasks if t["name"] == "robosuite/lift")
    assert lift["instruction"] == "lift the cube" and lift["objects"] == ["cube"]


def test_unknown_task_exits_2_with_one_clear_line():
    result = subprocess.run([sys.executable, "-m", "agentic_vla.cli", "collect", "--task", "robosuite/lfit",
                             "--episodes", "1"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "error: unknown task 'robosuite/lfit'. Did you mean: robosuite/lift" in result.stderr
    assert "Traceback" not in result.stderr
