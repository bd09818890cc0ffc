"""A minimal client for OpenAI-compatible ``/v1/chat/completions`` servers (vLLM, Ollama, llama.cpp).

Used by the LLM decomposer and the VLM exploration critic. It does four things and nothing else:
posts chat messages (text and base64 data-URL images), bounds the time (one overall deadline per
call, retries included), the reply's size and the number of attempts, pulls the JSON out of a
reply, and keeps the API key out of configs, logs, reprs and exceptions.

The key is never configured itself: ``api_key_env`` names the environment variable that holds it,
so a config file, a Prefect parameter or a memory-store record can be shared without leaking it.
Local servers usually need no key; leave ``api_key_env`` empty.
"""

from __future__ import annotations

import base64
import itertools
import json
import logging
import re
import struct
import time
import zlib
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

from agentic_vla.clients.transport import (InvalidReplyError, ModelServerError, check_key_env, check_url, loads,
                                           post_json, read_key, redact_url)
from agentic_vla.errors import ConfigError

logger = logging.getLogger("agentic_vla.clients")

_RETRYABLE_STATUS = {408, 429, 500, 502, 503, 504}  # overloaded or restarting servers; others will not improve


@dataclass(frozen=True)
class ChatClientConfig:
    # The server's OpenAI base URL: vLLM http://127.0.0.1:8000/v1, Ollama http://127.0.0.1:11434/v1,
    # llama.cpp http://127.0.0.1:8080/v1. A full .../chat/completions URL is accepted as well.
    base_url: str = "http://127.0.0.1:8000/v1"
    model: str = ""  # as the server names it, e.g. "Qwen/Qwen3-8B" (vLLM) or "qwen3:8b" (Ollama)
    timeout_s: float = 30.0  # overall deadline of one chat call, every attempt and backoff included
    max_retries: int = 1  # extra attempts after a timeout, a refused connection or a 429/5xx
    retry_backoff_s: float = 0.5  # wait before retry k is retry_backoff_s * 2**k
    api_key_env: str = ""  # NAME of the environment variable holding the key; empty: send none
    temperature: float = 0.0  # deterministic decoding: the same instruction gives the same plan
    max_tokens: int = 1024  # room for a reasoning model's <think> block before the JSON
    max_reply_bytes: int = 4_000_000  # a larger reply is refused unread (a chat completion is kilobytes)

    def __post_init__(self) -> None:
        parsed = urlparse(self.base_url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ConfigError(f"model server URL {redact_url(self.base_url)!r} must look like http://HOST:PORT/v1 "
                              "(vLLM :8000, Ollama :11434, llama.cpp :8080)")
        check_url(self.base_url, "model server URL")
        if not self.model.strip():
            raise ConfigError("no model name: pass the name the server serves (e.g. --model qwen3:8b for Ollama; "
                              "GET <url>/models lists them)")
        if not self.timeout_s > 0:
            raise ConfigError(f"timeout_s must be positive, got {self.timeout_s}")
        if not 0 <= self.max_retries <= 10:
            raise ConfigError(f"max_retries must be between 0 and 10, got {self.max_retries}")
        if self.retry_backoff_s < 0:
            raise ConfigError(f"retry_backoff_s must be non-negative, got {self.retry_backoff_s}")
        if self.max_tokens < 1:
            raise ConfigError(f"max_tokens must be at least 1, got {self.max_tokens}")
        if not isinstance(self.max_reply_bytes, int) or self.max_reply_bytes < 1024:
            raise ConfigError(f"max_reply_bytes must be an integer >= 1024, got {self.max_reply_bytes!r}")
        check_key_env(self.api_key_env)  # never echoed: a key pasted there must not reach a log

    @property
    def endpoint(self) -> str:
        url = self.base_url.rstrip("/")
        return url if url.endswith("/chat/completions") else url + "/chat/completions"


# --- message parts ----------------------------------------------------------------------------------

def text_part(text: str) -> dict:
    return {"type": "text", "text": text}


def image_part(image: Any, mime: str | None = None) -> dict:
    """An image as a base64 data URL: encoded PNG/JPEG bytes or an HxWx3 uint8 array (sent as PNG)."""
    data = image if isinstance(image, bytes) else encode_png(image)
    mime = mime or ("image/jpeg" if data.startswith(b"\xff\xd8") else "image/png")
    return {"type": "image_url", "image_url": {"url": f"data:{mime};base64,{base64.b64encode(data).decode()}"}}


def system_message(text: str) -> dict:
    return {"role": "system", "content": text}


def user_message(text: str, images: tuple | list = ()) -> dict:
    # Plain-string content when there is no image: some text-only servers reject the list form.
    content = [text_part(text), *(image_part(image) for image in images)] if images else text
    return {"role": "user", "content": content}


def encode_png(rgb: Any) -> bytes:
    """HxWx3 uint8 array -> PNG bytes, with zlib only (no imaging library needed for a camera frame)."""
    import numpy as np

    array = np.ascontiguousarray(rgb)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"an image must be an HxWx3 uint8 array, got {array.dtype} {array.shape}")
    height, width, _ = array.shape
    rows = b"".join(b"\x00" + array[y].tobytes() for y in range(height))  # filter type 0 on every row

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")


