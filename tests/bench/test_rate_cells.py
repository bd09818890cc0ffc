"""A success-rate cell of the benchmark tables carries its 95% Wilson interval of the pooled
evaluation episodes, so a reader sees from the table alone which differences the data resolves."""

from agentic_vla.stats import wilson_interval
from ops.bench.protocols.base import fmt_rate, success_counts, summarise


def test_one_seed_cell_is_rate_and_wilson_interval():
    low, high = wilson_interval(17, 50)
    assert fmt_rate(summarise([0.34]), 50) == f"34.0 [{100 * low:.1f}, {100 * high:.1f}]"


def test_several_seeds_pool_their_episodes_and_show_the_spread():
    summary = summarise([0.2, 0.4])
    assert success_counts(summary, 50) == (30, 100)
    cell = fmt_rate(summary, 50)
    low, high = wilson_interval(30, 100)
    assert cell == f"30.0 ± 10.0 [{100 * low:.1f}, {100 * high:.1f}]"


def test_per_task_rates_pool_over_tasks_and_seeds():
    per_task = {"a": summarise([1.0, 0.5]), "b": summarise([0.0, 0.5])}
    assert success_counts(summarise([0.5, 0.5]), 10, per_task) == (20, 40)


def test_a_mean_over_tasks_counts_every_task_episode():
    # A row that kept only the per-seed mean over 2 tasks: 0.25 of 2 x 50 episodes.
    assert success_counts(summarise([0.25]), 50, n_tasks=2) == (25, 100)


def test_unknown_evaluation_size_falls_back_to_mean_and_std():
    assert fmt_rate(summarise([0.34]), None) == "34.0 ± 0.0"
    assert fmt_rate(summarise([None]), 50) == "n/a"
