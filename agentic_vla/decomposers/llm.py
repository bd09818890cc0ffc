"""Decomposer backend "llm": a language model behind an OpenAI-compatible chat endpoint (ARS backend (b)).

As in the paper, the model is asked for 2-6 sub-goals as JSON. Its answer is only used if it
validates against the ``SubGoal`` schema; a server that is down, too slow, or answers nonsense
(no JSON, wrong fields, an unknown skill, an empty or overlong list, JSON nested too deeply, a
reply too large, or any other exception on the way) makes the decomposer fall back
to the rule-based parser, with a warning on the ``agentic_vla.decomposers`` logger and
``last_source`` saying so, so that an adaptation run never stops for want of a plan.
"""

from __future__ import annotations

import json
import logging
from typing import Any

from agentic_vla.clients import ChatClient, InvalidReplyError, ModelServerError, system_message, user_message
from agentic_vla.decomposers.protocol import Decomposer
from agentic_vla.decomposers.rule_based import parse_instruction
from agentic_vla.subgoals import SKILLS, InvalidSubGoalError, SubGoal

logger = logging.getLogger("agentic_vla.decomposers")

SYSTEM_PROMPT = f"""\
You are the task planner of a robot arm with a parallel-jaw gripper at a tabletop.
Decompose the manipulation instruction you are given into 2 to 6 sub-goals that the robot completes
one after another. The progress of each sub-goal is checked on its own, so every sub-goal must be one
short, observable step with exactly one skill, chosen from: {", ".join(SKILLS)}.
Call objects by the names the instruction uses.
Answer with a JSON list only, no other text. Each item is an object with the keys
"text" (the step as a short imperative, e.g. "grasp the black bowl"), "skill" (one of the skills
above), "object" (what the skill acts on) and "target" (where the object goes or what it ends up
relative to; "" when there is none)."""

# Few-shot examples, answered by the rule-based parser so that both backends speak the same style.
EXAMPLES = ("pick up the black bowl and place it on the plate", "open the top drawer and put the bowl inside")


def build_messages(instruction: str) -> list[dict]:
    messages = [system_message(SYSTEM_PROMPT)]
    for example in EXAMPLES:
        answer = json.dumps([s.to_dict() for s in parse_instruction(example)])
        messages += [user_message(f"Instruction: {example}"), {"role": "assistant", "content": answer}]
    return messages + [user_message(f"Instruction: {instruction}")]


def parse_reply(data: Any, max_subgoals: int) -> list[SubGoal]:
    """The model's JSON as sub-goals, or InvalidReplyError saying what is wrong with it."""
    if isinstance(data, dict) and len(data) == 1 and isinstance(next(iter(data.values())), list):
        data = next(iter(data.values()))  # {"subgoals": [...]}, a common wrapping
    if not isinstance(data, list):
        raise InvalidReplyError(f"the model answered a JSON {type(data).__name__}, not a list of sub-goals")
    if not 1 <= len(data) <= max_subgoals:
        raise InvalidReplyError(f"the model answered {len(data)} sub-goals; between 1 and {max_subgoals} are usable")
    subgoals = []
    for index, item in enumerate(data):
        if isinstance(item, dict) and isinstance(item.get("skill"), str):  # "Turn on" means turn_on
            item = {**item, "skill": item["skill"].strip().lower().replace(" ", "_")}
        try:
            subgoals.append(SubGoal.from_dict(item))
        except InvalidSubGoalError as exc:
            raise InvalidReplyError(f"sub-goal {index + 1} of the model's answer is invalid: {exc}") from None
    return subgoals


class LLMDecomposer:
    name = "llm"

    def __init__(self, client: ChatClient, max_subgoals: int = 8, fallback: Decomposer | None = None) -> None:
        self.client = client
        self.max_subgoals = max_subgoals
        self.fallback = fallback  # None: raise ModelServerError instead of falling back
        self.last_source = self.name

    def __repr__(self) -> str:
        return f"LLMDecomposer({self.client!r}, max_subgoals={self.max_subgoals}, fallback={self.fallback!r})"

    def decompose(self, instruction: str) -> list[SubGoal]:
        try:
            subgoals = parse_reply(self.client.chat_json(build_messages(instruction)), self.max_subgoals)
        except Exception as exc:  # any failure of the backend, not only the expected ones, takes the fallback
            # Whatever the message quotes from the server's answer passes the client's redaction of its key.
            if not isinstance(exc, ModelServerError):
                exc = ModelServerError(f"the LLM decomposer failed: {type(exc).__name__}: {str(exc)[:200]}")
            exc = type(exc)(getattr(self.client, "redact", str)(str(exc)), exc.retryable)
            if self.fallback is None:
                raise exc from None
            logger.warning("LLM decomposer: %s; using the %s decomposer instead", exc, self.fallback.name)
            subgoals = self.fallback.decompose(instruction)
            self.last_source = f"{self.fallback.name} (fallback)"
            return subgoals
        self.last_source = self.name
        return subgoals

