"""The contract between the reward stage and a decomposer backend."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from agentic_vla.subgoals import SubGoal


@runtime_checkable
class Decomposer(Protocol):
    name: str  # the configured backend: "rule", "llm", "none", "fixed3"
    # Which backend produced the last answer: equal to ``name``, except "rule (fallback)" when the
    # LLM backend could not answer and the rule-based parser did. Flows display it with the sub-goals.
    last_source: str

    def decompose(self, instruction: str) -> list[SubGoal]:
        """Sub-goals in execution order; raises InvalidInstructionError when nothing is actionable."""
        ...
