"""Decomposition metrics against hand-computed values, and the oracle file's integrity."""

import pytest

from agentic_vla.envs import get_task
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SKILLS, SubGoal
from ops.bench.decomposition_metrics import (
    aggregate, alias_table, load_oracle, normalise_name, score, score_task, subgoal_key,
)

ORACLE = [SubGoal("reach the bowl", "reach", "bowl"), SubGoal("grasp the bowl", "grasp", "bowl"),
          SubGoal("lift the bowl", "lift", "bowl"), SubGoal("place the bowl on the plate", "place", "bowl", "plate")]
ALIASES = alias_table({"bowl": ["akita black bowl", "black bowl"]})


def test_names_normalise_and_aliases_map_to_one_canonical_name():
    assert normalise_name("The Akita-Black  Bowl.") == "akita black bowl"
    assert subgoal_key(SubGoal("x", "place", "Akita Black Bowl", "the plate"), ALIASES) == ("place", "bowl", "plate")
    with pytest.raises(ConfigError, match="names both"):
        alias_table({"bowl": ["dish"], "plate": ["dish"]})


def test_a_perfect_plan_scores_one_everywhere():
    result = score(ORACLE, ORACLE)
    assert result == {"n_predicted": 4, "n_oracle": 4, "matched": 4, "matched_ordered": 4, "coverage": 1.0,
                      "coverage_ordered": 1.0, "precision": 1.0, "precision_ordered": 1.0, "exact_sequence": True}


def test_hand_computed_partial_plan():
    # Predicted: grasp (alias of the bowl), reach, place on the wrong target, and an extra push.
    predicted = [SubGoal("grab it", "grasp", "black bowl"), SubGoal("go", "reach", "the bowl"),
                 SubGoal("put", "place", "bowl", "stove"), SubGoal("shove", "push", "plate")]
    result = score(predicted, ORACLE, ALIASES)
    # matched {grasp bowl, reach bowl} = 2 of 4 oracle, 2 of 4 predicted; in order only one of the
    # two (reach comes after grasp in the prediction): LCS = 1.
    assert result["matched"] == 2 and result["matched_ordered"] == 1
    assert result["coverage"] == pytest.approx(0.5) and result["coverage_ordered"] == pytest.approx(0.25)
    assert result["precision"] == pytest.approx(0.5) and result["precision_ordered"] == pytest.approx(0.25)
    assert result["exact_sequence"] is False
    # Without the alias table, "black bowl" is another object: only the reach matches.
    assert score(predicted, ORACLE)["matched"] == 1


def test_matching_is_one_to_one_and_an_empty_prediction_scores_zero():
    twice = [SubGoal("reach", "reach", "bowl"), SubGoal("reach again", "reach", "bowl")]
    result = score(twice, ORACLE)
    assert result["matched"] == 1 and result["coverage"] == pytest.approx(0.25) and result["precision"] == 0.5
    empty = score([], ORACLE)
    assert empty["coverage"] == 0.0 and empty["precision"] == 0.0 and empty["n_predicted"] == 0


def test_aggregate_means_over_instructions():
    summary = aggregate([score(ORACLE, ORACLE), score(ORACLE[:1], ORACLE)])
    assert summary["n"] == 2
    assert summary["coverage"] == pytest.approx((1.0 + 0.25) / 2)
    assert summary["precision"] == pytest.approx(1.0)
    assert summary["exact_sequence"] == pytest.approx(0.5)
    assert summary["n_predicted_mean"] == pytest.approx(2.5) and summary["n_oracle_mean"] == pytest.approx(4.0)


def test_the_oracle_covers_every_libero_10_and_libero_goal_instruction():
    oracle = load_oracle()
    expected = {f"{suite}/{i}" for suite in ("libero_10", "libero_goal") for i in range(10)}
    assert set(oracle) == expected
    for name, entry in oracle.items():
        task = get_task(name)
        assert entry.instruction == task.instruction, name  # written for the registered wording
        assert all(s.skill in SKILLS for s in entry.subgoals)
        assert 2 <= len(entry.subgoals) <= 8, name
        assert score_task(list(entry.subgoals), entry)["exact_sequence"]
        # Every object and target is a scene object (by name or alias), or a part of one whose
        # aliases name it ("bottom drawer" -> "bottom drawer of the white cabinet").
        raw = [normalise_name(n) for n in task.object_names]
        scene = {entry.aliases.get(n, n) for n in raw}
        for subgoal in entry.subgoals:
            for name in subgoal_key(subgoal, entry.aliases)[1:]:
                if name and name not in scene:
                    names = [a for a, canonical in entry.aliases.items() if canonical == name]
                    assert any(r in a for a in names for r in raw), f"{name!r} of {task.name} is not in its scene"


def test_task_aliases_override_and_a_broken_oracle_file_is_a_config_error(tmp_path):
    oracle = load_oracle()
    plates = oracle["libero_10/4"]
    assert subgoal_key(SubGoal("p", "place", "porcelain mug", "plate 1"), plates.aliases) == \
        ("place", "white mug", "left plate")
    bad = tmp_path / "oracle.yaml"
    bad.write_text("tasks:\n  libero_goal/7:\n    instruction: turn on the stove\n"
                   "    subgoals:\n      - {text: fly, skill: fly, object: stove}\n")
    with pytest.raises(ConfigError, match="libero_goal/7"):
        load_oracle(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="tasks"):
        load_oracle(bad)
