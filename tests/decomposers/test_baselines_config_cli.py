"""The paper's baselines, the config, the stage function and ``agentic-vla decompose``."""

import json

import pytest
from conftest import completion

from agentic_vla.cli import main
from agentic_vla.decomposers import BACKENDS, DecomposerConfig, make_decomposer, parse_instruction
from agentic_vla.errors import ConfigError, InvalidInstructionError
from agentic_vla.subgoals import SubGoal
from tasks.decompose import decompose_instruction, decompose_task, subgoal_rows

LONG = "put the black bowl in the bottom drawer of the cabinet and close it"


@pytest.mark.parametrize("instruction, skill, obj, target", [
    ("pick up the black bowl and place it on the plate", "place", "black bowl", "plate"),
    (LONG, "close", "bottom drawer of the cabinet", ""),
    ("open the door", "open", "door", ""),
    ("lift the cube", "lift", "cube", ""),
])
def test_no_decomposition_is_the_whole_instruction(instruction, skill, obj, target):
    assert make_decomposer(DecomposerConfig(backend="none")).decompose(instruction) == \
        [SubGoal(instruction, skill, obj, target)]


def test_fixed_three_step_template():
    subgoals = make_decomposer(DecomposerConfig(backend="fixed3")).decompose(LONG)
    assert [(s.text, s.skill, s.object) for s in subgoals] == [
        ("approach the black bowl", "reach", "black bowl"),
        ("manipulate the black bowl", "grasp", "black bowl"),
        (f"complete the task: {LONG}", "close", "bottom drawer of the cabinet")]
    assert [s.skill for s in make_decomposer(DecomposerConfig(backend="fixed3")).decompose("turn on the stove")] \
        == ["reach", "turn_on", "turn_on"]


def test_every_backend_is_built_and_names_itself():
    for backend in BACKENDS:
        decomposer = make_decomposer(DecomposerConfig(backend=backend, model="m"))
        assert decomposer.name == decomposer.last_source == backend


@pytest.mark.parametrize("kwargs, message", [
    ({"backend": "gpt"}, "unknown decomposer backend 'gpt'; choose one of rule, llm, none, fixed3"),
    ({"backend": "llm"}, "no model name"),
    ({"backend": "llm", "model": "m", "url": "localhost:8000"}, "must look like http://HOST:PORT/v1"),
    ({"backend": "llm", "model": "m", "timeout_s": -1}, "timeout_s must be positive"),
    ({"max_subgoals": 0}, "max_subgoals must be at least 1"),
])
def test_config_errors_say_what_to_change(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        DecomposerConfig(**kwargs)


def test_stage_validates_the_instruction_and_accepts_a_built_decomposer():
    assert decompose_instruction("  put the bowl   on the plate ") == parse_instruction("put the bowl on the plate")
    with pytest.raises(InvalidInstructionError, match="the instruction is empty"):
        decompose_instruction("   ")
    decomposer = make_decomposer(DecomposerConfig(backend="none"))
    assert decompose_instruction("open the door", decomposer)[0].skill == "open"
    assert decompose_task.fn("open the door", DecomposerConfig()) == parse_instruction("open the door")
    assert subgoal_rows(parse_instruction("open the door"))[1] == \
        {"step": 2, "text": "open the door", "skill": "open", "object": "door", "target": ""}


def test_cli_json(capsys):
    assert main(["decompose", LONG, "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [s.to_dict() for s in parse_instruction(LONG)]
    assert main(["decompose", LONG, "--backend", "none", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"text": LONG, "skill": "close",
                                                    "object": "bottom drawer of the cabinet", "target": ""}]


def test_cli_readable_list_names_the_source(capsys):
    assert main(["decompose", "turn on the stove"]) == 0
    out = capsys.readouterr().out
    assert "2 sub-goals (from the rule decomposer)" in out and "turn_on  turn on the stove" in out


def test_cli_llm_backend_against_a_local_server(server, capsys):
    plan = [{"text": "reach the door", "skill": "reach", "object": "door", "target": ""},
            {"text": "open the door", "skill": "open", "object": "door", "target": ""}]
    server.replies = [completion(json.dumps(plan))]
    assert main(["decompose", "open the door", "--backend", "llm", "--url", server.url, "--model", "m",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == plan


def test_cli_errors_are_one_line_with_exit_code_2(capsys, closed_port_url):
    assert main(["decompose", "hello robot"]) == 2
    assert capsys.readouterr().err.startswith("error: found no manipulation verb in 'hello robot'")
    assert main(["decompose", "open the door", "--backend", "llm", "--url", closed_port_url, "--model", "m",
                 "--retries", "0", "--no-fallback"]) == 2
    assert "error: cannot reach model server" in capsys.readouterr().err
    assert main(["decompose", "open the door", "--backend", "llm"]) == 2
    assert "error: no model name" in capsys.readouterr().err
