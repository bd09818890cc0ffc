from agentic_vla.envs.libero_tasks import SAMPLED_STATE_OFFSET
from flows.adapt import SAMPLED_TRAIN_SEEDS
from ops.bench.state_split import compare, held_out_placements, markdown


def test_fresh_placements_lie_past_every_training_seed():
    seeds = held_out_placements(50)
    assert len(set(seeds)) == 50
    assert min(seeds) >= SAMPLED_STATE_OFFSET + SAMPLED_TRAIN_SEEDS


def test_each_checkpoint_is_compared_with_the_first_on_the_same_set():
    counts = {"sft": {"fixed": 25, "sampled": 26}, "binary": {"fixed": 31, "sampled": 45}}
    by_split = compare(counts, 50)
    assert "minus_first" not in by_split["fixed"]["sft"]
    assert by_split["fixed"]["binary"]["minus_first"]["verdict"] == "within"
    assert by_split["sampled"]["binary"]["minus_first"]["diff"] == (45 - 26) / 50
    assert by_split["sampled"]["binary"]["minus_first"]["verdict"] == "higher"
    text = markdown({"task": "libero_goal/0", "episodes": 50, "sampled_seeds": [1, 50], "by_split": by_split})
    assert "| binary | 31/50" in text and "higher" in text
