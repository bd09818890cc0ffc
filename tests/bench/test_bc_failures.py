from ops.bench.bc_failures import LIFTED_M, outcome_of


def test_outcome_classes_follow_the_object_height():
    assert outcome_of(True, [0.0, 0.0]) == "success"  # the environment's check wins, whatever the height
    assert outcome_of(False, [0.0, LIFTED_M / 2, 0.0]) == "never_lifted"
    assert outcome_of(False, [0.0, 0.1, 0.005]) == "dropped"
    assert outcome_of(False, [0.0, 0.1, 0.08]) == "held_at_end"
