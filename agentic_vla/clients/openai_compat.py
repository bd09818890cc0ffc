"""A minimal client for OpenAI-compatible ``/v1/chat/completions`` servers (vLLM, Ollama, llama.cpp).

Used by the LLM decomposer and the VLM exploration critic. It does four things and nothing else:
posts chat messages (text and base64 data-URL images), bounds the time and the number of attempts,
pulls the JSON out of a reply, and keeps the API key out of configs, logs, reprs and exceptions.

The key is never configured itself: ``api_key_env`` names the environment variable that holds it,
so a config file, a Prefect parameter or a memory-store record can be shared without leaking it.
Local servers usually need no key; leave ``api_key_env`` empty.
"""

from __future__ import annotations

import base64
import json
import logging
import os
import re
import struct
import time
import zlib
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

import httpx

from agentic_vla.errors import AgenticVLAError, ConfigError

logger = logging.getLogger("agentic_vla.clients")

_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_RETRYABLE_STATUS = {408, 429, 500, 502, 503, 504}  # overloaded or restarting servers; others will not improve


class ModelServerError(AgenticVLAError):
    """The model server could not be reached, was too slow, refused the request or answered nonsense."""

    def __init__(self, message: str, retryable: bool = False) -> None:
        super().__init__(message)
        self.retryable = retryable  # a timeout or an overloaded server may answer next time; a 401 will not


class InvalidReplyError(ModelServerError):
    """The server answered, but not with what was asked for (no JSON, wrong schema...)."""


@dataclass(frozen=True)
class ChatClientConfig:
    # The server's OpenAI base URL: vLLM http://127.0.0.1:8000/v1, Ollama http://127.0.0.1:11434/v1,
    # llama.cpp http://127.0.0.1:8080/v1. A full .../chat/completions URL is accepted as well.
    base_url: str = "http://127.0.0.1:8000/v1"
    model: str = ""  # as the server names it, e.g. "Qwen/Qwen3-8B" (vLLM) or "qwen3:8b" (Ollama)
    timeout_s: float = 30.0  # per connect/read/write phase, as httpx applies it
    max_retries: int = 1  # extra attempts after a timeout, a refused connection or a 429/5xx
    retry_backoff_s: float = 0.5  # wait before retry k is retry_backoff_s * 2**k
    api_key_env: str = ""  # NAME of the environment variable holding the key; empty: send none
    temperature: float = 0.0  # deterministic decoding: the same instruction gives the same plan
    max_tokens: int = 1024  # room for a reasoning model's <think> block before the JSON

    def __post_init__(self) -> None:
        parsed = urlparse(self.base_url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ConfigError(f"model server URL {self.base_url!r} must look like http://HOST:PORT/v1 "
                              "(vLLM :8000, Ollama :11434, llama.cpp :8080)")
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
        if self.api_key_env and not _ENV_NAME.match(self.api_key_env):
            # Deliberately not echoed: a user who pasted the key itself here must not see it in a log.
            raise ConfigError("api_key_env must be the NAME of an environment variable holding the key "
                              "(e.g. OPENAI_API_KEY), not the key itself")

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
    decoder = json.JSONDecoder()
    for match in re.finditer(r"[\[{]", text):
        try:
            return decoder.raw_decode(text, match.start())[0]
        except json.JSONDecodeError:
            continue
    excerpt = text[:120] + ("..." if len(text) > 120 else "")
    raise InvalidReplyError(f"the model's reply contains no JSON: {excerpt!r}")


# --- the client -------------------------------------------------------------------------------------

class ChatClient:
    """Posts chat messages to one model on one server. The API key is read once, at construction."""

    def __init__(self, config: ChatClientConfig) -> None:
        self.config = config
        self.__api_key = ""  # name-mangled and never part of repr/str
        if config.api_key_env:
            key = os.environ.get(config.api_key_env, "")
            if not key:
                raise ConfigError(f"environment variable {config.api_key_env} (api_key_env) is not set or empty: "
                                  f"export {config.api_key_env}=... or leave api_key_env empty for a local server")
            self.__api_key = key

    def __repr__(self) -> str:
        return (f"ChatClient(endpoint={self.config.endpoint!r}, model={self.config.model!r}, "
                f"api_key={'<from $' + self.config.api_key_env + '>' if self.__api_key else None})")

    def _redact(self, text: str) -> str:
        return text.replace(self.__api_key, "<redacted>") if self.__api_key else text

    def chat(self, messages: list[dict], **params: Any) -> str:
        """The assistant's reply text. ``params`` (e.g. temperature) override the config's for this call."""
        config = self.config
        body = {"model": config.model, "messages": messages, "temperature": config.temperature,
                "max_tokens": config.max_tokens, "stream": False, **params}
        headers = {"Authorization": f"Bearer {self.__api_key}"} if self.__api_key else {}
        attempts = config.max_retries + 1
        for attempt in range(attempts):
            try:
                return self._reply_text(self._post(body, headers))
            except ModelServerError as exc:
                if not exc.retryable or attempt + 1 == attempts:
                    raise
                delay = config.retry_backoff_s * 2 ** attempt
                logger.info("attempt %d/%d at %s failed (%s); retrying in %.1f s",
                            attempt + 1, attempts, config.endpoint, exc, delay)
                time.sleep(delay)

    def chat_json(self, messages: list[dict], **params: Any) -> Any:
        return extract_json(self.chat(messages, **params))

    def _post(self, body: dict, headers: dict) -> httpx.Response:
        config = self.config
        where = f"model server {config.endpoint}"
        try:
            with httpx.Client(timeout=config.timeout_s) as http:
                response = http.post(config.endpoint, json=body, headers=headers)
        except httpx.TimeoutException:
            raise ModelServerError(f"{where} did not answer within {config.timeout_s:g} s: is the model "
                                   "loaded? raise the timeout for a large model on a slow machine",
                                   retryable=True) from None
        except httpx.TransportError as exc:
            reason = self._redact(str(exc)) or type(exc).__name__
            raise ModelServerError(f"cannot reach {where} ({reason}): is the server running, and are the host "
                                   "and port right?", retryable=True) from None
        if response.status_code != 200:
            detail = self._redact(response.text[:200].strip())
            raise ModelServerError(f"{where} answered HTTP {response.status_code}: {detail}"
                                   f"{self._status_hint(response.status_code)}",
                                   retryable=response.status_code in _RETRYABLE_STATUS)
        return response

    def _status_hint(self, status: int) -> str:
        if status in (401, 403):
            if self.config.api_key_env:
                return f" (check the key in ${self.config.api_key_env})"
            return " (the server wants a key: set api_key_env to the NAME of the variable holding it)"
        return " (check the URL and the model name)" if status == 404 else ""

    def _reply_text(self, response: httpx.Response) -> str:
        try:
            content = response.json()["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            excerpt = self._redact(response.text[:120])
            raise InvalidReplyError(f"model server {self.config.endpoint} sent something that is not a chat "
                                    f"completion: {excerpt!r}") from None
        if not isinstance(content, str) or not content.strip():
            raise InvalidReplyError(f"model server {self.config.endpoint} sent an empty reply")
        return content

