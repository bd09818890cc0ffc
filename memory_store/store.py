"""``MemoryStore``: the Experience Memory, a durable bank of adapted policy weights.

Layout of a store folder (``MemoryStore("runs/memory")``)::

    memory.db                     SQLite (WAL): entries, base models, state; schema by Alembic
    weights/ab/<sha256>.safetensors   content-addressed weights files
    weights/index.faiss           FAISS index of the embeddings, stamped with a generation
    weights/index.faiss.lock      lock file of index writers

With a SQLAlchemy URL (``MemoryStore("postgresql+psycopg://...", weights_dir="/data/memory")``) the
database lives elsewhere and ``weights_dir`` holds the files; use one weights folder per database.

Order of every insert, so that a crash at any point leaves a state ``verify(repair=True)`` fixes:
the weights file is written first (durably), then the row is committed, then the index is updated.
Until the row commits the file is an orphan (removed by repair); until the index is updated it is
stale, which every reader notices (its generation lags the database's) and fixes by itself.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from contextlib import contextmanager
from typing import Any, Iterator

import numpy as np
import sqlalchemy as sa
import torch
from alembic.migration import MigrationContext

from memory_store import schema
from memory_store._crash import crash_point
from memory_store.blobs import BlobStore, WeightsReader, describe, encode, validate_state_dict
from memory_store.blobs import fingerprint as architecture_fingerprint
from memory_store.db import Database
from memory_store.errors import (
    CorruptEntryError,
    EntryNotFoundError,
    FingerprintMismatchError,
    InvalidInputError,
    MemoryStoreError,
    StoreNotFoundError,
)
from memory_store.fileio import is_abandoned_tmp
from memory_store.index import IndexFile, IndexFileError, empty_index, index_ids, index_vectors, normalize
from memory_store.prune import coverage_order
from memory_store.records import Entry, EntryMetadata, Hit, Problem, PrunePlan, VerifyReport, WarmStart, WeightsRef

DB_NAME = "memory.db"
UNSPECIFIED_ENCODER = "unspecified"
_IN_CHUNK = 500  # ids per "IN (...)" clause: below every backend's bound-parameter limit

_E = schema.entries
_B = schema.base_models
_S = schema.store_state
_ACTIVE = _E.c.quarantined_at.is_(None)


def _validate_instruction(instruction: object) -> str:
    if not isinstance(instruction, str) or not instruction.strip():
        raise InvalidInputError(f"instruction must be a non-empty string, got {instruction!r}")
    return instruction


def _validate_embedding(embedding: object) -> np.ndarray:
    """A 1-D finite non-zero float32 copy of ``embedding`` (numpy array, torch tensor or sequence)."""
    if isinstance(embedding, torch.Tensor):
        embedding = embedding.detach().cpu().numpy()
    array = np.asarray(embedding)
    if array.dtype.kind not in "fi":
        raise InvalidInputError(f"embedding must hold real numbers, got dtype {array.dtype}")
    if array.ndim != 1 or array.size == 0:
        raise InvalidInputError(f"embedding must be one non-empty vector (1-D), got shape {array.shape}")
    with np.errstate(over="ignore"):  # an overflow becomes inf, refused just below
        vector = array.astype(np.float32)
    if not np.isfinite(vector).all():
        raise InvalidInputError("embedding contains NaN or infinite values (as float32)")
    if not np.any(vector):
        raise InvalidInputError("embedding is all zeros: it has no direction to compare by cosine")
    return vector


def _mix(tensors: list[torch.Tensor], weights: np.ndarray) -> torch.Tensor:
    """sum_j weights[j] * tensors[j], accumulated in float32 (float64 for float64 tensors) and
    returned in the tensors' dtype; a non-float tensor is taken from the first (nearest) entry."""
    first = tensors[0]
    if not first.is_floating_point():
        return first.clone()
    accumulate = torch.float64 if first.dtype == torch.float64 else torch.float32
    total = torch.zeros(first.shape, dtype=accumulate)
    for tensor, weight in zip(tensors, weights):
        total.add_(tensor.to(accumulate), alpha=float(weight))
    return total.to(first.dtype)


def _chunks(values: Sequence[int]) -> Iterable[Sequence[int]]:
    for start in range(0, len(values), _IN_CHUNK):
        yield values[start : start + _IN_CHUNK]


