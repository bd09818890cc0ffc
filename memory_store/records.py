"""The typed values the store hands in and out."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any, Iterator

import numpy as np

from memory_store.errors import InvalidInputError


_INT32_MAX = 2**31 - 1


def _utc_now() -> datetime:
    return datetime.now(timezone.utc)


@dataclass(frozen=True)
class EntryMetadata:
    """What is known about how an entry's weights were obtained.

    ``success_rate`` is the evaluated success in [0, 1], ``iterations`` the number of training
    iterations that produced the weights, ``complexity`` the task's number of sub-goals, ``tags`` any
    JSON object (suite, task id, seed, ...). ``created_at`` must be timezone-aware; it is kept in UTC.
    """

    success_rate: float
    iterations: int
    complexity: int = 1
    created_at: datetime = field(default_factory=_utc_now)
    tags: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        rate = self.success_rate
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or not 0 <= rate <= 1:
            raise InvalidInputError(f"success_rate must be a number in [0, 1], got {rate!r}")
        object.__setattr__(self, "success_rate", float(rate))
        for name, minimum in (("iterations", 0), ("complexity", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise InvalidInputError(f"{name} must be an int >= {minimum}, got {value!r}")
            if value > _INT32_MAX:  # the column is a 32-bit integer on PostgreSQL
                raise InvalidInputError(f"{name} must be at most {_INT32_MAX}, got {value}")
        if not isinstance(self.created_at, datetime) or self.created_at.tzinfo is None:
            raise InvalidInputError(
                f"created_at must be a timezone-aware datetime (e.g. datetime.now(timezone.utc)), got {self.created_at!r}"
            )
        object.__setattr__(self, "created_at", self.created_at.astimezone(timezone.utc))
        if not isinstance(self.tags, dict):
            raise InvalidInputError(f"tags must be a dict (a JSON object), got {type(self.tags).__name__}")
        try:
            text = json.dumps(self.tags, allow_nan=False, ensure_ascii=False)
            same = json.loads(text) == self.tags
            text.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise InvalidInputError(f"tags must be valid text: {exc.reason} at position {exc.start} of their JSON") from None
        except (TypeError, ValueError, RecursionError) as exc:
            raise InvalidInputError(f"tags must be JSON data: {exc}") from None
        if not same:
            raise InvalidInputError(
                "tags must survive a JSON round trip unchanged: use str keys and lists instead of tuples"
            )
        if "\x00" in text:
            raise InvalidInputError("tags contain a NUL character, which PostgreSQL cannot store")

    @classmethod
    def problem(cls, **fields: Any) -> str | None:
        """Why these stored fields are not valid metadata (None when they are)."""
        try:
            cls(**fields)
        except (InvalidInputError, TypeError) as exc:
            return f"stored metadata is invalid: {exc}"
        return None

    @classmethod
    def from_stored(cls, **fields: Any) -> "EntryMetadata":
        """Metadata read from the database, taken as stored: checked when it was written, and a
        damaged row must still be listed (``verify`` reports it, ``problem`` says why)."""
        value = object.__new__(cls)
        for name, item in fields.items():
            object.__setattr__(value, name, item)
        return value

    @classmethod
    def coerce(cls, value: "EntryMetadata | dict[str, Any]") -> "EntryMetadata":
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            try:
                return cls(**value)
            except TypeError as exc:
                raise InvalidInputError(
                    f"metadata: {exc}; the fields are success_rate, iterations, complexity, created_at, tags"
                ) from exc
        raise InvalidInputError(f"metadata must be an EntryMetadata or a dict, got {type(value).__name__}")


@dataclass(frozen=True)
class WeightsRef:
    """Where an entry's weights live and what they are.

    ``sha256`` hashes the safetensors file, ``path`` is relative to the store's weights folder,
    ``bytes`` is that file's size. ``param_count``, ``dtype`` and ``fingerprint`` describe the full
    state dict, also when the file keeps only the parameters that differ from ``base_model``.
    """

    sha256: str
    path: str
    bytes: int
    param_count: int
    dtype: str
    fingerprint: str
    base_model: str | None
    check: str | None = None  # XXH3-128 of the file, checked on every read (None in rows before revision 0003)


@dataclass(frozen=True, eq=False)
class Entry:
    id: int
    instruction: str
    embedding: np.ndarray  # float32, exactly as inserted (the index holds its L2-normalised copy)
    encoder: str
    weights: WeightsRef
    metadata: EntryMetadata
    quarantine_reason: str | None  # None for a healthy entry

    @property
    def embedding_dim(self) -> int:
        return int(self.embedding.shape[0])


@dataclass(frozen=True, eq=False)
class Hit(Entry):
    cosine: float


@dataclass
class WarmStart:
    """The result of ``MemoryStore.warm_start``.

    ``state_dict`` is None when no entry matched (the caller cold-starts); ``bool(ws)`` says which.
    ``neighbors`` lists (entry id, softmax weight) of the entries mixed, ``skipped`` lists
    (entry id, reason) of nearer entries that could not be used.
    """

    state_dict: dict[str, Any] | None
    neighbors: list[tuple[int, float]]
    skipped: list[tuple[int, str]]

    def __bool__(self) -> bool:
        return self.state_dict is not None


@dataclass(frozen=True)
class Problem:
    """One inconsistency found by ``verify``. ``kind`` is one of ``VerifyReport.KINDS``."""

    kind: str
    detail: str
    entry_id: int | None = None
    path: str | None = None


@dataclass
class VerifyReport:
    KINDS = (
        "missing_weights",  # a row whose weights (or base model) file is gone: repair deletes the row
        "hash_mismatch",  # a file whose content is not what its row says: repair quarantines the entries
        "bad_path",  # a row whose weights path is not the one its sha256 names: repair quarantines it (no file is touched)
        "bad_file",  # a weights file that is a link, a special file or not a store file: repair quarantines the entry
        "check_value",  # a file that matches its sha256 but not its row's check value: repair recomputes the value
        "bad_embedding",  # an unusable embedding (size, NaN, inf, norm underflow): repair quarantines the entry
        "bad_row",  # invalid stored metadata (success rate, counts, tags): repair quarantines the entry
        "orphan_file",  # a weights file no row refers to: repair deletes it
        "temp_file",  # a temporary file left by a dead writer: repair deletes it
        "index",  # the FAISS index file is missing, corrupt, stale or differs from the database: repair rebuilds it
        "foreign_file",  # something in the weights folder the store did not write (a link, a stray file): left alone
    )

    problems: list[Problem]
    repaired: bool

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass
class PrunePlan:
    """What ``prune`` removed (or, with ``dry_run``, would remove). Iterating yields the removed ids.

    ``kept`` is in selection order (best first); ``reasons`` explains every id of ``removed``.
    """

    removed: list[int]
    kept: list[int]
    reasons: dict[int, str]
    dry_run: bool

    def __iter__(self) -> Iterator[int]:
        return iter(self.removed)

    def __len__(self) -> int:
        return len(self.removed)
