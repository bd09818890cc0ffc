"""Demos start from placements no evaluation uses (``init_states="sampled"``), unless asked otherwise."""

import pytest

from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET
from agentic_vla.errors import AgenticVLAError
from tasks.collect import candidate_init_states, collect_demos, demo_path


def test_sampled_candidates_never_include_an_evaluation_state():
    for task in ("libero_object/0", "robosuite/lift"):
        states = candidate_init_states(task, 5)
        assert len(states) == 15 and min(states) == SAMPLED_STATE_OFFSET
        assert candidate_init_states(task, 5, offset=7)[0] == SAMPLED_STATE_OFFSET + 7
    assert candidate_init_states("libero_object/0", 5, init_states="fixed") == list(range(50))
    assert candidate_init_states("robosuite/lift", 5, init_states="fixed") == list(range(15))
    with pytest.raises(AgenticVLAError, match="init_states must be one of sampled, fixed"):
        candidate_init_states("robosuite/lift", 5, init_states="eval")
    assert demo_path("d", "robosuite/lift", "lowdim").name == "robosuite__lift.hdf5"
    assert demo_path("d", "robosuite/lift", "lowdim", "fixed").name == "robosuite__lift-fixed.hdf5"


@pytest.mark.slow
def test_collected_demos_record_their_starts_and_a_cache_of_other_starts_is_not_reused(tmp_path):
    from agentic_vla.data import read_demos

    sampled = collect_demos("robosuite/lift", 1, tmp_path, workers=1, progress=False)
    (demo,) = read_demos(sampled.path)
    assert sampled.init_states == "sampled" and demo.attrs["init_state_index"] >= SAMPLED_STATE_OFFSET
    fixed = collect_demos("robosuite/lift", 1, tmp_path, workers=1, progress=False, init_states="fixed")
    assert fixed.path != sampled.path and read_demos(fixed.path)[0].attrs["init_state_index"] == 0
    again = collect_demos("robosuite/lift", 1, tmp_path, workers=1, progress=False)
    assert again.wall_time_s == sampled.wall_time_s  # read back from its report, not collected again
