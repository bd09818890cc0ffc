"""The HTTP progress critic against a real local server (ThreadingHTTPServer on 127.0.0.1) that
answers correctly, slowly, with garbage, or not at all; the fallback to the state critic on a
real robosuite/lift scene; the API key; one real camera episode through the rollout engine."""

import base64
import json
import logging
import re
import socket
import struct
import threading
import time
import zlib
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import torch

from agentic_vla.clients import InvalidReplyError, ModelServerError
from agentic_vla.critics import CriticConfig, CriticContext, StateProgressCritic, make_critic
from agentic_vla.critics.http_progress import HTTPProgressCritic
from agentic_vla.decomposers import parse_instruction
from agentic_vla.envs import EnvConfig, make_env
from agentic_vla.errors import ConfigError

SUBGOALS = parse_instruction("lift the cube")  # reach, grasp, lift
TIMEOUT = 0.5
KEY = "sk-test-0123456789-very-secret"
STATE = {"use_text_encoder": False}


def answer(body: dict) -> list[float]:
    """What the 'ok' server answers: depends on the request, so the test sees it was read."""
    return [round(min(1.0, body["step"] / 100 + 0.1 * i), 4) for i in range(len(body["subgoals"]))]


GARBAGE = {
    "not_json": (200, "text/html", lambda h: f"<html>oops {h.get('Authorization', '')}</html>"),
    "wrong_length": (200, "application/json", lambda h: json.dumps({"progress": [0.5]})),
    "out_of_range": (200, "application/json", lambda h: json.dumps({"progress": [0.2, 1.5, 0.1]})),
    "nan": (200, "application/json", lambda h: '{"progress": [NaN, 0.1, 0.2]}'),
    "no_progress_key": (200, "application/json", lambda h: json.dumps({"score": [0.1, 0.2, 0.3]})),
    "strings": (200, "application/json", lambda h: json.dumps({"progress": ["high", "low", "low"]})),
    "http_500": (500, "text/plain", lambda h: f"internal error; got {h.get('Authorization', '')}"),
}


class Server:
    """A real HTTP server in a thread; ``mode`` picks how it answers; ``requests`` records them."""

    def __init__(self):
        self.mode = "ok"
        self.requests: list[tuple[dict, dict]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep the test output clean
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                headers = dict(self.headers)
                outer.requests.append((body, headers))
                mode = outer.mode
                if mode == "fail_once":  # a server restarting: one 503, then answers
                    mode, outer.mode = "http_503", "ok"
                if mode == "slow":
                    time.sleep(TIMEOUT * 3)
                if mode == "http_503":
                    status, kind, payload = 503, "text/plain", "restarting"
                elif mode in ("ok", "slow"):
                    status, kind, payload = 200, "application/json", json.dumps({"progress": answer(body)})
                else:
                    status, kind, make = GARBAGE[mode]
                    payload = make(headers)
                data = payload.encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", kind)
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (slow mode)
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/progress"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    s.close()


@pytest.fixture(autouse=True)
def _reset(server):
    server.mode, server.requests[:] = "ok", []


@pytest.fixture(scope="module")
def scene():
    """A real robosuite/lift scene, the simulator the state-critic fallback reads."""
    env = make_env("robosuite/lift", EnvConfig(max_steps=16))
    obs, _ = env.reset(init_state_index=0)
    yield env, obs
    env.close()


def closed_port_url() -> str:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    return f"http://127.0.0.1:{port}/progress"


def _frame(seed: int, size: int = 24) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)


def _camera_context(step: int, frame: np.ndarray) -> CriticContext:
    obs = {"proprio": np.arange(9, dtype=np.float32) / 10, "object_poses": np.zeros((1, 14), np.float32),
           "agentview_image": frame}
    return CriticContext("lift the cube", ("cube",), obs, step)


def decode_png(text: str) -> np.ndarray:
    """Inverse of encode_png (8-bit RGB, filter 0 on every row), to check the pixels sent."""
    data = base64.b64decode(text)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    idat_len = struct.unpack(">I", data[33:37])[0]
    assert data[37:41] == b"IDAT"
    raw = zlib.decompress(data[41:41 + idat_len])
    rows = np.frombuffer(raw, np.uint8).reshape(height, 1 + width * 3)
    assert np.all(rows[:, 0] == 0)
    return rows[:, 1:].reshape(height, width, 3)


