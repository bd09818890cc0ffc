"""One HTTP POST to a model server, bounded in time and size, and the rules that keep keys out of
configs, logs and errors. Shared by the chat client and the HTTP progress critic.

httpx applies its timeouts per phase (connect, each read, each write), so a server that sends one
byte a second never trips a 2 s read timeout. ``post_json`` therefore runs the request in a worker
thread and waits for it at most ``deadline_s`` overall; at the deadline the connection is closed
and ``ModelServerError`` is raised. The body is read as a stream and refused past ``max_bytes``
(declared or received, after content decoding), so a 100 MB reply is never held.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from typing import Any
from urllib.parse import parse_qsl, urlparse, urlunparse

from agentic_vla.errors import AgenticVLAError, ConfigError

_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")
# Prefixes of common API tokens (Hugging Face, GitHub, GitLab, Slack, OpenAI/Anthropic-style, AWS, Google).
_TOKEN_PREFIXES = ("hf_", "ghp_", "gho_", "ghu_", "ghs_", "ghr_", "github_pat_", "glpat", "xoxa", "xoxb", "xoxp", "xoxr",
                   "xoxs", "sk_", "sk-", "rk_", "pk_", "akia", "asia", "aiza")
_SECRET_QUERY = re.compile(r"key|token|secret|passw|auth|sig|credential", re.IGNORECASE)


class ModelServerError(AgenticVLAError):
    """The model server could not be reached, was too slow, refused the request or answered nonsense."""

    def __init__(self, message: str, retryable: bool = False) -> None:
        super().__init__(message)
        self.retryable = retryable  # a timeout or an overloaded server may answer next time; a 401 will not


class InvalidReplyError(ModelServerError):
    """The server answered, but not with what was asked for (no JSON, wrong schema...)."""


def looks_like_secret(text: str) -> bool:
    """Whether ``text`` looks like a key rather than the name of a variable holding one."""
    lowered = text.lower()
    if lowered.startswith(_TOKEN_PREFIXES):
        return True
    if re.fullmatch(r"[0-9a-fA-F]{16,}", text):
        return True
    digits = sum(c.isdigit() for c in text)
    mixed = any(c.islower() for c in text) and any(c.isupper() for c in text)
    return len(text) >= 20 and digits >= 3 and (mixed or "_" not in text)


def check_key_env(name: str | None, option: str = "api_key_env") -> None:
    """Refuse an ``api_key_env`` that is not plainly a variable name: a key pasted there would
    otherwise be written to configs, the Prefect database and error messages. The value is never
    repeated in the message."""
    if not name:
        return
    if not isinstance(name, str) or not _ENV_NAME.match(name) or looks_like_secret(name) or any(
            value == name for value in os.environ.values() if len(value) >= 8):
        raise ConfigError(f"{option} must be the NAME of an environment variable holding the key (e.g. OPENAI_API_KEY), "
                          "not the key itself; what was given is not repeated here: if it was a key, rotate it")


def read_key(name: str | None, option: str = "api_key_env") -> str:
    """The key in the variable ``name`` (checked with ``check_key_env``), or "" without a name."""
    if not name:
        return ""
    check_key_env(name, option)
    key = os.environ.get(name, "")
    if not key:
        raise ConfigError(f"the environment variable named by {option} is not set or empty: export it, or leave "
                          f"{option} empty for a local server that needs no key")
    return key


def check_url(url: str, what: str) -> None:
    """Refuse credentials in a model-server URL (user:password@ or a key in the query): they would
    be written wherever the URL is. The URL is echoed without them."""
    parsed = urlparse(url)
    if parsed.username is not None or parsed.password is not None:
        raise ConfigError(f"{what} {redact_url(url)!r} carries credentials (user:password@): put the key in an "
                          "environment variable and name it with api_key_env")
    if any(_SECRET_QUERY.search(name) for name, _ in parse_qsl(parsed.query, keep_blank_values=True)):
        raise ConfigError(f"{what} {redact_url(url)!r} carries a key in its query string: put the key in an "
                          "environment variable and name it with api_key_env")


def redact_url(url: str) -> str:
    """``url`` without user info and with the values of its query parameters hidden."""
    try:
        parsed = urlparse(url)
        netloc = parsed.hostname or ""
        if parsed.port:
            netloc = f"{netloc}:{parsed.port}"
        if parsed.username is not None or parsed.password is not None:
            netloc = "***@" + netloc
        query = "&".join(f"{name}=***" for name, _ in parse_qsl(parsed.query, keep_blank_values=True))
        return urlunparse((parsed.scheme, netloc, parsed.path, "", query, ""))
    except ValueError:
        return "<unparsable URL>"


def loads(data: bytes | str, where: str) -> Any:
    """JSON from a server, any failure (bad UTF-8, bad JSON, nesting too deep) as InvalidReplyError."""
    try:
        return json.loads(data)
    except (ValueError, RecursionError):
        text = data.decode("utf-8", "replace") if isinstance(data, bytes) else data
        raise InvalidReplyError(f"{where} answered something that is not JSON: {text[:120]!r}") from None


def post_json(url: str, body: dict, headers: dict, deadline_s: float, max_bytes: int, where: str,
              redact=lambda text: text, budget_s: float | None = None) -> tuple[int, bytes]:
    """(status, body bytes) of one POST, within ``deadline_s`` seconds overall and ``max_bytes``
    of body. Raises ModelServerError (retryable for timeouts and unreachable servers); its message
    names ``budget_s`` (the caller's whole budget, default ``deadline_s``)."""
    import httpx

    shown = deadline_s if budget_s is None else budget_s

    started = time.monotonic()
    outcome: dict[str, Any] = {}
    client = httpx.Client(timeout=httpx.Timeout(deadline_s))

    def work() -> None:
        try:
            with client.stream("POST", url, json=body, headers=headers) as response:
                declared = response.headers.get("content-length")
                if declared is not None and declared.isdigit() and int(declared) > max_bytes:
                    raise InvalidReplyError(f"{where} announced a reply of {int(declared):,} bytes, more than the "
                                            f"{max_bytes:,} accepted")
                chunks, size = [], 0
                for chunk in response.iter_bytes():
                    size += len(chunk)
                    if size > max_bytes:
                        raise InvalidReplyError(f"{where} sent more than {max_bytes:,} bytes; the reply is refused")
                    chunks.append(chunk)
                    if time.monotonic() - started > deadline_s:
                        raise TimeoutError
                outcome["result"] = (response.status_code, b"".join(chunks))
        except BaseException as exc:  # reported by the caller's thread
            outcome["error"] = exc

    worker = threading.Thread(target=work, name="model-server-request", daemon=True)
    worker.start()
    worker.join(deadline_s)
    if worker.is_alive():
        client.close()  # the worker's next read fails; it is a daemon thread and ends on its own
        raise ModelServerError(f"{where} did not answer within {shown:g} s overall: is the model loaded? "
                               "raise the timeout for a large model on a slow machine", retryable=True)
    client.close()
    error = outcome.get("error")
    if error is None:
        return outcome["result"]
    if isinstance(error, ModelServerError):
        raise type(error)(redact(str(error)), error.retryable) from None
    if isinstance(error, (TimeoutError, httpx.TimeoutException)):
        raise ModelServerError(f"{where} did not answer within {shown:g} s overall: is the model loaded? "
                               "raise the timeout for a large model on a slow machine", retryable=True) from None
    if isinstance(error, httpx.TransportError):
        reason = redact(str(error)) or type(error).__name__
        raise ModelServerError(f"cannot reach {where} ({reason}): is the server running, and are the host and port "
                               "right?", retryable=True) from None
    if isinstance(error, Exception):
        raise ModelServerError(f"{where} failed: {type(error).__name__}: {redact(str(error))[:200]}") from None
    raise error
