"""The OpenAI-compatible chat client against a local server: success, retries, timeouts, refusals, garbage."""

import json
import logging
import time

import numpy as np
import pytest
from conftest import Reply, completion

from agentic_vla.clients import (ChatClient, ChatClientConfig, InvalidReplyError, ModelServerError, encode_png,
                                 extract_json, image_part, user_message)
from agentic_vla.errors import ConfigError

SECRET = "sk-test-9f8e7d6c5b4a"  # a fake key: it must never show up in logs, errors or reprs


def client_for(url: str, **overrides) -> ChatClient:
    return ChatClient(ChatClientConfig(**{"base_url": url, "model": "fake-model", "timeout_s": 2.0,
                                          "retry_backoff_s": 0.0, **overrides}))


def test_posts_model_messages_and_key_and_returns_the_reply(server, monkeypatch):
    monkeypatch.setenv("FAKE_SERVER_KEY", SECRET)
    server.replies = [completion("hello")]
    client = client_for(server.url, api_key_env="FAKE_SERVER_KEY")
    assert client.chat([user_message("hi")], temperature=0.5) == "hello"
    (request,) = server.requests
    assert request["path"] == "/v1/chat/completions"
    assert request["headers"]["Authorization"] == f"Bearer {SECRET}"
    assert request["json"]["model"] == "fake-model" and request["json"]["temperature"] == 0.5
    assert request["json"]["messages"] == [{"role": "user", "content": "hi"}]
    assert SECRET not in repr(client) and "FAKE_SERVER_KEY" in repr(client)


def test_no_key_configured_sends_no_authorization(server):
    server.replies = [completion("ok")]
    client_for(server.url).chat([user_message("hi")])
    assert "Authorization" not in server.requests[0]["headers"]


def test_full_endpoint_url_is_accepted(server):
    server.replies = [completion("ok")]
    assert client_for(server.url + "/chat/completions").chat([user_message("hi")]) == "ok"


def test_overloaded_server_is_retried_then_answers(server):
    server.replies = [Reply(status=503, body=b"busy"), completion('["fine"]')]
    assert client_for(server.url, max_retries=2).chat_json([user_message("hi")]) == ["fine"]
    assert len(server.requests) == 2


def test_slow_server_times_out_after_bounded_retries(server):
    server.replies = [Reply(body=b"{}", delay_s=1.5)]
    start = time.perf_counter()
    with pytest.raises(ModelServerError, match=r"did not answer within 0.2 s overall"):
        client_for(server.url, timeout_s=0.2, max_retries=1).chat([user_message("hi")])
    assert time.perf_counter() - start < 0.7  # one overall deadline of 0.2 s, not the server's 1.5 s
    assert len(server.requests) == 1  # the first attempt used the whole budget: no time for a retry


def test_closed_port_is_a_clear_error(closed_port_url):
    with pytest.raises(ModelServerError, match="cannot reach model server .* is the server running"):
        client_for(closed_port_url, max_retries=1).chat([user_message("hi")])


def test_rejected_key_is_not_retried_and_never_echoed(server, monkeypatch, caplog):
    """The server even echoes the key back in its error body: the client must redact it."""
    monkeypatch.setenv("FAKE_SERVER_KEY", SECRET)
    server.replies = [Reply(status=401, body=json.dumps({"error": f"invalid key {SECRET}"}).encode())]
    caplog.set_level(logging.DEBUG)  # httpx and httpcore log requests at DEBUG
    with pytest.raises(ModelServerError, match=r"HTTP 401.*check the key in \$FAKE_SERVER_KEY") as error:
        client_for(server.url, api_key_env="FAKE_SERVER_KEY", max_retries=3).chat([user_message("hi")])
    assert len(server.requests) == 1
    assert SECRET not in str(error.value) and SECRET not in caplog.text


def test_key_never_logged_across_retries_and_timeouts(server, monkeypatch, caplog):
    monkeypatch.setenv("FAKE_SERVER_KEY", SECRET)
    server.replies = [Reply(status=500, body=b"oops"), Reply(body=b"{}", delay_s=1.0)]
    caplog.set_level(logging.DEBUG)
    with pytest.raises(ModelServerError) as error:
        client_for(server.url, api_key_env="FAKE_SERVER_KEY", timeout_s=0.2, max_retries=1).chat([user_message("x")])
    assert "retrying" in caplog.text
    assert SECRET not in caplog.text and SECRET not in str(error.value)


@pytest.mark.parametrize("body", [b"<html>502 Bad Gateway</html>", b'{"choices": []}', b'{"object": "error"}'])
def test_answer_that_is_not_a_chat_completion(server, body):
    server.replies = [Reply(body=body)]
    with pytest.raises(InvalidReplyError, match="not a chat completion"):
        client_for(server.url).chat([user_message("hi")])


def test_missing_key_variable_is_a_config_error(monkeypatch):
    monkeypatch.delenv("FAKE_SERVER_KEY", raising=False)
    with pytest.raises(ConfigError, match="variable named by api_key_env is not set") as error:
        client_for("http://127.0.0.1:1/v1", api_key_env="FAKE_SERVER_KEY")
    assert "FAKE_SERVER_KEY" not in str(error.value)  # what was typed is never repeated: it may be a key


@pytest.mark.parametrize("overrides, message", [
    ({"base_url": "127.0.0.1:8000"}, "must look like http://HOST:PORT/v1"),
    ({"model": " "}, "no model name"),
    ({"timeout_s": 0}, "timeout_s must be positive"),
    ({"max_retries": 50}, "max_retries must be between 0 and 10"),
    ({"api_key_env": SECRET}, "NAME of an environment variable"),
])
def test_config_validation(overrides, message):
    with pytest.raises(ConfigError, match=message) as error:
        ChatClientConfig(**{"model": "m", **overrides})
    assert SECRET not in str(error.value)


@pytest.mark.parametrize("reply", [
    '[{"a": 1}]',
    'Here is the plan:\n```json\n[{"a": 1}]\n```\nGood luck!',
    '```\n[{"a": 1}]\n```',
    '<think>The user wants [a plan]. {Let me think.}</think>\n[{"a": 1}]',
    'Sure! [{"a": 1}] is the answer.',
])
def test_extract_json_bare_fenced_embedded_or_after_thinking(reply):
    assert extract_json(reply) == [{"a": 1}]


def test_extract_json_without_json_says_what_came():
    with pytest.raises(InvalidReplyError, match="contains no JSON: 'I cannot help with that.'"):
        extract_json("I cannot help with that.")


def test_image_parts_are_png_data_urls():
    import imageio.v3 as iio

    frame = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert np.array_equal(iio.imread(encode_png(frame), extension=".png"), frame)
    message = user_message("what do you see?", images=[frame, b"\xff\xd8jpeg"])
    text, png, jpeg = message["content"]
    assert text == {"type": "text", "text": "what do you see?"}
    assert png["image_url"]["url"].startswith("data:image/png;base64,iVBORw0KGgo")
    assert jpeg["image_url"]["url"].startswith("data:image/jpeg;base64,/9hqcGVn")
    assert image_part(b"GIF89a", mime="image/gif")["image_url"]["url"] == "data:image/gif;base64,R0lGODlh"
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        encode_png(np.zeros((4, 4), dtype=np.float32))
