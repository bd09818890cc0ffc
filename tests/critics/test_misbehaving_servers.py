"""Model servers that misbehave, for real, on 127.0.0.1: one that drips a byte at a time (through
the headers or the body), one that answers deeply nested JSON, one that answers 100 MB, one that
declares a huge body. Every remote backend - the chat client, the LLM decomposer, the HTTP
progress critic - keeps one overall deadline and a size cap, and every failure takes the
documented fallback (decomposer -> rule parser, critic -> state critic). Keys stay out of names,
reprs, errors and pickles."""

from __future__ import annotations

import logging
import pickle
import socket
import threading
import time

import numpy as np
import pytest

from agentic_vla.clients import ChatClient, ChatClientConfig, ModelServerError, user_message
from agentic_vla.critics import CriticContext
from agentic_vla.critics.http_progress import HTTPProgressCritic
from agentic_vla.decomposers import LLMDecomposer, RuleBasedDecomposer, parse_instruction
from agentic_vla.errors import ConfigError

SUBGOALS = parse_instruction("lift the cube")
DEADLINE = 0.8


class RawServer:
    """A TCP server on 127.0.0.1 that reads a request and then plays ``behaviour`` on the socket."""

    def __init__(self, behaviour):
        self.behaviour = behaviour
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.port = self.sock.getsockname()[1]
        self.stop = threading.Event()
        self.requests = 0
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        self.sock.settimeout(0.1)
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn):
        try:
            data = b""
            while b"\r\n\r\n" not in data:
                data += conn.recv(65536)
            head, _, body = data.partition(b"\r\n\r\n")
            length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")), 0)
            while len(body) < length:
                body += conn.recv(65536)
            self.requests += 1
            self.behaviour(conn, self.stop)
        except OSError:
            pass
        finally:
            conn.close()

    def close(self):
        self.stop.set()
        self.sock.close()


def drip_headers(conn, stop):
    for byte in b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nX-Slow: " + b"a" * 10_000:
        if stop.is_set():
            return
        conn.sendall(bytes([byte]))
        time.sleep(0.05)


def drip_body(conn, stop):
    conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n")
    for _ in range(100_000):
        if stop.is_set():
            return
        conn.sendall(b" ")
        time.sleep(0.05)


def send(body: bytes, declared: int | None = None, undeclared: bool = False):
    def behaviour(conn, stop):
        length = b"" if undeclared else b"Content-Length: " + str(len(body) if declared is None else declared).encode() + b"\r\n"
        conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n" + length + b"\r\n")
        for start in range(0, len(body), 1 << 20):
            if stop.is_set():
                return
            conn.sendall(body[start:start + (1 << 20)])
    return behaviour


NESTED = b"[" * 100_000 + b"]" * 100_000
NESTED_CHAT = (b'{"choices": [{"message": {"content": "' + b"[" * 50_000 + b'"}}]}')
HUGE = b'{"progress": [' + b"0.5, " * 20_000_000 + b"0.5]}"  # 100 MB

BEHAVIOURS = {
    "drips its headers": drip_headers,
    "drips its body": drip_body,
    "nests JSON 100k deep": send(NESTED),
    "answers 100 MB": send(HUGE, undeclared=True),  # no length: the cap must count what arrives
    "declares 10 GB": send(b"{}", declared=10 * 2**30),
}


EXPECTED = {  # what the error says, so that each case fails for its own reason
    "drips its headers": f"within {DEADLINE:g} s overall",
    "drips its body": f"within {DEADLINE:g} s overall",
    "nests JSON 100k deep": "not JSON|not a chat completion",
    "answers 100 MB": "more than 4,000,000 bytes|more than 1,000,000 bytes",
    "declares 10 GB": "announced a reply of",
}


@pytest.fixture(params=list(BEHAVIOURS), ids=list(BEHAVIOURS))
def bad_server(request):
    server = RawServer(BEHAVIOURS[request.param])
    yield server, request.param
    server.close()


def context(step: int = 0) -> CriticContext:
    proprio = np.zeros(9, dtype=np.float32)
    return CriticContext("lift the cube", ("cube",), {"proprio": proprio}, step)


def test_chat_client_keeps_one_deadline_and_a_size_cap(bad_server):
    server, behaviour = bad_server
    client = ChatClient(ChatClientConfig(base_url=f"http://127.0.0.1:{server.port}/v1", model="m", timeout_s=DEADLINE,
                                         max_retries=2, retry_backoff_s=0.1))
    started = time.monotonic()
    with pytest.raises(ModelServerError, match=EXPECTED[behaviour]):
        client.chat_json([user_message("lift the cube")])
    assert time.monotonic() - started < DEADLINE + 1.0, behaviour


