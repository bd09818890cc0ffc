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

Failures - the server down, slower than ``timeout_s`` (one overall deadline per check, every
attempt included: ``retries`` further attempts follow a timeout, refused connection or
408/429/5xx while time is left), another HTTP error, a reply larger than ``max_reply_bytes``, or
an answer that is not that JSON (not JSON, nested too deeply, no "progress", the wrong count,
values outside [0, 1] or NaN), or any other exception on the way:

* ``fallback="state"`` (default): that call is scored by the embedded privileged-state critic
  instead, and ONE warning per episode is logged (``logging``, logger ``agentic_vla.critics``).
  The state critic needs the simulator, so the critic then has ``requires_env = True``;
* ``fallback="none"``: ``agentic_vla.clients.ModelServerError`` (``InvalidReplyError`` for a bad
  answer) is raised, its message naming the url; ``requires_env = False``.

The API key is read once from the environment variable ``api_key_env`` names (never configured
itself), sent only in the header, and kept out of reprs, logs, error messages and pickles (a
worker process reads it from its environment again); a URL with credentials in it is refused.
"""

from __future__ import annotations

import base64
import logging
import time
import uuid
from dataclasses import dataclass, field, fields
from typing import Any, Sequence
from urllib.parse import urlparse

import numpy as np

from agentic_vla.clients import InvalidReplyError, ModelServerError, encode_png
from agentic_vla.clients.transport import check_key_env, check_url, loads, post_json, read_key, redact_url
from agentic_vla.critics.protocol import CriticContext, check_progress
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal

logger = logging.getLogger("agentic_vla.critics")

FALLBACKS = ("state", "none")
_RETRYABLE_STATUS = {408, 429, 500, 502, 503, 504}  # overloaded or restarting servers; others will not improve


@dataclass(frozen=True)
class HTTPCriticConfig:
    url: str = "http://127.0.0.1:8111/progress"  # the full endpoint the JSON is posted to
    timeout_s: float = 5.0  # overall deadline of one check, retries included; a check runs every 16 steps (~0.3 s of physics)
    retries: int = 0  # extra attempts after a timeout, a refused connection or a 408/429/5xx
    retry_backoff_s: float = 0.25  # wait before retry k is retry_backoff_s * 2**k
    api_key_env: str | None = None  # NAME of the environment variable holding the key; None: send none
    fallback: str = "state"  # "state": score a failed call with the state critic (warned); "none": raise
    image_key: str = "agentview_image"  # the observation key of the frame to send (camera mode)
    state_options: dict[str, Any] = field(default_factory=dict)  # StateCriticConfig fields for the fallback
    max_reply_bytes: int = 1_000_000  # a larger answer is refused unread (K numbers are a few bytes)

    def __post_init__(self) -> None:
        parsed = urlparse(self.url) if isinstance(self.url, str) else None
        if parsed is None or parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ConfigError(f"progress critic URL {redact_url(str(self.url))!r} must look like http://HOST:PORT/PATH "
                              "(the full endpoint the request is posted to)")
        check_url(self.url, "progress critic URL")
        if not self.timeout_s > 0:
            raise ConfigError(f"timeout_s must be a positive number of seconds, got {self.timeout_s}")
        if not isinstance(self.retries, int) or not 0 <= self.retries <= 10:
            raise ConfigError(f"retries must be an integer between 0 and 10, got {self.retries!r}")
        if self.retry_backoff_s < 0:
            raise ConfigError(f"retry_backoff_s must be non-negative, got {self.retry_backoff_s}")
        if self.fallback not in FALLBACKS:
            raise ConfigError(f"fallback must be one of {FALLBACKS} ('state': the embedded state critic answers "
                              f"when the server fails; 'none': raise), got {self.fallback!r}")
        check_key_env(self.api_key_env)  # not echoed: a key pasted there must not reach a log
        if isinstance(self.max_reply_bytes, bool) or not isinstance(self.max_reply_bytes, int) \
                or self.max_reply_bytes < 1024:
            raise ConfigError(f"max_reply_bytes must be an integer >= 1024, got {self.max_reply_bytes!r}")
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

    @staticmethod
    def check_options(options: dict) -> HTTPCriticConfig:
        """The options as a validated config (URL without credentials, api_key_env a plain name),
        without reading any key: for configs that record the options before a critic is made."""
        known = {f.name for f in fields(HTTPCriticConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown http-critic option(s) {unknown}; known: {sorted(known)}")
        try:
            return HTTPCriticConfig(**options)
        except TypeError as exc:  # e.g. timeout_s="5 s": a comparison with a string
            raise ConfigError(f"http-critic options of the wrong type ({exc}): {sorted(options)}") from None

    def __init__(self, **options) -> None:
        self.config = self.check_options(options)
        config = self.config
        self.name = f"http (VLAC-style server at {redact_url(config.url)})"
        self.requires_env = config.fallback == "state"
        self.__api_key = read_key(config.api_key_env)  # name-mangled, never in repr, logs, errors or pickles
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
        return f"HTTPProgressCritic(url={redact_url(self.config.url)!r}, fallback={self.config.fallback!r}, api_key={key})"

    def __getstate__(self) -> dict:  # no open connection pool and no key travel; the key is re-read from the env
        state = self.__dict__.copy()
        state["_http"] = None
        state.pop("_HTTPProgressCritic__api_key", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__api_key = read_key(self.config.api_key_env)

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
                values = parse_progress(data, len(subgoals), redact_url(self.config.url))
            except InvalidReplyError as exc:  # the excerpt of a bad answer could echo the key
                raise InvalidReplyError(self._redact(str(exc))) from None
        except Exception as exc:  # any failure of the backend, not only the expected ones, takes the fallback
            if not isinstance(exc, ModelServerError):
                exc = ModelServerError(f"progress critic server {redact_url(self.config.url)} failed: "
                                       f"{type(exc).__name__}: {self._redact(str(exc))[:200]}")
            if self.fallback is None:
                raise exc from None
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

    def _post(self, body: dict) -> Any:
        attempts = self.config.retries + 1
        deadline = time.monotonic() + self.config.timeout_s
        for attempt in range(attempts):
            try:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ModelServerError(f"progress critic server {redact_url(self.config.url)} did not answer "
                                           f"within {self.config.timeout_s:g} s overall")
                return self._post_once(body, remaining)
            except ModelServerError as exc:
                delay = self.config.retry_backoff_s * 2 ** attempt
                if not exc.retryable or attempt + 1 == attempts or time.monotonic() + delay >= deadline:
                    raise
                logger.info("http progress critic: attempt %d/%d failed (%s); retrying in %.2f s",
                            attempt + 1, attempts, exc, delay)
                time.sleep(delay)

    def _post_once(self, body: dict, deadline_s: float) -> Any:
        where = f"progress critic server {redact_url(self.config.url)}"
        headers = {"Authorization": f"Bearer {self.__api_key}"} if self.__api_key else {}
        status, data = post_json(self.config.url, body, headers, deadline_s, self.config.max_reply_bytes, where,
                                 self._redact, budget_s=self.config.timeout_s)
        if status != 200:
            detail = self._redact(" ".join(data[:200].decode("utf-8", "replace").split()))
            hint = " (check the key in $" + self.config.api_key_env + ")" if status in (401, 403) \
                and self.config.api_key_env else ""
            raise ModelServerError(f"{where} answered HTTP {status}: {detail}{hint}",
                                   retryable=status in _RETRYABLE_STATUS)
        try:
            return loads(data, where)
        except InvalidReplyError as exc:
            raise InvalidReplyError(self._redact(str(exc))) from None

    def close(self) -> None:
        if self._http is not None:
            self._http.close()
            self._http = None