# --- JSON in replies --------------------------------------------------------------------------------

_THINK = re.compile(r"<think>.*?</think>", re.DOTALL)  # Qwen3 and other reasoning models
_FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.DOTALL)


def extract_json(reply: str) -> Any:
    """The first JSON value in a model's reply: bare, in a ```json fence, or embedded in prose."""
    text = _THINK.sub("", reply).strip()
    candidates = [text, *(m.group(1).strip() for m in _FENCE.finditer(text))]
    for candidate in candidates:
        try:
            return json.loads(candidate)
        except json.JSONDecodeError:
            pass
        except RecursionError:
            raise InvalidReplyError("the model's reply nests JSON too deeply to be a plan") from None
    decoder = json.JSONDecoder()
    for match in itertools.islice(re.finditer(r"[\[{]", text), 64):  # bounded: a reply of brackets is not quadratic
        try:
            return decoder.raw_decode(text, match.start())[0]
        except json.JSONDecodeError:
            continue
        except RecursionError:
            raise InvalidReplyError("the model's reply nests JSON too deeply to be a plan") from None
    excerpt = text[:120] + ("..." if len(text) > 120 else "")
    raise InvalidReplyError(f"the model's reply contains no JSON: {excerpt!r}")


# --- the client -------------------------------------------------------------------------------------

class ChatClient:
    """Posts chat messages to one model on one server. The API key is read once, at construction."""

    def __init__(self, config: ChatClientConfig) -> None:
        self.config = config
        self.__api_key = read_key(config.api_key_env)  # name-mangled and never part of repr/str

    def __repr__(self) -> str:
        return (f"ChatClient(endpoint={redact_url(self.config.endpoint)!r}, model={self.config.model!r}, "
                f"api_key={'<from $' + self.config.api_key_env + '>' if self.__api_key else None})")

    def __getstate__(self) -> dict:  # the key never travels in a pickle: it is read from the environment again
        state = self.__dict__.copy()
        state.pop("_ChatClient__api_key", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__api_key = read_key(self.config.api_key_env)

    def _redact(self, text: str) -> str:
        return text.replace(self.__api_key, "<redacted>") if self.__api_key else text

    def redact(self, text: str) -> str:
        """``text`` with this client's key hidden: for messages built from what the server sent."""
        return self._redact(text)

    def chat(self, messages: list[dict], **params: Any) -> str:
        """The assistant's reply text. ``params`` (e.g. temperature) override the config's for this call."""
        config = self.config
        body = {"model": config.model, "messages": messages, "temperature": config.temperature,
                "max_tokens": config.max_tokens, "stream": False, **params}
        headers = {"Authorization": f"Bearer {self.__api_key}"} if self.__api_key else {}
        attempts = config.max_retries + 1
        deadline = time.monotonic() + config.timeout_s
        for attempt in range(attempts):
            try:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ModelServerError(f"model server {redact_url(config.endpoint)} did not answer within "
                                           f"{config.timeout_s:g} s overall")
                return self._reply_text(*self._post(body, headers, remaining))
            except ModelServerError as exc:
                delay = config.retry_backoff_s * 2 ** attempt
                if not exc.retryable or attempt + 1 == attempts or time.monotonic() + delay >= deadline:
                    raise
                logger.info("attempt %d/%d at %s failed (%s); retrying in %.1f s",
                            attempt + 1, attempts, redact_url(config.endpoint), exc, delay)
                time.sleep(delay)

    def chat_json(self, messages: list[dict], **params: Any) -> Any:
        try:
            return extract_json(self.chat(messages, **params))
        except InvalidReplyError as exc:  # its excerpt of the reply could echo the key
            raise InvalidReplyError(self._redact(str(exc))) from None

    def _post(self, body: dict, headers: dict, deadline_s: float) -> tuple[int, bytes]:
        config = self.config
        where = f"model server {redact_url(config.endpoint)}"
        status, data = post_json(config.endpoint, body, headers, deadline_s, config.max_reply_bytes, where, self._redact,
                                 budget_s=config.timeout_s)
        if status != 200:
            detail = self._redact(" ".join(data[:200].decode("utf-8", "replace").split()))
            raise ModelServerError(f"{where} answered HTTP {status}: {detail}{self._status_hint(status)}",
                                   retryable=status in _RETRYABLE_STATUS)
        return status, data

    def _status_hint(self, status: int) -> str:
        if status in (401, 403):
            if self.config.api_key_env:
                return f" (check the key in ${self.config.api_key_env})"
            return " (the server wants a key: set api_key_env to the NAME of the variable holding it)"
        return " (check the URL and the model name)" if status == 404 else ""

    def _reply_text(self, status: int, data: bytes) -> str:
        where = f"model server {redact_url(self.config.endpoint)}"
        try:
            content = loads(data, where)["choices"][0]["message"]["content"]
        except (InvalidReplyError, KeyError, IndexError, TypeError):
            excerpt = self._redact(data[:120].decode("utf-8", "replace"))
            raise InvalidReplyError(f"{where} sent something that is not a chat completion: {excerpt!r}") from None
        if not isinstance(content, str) or not content.strip():
            raise InvalidReplyError(f"{where} sent an empty reply")
        return content