def test_llm_decomposer_falls_back_to_rules_on_every_misbehaviour(bad_server, caplog):
    server, behaviour = bad_server
    client = ChatClient(ChatClientConfig(base_url=f"http://127.0.0.1:{server.port}/v1", model="m", timeout_s=DEADLINE,
                                         max_retries=0))
    decomposer = LLMDecomposer(client, fallback=RuleBasedDecomposer())
    started = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="agentic_vla.decomposers"):
        subgoals = decomposer.decompose("lift the cube")
    assert time.monotonic() - started < DEADLINE + 1.0
    assert subgoals == parse_instruction("lift the cube") and decomposer.last_source == "rule (fallback)"
    assert "using the rule decomposer instead" in caplog.text


def test_nested_json_inside_a_chat_reply_falls_back():
    server = RawServer(send(NESTED_CHAT))
    try:
        client = ChatClient(ChatClientConfig(base_url=f"http://127.0.0.1:{server.port}/v1", model="m", timeout_s=DEADLINE))
        decomposer = LLMDecomposer(client, fallback=RuleBasedDecomposer())
        assert decomposer.decompose("lift the cube") == parse_instruction("lift the cube")
        assert decomposer.last_source == "rule (fallback)"
    finally:
        server.close()


def test_http_critic_keeps_one_deadline_and_falls_back_to_the_state_critic(bad_server):
    server, behaviour = bad_server
    critic = HTTPProgressCritic(url=f"http://127.0.0.1:{server.port}/progress", timeout_s=DEADLINE, retries=3,
                                retry_backoff_s=0.1, fallback="none")
    started = time.monotonic()
    with pytest.raises(ModelServerError, match=EXPECTED[behaviour]):
        critic.progress(context(), SUBGOALS)
    assert time.monotonic() - started < DEADLINE + 1.0, behaviour


def test_http_critic_fallback_runs_on_a_real_scene():
    from agentic_vla.envs import EnvConfig, make_env

    server = RawServer(send(NESTED))
    env = make_env("robosuite/lift", EnvConfig(max_steps=16))
    try:
        obs, _ = env.reset(init_state_index=0)
        critic = HTTPProgressCritic(url=f"http://127.0.0.1:{server.port}/progress", timeout_s=DEADLINE,
                                    state_options={"use_text_encoder": False})
        ctx = CriticContext.from_env(env, obs, 0, "lift the cube")
        critic.begin_episode(ctx, SUBGOALS)
        values = critic.progress(ctx, SUBGOALS)
        assert critic.last_source == "state (fallback)" and values.shape == (3,) and np.isfinite(values).all()
    finally:
        env.close()
        server.close()


SECRET = "s3cr3t-Key-0123456789abcdefXYZ"


@pytest.mark.parametrize("typed", ["hf_AbCdEfGhIjKlMnOpQrStUvWxYz012345", "ghp_0123456789abcdefABCDEF0123456789abcd",
                                   "0123456789abcdef0123456789abcdef", "sk-proj-0123456789", "AKIAIOSFODNN7EXAMPLE"])
def test_a_key_typed_where_a_variable_name_belongs_is_refused_without_echo(typed):
    for build in (lambda: ChatClientConfig(model="m", api_key_env=typed),
                  lambda: HTTPProgressCritic(api_key_env=typed, fallback="none")):
        with pytest.raises(ConfigError, match="NAME of an environment variable") as error:
            build()
        assert typed not in str(error.value)


def test_a_key_that_is_the_value_of_a_variable_is_refused(monkeypatch):
    monkeypatch.setenv("MY_SERVER_KEY", "PLAINUPPERCASEKEYWITHOUTDIGITS")
    with pytest.raises(ConfigError, match="NAME of an environment variable"):
        ChatClientConfig(model="m", api_key_env="PLAINUPPERCASEKEYWITHOUTDIGITS")


@pytest.mark.parametrize("url", ["http://user:hunter2-pass@127.0.0.1:8000/v1", "http://127.0.0.1:8000/v1?api_key=hunter2-pass"])
def test_credentials_in_a_url_are_refused_and_not_echoed(url):
    for build in (lambda: ChatClientConfig(base_url=url, model="m"), lambda: HTTPProgressCritic(url=url, fallback="none")):
        with pytest.raises(ConfigError, match="credentials|key in its query") as error:
            build()
        assert "hunter2" not in str(error.value)


def test_the_key_is_not_in_a_pickle_nor_in_names(monkeypatch):
    monkeypatch.setenv("VLAC_TEST_KEY", SECRET)
    critic = HTTPProgressCritic(url="http://127.0.0.1:9/progress", api_key_env="VLAC_TEST_KEY", fallback="none")
    client = ChatClient(ChatClientConfig(model="m", api_key_env="VLAC_TEST_KEY"))
    for thing in (critic, client):
        data = pickle.dumps(thing)
        assert SECRET.encode() not in data and SECRET not in repr(thing)
        assert pickle.loads(data)._HTTPProgressCritic__api_key == SECRET if thing is critic else \
            pickle.loads(data)._ChatClient__api_key == SECRET  # read from the environment again
    assert SECRET not in critic.name
