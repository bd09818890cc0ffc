"""Intervals for success rates, so that a comparison is a verdict only when the data can decide it.

* ``wilson_interval(k, n)``: the Wilson score interval of a binomial proportion (95% by default).
  Unlike the normal approximation it stays inside [0, 1] and is sensible at 0/n and n/n, which is
  where evaluation success rates of robot policies often sit.
* ``difference_interval(k1, n1, k2, n2)``: Newcombe's hybrid score interval (method 10) for
  p1 - p2 of two independent proportions, built from the two Wilson intervals.
* ``verdict(...)``: "higher" / "lower" when the difference interval excludes zero, else "within";
  ``gain_summary(...)`` gives the difference, its interval and the verdict together.
"""

from __future__ import annotations

import math

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    if n < 1:
        raise ValueError(f"a success rate needs at least one episode, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, {n}], got {successes}")
    p = successes / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def difference_interval(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> tuple[float, float]:
    """(low, high) for p1 - p2 (Newcombe 1998, method 10)."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    return (d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2),
            d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))


def verdict(k1: int, n1: int, k2: int, n2: int) -> str:
    return gain_summary(k1, n1, k2, n2)["verdict"]


def gain_summary(k1: int, n1: int, k2: int, n2: int) -> dict:
    """{"gain": p1 - p2, "ci95": (low, high), "verdict"} of rate 1 over rate 2, one interval computed."""
    low, high = difference_interval(k1, n1, k2, n2)
    return {"gain": k1 / n1 - k2 / n2, "ci95": (low, high),
            "verdict": "higher" if low > 0 else "lower" if high < 0 else "within"}


def rate_summary(successes: int, n: int) -> dict:
    """{"rate", "successes", "episodes", "ci95": [low, high]} for results files."""
    low, high = wilson_interval(successes, n)
    return {"rate": successes / n, "successes": int(successes), "episodes": int(n),
            "ci95": [round(low, 4), round(high, 4)]}
