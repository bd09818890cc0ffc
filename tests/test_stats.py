"""Wilson and Newcombe intervals against published values."""

import pytest

from agentic_vla.stats import difference_interval, rate_summary, verdict, wilson_interval


def test_wilson_matches_published_values():
    # Newcombe (1998), Table I: 81/263 -> 0.2553 to 0.3662; 0/10 -> 0 to 0.2775
    low, high = wilson_interval(81, 263)
    assert low == pytest.approx(0.2553, abs=1e-4) and high == pytest.approx(0.3662, abs=1e-4)
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(10, 10)[1] == pytest.approx(1.0)


def test_newcombe_difference_matches_published_values():
    # Newcombe (1998), Table II, example (a): 56/70 - 48/80 -> 0.0524 to 0.3339
    low, high = difference_interval(56, 70, 48, 80)
    assert low == pytest.approx(0.0524, abs=1e-4) and high == pytest.approx(0.3339, abs=1e-4)


def test_verdict_needs_separated_intervals():
    assert verdict(40, 50, 10, 50) == "higher"
    assert verdict(10, 50, 40, 50) == "lower"
    assert verdict(26, 50, 24, 50) == "within"


def test_bad_counts_are_refused():
    with pytest.raises(ValueError):
        wilson_interval(3, 0)
    with pytest.raises(ValueError):
        wilson_interval(5, 4)
    assert rate_summary(5, 10)["ci95"][0] < 0.5 < rate_summary(5, 10)["ci95"][1]


def test_gain_summary_carries_the_difference_its_interval_and_the_verdict():
    from agentic_vla.stats import gain_summary

    summary = gain_summary(56, 70, 48, 80)
    assert summary["gain"] == pytest.approx(0.2)
    assert summary["ci95"] == difference_interval(56, 70, 48, 80) and summary["verdict"] == "higher"
