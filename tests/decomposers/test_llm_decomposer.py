"""The LLM decomposer against a local server: a valid answer is used; anything else falls back, warned."""

import json
import logging

import pytest
from conftest import Reply, completion

from agentic_vla.clients import ModelServerError
from agentic_vla.decomposers import DecomposerConfig, make_decomposer, parse_instruction
from agentic_vla.decomposers.llm import SYSTEM_PROMPT, build_messages, parse_reply
from agentic_vla.subgoals import SKILLS

INSTRUCTION = "put the bowl on the stove"
MODEL_PLAN = [{"text": "reach the bowl", "skill": "reach", "object": "bowl", "target": ""},
              {"text": "grasp the bowl", "skill": "grasp", "object": "bowl"},
              {"text": "put the bowl on the stove", "skill": "place", "object": "bowl", "target": "stove"}]


def llm(url: str, **overrides):
    return make_decomposer(DecomposerConfig(**{"backend": "llm", "url": url, "model": "fake-model",
                                               "timeout_s": 0.3, "max_retries": 0, **overrides}))


def test_prompt_asks_for_the_schema_with_examples():
    messages = build_messages(INSTRUCTION)
    assert messages[0] == {"role": "system", "content": SYSTEM_PROMPT}
    assert "2 to 6 sub-goals" in SYSTEM_PROMPT and all(skill in SYSTEM_PROMPT for skill in SKILLS)
    assert messages[-1] == {"role": "user", "content": f"Instruction: {INSTRUCTION}"}
    example_answer = json.loads(messages[2]["content"])  # the few-shot answers are valid sub-goals
    assert parse_reply(example_answer, 8) == parse_instruction(messages[1]["content"].removeprefix("Instruction: "))


def test_valid_fenced_answer_is_used(server):
    server.replies = [completion(f"```json\n{json.dumps(MODEL_PLAN)}\n```")]
    decomposer = llm(server.url)
    subgoals = decomposer.decompose(INSTRUCTION)
    assert [s.to_dict() for s in subgoals] == [{**s, "target": s.get("target", "")} for s in MODEL_PLAN]
    assert decomposer.last_source == "llm"
    request = server.requests[0]["json"]
    assert request["model"] == "fake-model" and request["temperature"] == 0.0
    assert request["messages"][-1]["content"] == f"Instruction: {INSTRUCTION}"


def test_wrapped_list_and_loose_skill_spelling_are_accepted(server):
    server.replies = [completion(json.dumps({"subgoals": [
        {"text": "reach the stove", "skill": "reach", "object": "stove", "target": ""},
        {"text": "turn on the stove", "skill": "Turn on", "object": "stove", "target": ""}]}))]
    assert [s.skill for s in llm(server.url).decompose("turn on the stove")] == ["reach", "turn_on"]


GARBAGE = {
    "prose": completion("I am sorry, I cannot control robots."),
    "wrong schema": completion(json.dumps([{"step": 1, "action": "grab", "thing": "bowl"}])),
    "unknown skill": completion(json.dumps([{"text": "fly to the bowl", "skill": "fly", "object": "bowl"}])),
    "empty object": completion(json.dumps([{"text": "reach", "skill": "reach", "object": ""}])),
    "empty list": completion("[]"),
    "too many": completion(json.dumps(MODEL_PLAN * 10)),
    "a number": completion("42"),
    "not a completion": Reply(body=b"<html>bad gateway</html>"),
    "server error": Reply(status=500, body=b"internal error"),
    "slow": Reply(body=b"{}", delay_s=1.0),
}


@pytest.mark.parametrize("reply", GARBAGE.values(), ids=GARBAGE.keys())
def test_bad_answers_fall_back_to_rules_with_a_warning(server, reply, caplog):
    server.replies = [reply]
    decomposer = llm(server.url)
    with caplog.at_level(logging.WARNING, logger="agentic_vla.decomposers"):
        subgoals = decomposer.decompose(INSTRUCTION)
    assert subgoals == parse_instruction(INSTRUCTION)
    assert decomposer.last_source == "rule (fallback)"
    (record,) = [r for r in caplog.records if r.name == "agentic_vla.decomposers"]
    assert record.levelno == logging.WARNING and "using the rule decomposer instead" in record.getMessage()


def test_server_down_falls_back_and_a_later_success_is_reported(closed_port_url, server, caplog):
    down = llm(closed_port_url)
    with caplog.at_level(logging.WARNING, logger="agentic_vla.decomposers"):
        assert down.decompose(INSTRUCTION) == parse_instruction(INSTRUCTION)
    assert down.last_source == "rule (fallback)" and "cannot reach model server" in caplog.text
    server.replies = [completion(json.dumps(MODEL_PLAN))]
    up = llm(server.url)
    up.last_source = "rule (fallback)"  # as left by an earlier failure
    up.decompose(INSTRUCTION)
    assert up.last_source == "llm"


def test_without_fallback_the_error_reaches_the_caller(closed_port_url):
    with pytest.raises(ModelServerError, match="cannot reach"):
        llm(closed_port_url, fallback=False).decompose(INSTRUCTION)


def test_key_stays_out_of_fallback_warnings(server, monkeypatch, caplog):
    secret = "sk-decomposer-0a1b2c3d"
    monkeypatch.setenv("DECOMPOSER_KEY", secret)
    server.replies = [Reply(status=403, body=f"forbidden for {secret}".encode())]
    decomposer = llm(server.url, api_key_env="DECOMPOSER_KEY")
    with caplog.at_level(logging.DEBUG):
        decomposer.decompose(INSTRUCTION)
    assert server.requests[0]["headers"]["Authorization"] == f"Bearer {secret}"
    assert "HTTP 403" in caplog.text and secret not in caplog.text and secret not in repr(decomposer)
