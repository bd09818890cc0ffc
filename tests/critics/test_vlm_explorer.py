"""The VLM exploration critic against a local chat server that answers correctly, slowly, with
garbage or not at all: a valid answer is used, anything else falls back to the scene critic with a
warning, and the API key never reaches a log."""

import json
import logging

import numpy as np
import pytest
from tests.critics.scenes import PICK, context, lift  # noqa: F401 (lift: a fixture)

from agentic_vla.clients import ChatClientConfig, ModelServerError
from agentic_vla.critics.exploration import (
    SYSTEM_PROMPT,
    ExplorationConfig,
    VLMExplorationCritic,
    make_explorer,
    parse_suggestion,
)
from agentic_vla.errors import ConfigError
# The decomposer tests' scripted chat server and its fixtures, shared rather than copied.
from tests.decomposers.conftest import Reply, closed_port_url, completion, no_proxy, server  # noqa: F401

KEY_ENV, KEY = "AGENTIC_VLA_TEST_VLM_KEY", "sk-test-do-not-log-4242"
FRAME = np.full((16, 16, 3), 127, dtype=np.uint8)


@pytest.fixture(autouse=True)
def api_key(monkeypatch):
    monkeypatch.setenv(KEY_ENV, KEY)


@pytest.fixture
def scene(lift):
    obs, _ = lift.reset(seed=0)
    return lift, obs


def vlm(url: str) -> VLMExplorationCritic:
    client = ChatClientConfig(base_url=url, model="fake-vl", timeout_s=0.3, max_retries=0, api_key_env=KEY_ENV)
    return make_explorer(ExplorationConfig("vlm", client=client, options={"use_text_encoder": False}))


def _ask(critic, env, obs, frame=FRAME, index=0):
    extra = {} if frame is None else {"agentview_image": frame}
    critic.begin_episode(context(env, obs, **extra), PICK)
    return critic.suggest(context(env, obs, **extra), PICK, index)


def test_a_valid_answer_is_used_with_its_direction(server, scene, caplog):
    server.replies = [completion('{"suggestion": "Move the gripper left toward the cube."}')]
    critic = vlm(server.url)
    suggestion = _ask(critic, *scene)
    assert suggestion.text == "Move the gripper left toward the cube" and suggestion.source == "vlm"
    assert suggestion.direction[1] > 0 and critic.last_source == "vlm"  # left = +y
    request = server.requests[0]
    system, user = request["json"]["messages"]
    assert system["content"] == SYSTEM_PROMPT and "robot's left is the image's right" in SYSTEM_PROMPT
    text, image = user["content"]
    assert "Task: lift the cube" in text["text"] and "Current sub-goal: reach the cube" in text["text"]
    assert image["image_url"]["url"].startswith("data:image/png;base64,")
    assert request["headers"]["Authorization"] == f"Bearer {KEY}"
    assert KEY not in caplog.text


@pytest.mark.parametrize("reply, why", [
    (Reply(body=b"", delay_s=1.0), "did not answer"),  # slower than the 0.3 s timeout
    (completion("sure, I would move it somewhere"), "no JSON"),
    (completion('{"suggestion": 7}'), "must be a sentence"),
    (completion('{"advice": "move left"}'), "not {\"suggestion\""),
    (completion(json.dumps({"suggestion": "Move left. Then close the gripper. Then lift."})), "more than one"),
    (completion(json.dumps({"suggestion": " ".join(["left"] * 30)})), "not one short sentence"),
    (Reply(status=500, body=f"internal error, key {KEY}".encode()), "HTTP 500"),
])
def test_slow_or_nonsense_answers_fall_back_to_the_scene_critic(server, scene, caplog, reply, why):
    server.replies = [reply]
    critic = vlm(server.url)
    with caplog.at_level(logging.WARNING, logger="agentic_vla.critics"):
        suggestion = _ask(critic, *scene)
    assert suggestion.source == "scene (fallback)" and suggestion.text.startswith("move the gripper")
    assert critic.last_source.endswith("(fallback)")
    assert why in caplog.text and "using the scene" in caplog.text
    assert KEY not in caplog.text


def test_a_closed_port_falls_back(scene, caplog, closed_port_url):
    with caplog.at_level(logging.WARNING, logger="agentic_vla.critics"):
        suggestion = _ask(vlm(closed_port_url), *scene)
    assert suggestion.source == "scene (fallback)" and "cannot reach" in caplog.text and KEY not in caplog.text


def test_lowdim_mode_has_no_frame_falls_back_and_says_so_once(server, scene, caplog):
    critic = vlm(server.url)
    with caplog.at_level(logging.WARNING, logger="agentic_vla.critics"):
        first, second = _ask(critic, *scene, frame=None), _ask(critic, *scene, frame=None)
    assert first.source == second.source == "scene (fallback)" and not server.requests
    assert caplog.text.count("needs the agentview frame") == 1


def test_without_a_fallback_errors_propagate_and_null_means_nothing_to_correct(server, scene):
    server.replies = [completion('{"suggestion": null}'), completion("garbage")]
    critic = VLMExplorationCritic(vlm(server.url).client, fallback=None)
    assert _ask(critic, *scene) is None
    with pytest.raises(ModelServerError):
        _ask(critic, *scene)
    assert _ask(critic, *scene, index=len(PICK)) is None  # all sub-goals done: the VLM is not asked
    assert len(server.requests) == 2


def test_parse_and_config_validation():
    assert parse_suggestion({"suggestion": "  lower the gripper   before closing it. "}) == \
        "lower the gripper before closing it"
    with pytest.raises(ConfigError, match="needs client"):
        ExplorationConfig("vlm")