def test_a_correct_server_gets_the_documented_request_and_its_numbers_come_back(server):
    critic = make_critic(CriticConfig("http", {"url": server.url, "fallback": "none", "timeout_s": TIMEOUT}))
    assert isinstance(critic, HTTPProgressCritic) and critic.requires_env is False and server.url in critic.name
    first, later = _frame(0), _frame(1)
    critic.begin_episode(_camera_context(0, first), SUBGOALS)
    values = [critic.progress(_camera_context(step, frame), SUBGOALS) for step, frame in ((0, first), (32, later))]
    assert len(server.requests) == 2
    for (body, headers), got in zip(server.requests, values):
        np.testing.assert_allclose(got, answer(body))
        assert "authorization" not in {k.lower() for k in headers}  # no api_key_env: no key sent
    body = server.requests[1][0]
    assert body["step"] == 32 and body["instruction"] == "lift the cube" and body["object_names"] == ["cube"]
    assert body["subgoals"] == [s.to_dict() for s in SUBGOALS]
    np.testing.assert_allclose(body["proprio"], np.arange(9) / 10, atol=1e-6)
    np.testing.assert_array_equal(decode_png(body["image"]), later)
    np.testing.assert_array_equal(decode_png(body["reference_image"]), first)  # the episode's first frame
    assert server.requests[0][0]["episode"] == body["episode"]
    critic.begin_episode(_camera_context(0, later), SUBGOALS)
    critic.progress(_camera_context(0, later), SUBGOALS)
    assert server.requests[2][0]["episode"] != body["episode"]  # a new episode id per episode
    lowdim = CriticContext("lift the cube", ("cube",), {"proprio": np.zeros(9, np.float32)}, 5)
    critic.begin_episode(lowdim, SUBGOALS)
    critic.progress(lowdim, SUBGOALS)
    assert server.requests[3][0]["image"] is None and server.requests[3][0]["reference_image"] is None


@pytest.mark.parametrize("mode", ["slow", "closed", *GARBAGE])
def test_failures_raise_a_model_server_error_naming_the_url_without_fallback(server, mode):
    url = closed_port_url() if mode == "closed" else server.url
    server.mode = "ok" if mode == "closed" else mode
    critic = HTTPProgressCritic(url=url, fallback="none", timeout_s=TIMEOUT)
    context = _camera_context(16, _frame(2))
    critic.begin_episode(context, SUBGOALS)
    expected = InvalidReplyError if mode in GARBAGE and mode != "http_500" else ModelServerError
    start = time.perf_counter()
    with pytest.raises(expected, match=re.escape(url)) as info:
        critic.progress(context, SUBGOALS)
    assert time.perf_counter() - start < TIMEOUT * 2.5  # a slow server costs about one timeout, not its delay
    message = str(info.value)
    hint = {"slow": "did not answer within", "closed": "cannot reach", "not_json": "not JSON",
            "wrong_length": "1 progress values for 3", "out_of_range": "outside", "nan": "outside",
            "no_progress_key": "not {\"progress\"", "strings": "non-numeric", "http_500": "HTTP 500"}[mode]
    assert hint in message, message


def test_retries_reach_a_server_that_recovers(server):
    critic = HTTPProgressCritic(url=server.url, fallback="none", timeout_s=TIMEOUT, retries=2, retry_backoff_s=0.05)
    server.mode = "fail_once"
    context = _camera_context(16, _frame(3))
    critic.begin_episode(context, SUBGOALS)
    np.testing.assert_allclose(critic.progress(context, SUBGOALS), answer(server.requests[-1][0]))
    assert len(server.requests) == 2
    server.mode = "http_500"  # not retried past the limit: 3 attempts, then the error
    with pytest.raises(ModelServerError, match="HTTP 500"):
        critic.progress(context, SUBGOALS)
    assert len(server.requests) == 5


@pytest.mark.parametrize("mode", ["slow", "closed", "not_json", "wrong_length", "out_of_range", "nan", "http_500"])
def test_failures_fall_back_to_the_state_critic_with_one_warning_per_episode(server, scene, mode, caplog):
    env, obs = scene
    url = closed_port_url() if mode == "closed" else server.url
    server.mode = mode if mode != "closed" else "ok"
    critic = make_critic(CriticConfig("http", {"url": url, "timeout_s": TIMEOUT, "state_options": STATE}))
    assert critic.requires_env is True  # the fallback reads the simulator
    reference = StateProgressCritic(**STATE)
    context = CriticContext.from_env(env, obs, step=0)
    with caplog.at_level(logging.INFO, logger="agentic_vla"):
        for episode in range(2):
            critic.begin_episode(context, SUBGOALS)
            reference.begin_episode(context, SUBGOALS)
            for step in (0, 16):
                ctx = CriticContext.from_env(env, obs, step=step)
                np.testing.assert_allclose(critic.progress(ctx, SUBGOALS), reference.progress(ctx, SUBGOALS))
                assert critic.last_source == "state (fallback)"
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2, [r.getMessage() for r in warnings]  # one per episode, not one per call
    assert all(url in r.getMessage() and "state" in r.getMessage() for r in warnings)
    server.mode = "ok"  # the server is back: its numbers are used again, no new warning
    critic.begin_episode(context, SUBGOALS)
    if mode != "closed":
        np.testing.assert_allclose(critic.progress(context, SUBGOALS), answer(server.requests[-1][0]))
        assert critic.last_source == "http"


