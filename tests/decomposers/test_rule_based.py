"""The rule-based decomposer on every registered task's instruction, on paraphrases and on new ones."""

import re

import pytest

from agentic_vla.decomposers import parse_instruction
from agentic_vla.envs import list_tasks
from agentic_vla.errors import InvalidInstructionError
from agentic_vla.subgoals import SKILLS

TASKS = list_tasks()


def plan(instruction: str) -> list[tuple[str, str, str]]:
    return [(s.skill, s.object, s.target) for s in parse_instruction(instruction)]


def pick_and_place(obj: str, target: str) -> list[tuple[str, str, str]]:
    return [("reach", obj, ""), ("grasp", obj, ""), ("lift", obj, ""), ("place", obj, target)]


def articulate(skill: str, obj: str) -> list[tuple[str, str, str]]:
    return [("reach", obj, ""), (skill, obj, "")]


def _named_in(name: str, instruction: str) -> bool:
    """"moka pot 2" is named by "both moka pots": drop the index, allow the plural."""
    base = re.sub(r" \d+$", "", name)
    return base in instruction or base + "s" in instruction


def test_every_registered_task_count():
    assert len(TASKS) == 49  # 9 robosuite + 40 LIBERO: this file must see them all


@pytest.mark.parametrize("spec", TASKS, ids=[t.name for t in TASKS])
def test_every_registered_instruction_gives_a_coherent_plan(spec):
    subgoals = parse_instruction(spec.instruction)
    assert subgoals and all(s.skill in SKILLS for s in subgoals)
    assert subgoals[0].skill == "reach"
    held = None
    for k, s in enumerate(subgoals):
        assert _named_in(s.object, spec.instruction), (s, spec.instruction)
        assert not s.target or _named_in(s.target, spec.instruction), (s, spec.instruction)
        assert s.object in s.text or s.object.split(" ")[0] in s.text
        if s.skill != "reach":  # every skill acts on what the robot just reached or holds
            assert subgoals[k - 1].object == s.object
        if s.skill == "grasp":
            held = s.object
        if s.skill in ("lift", "place"):
            assert held == s.object, f"{s.skill} of {s.object} without grasping it first"
        if s.skill == "place":
            held = None


@pytest.mark.parametrize("name, expected", [
    ("robosuite/lift", pick_and_place("cube", "")[:3]),
    ("robosuite/stack", pick_and_place("red cube", "green cube")),
    ("robosuite/pick_place_milk", pick_and_place("milk carton", "compartment of the bin")),
    ("robosuite/nut_assembly_round", pick_and_place("round nut", "round peg")),
    ("robosuite/door", articulate("open", "door")),
    ("libero_spatial/0", pick_and_place("black bowl", "plate")),
    ("libero_spatial/4", pick_and_place("black bowl", "plate")),
    ("libero_object/3", pick_and_place("bbq sauce", "basket")),
    ("libero_goal/0", articulate("open", "middle drawer of the cabinet")),
    ("libero_goal/2", pick_and_place("wine bottle", "cabinet")),
    ("libero_goal/3", articulate("open", "top drawer") + pick_and_place("bowl", "top drawer")),
    ("libero_goal/5", [("reach", "plate", ""), ("push", "plate", "stove")]),
    ("libero_goal/7", articulate("turn_on", "stove")),
    ("libero_10/0", pick_and_place("alphabet soup", "basket") + pick_and_place("tomato sauce", "basket")),
    ("libero_10/2", articulate("turn_on", "stove") + pick_and_place("moka pot", "stove")),
    ("libero_10/3", pick_and_place("black bowl", "bottom drawer of the cabinet")
     + articulate("close", "bottom drawer of the cabinet")),
    ("libero_10/4", pick_and_place("white mug", "left plate") + pick_and_place("yellow and white mug", "right plate")),
    ("libero_10/5", pick_and_place("book", "back compartment of the caddy")),
    ("libero_10/6", pick_and_place("white mug", "plate") + pick_and_place("chocolate pudding", "plate")),
    ("libero_10/8", pick_and_place("moka pot 1", "stove") + pick_and_place("moka pot 2", "stove")),
    ("libero_10/9", pick_and_place("yellow and white mug", "microwave") + articulate("close", "microwave")),
])
def test_representative_registered_tasks(name, expected):
    assert plan(next(t.instruction for t in TASKS if t.name == name)) == expected


