"""``HTTPProgressCritic``: sub-goal progress from a VLAC-style critic served over HTTP.

The paper scores sub-goals with VLAC, a vision-language progress critic that compares the current
frame with the episode's first one. This backend posts what such a server needs and validates
what it answers; any server that speaks the contract below can stand behind it (a VLAC wrapper,
a VLM prompted for progress, a learned critic on a GPU machine).

Request: ``POST <url>`` with ``Content-Type: application/json`` (and ``Authorization: Bearer
<key>`` when ``api_key_env`` names a variable holding a key)::

    {
      "instruction": "lift the cube",
      "subgoals": [{"text": "reach the cube", "skill": "reach", "object": "cube", "target": ""}, ...],
      "step": 32,                        # environment steps taken in this episode
      "episode": "3f2a...",              # a fresh id per episode (begin_episode), for server-side caches
      "object_names": ["cube"],
      "proprio": [9 floats],             # eef position (3), eef quaternion xyzw (4), finger joints (2)
      "image": "<base64 PNG>" | null,    # the current agentview frame (camera mode), upright RGB
      "reference_image": "<base64 PNG>" | null   # the episode's first frame, which VLAC compares with
    }

Response: ``200`` with ``{"progress": [p_1, ..., p_K]}``, one number in [0, 1] per sub-goal in
the order sent (``check_progress`` validates it; other keys are ignored).

Failures - the server down, slower than ``timeout_s`` (after ``retries`` further attempts for a
timeout, refused connection or 408/429/5xx), another HTTP error, or an answer that is not that
JSON (not JSON, no "progress", the wrong count, values outside [0, 1] or NaN):

* ``fallback="state"`` (default): that call is scored by the embedded privileged-state critic
  instead, and ONE warning per episode is logged (``logging``, logger ``agentic_vla.critics``).
  The state critic needs the simulator, so the critic then has ``requires_env = True``;
* ``fallback="none"``: ``agentic_vla.clients.ModelServerError`` (``InvalidReplyError`` for a bad
  answer) is raised, its message naming the url; ``requires_env = False``.

The API key is read once from the environment variable ``api_key_env`` names (never configured
itself), sent only in the header, and kept out of reprs, logs and error messages.
"""

from __future__ import annotations

import base64
import logging
import os
import re
import time
import uuid
from dataclasses import dataclass, field, fields
from typing import Any, Sequence
from urllib.parse import urlparse

import numpy as np

from agentic_vla.clients import InvalidReplyError, ModelServerError, encode_png
from agentic_vla.critics.protocol import CriticContext, check_progress
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal

logger = logging.getLogger("agentic_vla.critics")

FALLBACKS = ("state", "none")
_ENV_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_RETRYABLE_STATUS = {408, 429, 500, 502, 503, 504}  # overloaded or restarting servers; others will not improve