def test_the_api_key_is_sent_as_bearer_and_never_logged(server, scene, monkeypatch, caplog):
    env, obs = scene
    monkeypatch.setenv("VLAC_TEST_KEY", KEY)
    context = CriticContext.from_env(env, obs, step=0)
    with caplog.at_level(logging.DEBUG):
        critic = HTTPProgressCritic(url=server.url, api_key_env="VLAC_TEST_KEY", timeout_s=TIMEOUT,
                                    state_options=STATE)
        critic.begin_episode(context, SUBGOALS)
        critic.progress(context, SUBGOALS)
        server.mode = "not_json"  # the server echoes the Authorization header into its answer
        critic.begin_episode(context, SUBGOALS)
        critic.progress(context, SUBGOALS)
        server.mode = "http_500"
        strict = HTTPProgressCritic(url=server.url, api_key_env="VLAC_TEST_KEY", fallback="none",
                                    timeout_s=TIMEOUT, retries=1, retry_backoff_s=0.01)
        strict.begin_episode(context, SUBGOALS)
        with pytest.raises(ModelServerError) as info:
            strict.progress(context, SUBGOALS)
    assert all(h["Authorization"] == f"Bearer {KEY}" for _, h in server.requests)
    assert "<redacted>" in caplog.text  # the echo was logged, redacted
    assert "Bearer" in str(info.value) and "<redacted>" in str(info.value)
    for text in (caplog.text, str(info.value), repr(critic), repr(strict), critic.name):
        assert KEY not in text


def test_bad_configs_are_clear_errors(monkeypatch):
    for options, match in [
        ({"url": "127.0.0.1:8111"}, "must look like http://HOST:PORT/PATH"),
        ({"fallback": "vlm"}, "fallback must be one of"),
        ({"timeout_s": 0}, "timeout_s"),
        ({"retries": -1}, "retries"),
        ({"api_key_env": "sk-live-1234"}, "NAME of an environment variable"),
        ({"urll": "http://x"}, "unknown http-critic option"),
        ({"timeout_s": "5 s"}, "wrong type"),
    ]:
        with pytest.raises(ConfigError, match=match):
            HTTPProgressCritic(**options)
    monkeypatch.delenv("VLAC_UNSET_KEY", raising=False)
    with pytest.raises(ConfigError, match="variable named by api_key_env is not set") as error:
        HTTPProgressCritic(api_key_env="VLAC_UNSET_KEY")
    assert "VLAC_UNSET_KEY" not in str(error.value)
    try:
        HTTPProgressCritic(api_key_env="sk-live-1234")
    except ConfigError as exc:
        assert "sk-live-1234" not in str(exc)  # a pasted key is not echoed


def test_a_real_camera_episode_through_the_rollout_engine(server):
    from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
    from agentic_vla.rollout import EpisodeRequest, RolloutEngine

    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig()).eval()
    config = CriticConfig("http", {"url": server.url, "timeout_s": 5.0, "fallback": "none"})
    env_config = EnvConfig(obs_mode="camera", image_size=32, cameras=("agentview",), max_steps=16)
    with RolloutEngine(policy, env_config, workers=0, seed=0, critic=config) as engine:
        (episode,) = engine.run([EpisodeRequest("robosuite/lift", init_state_index=0, subgoals=SUBGOALS)])
    trace = episode.progress
    assert trace.steps == [0, 16] and len(server.requests) == 2
    for (body, _), values in zip(server.requests, trace.values):
        np.testing.assert_allclose(values, answer(body))
        assert decode_png(body["image"]).shape == (32, 32, 3)
        assert len(body["proprio"]) == 9
    assert [b["step"] for b, _ in server.requests] == [0, 16]
    first, last = (decode_png(server.requests[i][0]["image"]) for i in (0, 1))
    np.testing.assert_array_equal(decode_png(server.requests[1][0]["reference_image"]), first)
    assert first.std() > 5 and last.std() > 5  # rendered frames of the real scene, not blank buffers