class MemoryStore:
    """The Experience Memory. See the module docstring for the layout and the write order.

    ``location`` is a folder (created when ``create``; SQLite inside) or a SQLAlchemy URL, which then
    needs ``weights_dir``. Opening upgrades the schema to the newest revision. One object per process
    (or thread); any number of processes may share a store.
    """

    def __init__(self, location: str | os.PathLike, weights_dir: str | os.PathLike | None = None, *, create: bool = True):
        location = str(location)
        if "://" in location:
            if weights_dir is None:
                raise InvalidInputError("a store given by database URL needs weights_dir=<folder for the weights files>")
            url: str | sa.URL = location
            self.weights_dir = Path(weights_dir)
        else:
            root = Path(location)
            if not create and not (root / DB_NAME).is_file():
                raise StoreNotFoundError(f"no memory store at {root} (expected {root / DB_NAME})")
            root.mkdir(parents=True, exist_ok=True)
            url = sa.URL.create("sqlite", database=str((root / DB_NAME).resolve()))
            self.weights_dir = Path(weights_dir) if weights_dir is not None else root / "weights"
        self.weights_dir.mkdir(parents=True, exist_ok=True)
        self._db = Database(url)
        self._db.upgrade()
        self._blobs = BlobStore(self.weights_dir)
        self._index_file = IndexFile(self.weights_dir / "index.faiss")
        self._index = None  # in-memory FAISS index, valid for self._index_generation
        self._index_generation: int | None = None

    @property
    def url(self) -> str:
        """The database URL, password hidden."""
        return self._db.url.render_as_string(hide_password=True)

    def close(self) -> None:
        self._db.dispose()

    def __enter__(self) -> "MemoryStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"MemoryStore({self.url!r}, weights_dir={str(self.weights_dir)!r})"

    # ----------------------------------------------------------------------------------- writing

    def register_base(self, name: str, state_dict: Mapping[str, torch.Tensor]) -> str:
        """Register the model that compact entries are stored against; returns its fingerprint.

        Registering the same name with the same weights again is a no-op; with other weights it is an
        error, because stored entries are differences from the registered ones.
        """
        if not isinstance(name, str) or not name.strip():
            raise InvalidInputError(f"a base model needs a non-empty name, got {name!r}")
        tensors = validate_state_dict(state_dict, what=f"base model {name!r}")
        data = encode(tensors, list(tensors), base=None)
        sha = hashlib.sha256(data).hexdigest()
        relpath = self._blobs.relpath(sha)
        params, dtype = describe(tensors)
        fp = architecture_fingerprint(tensors)

        def registered(conn: sa.Connection) -> bool:
            existing = conn.execute(sa.select(_B.c.weights_sha256).where(_B.c.name == name)).scalar()
            if existing is not None and existing != sha:
                raise InvalidInputError(f"a different base model is already registered as {name!r}; pick another name")
            return existing is not None

        if self._db.read(registered):
            return fp
        self._blobs.write(sha, data)

        def txn(conn: sa.Connection) -> None:
            if registered(conn):  # by a concurrent caller since our check
                return
            self._ensure_file(sha, data)
            conn.execute(sa.insert(_B).values(
                name=name, weights_sha256=sha, weights_path=relpath, weights_bytes=len(data),
                param_count=params, dtype=dtype, fingerprint=fp, created_at=datetime.now(timezone.utc),
            ))

        self._db.write(txn)
        return fp

    def insert(
        self,
        instruction: str,
        embedding: Any,
        state_dict: Mapping[str, torch.Tensor],
        metadata: EntryMetadata | dict[str, Any],
        *,
        encoder: str | None = None,
        base: str | None = None,
    ) -> int:
        """Store one entry; returns its id. Invalid input raises ``InvalidInputError`` and writes nothing.

        ``encoder`` names the text encoder of ``embedding`` (the store's first insert fixes it, and
        the dimension). With ``base`` (a name given to ``register_base``) only the parameters that
        differ from the base model are stored; the state dict must have the base's architecture.
        """
        return self.insert_many([(instruction, embedding, state_dict, metadata)], encoder=encoder, base=base)[0]

    def insert_many(
        self,
        items: Iterable[tuple[str, Any, Mapping[str, torch.Tensor], EntryMetadata | dict[str, Any]]],
        *,
        encoder: str | None = None,
        base: str | None = None,
    ) -> list[int]:
        """Store (instruction, embedding, state_dict, metadata) tuples in one transaction: all or none.

        Identical weights are stored once (files are content-addressed), so importing many entries
        that share weights costs one file.
        """
        if encoder is not None and (not isinstance(encoder, str) or not encoder):
            raise InvalidInputError(f"encoder must be a non-empty name, got {encoder!r}")
        items = list(items)
        rows: list[dict[str, Any]] = []
        files: dict[str, bytes] = {}
        with self._base(base) as (base_row, base_reader):
            for position, item in enumerate(items):
                try:
                    if not isinstance(item, (tuple, list)) or len(item) != 4:
                        raise InvalidInputError("expected an (instruction, embedding, state_dict, metadata) tuple")
                    row, data = self._prepare(*item, base_row=base_row, base_reader=base_reader)
                except InvalidInputError as exc:
                    if len(items) == 1:
                        raise
                    raise type(exc)(f"item {position}: {exc}") from exc
                rows.append(row)
                files[row["weights_sha256"]] = data
        if not rows:
            return []
        dims = sorted({row["embedding_dim"] for row in rows})
        if len(dims) > 1:
            raise InvalidInputError(f"the embeddings have different dimensions {dims}")
        self._check_space(self._state(), dims[0], encoder)  # before any file is written
        for sha, data in files.items():
            self._blobs.write(sha, data)

        def txn(conn: sa.Connection) -> list[int]:
            store_encoder = self._claim_space(conn, dims[0], encoder)
            for row in rows:
                row["encoder"] = store_encoder
            for sha, data in files.items():
                self._ensure_file(sha, data)
            result = conn.execute(sa.insert(_E).returning(_E.c.id, sort_by_parameter_order=True), rows)
            ids = [int(i) for i in result.scalars()]
            self._db.bump_generation(conn)
            crash_point("row_inserted")
            return ids

        try:
            ids = self._db.write(txn)
        except MemoryStoreError:  # refused under the lock (a first insert with another dimension won the race)
            self._discard_unreferenced(files)
            raise
        crash_point("committed")
        self._sync_index()
        return ids

    def _prepare(self, instruction, embedding, state_dict, metadata, *, base_row, base_reader) -> tuple[dict[str, Any], bytes]:
        """Validate one item and build its row and file bytes (nothing is written here)."""
        instruction = _validate_instruction(instruction)
        vector = _validate_embedding(embedding)
        meta = EntryMetadata.coerce(metadata)
        tensors = validate_state_dict(state_dict)
        fp = architecture_fingerprint(tensors)
        params, dtype = describe(tensors)
        stored = tensors
        if base_row is not None:
            if fp != base_row.fingerprint:
                raise FingerprintMismatchError(
                    f"the state dict's architecture (fingerprint {fp[:12]}) differs from base model "
                    f"{base_row.name!r} ({base_row.fingerprint[:12]}): store it without base= or register its own base"
                )
            stored = {name: t for name, t in tensors.items() if not torch.equal(t, base_reader.get(name))}
        data = encode(stored, list(tensors), base=base_row.name if base_row is not None else None)
        sha = hashlib.sha256(data).hexdigest()
        row = dict(
            instruction=instruction, embedding=vector.tobytes(), embedding_dim=int(vector.shape[0]),
            weights_sha256=sha, weights_path=self._blobs.relpath(sha), weights_bytes=len(data),
            param_count=params, dtype=dtype, fingerprint=fp,
            base_model=base_row.name if base_row is not None else None,
            success_rate=meta.success_rate, iterations=meta.iterations, complexity=meta.complexity,
            created_at=meta.created_at, tags=meta.tags,
        )
        return row, data

    @contextmanager
    def _base(self, name: str | None) -> Iterator[tuple[sa.Row | None, WeightsReader | None]]:
        """(row, reader) of the registered base model ``name``, or (None, None) without one."""
        if name is None:
            yield None, None
            return
        row = self._db.read(lambda conn: conn.execute(sa.select(_B).where(_B.c.name == name)).first())
        if row is None:
            raise InvalidInputError(f"no base model named {name!r}: register it first with register_base({name!r}, state_dict)")
        self._check_file(row.weights_path, row.weights_sha256, what=f"base model {name!r}")
        with WeightsReader(self._blobs.path(row.weights_path), None) as reader:
            yield row, reader

    def _claim_space(self, conn: sa.Connection, dim: int, encoder: str | None) -> str:
        """Check (or, on the first insert, fix) the store's embedding dimension and encoder; returns the encoder."""
        state = conn.execute(sa.select(_S.c.embedding_dim, _S.c.encoder).where(_S.c.id == 1)).one()
        if state.embedding_dim is None:
            chosen = encoder or UNSPECIFIED_ENCODER
            conn.execute(sa.update(_S).where(_S.c.id == 1).values(embedding_dim=dim, encoder=chosen))
            return chosen
        self._check_space(state, dim, encoder)
        return state.encoder

    @staticmethod
    def _check_space(state: sa.Row, dim: int, encoder: str | None) -> None:
        if state.embedding_dim is None:
            return
        if dim != state.embedding_dim:
            raise InvalidInputError(
                f"the embedding has {dim} dimensions but this store holds {state.embedding_dim}-dimensional "
                f"embeddings from encoder {state.encoder!r}; embed with that encoder"
            )
        if encoder is not None and encoder != state.encoder:
            raise InvalidInputError(f"this store holds embeddings from encoder {state.encoder!r}, not {encoder!r}")

    def _discard_unreferenced(self, shas: Iterable[str]) -> None:
        def txn(conn: sa.Connection) -> None:
            for sha in shas:
                if not self._is_referenced(conn, sha):
                    self._blobs.unlink(self._blobs.relpath(sha))

        self._db.write(txn)

    def _ensure_file(self, sha: str, data: bytes) -> None:
        """Inside a write transaction: rewrite a file that a concurrent delete or repair removed
        between our write and our lock (both remove files only while holding the lock)."""
        if not self._blobs.exists(self._blobs.relpath(sha)):
            self._blobs.write(sha, data)

    def delete(self, entry_id: int) -> None:
        """Remove an entry, and its weights file unless another entry or base model shares it."""

        def txn(conn: sa.Connection) -> None:
            row = conn.execute(sa.select(_E.c.weights_path, _E.c.weights_sha256).where(_E.c.id == entry_id)).first()
            if row is None:
                raise EntryNotFoundError(f"no entry with id {entry_id}")
            self._delete_rows(conn, [entry_id])

        self._db.write(txn)
        self._sync_index()

    def _delete_rows(self, conn: sa.Connection, ids: Sequence[int]) -> None:
        """Delete rows, then the files nobody references any more. The files go while the write
        lock is held, so a concurrent insert of the same content cannot lose its file (it re-checks
        under the lock), and before the commit: a crash in between leaves a row without a file,
        which repair deletes, as the caller intended."""
        paths: set[tuple[str, str]] = set()
        for chunk in _chunks(list(ids)):
            paths.update(conn.execute(sa.select(_E.c.weights_path, _E.c.weights_sha256).where(_E.c.id.in_(chunk))).all())
            conn.execute(sa.delete(_E).where(_E.c.id.in_(chunk)))
        for relpath, sha in sorted(paths):
            if not self._is_referenced(conn, sha):
                self._blobs.unlink(relpath)
        crash_point("delete_unlinked")
        self._db.bump_generation(conn)

    @staticmethod
    def _is_referenced(conn: sa.Connection, sha: str) -> bool:
        in_entries = conn.execute(sa.select(_E.c.id).where(_E.c.weights_sha256 == sha).limit(1)).first()
        in_bases = conn.execute(sa.select(_B.c.name).where(_B.c.weights_sha256 == sha).limit(1)).first()
        return in_entries is not None or in_bases is not None

    def _quarantine(self, ids: Sequence[int], reason: str) -> None:
        def txn(conn: sa.Connection) -> None:
            self._quarantine_rows(conn, ids, reason)

        self._db.write(txn)
        self._sync_index()

    def _quarantine_rows(self, conn: sa.Connection, ids: Sequence[int], reason: str) -> None:
        for chunk in _chunks(list(ids)):
            conn.execute(
                sa.update(_E).where(_E.c.id.in_(chunk), _ACTIVE)
                .values(quarantined_at=datetime.now(timezone.utc), quarantine_reason=reason)
            )
        self._db.bump_generation(conn)

    # ----------------------------------------------------------------------------------- reading

    @property
    def embedding_dim(self) -> int | None:
        """The dimension of the store's embeddings (None until the first insert)."""
        return self._state().embedding_dim

    @property
    def encoder(self) -> str | None:
        """The name of the text encoder the store's embeddings come from (None until the first insert)."""
        return self._state().encoder

    def _state(self) -> sa.Row:
        return self._db.read(lambda conn: conn.execute(sa.select(_S).where(_S.c.id == 1)).one())

    def __len__(self) -> int:
        """The number of healthy (not quarantined) entries."""
        return self._db.read(lambda conn: conn.execute(sa.select(sa.func.count()).select_from(_E).where(_ACTIVE)).scalar_one())

    def get(self, entry_id: int) -> Entry:
        """The entry with this id (quarantined ones too: see ``quarantine_reason``)."""
        row = self._db.read(lambda conn: conn.execute(sa.select(_E).where(_E.c.id == entry_id)).first())
        if row is None:
            raise EntryNotFoundError(f"no entry with id {entry_id}")
        return self._entry(row)

    def query(
        self,
        *,
        min_success: float | None = None,
        text: str | None = None,
        fingerprint: str | None = None,
        limit: int | None = None,
        include_quarantined: bool = False,
    ) -> list[Entry]:
        """Entries by id, filtered by minimum success rate, a case-insensitive substring of the
        instruction, and an architecture fingerprint."""
        stmt = sa.select(_E).order_by(_E.c.id)
        if not include_quarantined:
            stmt = stmt.where(_ACTIVE)
        if min_success is not None:
            stmt = stmt.where(_E.c.success_rate >= min_success)
        if text:
            stmt = stmt.where(_E.c.instruction.icontains(text, autoescape=True))
        if fingerprint is not None:
            stmt = stmt.where(_E.c.fingerprint == fingerprint)
        if limit is not None:
            stmt = stmt.limit(limit)
        return [self._entry(row) for row in self._db.read(lambda conn: conn.execute(stmt).all())]

    def load_state_dict(self, entry_id: int) -> dict[str, torch.Tensor]:
        """The entry's full state dict, in the order it was inserted, after checking the file's hash.

        A missing or corrupt file quarantines the entry and raises ``CorruptEntryError``.
        """
        entry = self.get(entry_id)
        if entry.quarantine_reason is not None:
            raise CorruptEntryError(f"entry {entry_id} is quarantined: {entry.quarantine_reason}")
        with self._reader(entry) as reader:
            return reader.state_dict()

    def retrieve(self, embedding: Any, k: int = 3, *, encoder: str | None = None) -> list[Hit]:
        """The ``k`` healthy entries nearest to ``embedding`` by cosine similarity, nearest first."""
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise InvalidInputError(f"k must be a positive int, got {k!r}")
        return self._nearest(embedding, k, encoder)[0]

    def _nearest(self, embedding: Any, k: int, encoder: str | None) -> tuple[list[Hit], int]:
        """(the k nearest hits, the number of indexed entries)."""
        query = _validate_embedding(embedding)
        dim, store_encoder = self._sync_index()
        if dim is None:
            return [], 0
        if query.shape[0] != dim:
            raise InvalidInputError(f"the query has {query.shape[0]} dimensions but this store holds {dim}-dimensional embeddings")
        if encoder is not None and encoder != store_encoder:
            raise InvalidInputError(f"the query comes from encoder {encoder!r} but this store holds {store_encoder!r} embeddings")
        total = self._index.ntotal
        if total == 0:
            return [], 0
        cosines, ids = self._index.search(normalize(query[None]), min(k, total))
        found = [(int(i), float(c)) for i, c in zip(ids[0], cosines[0]) if i >= 0]
        rows = self._db.read(lambda conn: {r.id: r for r in conn.execute(sa.select(_E).where(_E.c.id.in_([i for i, _ in found]), _ACTIVE))})
        # A row deleted since the index was synced is simply left out.
        hits = [Hit(**self._fields(rows[i]), cosine=c) for i, c in found if i in rows]
        return hits, total

    def warm_start(
        self,
        embedding: Any,
        k: int = 3,
        tau: float = 0.1,
        *,
        fingerprint: str | Mapping[str, torch.Tensor],
        encoder: str | None = None,
    ) -> WarmStart:
        r"""Soft retrieval of initial weights for a new task (the paper's Experience Memory):

            theta_init = sum_{j in N_k(e)} softmax_j(cos(e, e_j) / tau) * theta_j

        where N_k(e) are the k entries nearest to the task embedding e among those whose architecture
        fingerprint equals ``fingerprint`` (a fingerprint string, or the requesting policy's state
        dict). Nearer entries with another architecture, or whose weights fail their hash check (they
        are quarantined), are skipped and listed in ``skipped`` with the reason. If none matches,
        ``state_dict`` is None and the caller cold-starts.

        Floating-point parameters are mixed in float32 (float64 ones in float64) one tensor at a time
        over memory-mapped files, so k large models never sit in memory at once; integer buffers
        (step counters and the like) cannot be averaged and are taken from the nearest entry.
        """
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise InvalidInputError(f"k must be a positive int, got {k!r}")
        if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not math.isfinite(tau) or tau <= 0:
            raise InvalidInputError(f"tau must be a positive temperature, got {tau!r}")
        if isinstance(fingerprint, str):
            wanted = fingerprint
        elif isinstance(fingerprint, Mapping) and all(isinstance(t, torch.Tensor) for t in fingerprint.values()):
            wanted = architecture_fingerprint(fingerprint)
        else:
            raise InvalidInputError("fingerprint must be a fingerprint string or the requesting policy's state dict")
        chosen: list[tuple[Hit, WeightsReader]] = []
        skipped: list[tuple[int, str]] = []
        try:
            considered: set[int] = set()
            search_k = k
            while len(chosen) < k:
                hits, total = self._nearest(embedding, search_k, encoder)
                for hit in hits:
                    if len(chosen) == k:
                        break
                    if hit.id in considered:  # found by a previous, narrower search
                        continue
                    considered.add(hit.id)
                    if hit.weights.fingerprint != wanted:
                        skipped.append((hit.id, f"architecture fingerprint {hit.weights.fingerprint[:12]} differs from the requested {wanted[:12]}"))
                        continue
                    try:
                        chosen.append((hit, self._reader(hit).__enter__()))
                    except CorruptEntryError as exc:
                        skipped.append((hit.id, str(exc)))
                if search_k >= total:
                    break
                search_k = min(total, search_k * 4)
            if not chosen:
                return WarmStart(state_dict=None, neighbors=[], skipped=skipped)
            logits = np.array([hit.cosine for hit, _ in chosen], dtype=np.float64) / tau
            weights = np.exp(logits - logits.max())
            weights /= weights.sum()
            state_dict = {name: _mix([reader.get(name) for _, reader in chosen], weights) for name in chosen[0][1].names}
            return WarmStart(state_dict=state_dict, neighbors=[(hit.id, float(w)) for (hit, _), w in zip(chosen, weights)], skipped=skipped)
        finally:
            for _, reader in chosen:
                reader.__exit__(None, None, None)

    def _reader(self, entry: Entry) -> WeightsReader:
        """A reader of the entry's weights after checking its file (and its base's) against the hash."""
        w = entry.weights
        base_path = None
        try:
            self._check_file(w.path, w.sha256, what=f"entry {entry.id}")
            if w.base_model is not None:
                base = self._db.read(lambda conn: conn.execute(sa.select(_B).where(_B.c.name == w.base_model)).one())
                self._check_file(base.weights_path, base.weights_sha256, what=f"base model {w.base_model!r} of entry {entry.id}")
                base_path = self._blobs.path(base.weights_path)
        except CorruptEntryError as exc:
            self._quarantine([entry.id], str(exc))
            raise CorruptEntryError(f"{exc}; entry {entry.id} is quarantined (see `agentic-vla memory verify`)") from None
        return WeightsReader(self._blobs.path(w.path), base_path)

    def _check_file(self, relpath: str, sha: str, what: str) -> None:
        if not self._blobs.exists(relpath):
            raise CorruptEntryError(f"{what}: weights file {relpath} is missing")
        if not self._blobs.hash_matches(relpath, sha):
            raise CorruptEntryError(f"{what}: weights file {relpath} does not match its sha256 (corrupted on disk)")

    @classmethod
    def _entry(cls, row: sa.Row) -> Entry:
        return Entry(**cls._fields(row))

    @staticmethod
    def _fields(row: sa.Row) -> dict[str, Any]:
        return dict(
            id=row.id,
            instruction=row.instruction,
            embedding=np.frombuffer(row.embedding, dtype=np.float32).copy(),
            encoder=row.encoder,
            weights=WeightsRef(
                sha256=row.weights_sha256, path=row.weights_path, bytes=row.weights_bytes,
                param_count=row.param_count, dtype=row.dtype, fingerprint=row.fingerprint, base_model=row.base_model,
            ),
            metadata=EntryMetadata(
                success_rate=row.success_rate, iterations=row.iterations, complexity=row.complexity,
                created_at=row.created_at, tags=row.tags,
            ),
            quarantine_reason=row.quarantine_reason,
        )

    # ----------------------------------------------------------------------------------- index

    def _sync_index(self) -> tuple[int | None, str | None]:
        """Make the in-memory index match the database; returns the store's (dim, encoder).

        Cheap when nothing changed (one query). Otherwise, under the index lock: adopt the index file
        if another process already wrote it at the database's generation, else bring the best index
        at hand up to date by id difference (entries are immutable and ids never reused, so equal id
        sets mean equal contents) and write it for the other processes.
        """
        state = self._state()
        dim = state.embedding_dim
        if dim is None:
            return None, None
        if self._index_generation == state.generation:
            return dim, state.encoder
        with self._index_file.locked():
            # Reading and checking a large file costs more than a catch-up of the index in memory,
            # so the file is only loaded when it is current or there is nothing in memory.
            on_disk = None
            if self._index is None or self._index_file.peek_generation() == state.generation:
                try:
                    on_disk, disk_generation = self._index_file.load()
                except IndexFileError:
                    pass
                else:
                    if on_disk.d != dim:
                        on_disk = None
                    elif disk_generation == state.generation:
                        self._index, self._index_generation = on_disk, disk_generation
                        return dim, state.encoder
            start = self._index if self._index is not None else on_disk
            self._catch_up(start if start is not None else empty_index(dim), dim)
        return dim, state.encoder

    def rebuild_index(self) -> int:
        """Rebuild the index from the database alone and write it; returns the number of vectors."""
        dim, _ = self._sync_index()
        if dim is None:
            return 0
        with self._index_file.locked():
            self._catch_up(empty_index(dim), dim)
        return self._index.ntotal

    def _catch_up(self, index, dim: int) -> None:
        """Add the missing and remove the extra entries of ``index``, then adopt and write it.
        The caller holds the index lock."""

        def read(conn: sa.Connection) -> tuple[int, np.ndarray]:
            # Generation first: the ids read after it are at least as new, so the file can only ever
            # claim an older generation than its content, which the next reader just re-checks.
            generation = conn.execute(sa.select(_S.c.generation).where(_S.c.id == 1)).scalar_one()
            ids = np.array(conn.execute(sa.select(_E.c.id).where(_ACTIVE)).scalars().all(), dtype=np.int64)
            return generation, ids

        generation, wanted = self._db.read(read)
        present = index_ids(index)
        extra = np.setdiff1d(present, wanted)
        if extra.size:
            index.remove_ids(extra)
        missing = np.setdiff1d(wanted, present)
        for chunk in _chunks(missing.tolist()):
            rows = self._db.read(lambda conn: conn.execute(sa.select(_E.c.id, _E.c.embedding).where(_E.c.id.in_(chunk))).all())
            rows = [r for r in rows if len(r.embedding) == 4 * dim]  # verify reports the others
            if rows:
                vectors = np.frombuffer(b"".join(r.embedding for r in rows), dtype=np.float32).reshape(-1, dim)
                index.add_with_ids(normalize(vectors), np.array([r.id for r in rows], dtype=np.int64))
        self._index_file.save(index, generation)
        self._index, self._index_generation = index, generation

    # ----------------------------------------------------------------------------------- pruning

    def prune(self, capacity: int = 100, dry_run: bool = False) -> PrunePlan:
        """Keep at most ``capacity`` healthy entries: those that best cover the task space,
        weighted by success. Deterministic; ``dry_run`` only reports.

        Score (see ``memory_store.prune``): the kept set S greedily maximises
        ``sum_i max_{j in S} success_j * max(0, cos(e_i, e_j))`` over all entries i, so an entry is
        kept for being both successful and unlike what is already kept; ties go to the higher success
        rate, then the newer entry. Each removed id gets a reason naming its closest kept entry.
        """
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 0:
            raise InvalidInputError(f"capacity must be an int >= 0, got {capacity!r}")
        rows = self._db.read(
            lambda conn: conn.execute(sa.select(_E.c.id, _E.c.embedding, _E.c.success_rate).where(_ACTIVE).order_by(_E.c.id)).all()
        )
        ids = np.array([r.id for r in rows], dtype=np.int64)
        if len(rows) <= capacity:
            return PrunePlan(removed=[], kept=ids.tolist(), reasons={}, dry_run=dry_run)
        vectors = normalize(np.stack([np.frombuffer(r.embedding, dtype=np.float32) for r in rows]))
        quality = np.array([r.success_rate for r in rows], dtype=np.float64)
        picks = coverage_order(vectors, quality, ids, capacity)
        kept_rows = np.array([j for j, _ in picks], dtype=np.int64)
        removed_rows = np.setdiff1d(np.arange(len(rows)), kept_rows)
        reasons: dict[int, str] = {}
        if kept_rows.size:
            similarity = vectors[removed_rows] @ vectors[kept_rows].T
            closest = similarity.argmax(axis=1)
            for position, (row, best) in enumerate(zip(removed_rows, closest)):
                keeper = kept_rows[best]
                reasons[int(ids[row])] = (
                    f"success {quality[row]:.2f}; not among the {capacity} entries of best success-weighted coverage; "
                    f"closest kept entry {ids[keeper]} (cos {similarity[position, best]:.3f}, success {quality[keeper]:.2f})"
                )
        else:
            reasons = {int(ids[row]): "capacity is 0" for row in removed_rows}
        removed = [int(ids[row]) for row in removed_rows]
        if not dry_run:
            self._db.write(lambda conn: self._delete_rows(conn, removed))
            self._sync_index()
        return PrunePlan(removed=removed, kept=[int(ids[j]) for j in kept_rows], reasons=reasons, dry_run=dry_run)

    # ----------------------------------------------------------------------------------- checking

    def verify(self, repair: bool = False) -> VerifyReport:
        """Check every invariant of the store; with ``repair``, restore them.

        Checks, in order: each row's weights file (and base model's) exists and matches its sha256,
        each embedding has the store's size, no weights file is unreferenced, no temporary file was
        abandoned, and the index file equals the database. ``VerifyReport.KINDS`` lists what repair
        does for each problem. Hashing runs outside the write lock; repair re-checks each problem
        under the lock before acting, because inserts may have run meanwhile.
        """
        problems = self._db.read(self._find_problems)
        if repair and problems:
            self._db.write(lambda conn: self._repair(conn, problems))
        index_problem = self._index_problem()
        if index_problem is not None:
            problems.append(index_problem)
            if repair:
                self.rebuild_index()
        return VerifyReport(problems=problems, repaired=repair)

    def _find_problems(self, conn: sa.Connection) -> list[Problem]:
        problems: list[Problem] = []
        dim = conn.execute(sa.select(_S.c.embedding_dim).where(_S.c.id == 1)).scalar_one()
        bases = {b.name: b for b in conn.execute(sa.select(_B))}
        entries = conn.execute(
            sa.select(_E.c.id, _E.c.weights_path, _E.c.weights_sha256, _E.c.base_model, _E.c.embedding_dim,
                      sa.func.length(_E.c.embedding).label("embedding_bytes"), _ACTIVE.label("active")).order_by(_E.c.id)
        ).all()
        file_state: dict[str, str] = {}  # relpath -> "ok" | "missing" | "mismatch", each file hashed once

        def state_of(relpath: str, sha: str) -> str:
            if relpath not in file_state:
                if not self._blobs.exists(relpath):
                    file_state[relpath] = "missing"
                else:
                    file_state[relpath] = "ok" if self._blobs.hash_matches(relpath, sha) else "mismatch"
            return file_state[relpath]

        for e in entries:
            own = state_of(e.weights_path, e.weights_sha256)
            base = bases.get(e.base_model)
            base_state = state_of(base.weights_path, base.weights_sha256) if base is not None else "ok"
            if "missing" in (own, base_state):
                which = e.weights_path if own == "missing" else f"{base.weights_path} (base model {base.name!r})"
                problems.append(Problem("missing_weights", f"entry {e.id}: weights file {which} is missing", e.id, e.weights_path))
            elif e.active and "mismatch" in (own, base_state):
                which = e.weights_path if own == "mismatch" else f"{base.weights_path} (base model {base.name!r})"
                problems.append(Problem("hash_mismatch", f"entry {e.id}: {which} does not match its sha256", e.id, e.weights_path))
            elif e.active and (e.embedding_dim != dim or e.embedding_bytes != 4 * e.embedding_dim):
                problems.append(Problem("bad_embedding", f"entry {e.id}: embedding of {e.embedding_bytes} bytes, expected {4 * dim}", e.id))
        for b in bases.values():
            if state_of(b.weights_path, b.weights_sha256) == "missing":
                problems.append(Problem("missing_weights", f"base model {b.name!r}: weights file {b.weights_path} is missing", None, b.weights_path))
        referenced = {e.weights_path for e in entries} | {b.weights_path for b in bases.values()}
        for relpath, temporary in self._blobs.scan():
            if temporary and is_abandoned_tmp(self._blobs.path(relpath)):
                problems.append(Problem("temp_file", f"{relpath}: temporary file left by an interrupted write", None, relpath))
            elif not temporary and relpath not in referenced:
                problems.append(Problem("orphan_file", f"{relpath}: no entry or base model refers to it", None, relpath))
        return problems

    def _repair(self, conn: sa.Connection, problems: list[Problem]) -> None:
        """Act on ``problems`` under the write lock, re-checking each against the current state."""
        for p in problems:
            if p.kind == "missing_weights" and p.entry_id is not None:
                row = conn.execute(sa.select(_E.c.weights_path, _B.c.weights_path.label("base_path"))
                                   .outerjoin(_B, _E.c.base_model == _B.c.name).where(_E.c.id == p.entry_id)).first()
                if row is not None and not (self._blobs.exists(row.weights_path) and (row.base_path is None or self._blobs.exists(row.base_path))):
                    self._delete_rows(conn, [p.entry_id])  # also removes its own file if the base was what got lost
            elif p.kind == "missing_weights" and not self._blobs.exists(p.path):
                # A lost base model; its dependants were reported, and deleted, before it.
                conn.execute(sa.delete(_B).where(_B.c.weights_path == p.path, ~sa.exists().where(_E.c.base_model == _B.c.name)))
            elif p.kind in ("hash_mismatch", "bad_embedding"):
                self._quarantine_rows(conn, [p.entry_id], p.detail)
            elif p.kind == "orphan_file":
                sha = Path(p.path).name.removesuffix(".safetensors")
                if not self._is_referenced(conn, sha):
                    self._blobs.unlink(p.path)
            elif p.kind == "temp_file" and is_abandoned_tmp(self._blobs.path(p.path)):
                self._blobs.unlink(p.path)

    def _index_problem(self) -> Problem | None:
        """The difference between the index file and the database, if any."""
        try:
            index, generation = self._index_file.load()
        except IndexFileError as exc:
            if len(self) == 0 and str(exc) == "missing":
                return None  # an empty store needs no index
            return Problem("index", f"index file {self._index_file.path.name}: {exc}")

        def read(conn: sa.Connection):
            state = conn.execute(sa.select(_S.c.generation, _S.c.embedding_dim).where(_S.c.id == 1)).one()
            rows = conn.execute(sa.select(_E.c.id, _E.c.embedding).where(_ACTIVE).order_by(_E.c.id)).all()
            return state, rows

        state, rows = self._db.read(read)
        if generation != state.generation:
            return Problem("index", f"index file is at generation {generation}, the database at {state.generation}")
        ids = index_ids(index)
        order = np.argsort(ids)
        if not np.array_equal(ids[order], np.array([r.id for r in rows], dtype=np.int64)):
            return Problem("index", "index file holds other entry ids than the database")
        if rows:
            expected = normalize(np.stack([np.frombuffer(r.embedding, dtype=np.float32) for r in rows]))
            if not np.array_equal(index_vectors(index)[order], expected):
                return Problem("index", "index file holds other vectors than the database")
        return None

    def stats(self) -> dict[str, Any]:
        """Counts, sizes and the state of the index, for ``agentic-vla memory stats``."""

        def read(conn: sa.Connection) -> dict[str, Any]:
            state = conn.execute(sa.select(_S).where(_S.c.id == 1)).one()
            count = sa.func.count()
            files = {r.weights_path: r.weights_bytes for r in conn.execute(sa.select(_E.c.weights_path, _E.c.weights_bytes))}
            files.update({r.weights_path: r.weights_bytes for r in conn.execute(sa.select(_B.c.weights_path, _B.c.weights_bytes))})
            return {
                "entries": conn.execute(sa.select(count).select_from(_E).where(_ACTIVE)).scalar_one(),
                "quarantined": conn.execute(sa.select(count).select_from(_E).where(~_ACTIVE)).scalar_one(),
                "base_models": conn.execute(sa.select(count).select_from(_B)).scalar_one(),
                "weights_files": len(files),
                "weights_bytes": sum(files.values()),
                "embedding_dim": state.embedding_dim,
                "encoder": state.encoder,
                "generation": state.generation,
                "schema_revision": MigrationContext.configure(conn).get_current_revision(),
            }

        stats = self._db.read(read)
        problem = self._index_problem()
        stats["index"] = "in sync" if problem is None else problem.detail
        stats["url"] = self.url
        stats["weights_dir"] = str(self.weights_dir)
        return stats
