"""The paper's decomposition baselines, for the ARS ablations.

Both read the instruction with the rule-based parser only to name the skill and the objects that
their fixed sub-goals refer to; their structure ignores how many steps the task really has.

- "none" (no decomposition): one sub-goal whose text is the whole instruction. Its skill, object and
  target are those of the last parsed sub-goal, the step whose effect is the task's end state
  ("place" for a pick-and-place, "close" for "... and close it", "open" for "open the door").
- "fixed3" (fixed 3-step): the template approach -> manipulate -> complete, mapped onto skills as
  approach = reach the first object; manipulate = the first skill that touches it (grasp for a
  pick-and-place, open/close/turn_on/turn_off/push for an articulation); complete = the last parsed
  sub-goal's skill, object and target, with the whole instruction as text.
"""

from __future__ import annotations

from agentic_vla.decomposers.rule_based import parse_instruction
from agentic_vla.subgoals import SubGoal


class NoDecomposition:
    name = "none"
    last_source = "none"

    def decompose(self, instruction: str) -> list[SubGoal]:
        final = parse_instruction(instruction)[-1]
        return [SubGoal(instruction, final.skill, final.object, final.target)]


class FixedThreeStep:
    name = "fixed3"
    last_source = "fixed3"

    def decompose(self, instruction: str) -> list[SubGoal]:
        subgoals = parse_instruction(instruction)
        first, final = subgoals[0], subgoals[-1]
        # A plan of reaches only ("reach the cube") has nothing to manipulate: the reach stands in.
        touch = next((s for s in subgoals if s.skill != "reach"), first)
        return [SubGoal(f"approach the {first.object}", "reach", first.object),
                SubGoal(f"manipulate the {touch.object}", touch.skill, touch.object),
                SubGoal(f"complete the task: {instruction}", final.skill, final.object, final.target)]