def test_texts_read_like_the_paper():
    texts = [s.text for s in parse_instruction(
        "pick up the black bowl between the plate and the ramekin and place it on the plate")]
    assert texts == ["reach the black bowl between the plate and the ramekin", "grasp the black bowl",
                     "lift the black bowl", "place the black bowl on the plate"]
    assert [s.text for s in parse_instruction("put the chocolate pudding to the right of the plate")][-1] == \
        "place the chocolate pudding to the right of the plate"
    assert [s.text for s in parse_instruction("push the plate to the front of the stove")] == \
        ["reach the plate", "push the plate in front of the stove"]
    assert parse_instruction("put both moka pots on the stove")[4].text == "reach the second moka pot"


@pytest.mark.parametrize("instruction, expected", [
    ("place the bowl onto the plate", pick_and_place("bowl", "plate")),
    ("grab the cube and raise it", pick_and_place("cube", "")[:3]),
    ("could you open the top drawer and put the bowl inside it",
     articulate("open", "top drawer") + pick_and_place("bowl", "top drawer")),
    ("Pick the bowl up, then set it down on the plate.", pick_and_place("bowl", "plate")),
    ("please grab the mug and drop it into the basket", pick_and_place("mug", "basket")),
    ("move the bowl from the stove to the plate", pick_and_place("bowl", "plate")),
    ("turn the stove off", articulate("turn_off", "stove")),
    ("switch on the stove, then put the moka pot on it", articulate("turn_on", "stove")
     + pick_and_place("moka pot", "stove")),
    ("shut the microwave", articulate("close", "microwave")),
    ("slide the plate next to the stove", [("reach", "plate", ""), ("push", "plate", "stove")]),
])
def test_paraphrases(instruction, expected):
    assert plan(instruction) == expected


@pytest.mark.parametrize("instruction, expected", [
    # none of these is a registered task: the grammar, not a table, answers
    ("stack the blue block on top of the yellow block", pick_and_place("blue block", "yellow block")),
    ("put the bowl on the plate and the cube in the basket",
     pick_and_place("bowl", "plate") + pick_and_place("cube", "basket")),
    ("pick up both cubes and put them in the basket", pick_and_place("cube 1", "basket")
     + pick_and_place("cube 2", "basket")),
    ("put the spoon between the cup and the plate", pick_and_place("spoon", "cup and plate")),
    ("take the bowl out of the drawer and close it", pick_and_place("bowl", "")[:3] + articulate("close", "drawer")),
    ("open the microwave, put the red and white mug in it and close it", articulate("open", "microwave")
     + pick_and_place("red and white mug", "microwave") + articulate("close", "microwave")),
    ("reach for the green cube", [("reach", "green cube", "")]),
])
def test_new_instructions(instruction, expected):
    assert plan(instruction) == expected


@pytest.mark.parametrize("instruction, message", [
    ("hello there", "found no manipulation verb in 'hello there'"),
    ("the bowl on the plate", "found no manipulation verb"),
    ("close it", "'it' in 'close it' refers to nothing mentioned before it"),
    ("open the door and put", "'put' in 'put' has no object: say what to put"),
    ("turn the stove", "say 'turn on' or 'turn off'"),
])
def test_nothing_actionable_is_a_clear_error(instruction, message):
    with pytest.raises(InvalidInstructionError, match=re.escape(message)):
        parse_instruction(instruction)