@dataclass(frozen=True)
class HTTPCriticConfig:
    url: str = "http://127.0.0.1:8111/progress"  # the full endpoint the JSON is posted to
    timeout_s: float = 5.0  # per connect/read/write phase; a check runs every 16 steps (~0.3 s of physics)
    retries: int = 0  # extra attempts after a timeout, a refused connection or a 408/429/5xx
    retry_backoff_s: float = 0.25  # wait before retry k is retry_backoff_s * 2**k
    api_key_env: str | None = None  # NAME of the environment variable holding the key; None: send none
    fallback: str = "state"  # "state": score a failed call with the state critic (warned); "none": raise
    image_key: str = "agentview_image"  # the observation key of the frame to send (camera mode)
    state_options: dict[str, Any] = field(default_factory=dict)  # StateCriticConfig fields for the fallback

    def __post_init__(self) -> None:
        parsed = urlparse(self.url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ConfigError(f"progress critic URL {self.url!r} must look like http://HOST:PORT/PATH "
                              "(the full endpoint the request is posted to)")
        if not self.timeout_s > 0:
            raise ConfigError(f"timeout_s must be a positive number of seconds, got {self.timeout_s}")
        if not isinstance(self.retries, int) or not 0 <= self.retries <= 10:
            raise ConfigError(f"retries must be an integer between 0 and 10, got {self.retries!r}")
        if self.retry_backoff_s < 0:
            raise ConfigError(f"retry_backoff_s must be non-negative, got {self.retry_backoff_s}")
        if self.fallback not in FALLBACKS:
            raise ConfigError(f"fallback must be one of {FALLBACKS} ('state': the embedded state critic answers "
                              f"when the server fails; 'none': raise), got {self.fallback!r}")
        if self.api_key_env is not None and not _ENV_NAME.match(self.api_key_env):
            # Not echoed: a user who pasted the key itself here must not find it in a log.
            raise ConfigError("api_key_env must be the NAME of an environment variable holding the key "
                              "(e.g. VLAC_API_KEY), not the key itself")
        if not isinstance(self.state_options, dict):
            raise ConfigError(f"state_options must be a dict of StateCriticConfig fields, got {self.state_options!r}")


def png_base64(frame: np.ndarray) -> str:
    return base64.b64encode(encode_png(np.asarray(frame, dtype=np.uint8))).decode("ascii")


def build_request(context: CriticContext, subgoals: Sequence[SubGoal], episode: str,
                  reference: np.ndarray | None, image_key: str = "agentview_image") -> dict:
    """The JSON body of one progress request (see the module docstring)."""
    frame = context.obs.get(image_key)
    proprio = context.obs.get("proprio")
    return {
        "instruction": context.instruction,
        "subgoals": [s.to_dict() for s in subgoals],
        "step": int(context.step),
        "episode": episode,
        "object_names": list(context.object_names),
        "proprio": None if proprio is None else [float(v) for v in np.asarray(proprio).reshape(-1)],
        "image": None if frame is None else png_base64(frame),
        "reference_image": None if reference is None else png_base64(reference),
    }


def parse_progress(data: Any, n_subgoals: int, url: str) -> np.ndarray:
    """The server's answer as (K,) progress, or InvalidReplyError saying what is wrong with it."""
    if not isinstance(data, dict) or "progress" not in data:
        excerpt = repr(data)[:120]
        raise InvalidReplyError(f"progress critic server {url} answered {excerpt}, not {{\"progress\": [...]}}")
    try:
        return check_progress(data["progress"], n_subgoals, f"http {url}")
    except ValueError as exc:
        raise InvalidReplyError(str(exc)) from None


class HTTPProgressCritic:
    """Progress critic backend (c): a VLAC-style server over HTTP, with the state critic as fallback.

    Build with ``HTTPCriticConfig`` fields, e.g. ``CriticConfig("http", {"url": ..., "fallback": "none"})``.
    ``last_source`` says who answered the last call: ``"http"`` or ``"state (fallback)"``.
    """

    def __init__(self, **options) -> None:
        known = {f.name for f in fields(HTTPCriticConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown http-critic option(s) {unknown}; known: {sorted(known)}")
        try:
            self.config = HTTPCriticConfig(**options)
        except TypeError as exc:  # e.g. timeout_s="5 s": a comparison with a string
            raise ConfigError(f"http-critic options of the wrong type ({exc}): {sorted(options)}") from None
        config = self.config
        self.name = f"http (VLAC-style server at {config.url})"
        self.requires_env = config.fallback == "state"
        self.__api_key = ""  # name-mangled, never in repr, logs or errors
        if config.api_key_env:
            key = os.environ.get(config.api_key_env, "")
            if not key:
                raise ConfigError(f"environment variable {config.api_key_env} (api_key_env) is not set or empty: "
                                  f"export {config.api_key_env}=... or leave api_key_env unset for a local server")
            self.__api_key = key
        self.fallback = None
        if config.fallback == "state":
            from agentic_vla.critics.state_progress import StateProgressCritic
            self.fallback = StateProgressCritic(**config.state_options)
        self.last_source = "http"
        self._episode = uuid.uuid4().hex
        self._reference: np.ndarray | None = None
        self._warned = False
        self._http = None

    def __repr__(self) -> str:
        key = f"<from ${self.config.api_key_env}>" if self.__api_key else None
        return f"HTTPProgressCritic(url={self.config.url!r}, fallback={self.config.fallback!r}, api_key={key})"

    def __getstate__(self) -> dict:  # no open connection pool travels; the key is re-read from the env
        state = self.__dict__.copy()
        state["_http"] = None
        return state

    # ------------------------------------------------------------------ ProgressCritic
    def begin_episode(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> None:
        self._episode = uuid.uuid4().hex
        frame = context.obs.get(self.config.image_key)
        self._reference = None if frame is None else np.array(frame, dtype=np.uint8, copy=True)
        self._warned = False
        if self.fallback is not None:
            self.fallback.begin_episode(context, subgoals)

    def progress(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> np.ndarray:
        try:
            body = build_request(context, subgoals, self._episode, self._reference, self.config.image_key)
            data = self._post(body)
            try:
                values = parse_progress(data, len(subgoals), self.config.url)
            except InvalidReplyError as exc:  # the excerpt of a bad answer could echo the key
                raise InvalidReplyError(self._redact(str(exc))) from None
        except ModelServerError as exc:
            if self.fallback is None:
                raise
            if not self._warned:
                logger.warning("http progress critic: %s; scoring with the %s instead (warned once per episode)",
                               exc, self.fallback.name)
                self._warned = True
            self.last_source = "state (fallback)"
            return self.fallback.progress(context, subgoals)
        self.last_source = "http"
        return values

    # ------------------------------------------------------------------ transport
    def _redact(self, text: str) -> str:
        return text.replace(self.__api_key, "<redacted>") if self.__api_key else text

    def _client(self):
        import httpx
        if self._http is None:
            self._http = httpx.Client(timeout=self.config.timeout_s)
        return self._http

    def _post(self, body: dict) -> Any:
        attempts = self.config.retries + 1
        for attempt in range(attempts):
            try:
                return self._post_once(body)
            except ModelServerError as exc:
                if not exc.retryable or attempt + 1 == attempts:
                    raise
                delay = self.config.retry_backoff_s * 2 ** attempt
                logger.info("http progress critic: attempt %d/%d failed (%s); retrying in %.2f s",
                            attempt + 1, attempts, exc, delay)
                time.sleep(delay)

    def _post_once(self, body: dict) -> Any:
        import httpx
        url, timeout = self.config.url, self.config.timeout_s
        where = f"progress critic server {url}"
        headers = {"Authorization": f"Bearer {self.__api_key}"} if self.__api_key else {}
        try:
            response = self._client().post(url, json=body, headers=headers)
        except httpx.TimeoutException:
            raise ModelServerError(f"{where} did not answer within {timeout:g} s (raise timeout_s for a slow "
                                   "model)", retryable=True) from None
        except httpx.TransportError as exc:
            reason = self._redact(str(exc)) or type(exc).__name__
            raise ModelServerError(f"cannot reach {where} ({reason}): is it running, and are host and port right?",
                                   retryable=True) from None
        if response.status_code != 200:
            detail = self._redact(response.text[:200].strip())
            hint = " (check the key in $" + self.config.api_key_env + ")" if response.status_code in (401, 403) \
                and self.config.api_key_env else ""
            raise ModelServerError(f"{where} answered HTTP {response.status_code}: {detail}{hint}",
                                   retryable=response.status_code in _RETRYABLE_STATUS)
        try:
            return response.json()
        except ValueError:
            excerpt = self._redact(response.text[:120])
            raise InvalidReplyError(f"{where} answered something that is not JSON: {excerpt!r}") from None

    def close(self) -> None:
        if self._http is not None:
            self._http.close()
            self._http = None
