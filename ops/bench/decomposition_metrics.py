"""How close a decomposer's sub-goals are to the hand-written oracle (ops/bench/oracle_subgoals.yaml).

A predicted sub-goal *matches* an oracle one when both have the same skill, the same object and
the same target, after name normalisation: lowercase, punctuation and articles dropped, and each
name the oracle file lists as an alias mapped to its canonical name ("akita black bowl" -> "bowl").
The text is not compared (it is free wording). Matching is one-to-one: each predicted sub-goal
matches at most one oracle sub-goal.

Per instruction:

* ``n_predicted``, ``n_oracle``: sub-goal counts;
* ``coverage``: share of oracle sub-goals matched by a predicted one (order ignored);
* ``coverage_ordered``: the same with the order kept: the longest common subsequence of the two
  key sequences, over ``n_oracle`` (a plan that grasps before it reaches loses here);
* ``precision`` / ``precision_ordered``: matched (resp. LCS) over ``n_predicted``: how much of
  what was predicted is a real step of the task;
* ``exact_sequence``: the same keys in the same order, nothing more, nothing less.
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import InvalidSubGoalError, SubGoal

ORACLE_PATH = Path(__file__).with_name("oracle_subgoals.yaml")
ARTICLES = frozenset({"the", "a", "an"})
SCORE_FIELDS = ("n_predicted", "n_oracle", "matched", "matched_ordered", "coverage", "coverage_ordered",
                "precision", "precision_ordered", "exact_sequence")

Key = tuple[str, str, str]


def normalise_name(name: str) -> str:
    """'The Akita-Black Bowl' -> 'akita black bowl'; "stove's knob" -> 'stove s knob'."""
    words = re.sub(r"[^a-z0-9]+", " ", name.lower()).split()
    return " ".join(w for w in words if w not in ARTICLES)


def alias_table(groups: Mapping[str, Iterable[str]] | None) -> dict[str, str]:
    """{canonical: [alias, ...]} -> {normalised alias: normalised canonical}; an alias listed under
    two canonical names is an error in the oracle file."""
    table: dict[str, str] = {}
    for canonical, aliases in (groups or {}).items():
        canon = normalise_name(canonical)
        for alias in [canonical, *(aliases or [])]:
            key = normalise_name(alias)
            if table.get(key, canon) != canon:
                raise ConfigError(f"oracle alias {alias!r} names both {table[key]!r} and {canon!r}: keep one")
            table[key] = canon
    return table


@dataclass(frozen=True)
class OracleTask:
    task: str
    instruction: str
    subgoals: tuple[SubGoal, ...]
    aliases: dict[str, str] = field(default_factory=dict)  # normalised alias -> normalised canonical name
    notes: str = ""


def load_oracle(path: str | Path = ORACLE_PATH) -> dict[str, OracleTask]:
    """The oracle file's tasks by name. A malformed file raises ConfigError naming the bad entry."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read the oracle sub-goals {path}: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("tasks"), dict):
        raise ConfigError(f"{path} must hold a mapping with a 'tasks' mapping (task name -> entry)")
    shared = data.get("aliases") or {}
    oracle = {}
    for name, entry in data["tasks"].items():
        try:
            subgoals = tuple(SubGoal.from_dict(s) for s in entry["subgoals"])
            instruction = entry["instruction"]
        except (KeyError, TypeError, InvalidSubGoalError) as exc:
            raise ConfigError(f"{path}: task {name!r} needs an instruction and valid subgoals ({exc})") from exc
        if not subgoals:
            raise ConfigError(f"{path}: task {name!r} has no sub-goals")
        # A task's own aliases win over the shared ones (e.g. which plate is the left one).
        aliases = {**alias_table(shared), **alias_table(entry.get("aliases"))}
        oracle[name] = OracleTask(name, instruction, subgoals, aliases, str(entry.get("notes", "")).strip())
    return oracle


def subgoal_key(subgoal: SubGoal, aliases: Mapping[str, str] | None = None) -> Key:
    aliases = aliases or {}

    def canonical(name: str) -> str:
        normal = normalise_name(name)
        return aliases.get(normal, normal)

    return subgoal.skill, canonical(subgoal.object), canonical(subgoal.target)


def _lcs(a: Sequence[Key], b: Sequence[Key]) -> int:
    row = [0] * (len(b) + 1)
    for x in a:
        previous_diagonal = 0
        for j, y in enumerate(b, start=1):
            previous_diagonal, row[j] = row[j], (previous_diagonal + 1 if x == y else max(row[j], row[j - 1]))
    return row[-1]


def score(predicted: Sequence[SubGoal], oracle: Sequence[SubGoal], aliases: Mapping[str, str] | None = None) -> dict:
    """The per-instruction metrics of the module docstring."""
    if not oracle:
        raise ValueError("an oracle decomposition has at least one sub-goal")
    pred_keys = [subgoal_key(s, aliases) for s in predicted]
    oracle_keys = [subgoal_key(s, aliases) for s in oracle]
    # Equal keys are interchangeable, so the largest one-to-one matching is the multiset intersection.
    matched = sum((Counter(pred_keys) & Counter(oracle_keys)).values())
    ordered = _lcs(pred_keys, oracle_keys)
    n_pred, n_oracle = len(pred_keys), len(oracle_keys)
    return {
        "n_predicted": n_pred,
        "n_oracle": n_oracle,
        "matched": matched,
        "matched_ordered": ordered,
        "coverage": matched / n_oracle,
        "coverage_ordered": ordered / n_oracle,
        "precision": matched / n_pred if n_pred else 0.0,
        "precision_ordered": ordered / n_pred if n_pred else 0.0,
        "exact_sequence": pred_keys == oracle_keys,
    }


def score_task(predicted: Sequence[SubGoal], oracle_task: OracleTask) -> dict:
    return score(predicted, oracle_task.subgoals, oracle_task.aliases)


def aggregate(scores: Sequence[dict]) -> dict:
    """Means over instructions of every metric (exact_sequence as a share), plus ``n`` instructions
    and the mean sub-goal counts."""
    if not scores:
        raise ValueError("aggregate needs at least one per-instruction score")
    n = len(scores)
    out = {"n": n}
    for name in SCORE_FIELDS:
        if name in ("matched", "matched_ordered"):
            continue
        out[f"{name}_mean" if name.startswith("n_") else name] = sum(float(s[name]) for s in scores) / n
    return out
