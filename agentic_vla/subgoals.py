"""Sub-goals: what Adaptive Reward Synthesis decomposes an instruction into.

Every decomposer backend (rule-based, LLM, the paper's baselines) returns ``list[SubGoal]``; the
progress critics score a trajectory per sub-goal and the reward stage weights them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from agentic_vla.errors import AgenticVLAError

SKILLS = ("reach", "grasp", "lift", "place", "open", "close", "turn_on", "turn_off", "push")


class InvalidSubGoalError(AgenticVLAError, ValueError):
    pass


@dataclass(frozen=True)
class SubGoal:
    """One step of a task, e.g. SubGoal("grasp the black bowl", "grasp", "black bowl", "")."""

    text: str
    skill: str
    object: str
    target: str = ""  # where the object goes or what it relates to; empty when there is none

    def __post_init__(self) -> None:
        if self.skill not in SKILLS:
            raise InvalidSubGoalError(f"sub-goal skill {self.skill!r} is not one of {', '.join(SKILLS)}")
        for name in ("text", "object"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value.strip():
                raise InvalidSubGoalError(f"sub-goal {name} must be a non-empty string, got {value!r}")
        if not isinstance(self.target, str):
            raise InvalidSubGoalError(f"sub-goal target must be a string (may be empty), got {self.target!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "SubGoal":
        if not isinstance(data, dict):
            raise InvalidSubGoalError(f"a sub-goal must be a JSON object, got {type(data).__name__}")
        unknown = set(data) - {"text", "skill", "object", "target"}
        if unknown:
            raise InvalidSubGoalError(f"unknown sub-goal field(s) {sorted(unknown)}")
        return cls(text=data.get("text", ""), skill=data.get("skill", ""), object=data.get("object", ""),
                   target=data.get("target", "") or "")
