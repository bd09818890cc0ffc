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
stale, which every reader notices (its generation lags the database's) and fixes by itself. A
write that fails before its commit (bad input, a full disk, a refused row) removes the files it
wrote; one that fails after it (the index file cannot be saved) still returns its ids, with a
warning, because the entry is stored.

What the database holds is not trusted: a weights path is only ever derived from the row's
sha256 (and the row must record that very path), embeddings are checked before they reach the
index, and a row that fails a check is quarantined by ``verify(repair=True)``, never followed.
A store whose folder cannot be written (a read-only medium, no write permission) is opened
read-only: every read works, a write raises ``StoreNotWritableError``.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from collections import namedtuple
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from contextlib import contextmanager
from urllib.parse import quote
from typing import Any, Iterator

import numpy as np
import sqlalchemy as sa
import torch
from alembic.migration import MigrationContext

from memory_store import schema
from memory_store._crash import crash_point
from memory_store.blobs import BlobStore, MappedWeights, WeightsReader, check_digest, describe, encode, valid_sha, validate_state_dict
from memory_store.blobs import fingerprint as architecture_fingerprint
from memory_store.db import Database
from memory_store.errors import (
    CorruptEntryError,
    EntryNotFoundError,
    FingerprintMismatchError,
    InvalidInputError,
    MemoryStoreError,
    StorageError,
    StoreNotFoundError,
    StoreNotWritableError,
)
from memory_store.fileio import is_abandoned_tmp
from memory_store.index import (COARSE_FROM, CoarseIndex, IndexFile, IndexFileError, empty_index, index_ids,
                                index_vectors, normalize, search)
from memory_store.adapters import lora_pairs, mix_adapters_exact
from memory_store.mixing import mix_verified, neighbour_weights
from memory_store.prune import coverage_order
from memory_store.records import Entry, EntryMetadata, Hit, Problem, PrunePlan, VerifyReport, WarmStart, WeightsRef

DB_NAME = "memory.db"
UNSPECIFIED_ENCODER = "unspecified"
_IN_CHUNK = 500  # ids per "IN (...)" clause: below every backend's bound-parameter limit

_E = schema.entries
_B = schema.base_models
_S = schema.store_state
_ACTIVE = _E.c.quarantined_at.is_(None)
_GENERATION = sa.select(_S.c.generation).where(_S.c.id == 1)
_NAME_MAX = 200  # String(200) columns: encoder and base model names
# Weights files a store keeps mapped between warm starts (a deleted one holds its disk space until
# it is dropped from here): a few times k, so that alternating neighbourhoods reuse their maps.
KEEP_MAPPED = 16
logger = logging.getLogger("memory_store")
_Neighbour = namedtuple("_Neighbour", "id weights cosine tags")  # what warm_start needs of a hit


def _tags_differ(tags: Mapping[str, Any], wanted: Mapping[str, Any] | None) -> str | None:
    """Why an entry's ``tags`` do not hold every key: value of ``wanted`` (a key it lacks reads as
    None), or None when they do. A damaged row's tags that are not an object hold no key."""
    tags = tags if isinstance(tags, Mapping) else {}
    for key, value in (wanted or {}).items():
        if tags.get(key) != value:
            return f"tag {key}={tags.get(key)!r} differs from the requested {value!r}"
    return None


def _validate_text(value: object, what: str, max_length: int | None = None) -> str:
    """A non-empty string that every backend stores as it is: UTF-8 encodable (no lone surrogate),
    no NUL character (PostgreSQL refuses it), at most ``max_length`` characters."""
    if not isinstance(value, str) or not value.strip():
        raise InvalidInputError(f"{what} must be a non-empty string, got {value!r:.80}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise InvalidInputError(f"{what} is not valid text: {exc.reason} at position {exc.start}") from None
    if "\x00" in value:
        raise InvalidInputError(f"{what} contains a NUL character")
    if max_length is not None and len(value) > max_length:
        raise InvalidInputError(f"{what} is {len(value)} characters long; at most {max_length} are stored")
    return value


def _validate_instruction(instruction: object) -> str:
    return _validate_text(instruction, "instruction")


def _validate_embedding(embedding: object, check_norm: bool = True) -> np.ndarray:
    """A 1-D finite non-zero float32 copy of ``embedding`` (numpy array, torch tensor or sequence),
    whose float32 norm does not underflow (unless ``check_norm`` is False: the caller checks it)."""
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
    if check_norm and not _normalizable(vector):
        raise _underflow(vector)
    return vector


_NO_INDEX_SIZE = (None, None, 0, 0)  # MemoryStore._index_size before an index's size is asked


def _query_unit(embedding: object) -> np.ndarray:
    """The query as one (1, d) float32 unit row, exactly as ``normalize`` makes it, or InvalidInputError.

    A 1-D float32 array whose squared norm lies well inside float32's range holds no NaN, inf or
    zero norm and cannot underflow, so it skips the general checks (a few µs each on the cold
    caches a search leaves); anything else takes them."""
    if type(embedding) is np.ndarray and embedding.dtype == np.float32 and embedding.ndim == 1 and embedding.size:
        row = embedding[None]
        square = float(np.add.reduce(row * row, axis=1)[0])  # normalize's own steps, checked on the way
        if 1e-30 < square < 1e30:
            # float32's correctly rounded root is float64's rounded to float32 (53 >= 2 * 24 + 2 bits):
            # numpy's sqrt on the 1-element array, without its call.
            return row / np.float32(math.sqrt(square))
    query = _validate_embedding(embedding, check_norm=False)
    with np.errstate(all="ignore"):
        unit = normalize(query[None])
    if not _is_unit(unit[0]):
        raise _underflow(query)
    return unit


def _underflow(vector: np.ndarray) -> InvalidInputError:
    return InvalidInputError(
        f"embedding's float32 norm underflows (largest |value| {float(np.abs(vector).max()):.3g}): "
        "it cannot be normalised for cosine similarity; scale it up"
    )


def _normalizable(vector: np.ndarray) -> bool:
    """Whether ``normalize`` (float32, as the index computes it) turns ``vector`` into a unit vector."""
    with np.errstate(all="ignore"):
        return _is_unit(normalize(vector[None])[0])


def _is_unit(unit: np.ndarray) -> bool:
    with np.errstate(all="ignore"):
        square = float(np.dot(unit.astype(np.float64), unit.astype(np.float64)))
    return math.isfinite(square) and abs(square - 1.0) < 2e-3


def _row_vector(blob: object, dim: int | None) -> np.ndarray | None:
    """A stored embedding as float32, or None when it is unusable (wrong size, NaN, inf, zero,
    underflowing norm): such rows are kept out of the index and reported by ``verify``."""
    if not isinstance(blob, (bytes, bytearray, memoryview)) or dim is None or len(blob) != 4 * dim or dim == 0:
        return None
    vector = np.frombuffer(blob, dtype=np.float32)
    if not np.isfinite(vector).all() or not np.any(vector) or not _normalizable(vector):
        return None
    return vector


def _not_writable(folder: Path) -> bool:
    """A folder on a read-only medium, or one this process may not write into."""
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return True
    except OSError:
        return False
    return not os.access(folder, os.W_OK)


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)


def _db_reason(exc: BaseException) -> str:
    """The database driver's message of ``exc``, on one line."""
    reason = str(getattr(exc, "orig", None) or exc)
    return " ".join(reason.split())[:300]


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
        db_file: Path | None = None
        if "://" in location:
            if weights_dir is None:
                raise InvalidInputError("a store given by database URL needs weights_dir=<folder for the weights files>")
            try:
                url: sa.URL = sa.make_url(location)
            except sa.exc.ArgumentError:
                raise InvalidInputError("the store location is not a folder nor a database URL "
                                        "(e.g. postgresql+psycopg://user@host/db)") from None
            self.weights_dir = Path(weights_dir)
            if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
                db_file = Path(url.database)
            if not create:
                if db_file is not None and not db_file.is_file():
                    raise StoreNotFoundError(f"no memory store at {url.render_as_string(hide_password=True)}: "
                                             f"{db_file} does not exist")
                if not self.weights_dir.is_dir():
                    raise StoreNotFoundError(f"no memory store weights folder at {self.weights_dir}")
        else:
            root = Path(location)
            db_file = root / DB_NAME
            if not create and not db_file.is_file():
                raise StoreNotFoundError(f"no memory store at {root} (expected {db_file})")
            url = sa.URL.create("sqlite", database=str(db_file.resolve()))
            self.weights_dir = Path(weights_dir) if weights_dir is not None else root / "weights"
        try:
            if create:
                for folder in ([db_file.parent] if db_file is not None else []) + [self.weights_dir]:
                    folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot create the store's folder {exc.filename}: {exc.strerror}") from None
        if not self.weights_dir.is_dir():
            raise StoreNotFoundError(f"the store's weights folder {self.weights_dir} does not exist")
        folders = [self.weights_dir] + ([db_file.parent] if db_file is not None else [])
        self.read_only = any(_not_writable(f) for f in folders) or (
            db_file is not None and db_file.is_file() and not os.access(db_file, os.W_OK))
        if self.read_only and db_file is not None and db_file.is_file():
            # Read-only SQLite, and immutable when no write-ahead log is pending: a WAL database on a
            # read-only medium cannot even be read otherwise (its shared-memory file cannot be made).
            query = {"mode": "ro", "uri": "true"}
            if not Path(f"{db_file}-wal").exists():
                query["immutable"] = "1"
            url = sa.URL.create("sqlite", database="file:" + quote(str(db_file.resolve())), query=query)
        self._db = Database(url, read_only=self.read_only)
        try:
            if not create and not self._db.has_store():
                raise StoreNotFoundError(f"the database {self._db.url.render_as_string(hide_password=True)} "
                                         "holds no memory store")
            self._db.upgrade()
        except sa.exc.SQLAlchemyError as exc:
            self._db.dispose()
            raise MemoryStoreError(f"cannot open the store's database {self._db.url.render_as_string(hide_password=True)}: "
                                   f"{_db_reason(exc)}") from None
        except BaseException:
            self._db.dispose()
            raise
        self._blobs = BlobStore(self.weights_dir)
        self._index_file = IndexFile(self.weights_dir / "index.faiss")
        self._index = None  # in-memory FAISS index, valid for self._index_generation
        self._index_generation: int | None = None
        self._index_encoder: str | None = None
        self._coarse: tuple[int, CoarseIndex] | None = None  # (generation, compressed first pass) of large indexes
        self._index_size: tuple = _NO_INDEX_SIZE  # (index, generation, its dimension, its vector count)
        self._rows: dict[int, dict | None] = {}  # fields of the rows found by searches, valid for _rows_generation
        self._rows_generation: int | None = None
        # Weights files warm_start keeps mapped between calls, by sha256, least recently used first:
        # each read checks that the path still holds that very, unchanged file (``_map``).
        self._kept: dict[str, MappedWeights] = {}
        self._plans: dict = {}  # warm_start's mixing plans over kept files (mixing.mix_verified)
        self._lora_architectures: dict[str, bool] = {}  # fingerprint: whether it is a LoRA adapter's

    @property
    def url(self) -> str:
        """The database URL, password hidden."""
        return self._db.url.render_as_string(hide_password=True)

    def close(self) -> None:
        self._forget_kept()
        self._db.dispose()

    def __enter__(self) -> "MemoryStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"MemoryStore({self.url!r}, weights_dir={str(self.weights_dir)!r})"

    def _writable(self) -> None:
        if self.read_only:
            raise StoreNotWritableError(f"the store at {self.weights_dir.parent if self.url.startswith('sqlite') else self.url} "
                                        "is read-only (its folder cannot be written): copy it to a writable folder to change it")

    # ----------------------------------------------------------------------------------- writing

    def register_base(self, name: str, state_dict: Mapping[str, torch.Tensor]) -> str:
        """Register the model that compact entries are stored against; returns its fingerprint.

        Registering the same name with the same weights again is a no-op; with other weights it is an
        error, because stored entries are differences from the registered ones.
        """
        self._writable()
        name = _validate_text(name, "a base model's name", _NAME_MAX)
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

        def txn(conn: sa.Connection) -> None:
            if registered(conn):  # by a concurrent caller since our check
                return
            self._ensure_file(sha, data)
            conn.execute(sa.insert(_B).values(
                name=name, weights_sha256=sha, weights_path=relpath, weights_bytes=len(data),
                param_count=params, dtype=dtype, fingerprint=fp, created_at=datetime.now(timezone.utc),
                weights_check=check_digest(data),
            ))

        self._write_files_then(txn, {sha: data})
        return fp

    def _write_files_then(self, txn, files: Mapping[str, bytes]):
        """Write ``files`` durably, then run ``txn`` under the write lock. If anything fails before
        the commit, the files nobody references are removed again and the error is raised (as a
        ``MemoryStoreError`` when it came from the disk or the database): nothing is left behind."""
        try:
            for sha, data in files.items():
                self._blobs.write(sha, data)
            return self._db.write(txn)
        except BaseException as exc:
            try:
                self._discard_unreferenced(files)
            except Exception as cleanup:  # the original error matters more; repair removes the orphans
                logger.warning("could not remove the weights files of a failed write (%s); "
                               "`verify --repair` removes them", cleanup)
            if isinstance(exc, sa.exc.SQLAlchemyError):
                raise StorageError(f"the database refused the write ({_db_reason(exc)}); nothing was stored") from None
            if isinstance(exc, OSError):
                raise StorageError(f"cannot write to the store ({exc.strerror or exc}); nothing was stored") from None
            raise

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
        self._writable()
        if encoder is not None:
            encoder = _validate_text(encoder, "encoder", _NAME_MAX)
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

        ids = self._write_files_then(txn, files)
        crash_point("committed")
        self._sync_index_after_write()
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
            if fp != base_row.fingerprint or set(tensors) != set(base_reader.names):
                raise FingerprintMismatchError(
                    f"the state dict's architecture (fingerprint {fp[:12]}) differs from base model "
                    f"{base_row.name!r} ({base_row.fingerprint[:12]}): store it without base= or register its own base"
                )
            stored = {name: t for name, t in tensors.items() if not _same(t, base_reader.view(name))}
        data = encode(stored, list(tensors), base=base_row.name if base_row is not None else None)
        sha = hashlib.sha256(data).hexdigest()
        row = dict(
            instruction=instruction, embedding=vector.tobytes(), embedding_dim=int(vector.shape[0]),
            weights_sha256=sha, weights_path=self._blobs.relpath(sha), weights_bytes=len(data),
            weights_check=check_digest(data), param_count=params, dtype=dtype, fingerprint=fp,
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
        if not isinstance(name, str):
            raise InvalidInputError(f"base must be the name of a registered base model, got {name!r:.80}")
        row = self._db.read(lambda conn: conn.execute(sa.select(_B).where(_B.c.name == name)).first())
        if row is None:
            raise InvalidInputError(f"no base model named {name!r}: register it first with register_base({name!r}, state_dict)")
        what = f"base model {name!r}"
        mapped = self._map(row.weights_sha256, row.weights_path, what)
        try:
            self._verify_mapped(mapped, row.weights_sha256, row.weights_check, what)
        except BaseException:
            mapped.close()
            raise
        with WeightsReader(mapped, None) as reader:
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
                    self._blobs.unlink(sha)

        self._db.write(txn)

    def _ensure_file(self, sha: str, data: bytes) -> None:
        """Inside a write transaction: rewrite a file that a concurrent delete or repair removed
        between our write and our lock (both remove files only while holding the lock)."""
        if not self._blobs.exists(sha):
            self._blobs.write(sha, data)

    def delete(self, entry_id: int) -> None:
        """Remove an entry, and its weights file unless another entry or base model shares it."""
        self._writable()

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
        shas: set[str] = set()
        for chunk in _chunks(list(ids)):
            shas.update(conn.execute(sa.select(_E.c.weights_sha256).where(_E.c.id.in_(chunk))).scalars().all())
            conn.execute(sa.delete(_E).where(_E.c.id.in_(chunk)))
        for sha in sorted(shas):  # the file named by the sha256, never the row's recorded path
            if not self._is_referenced(conn, sha):
                self._blobs.unlink(sha)
        crash_point("delete_unlinked")
        self._db.bump_generation(conn)

    @staticmethod
    def _is_referenced(conn: sa.Connection, sha: str) -> bool:
        in_entries = conn.execute(sa.select(_E.c.id).where(_E.c.weights_sha256 == sha).limit(1)).first()
        in_bases = conn.execute(sa.select(_B.c.name).where(_B.c.weights_sha256 == sha).limit(1)).first()
        return in_entries is not None or in_bases is not None

    def _quarantine(self, ids: Sequence[int], reason: str) -> None:
        """Quarantine entries found damaged by a read; a read-only store only logs it."""
        if self.read_only:
            logger.warning("entries %s are damaged (%s); the store is read-only, so they are skipped, not quarantined",
                           list(ids), reason)
            return

        def txn(conn: sa.Connection) -> None:
            self._quarantine_rows(conn, ids, reason)

        self._db.write(txn)
        self._sync_index_after_write()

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
        tags: Mapping[str, Any] | None = None,
    ) -> list[Entry]:
        """Entries by id, filtered by minimum success rate, a case-insensitive substring of the
        instruction, an architecture fingerprint, and tag values (as ``warm_start``'s ``tags``)."""
        stmt = sa.select(_E).order_by(_E.c.id)
        if not include_quarantined:
            stmt = stmt.where(_ACTIVE)
        if min_success is not None:
            stmt = stmt.where(_E.c.success_rate >= min_success)
        if text:
            stmt = stmt.where(_E.c.instruction.icontains(text, autoescape=True))
        if fingerprint is not None:
            stmt = stmt.where(_E.c.fingerprint == fingerprint)
        if limit is not None and not tags:
            stmt = stmt.limit(limit)
        found = [self._entry(row) for row in self._db.read(lambda conn: conn.execute(stmt).all())]
        if tags:  # in Python: JSON paths differ between SQLite and PostgreSQL, and a store holds ~100 entries
            found = [e for e in found if _tags_differ(e.metadata.tags, tags) is None][:limit]
        return found

    def load_state_dict(self, entry_id: int) -> dict[str, torch.Tensor]:
        """The entry's full state dict, in the order it was inserted, from bytes checked against
        the entry's check value (or sha256) in the same read.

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

    def _nearest(self, embedding: Any, k: int, encoder: str | None, hits: bool = True) -> tuple[list, int]:
        """(the k nearest hits, the number of indexed entries); without ``hits``, ``_Neighbour``s
        (id, weights, cosine: all warm_start reads, without building and copying the whole entries).

        With an index in memory it is searched first; then one query reads the store's generation.
        If it still equals the index's, the hits' fields are those cached since then (entries never
        change: every delete or quarantine moves the generation on), else the index is synced and
        the search repeated. The FAISS scan evicts the CPU caches, so everything around it costs
        several times its warm-cache time: hence the fast paths (query check, cached fields), and
        from ``COARSE_FROM`` entries a scan of 8-bit codes whose exact re-rank is certified to be
        the exact answer (``CoarseIndex``; uncertified queries scan the exact index).
        """
        unit = _query_unit(embedding)
        for _ in range(3):
            if self._index is None or self._index_generation is None:
                dim, _ = self._sync_index()
                if dim is None:
                    return [], 0
                continue
            index, generation = self._index, self._index_generation
            if self._index_size[0] is not index or self._index_size[1] != generation:
                # Each FAISS property is a wrapped C++ call: asked once per index and generation
                # (a catch-up, which changes an index in place, forgets them first).
                self._index_size = (index, generation, index.d, index.ntotal)
            _, _, dim, total = self._index_size
            if unit.shape[1] != dim:
                raise InvalidInputError(f"the query has {unit.shape[1]} dimensions but this store holds {dim}-dimensional embeddings")
            if encoder is not None and encoder != self._index_encoder:
                raise InvalidInputError(f"the query comes from encoder {encoder!r} but this store holds {self._index_encoder!r} embeddings")
            found: list[tuple[int, float]] = []
            if total:
                certified = coarse.search(unit, min(k, total)) if (coarse := self._coarse_index(index, generation, total)) else None
                cosines, ids = certified if certified is not None else search(index, unit, min(k, total))
                found = [(i, c) for i, c in zip(ids[0].tolist(), cosines[0].tolist()) if i >= 0]
            if self._rows_generation != generation:
                self._rows, self._rows_generation = {}, generation
                self._recheck_kept()
            cached = self._rows
            missing = [i for i, _ in found if i not in cached]

            current, rows = self._db.generation_and_rows(missing)
            if current != generation:  # the database moved on since the index was synced
                self._sync_index()
                continue
            for row in rows:
                cached[row.id] = self._fields(row)
            for i in missing:
                cached.setdefault(i, None)  # not active any more (a row deleted before this generation)
            if not hits:
                return [_Neighbour(i, fields["weights"], c, fields["metadata"].tags)
                        for i, c in found if (fields := cached.get(i)) is not None], total
            # Each hit gets its own copy of the embedding: the cached fields must not change under a caller.
            return [Hit(**{**fields, "embedding": fields["embedding"].copy()}, cosine=c)
                    for i, c in found if (fields := cached.get(i)) is not None], total
        raise MemoryStoreError("the store changed during three searches in a row; try again")

    def warm_start(
        self,
        embedding: Any,
        k: int = 3,
        tau: float = 0.1,
        *,
        fingerprint: str | Mapping[str, torch.Tensor],
        encoder: str | None = None,
        tags: Mapping[str, Any] | None = None,
    ) -> WarmStart:
        r"""Soft retrieval of initial weights for a new task (the paper's Experience Memory):

            theta_init = sum_{j in N_k(e)} softmax_j(cos(e, e_j) / tau) * theta_j

        where N_k(e) are the k entries nearest to the task embedding e among those whose architecture
        fingerprint equals ``fingerprint`` (a fingerprint string, or the requesting policy's state
        dict) and, with ``tags``, whose tags hold each of its key: value pairs (a key an entry lacks
        reads as None): weights of one architecture can still mean different things, e.g. a
        policy's action bins fitted to other demos. Nearer entries that do not match, or whose
        weights fail their check (they are quarantined), are skipped and listed in ``skipped`` with
        the reason. If none matches, ``state_dict`` is None and the caller cold-starts.

        Floating-point parameters are mixed in float32 (float64 ones in float64) block by block
        over memory-mapped files, and every file's bytes are hashed (XXH3-128) in the same pass,
        while they are in the cache: a file that fails its check is quarantined and the mixture is
        made again without it, so weights from a corrupted file are never returned. Integer
        buffers (step counters and the like) cannot be averaged and are taken from the nearest entry.
        """
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise InvalidInputError(f"k must be a positive int, got {k!r}")
        if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not math.isfinite(tau) or tau <= 0:
            raise InvalidInputError(f"tau must be a positive temperature, got {tau!r}")
        if tags is not None and not isinstance(tags, Mapping):
            raise InvalidInputError(f"tags must be a mapping of tag values to match, got {type(tags).__name__}")
        if isinstance(fingerprint, str):
            wanted = fingerprint
        elif isinstance(fingerprint, Mapping) and all(isinstance(t, torch.Tensor) for t in fingerprint.values()):
            wanted = architecture_fingerprint(fingerprint)
        else:
            raise InvalidInputError("fingerprint must be a fingerprint string or the requesting policy's state dict")
        chosen: list[list] = []  # [hit, reader, check value still to verify in the mixing pass (or None)]
        skipped: list[tuple[int, str]] = []
        considered: set[int] = set()
        try:
            while True:
                search_k, exhausted = k, False
                while len(chosen) < k and not exhausted:
                    hits, total = self._nearest(embedding, search_k, encoder, hits=False)
                    for hit in hits:
                        if len(chosen) == k:
                            break
                        if hit.id in considered:  # found by a previous, narrower search
                            continue
                        considered.add(hit.id)
                        if hit.weights.fingerprint != wanted:
                            skipped.append((hit.id, f"architecture fingerprint {hit.weights.fingerprint[:12]} differs from the requested {wanted[:12]}"))
                            continue
                        if (why := _tags_differ(hit.tags, tags)) is not None:
                            skipped.append((hit.id, why))
                            continue
                        try:
                            chosen.append(self._candidate(hit, chosen))
                        except CorruptEntryError as exc:
                            skipped.append((hit.id, str(exc)))
                    exhausted = search_k >= total
                    search_k = min(total, search_k * 4)
                if not chosen:
                    return WarmStart(state_dict=None, neighbors=[], skipped=skipped)
                weights = neighbour_weights([hit.cosine for hit, _, _ in chosen], tau)
                readers = [reader for _, reader, _ in chosen]
                kept = all(reader.own.kept and (reader.base is None or reader.base.kept) for reader in readers)
                state_dict, failed = mix_verified(readers, weights, [check for _, _, check in chosen],
                                                  self._plans if kept else None)
                del readers
                if not failed:
                    lora = self._lora_architectures.get(wanted)  # a property of the architecture alone
                    if lora is None:
                        lora = self._lora_architectures[wanted] = lora_pairs(state_dict) is not None
                        while len(self._lora_architectures) > 64:
                            self._lora_architectures.pop(next(iter(self._lora_architectures)))
                    if lora:  # adapters mix as their deltas B A, exactly (rank k r)
                        state_dict = mix_adapters_exact([reader.state_dict() for _, reader, _ in chosen], weights)
                    return WarmStart(state_dict=state_dict, neighbors=[(hit.id, w) for (hit, _, _), w in zip(chosen, weights.tolist())],
                                     skipped=skipped)
                del state_dict
                for position in sorted(failed, reverse=True):
                    hit, reader, _ = chosen.pop(position)
                    reader.__exit__(None, None, None)
                    self._forget_kept(reader)
                    reason = (f"entry {hit.id}: weights file {hit.weights.path} does not match its check value "
                              "(corrupted on disk)")
                    self._quarantine([hit.id], reason)
                    skipped.append((hit.id, f"{reason}; entry {hit.id} is quarantined (see `agentic-vla memory verify`)"))
                for item in chosen:
                    item[2] = None  # their bytes passed in the pass that just failed
        finally:
            for _, reader, _ in chosen:
                reader.__exit__(None, None, None)

    def _candidate(self, hit: Hit, chosen: list[list]) -> list:
        """[hit, reader, check] for warm_start. The check (XXH3) of a plain entry laid out like the
        nearest chosen one is left to the mixing pass; any other entry is verified here."""
        reader = self._kept_reader(hit) or self._reader(hit, verify=False, keep=True)
        try:
            if reader.base is None and reader.own.known_intact(hit.weights.check):
                return [hit, reader, None]
            first = chosen[0][1] if chosen else None
            fusable = hit.weights.check is not None and hit.weights.base_model is None and (
                first is None or (chosen[0][2] is not None and reader.same_layout(first)))
            if not fusable:
                self._verify_reader(hit, reader)
            return [hit, reader, hit.weights.check if fusable else None]
        except CorruptEntryError as exc:
            reader.__exit__(None, None, None)
            self._forget_kept(reader)
            self._quarantine([hit.id], str(exc))
            raise CorruptEntryError(f"{exc}; entry {hit.id} is quarantined (see `agentic-vla memory verify`)") from None
        except BaseException:
            reader.__exit__(None, None, None)
            self._forget_kept(reader)
            raise

    def _kept_reader(self, entry) -> WeightsReader | None:
        """A reader of a plain entry over its kept map, when the path still holds that very file
        unchanged and it holds the row's architecture (``_map``); else None, and ``_reader`` maps it."""
        w = entry.weights
        kept = self._valid_kept(w.sha256, w.path) if w.base_model is None else None
        if kept is None or kept.base is not None:
            return None
        reader = WeightsReader(kept, None)
        if reader.fingerprint() != w.fingerprint:
            return None
        self._use_kept(kept)
        return reader

    def _reader(self, entry: Entry, verify: bool = True, keep: bool = False) -> WeightsReader:
        """A reader of the entry's weights (and its base's); with ``verify``, every file's bytes are
        checked first. A damaged file quarantines the entry and raises ``CorruptEntryError``.
        With ``keep`` the files stay mapped after the reader is done (``_map``)."""
        w = entry.weights
        own = base = None
        try:
            try:
                own = self._map(w.sha256, w.path, f"entry {entry.id}", keep)
                if w.base_model is not None:
                    row = self._db.read(lambda conn: conn.execute(sa.select(_B).where(_B.c.name == w.base_model)).first())
                    if row is None:
                        raise CorruptEntryError(f"entry {entry.id}: its base model {w.base_model!r} is not registered")
                    base = self._map(row.weights_sha256, row.weights_path, f"base model {w.base_model!r} of entry {entry.id}", keep)
                    base.row = row
                reader = WeightsReader(own, base)
                if reader.fingerprint() != w.fingerprint:  # the file holds another architecture than its row says
                    raise CorruptEntryError(f"entry {entry.id}: weights file {w.path} holds an architecture (fingerprint "
                                            f"{reader.fingerprint()[:12]}) other than its row's ({str(w.fingerprint)[:12]})")
                if verify:
                    self._verify_reader(entry, reader)
                return reader
            except BaseException:
                for mapped in (own, base):
                    if mapped is not None:
                        mapped.release()
                        self._forget_kept(mapped)
                raise
        except CorruptEntryError as exc:
            self._quarantine([entry.id], str(exc))
            raise CorruptEntryError(f"{exc}; entry {entry.id} is quarantined (see `agentic-vla memory verify`)") from None

    def _map(self, sha: str, recorded_path: str, what: str, keep: bool = False) -> MappedWeights:
        """The file of ``sha`` mapped. With ``keep`` it stays mapped for the next call, and a map kept
        from an earlier call is used again when the path holds that very file, unchanged (its
        sub-folder a folder and it a regular file, links not followed, with the same device, inode,
        size and times): what the map shows is then what opening the path again would show."""
        if keep and sha in self._kept:
            kept = self._valid_kept(sha, recorded_path)
            if kept is not None:
                self._use_kept(kept)
                return kept
            self._forget_kept(self._kept[sha])
        relpath = self._blobs.checked_relpath(sha, recorded_path, what)
        try:
            fd = self._blobs.open(sha)
        except CorruptEntryError as exc:
            raise CorruptEntryError(f"{what}: {exc}") from None
        try:
            mapped = MappedWeights(fd, relpath, sha)
        except CorruptEntryError as exc:
            raise CorruptEntryError(f"{what}: {exc}") from None
        finally:
            os.close(fd)
        if keep:
            while len(self._kept) >= KEEP_MAPPED:
                self._forget_kept(next(iter(self._kept.values())))
            mapped.kept, mapped.users, mapped.paths = True, 1, self._blobs.stat_paths(sha)
            self._kept[sha] = mapped
        return mapped

    def _valid_kept(self, sha: str, recorded_path: str) -> MappedWeights | None:
        """The map kept for ``sha`` when the row's path is its checked path (kept.relpath, so that
        very string) and the path still holds that very file, unchanged; else None."""
        kept = self._kept.get(sha)
        if kept is None or recorded_path != kept.relpath or not kept.same_file(self._blobs.lstat(sha, kept.paths)):
            return None
        return kept

    def _use_kept(self, kept: MappedWeights) -> None:
        """One more reader of a kept map, now the most recently used."""
        self._kept[kept.sha] = self._kept.pop(kept.sha)
        kept.users += 1

    def _recheck_kept(self) -> None:
        """Stop keeping the files that changed or went (the entries changed: a removed file must
        not stay allocated because this store still maps it)."""
        for sha, mapped in list(self._kept.items()):
            if not mapped.same_file(self._blobs.lstat(sha, mapped.paths)):
                self._forget_kept(mapped)

    def _forget_kept(self, what: MappedWeights | WeightsReader | None = None) -> None:
        """Stop keeping a file mapped (those of a reader; every kept file when None), dropping the
        plans over it; it is closed once no reader uses it any more."""
        if what is None:
            maps = list(self._kept.values())
        elif isinstance(what, WeightsReader):
            maps = [m for m in (what.own, what.base) if m is not None]
        else:
            maps = [what]
        self._plans.clear()  # they view the files' maps, which could not be closed under them
        for mapped in maps:
            if self._kept.get(mapped.sha) is mapped:
                del self._kept[mapped.sha]
            mapped.kept = False
            if not mapped.users:
                mapped.close()

    def _verify_reader(self, entry: Entry, reader: WeightsReader) -> None:
        """Check the bytes of the entry's file, and of its base's, against their check values (or
        their sha256 where the row predates check values, which are then filled in)."""
        w = entry.weights
        self._verify_mapped(reader.own, w.sha256, w.check, f"entry {entry.id}")
        if reader.base is not None:
            row = reader.base.row
            self._verify_mapped(reader.base, row.weights_sha256, row.weights_check,
                                f"base model {row.name!r} of entry {entry.id}")

    def _verify_mapped(self, mapped: MappedWeights, sha: str, check: str | None, what: str) -> None:
        if mapped.known_intact(check):
            return
        if not mapped.digest_matches(sha, check):
            value = "check value" if check is not None else "sha256"
            raise CorruptEntryError(f"{what}: weights file {mapped.relpath} does not match its {value} (corrupted on disk)")
        if check is None and not self.read_only:  # a row from before revision 0003: its check, once
            digest = check_digest(mapped.view)

            def txn(conn: sa.Connection) -> None:
                for table in (_E, _B):
                    conn.execute(sa.update(table).where(table.c.weights_sha256 == sha, table.c.weights_check.is_(None))
                                 .values(weights_check=digest))

            try:
                self._db.write(txn)
            except (MemoryStoreError, sa.exc.SQLAlchemyError) as exc:
                logger.warning("could not record the check value of %s (%s); its sha256 is checked again next time",
                               mapped.relpath, exc)

    @classmethod
    def _entry(cls, row: sa.Row) -> Entry:
        return Entry(**cls._fields(row))

    @staticmethod
    def _fields(row: sa.Row) -> dict[str, Any]:
        """An entry's fields from its row, whatever the row holds (a damaged row still lists;
        ``verify`` reports it)."""
        blob = row.embedding if isinstance(row.embedding, (bytes, bytearray, memoryview)) else b""
        return dict(
            id=row.id,
            instruction=row.instruction,
            embedding=np.frombuffer(blob[: len(blob) // 4 * 4], dtype=np.float32).copy(),
            encoder=row.encoder,
            weights=WeightsRef(
                sha256=row.weights_sha256, path=row.weights_path, bytes=row.weights_bytes,
                param_count=row.param_count, dtype=row.dtype, fingerprint=row.fingerprint, base_model=row.base_model,
                check=row.weights_check,
            ),
            metadata=EntryMetadata.from_stored(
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
        sets mean equal contents) and write it for the other processes. A read-only store (or one
        whose lock file cannot be made) builds its index in memory and writes nothing.
        """
        state = self._state()
        dim = state.embedding_dim
        if dim is None:
            return None, None
        self._index_encoder = state.encoder
        if self._index_generation == state.generation:
            return dim, state.encoder
        if self.read_only:
            self._load_or_catch_up(state, dim, save=False)
            return dim, state.encoder
        try:
            lock = self._index_file.locked()
            lock.__enter__()
        except OSError as exc:
            logger.warning("index lock file %s cannot be used (%s); the index is kept in memory only",
                           self._index_file.lock_path, exc.strerror or exc)
            self._load_or_catch_up(state, dim, save=False)
            return dim, state.encoder
        try:
            self._load_or_catch_up(state, dim, save=True)
        finally:
            lock.__exit__(None, None, None)
        return dim, state.encoder

    def _load_or_catch_up(self, state: sa.Row, dim: int, save: bool) -> None:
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
                    self._index_size = _NO_INDEX_SIZE  # not to keep the index it replaces alive
                    return
        start = self._index if self._index is not None else on_disk
        self._catch_up(start if start is not None else empty_index(dim), dim, save)

    def _sync_index_after_write(self) -> None:
        """After a commit: the write is done whatever happens to the index (derived data), so a
        failure to save the index is a warning, never an error the caller would retry."""
        try:
            self._sync_index()
        except Exception as exc:
            self._index, self._index_generation = None, None
            logger.warning("the entry is stored, but the index could not be updated (%s); the next reader rebuilds it", exc)

    def rebuild_index(self) -> int:
        """Rebuild the index from the database alone and write it; returns the number of vectors."""
        self._writable()
        dim, _ = self._sync_index()
        if dim is None:
            return 0
        with self._index_file.locked():
            self._catch_up(empty_index(dim), dim, save=True, strict=True)
        return self._index.ntotal

    def _coarse_index(self, index, generation: int, total: int) -> CoarseIndex | None:
        """The compressed first pass over ``index`` of ``total`` vectors (built once per generation),
        or None for an index small enough to scan exactly at the same cost."""
        if total < COARSE_FROM:
            return None
        if self._coarse is None or self._coarse[0] != generation or self._coarse[1].ntotal != total:
            self._coarse = (generation, CoarseIndex(index))
        return self._coarse[1]

    def _catch_up(self, index, dim: int, save: bool = True, strict: bool = False) -> None:
        """Add the missing and remove the extra entries of ``index``, then adopt it (and write it,
        with ``save``). The caller holds the index lock. Rows whose embedding is unusable stay out."""

        def read(conn: sa.Connection) -> tuple[int, np.ndarray]:
            # Generation first: the ids read after it are at least as new, so the file can only ever
            # claim an older generation than its content, which the next reader just re-checks.
            generation = conn.execute(sa.select(_S.c.generation).where(_S.c.id == 1)).scalar_one()
            ids = np.array(conn.execute(sa.select(_E.c.id).where(_ACTIVE)).scalars().all(), dtype=np.int64)
            return generation, ids

        generation, wanted = self._db.read(read)
        self._index_size = _NO_INDEX_SIZE  # ``index`` may be the searched one: its size changes below
        present = index_ids(index)
        extra = np.setdiff1d(present, wanted)
        if extra.size:
            index.remove_ids(extra)
        missing = np.setdiff1d(wanted, present)
        for chunk in _chunks(missing.tolist()):
            rows = self._db.read(lambda conn: conn.execute(sa.select(_E.c.id, _E.c.embedding).where(_E.c.id.in_(chunk))).all())
            usable = [(r.id, v) for r in rows if (v := _row_vector(r.embedding, dim)) is not None]  # verify reports the others
            if usable:
                vectors = np.stack([v for _, v in usable])
                index.add_with_ids(normalize(vectors), np.array([i for i, _ in usable], dtype=np.int64))
        self._index, self._index_generation = index, generation
        if save:
            try:
                self._index_file.save(index, generation)
            except OSError as exc:
                if strict:
                    raise StorageError(f"cannot write the index file {self._index_file.path}: {exc.strerror or exc}") from None
                logger.warning("the index file %s could not be written (%s); it is kept in memory and rebuilt by the next writer",
                               self._index_file.path, exc.strerror or exc)

    # ----------------------------------------------------------------------------------- pruning

    def prune(self, capacity: int = 100, dry_run: bool = False) -> PrunePlan:
        """Keep at most ``capacity`` healthy entries: those that best cover the task space,
        weighted by success. Deterministic; ``dry_run`` only reports.

        Score (see ``memory_store.prune``): the kept set S greedily maximises
        ``sum_i max_{j in S} success_j * max(0, cos(e_i, e_j))`` over all entries i, so an entry is
        kept for being both successful and unlike what is already kept; ties go to the higher success
        rate, then the newer entry. Each removed id gets a reason naming its closest kept entry.
        Entries whose row is damaged (an unusable embedding or success rate) take no part: ``verify``
        reports them and ``verify(repair=True)`` quarantines them.
        """
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 0:
            raise InvalidInputError(f"capacity must be an int >= 0, got {capacity!r}")
        if not dry_run:
            self._writable()
        dim = self.embedding_dim
        rows = self._db.read(
            lambda conn: conn.execute(sa.select(_E.c.id, _E.c.embedding, _E.c.success_rate).where(_ACTIVE).order_by(_E.c.id)).all()
        )
        rows = [(r.id, v, r.success_rate) for r in rows if (v := _row_vector(r.embedding, dim)) is not None
                and isinstance(r.success_rate, (int, float)) and 0 <= r.success_rate <= 1]
        ids = np.array([r[0] for r in rows], dtype=np.int64)
        if len(rows) <= capacity:
            return PrunePlan(removed=[], kept=ids.tolist(), reasons={}, dry_run=dry_run)
        vectors = normalize(np.stack([r[1] for r in rows]))
        quality = np.array([r[2] for r in rows], dtype=np.float64)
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

        Checks, in order: each row's weights path is the one its sha256 names, its weights file (and
        base model's) is a regular file in the store that parses as a store weights file and
        matches its sha256 (and check value), its embedding is usable and its metadata valid; no
        weights file is unreferenced, no temporary file was abandoned, nothing foreign lies in the
        weights folder, and the index file equals the database. ``VerifyReport.KINDS`` lists what
        repair does for each problem. Hashing runs outside the write lock; repair re-checks each
        problem under the lock before acting, because inserts may have run meanwhile.
        """
        if repair:
            self._writable()
        problems = self._db.read(self._find_problems)
        if repair and problems:
            self._db.write(lambda conn: self._repair(conn, problems))
            self._sync_index_after_write()  # the index follows what repair changed
        index_problem = self._index_problem()
        if index_problem is not None:
            problems.append(index_problem)
            if repair:
                self.rebuild_index()
        return VerifyReport(problems=problems, repaired=repair)

    def _file_state(self, sha: str, check: str | None) -> str:
        """"ok", "missing", "foreign" (a link or special file), "not_ours" (does not parse as a
        store weights file), "mismatch" (sha256) or "bad_check" (the sha256 matches, the row's check
        value does not)."""
        state = self._blobs.state(sha)
        if state != "ok":
            return state
        try:
            fd = self._blobs.open(sha)
        except CorruptEntryError:
            return "foreign"
        try:
            mapped = MappedWeights(fd, self._blobs.relpath(sha))
        except CorruptEntryError:
            return "mismatch" if self._blobs.sha256(sha) != sha else "not_ours"
        finally:
            os.close(fd)
        try:
            if hashlib.sha256(mapped.view).hexdigest() != sha:
                return "mismatch"
            if check is not None and check_digest(mapped.view) != check:
                return "bad_check"
            if mapped.base is None:  # a plain file: the architecture its header holds, for the row's check
                self._file_fingerprints[sha] = WeightsReader(mapped, None).fingerprint()
            return "ok"
        finally:
            mapped.close()

    def _find_problems(self, conn: sa.Connection) -> list[Problem]:
        problems: list[Problem] = []
        dim = conn.execute(sa.select(_S.c.embedding_dim).where(_S.c.id == 1)).scalar_one()
        bases = {b.name: b for b in conn.execute(sa.select(_B))}
        entries = conn.execute(sa.select(_E, _ACTIVE.label("active")).order_by(_E.c.id)).all()
        file_state: dict[tuple[str, str | None], str] = {}  # each file hashed once
        self._file_fingerprints: dict[str, str] = {}

        def state_of(row) -> str:
            sha, path = row.weights_sha256, row.weights_path
            if not (valid_sha(sha) and path == self._blobs.relpath(sha)):
                return "bad_path"
            key = (sha, row.weights_check)
            if key not in file_state:
                file_state[key] = self._file_state(sha, row.weights_check)
            return file_state[key]

        explain = {
            "bad_path": "its row names weights path {path!r}, not the one its sha256 names (never followed)",
            "foreign": "weights file {path} is a symbolic link or not a regular file (never followed)",
            "not_ours": "weights file {path} is not a memory-store weights file",
            "mismatch": "{path} does not match its sha256",
            "bad_check": "{path} matches its sha256 but not the check value in its row",
            "other_architecture": "weights file {path} holds another architecture than its row's fingerprint",
        }
        kinds = {"bad_path": "bad_path", "foreign": "bad_file", "not_ours": "bad_file", "mismatch": "hash_mismatch",
                 "bad_check": "check_value", "other_architecture": "bad_file"}
        for e in entries:
            own = state_of(e)
            base = bases.get(e.base_model)
            base_state = state_of(base) if base is not None else ("ok" if e.base_model is None else "missing")
            which = f"entry {e.id}"
            if "missing" in (own, base_state):
                path = e.weights_path if own == "missing" else f"{base.weights_path if base else '?'} (base model {e.base_model!r})"
                problems.append(Problem("missing_weights", f"{which}: weights file {path} is missing", e.id, e.weights_path))
                continue
            if not e.active:
                continue
            bad = own if own != "ok" else base_state
            if bad == "ok" and self._file_fingerprints.get(e.weights_sha256, e.fingerprint) != e.fingerprint:
                bad = "other_architecture"
            if bad != "ok":
                row = e if own != "ok" or bad == "other_architecture" else base
                path = row.weights_path if row is e else f"{row.weights_path} (base model {row.name!r})"
                problems.append(Problem(kinds[bad], f"{which}: " + explain[bad].format(path=str(path)[:120]), e.id, str(e.weights_path)[:300]))
            elif _row_vector(e.embedding, dim) is None or e.embedding_dim != dim:
                size = len(e.embedding) if isinstance(e.embedding, (bytes, bytearray, memoryview)) else 0
                problems.append(Problem("bad_embedding", f"{which}: embedding of {size} bytes is unusable (expected {4 * (dim or 0)} "
                                                         "bytes of finite values with a normalisable norm)", e.id))
            elif (reason := EntryMetadata.problem(success_rate=e.success_rate, iterations=e.iterations, complexity=e.complexity,
                                                  created_at=e.created_at, tags=e.tags)) is not None:
                problems.append(Problem("bad_row", f"{which}: {reason}", e.id))
        for b in bases.values():
            if state_of(b) == "missing":
                problems.append(Problem("missing_weights", f"base model {b.name!r}: weights file {b.weights_path} is missing", None, b.weights_path))
        referenced = {e.weights_sha256 for e in entries} | {b.weights_sha256 for b in bases.values()}
        for relpath, kind in self._blobs.scan():
            if kind == "temp" and is_abandoned_tmp(self._blobs.path(relpath)):
                problems.append(Problem("temp_file", f"{relpath}: temporary file left by an interrupted write", None, relpath))
            elif kind == "weights" and relpath.split("/")[1].removesuffix(".safetensors") not in referenced:
                problems.append(Problem("orphan_file", f"{relpath}: no entry or base model refers to it", None, relpath))
            elif kind == "foreign":
                problems.append(Problem("foreign_file", f"{relpath}: not a file of the store (a symbolic link, a special "
                                                        "file or an unknown name); left alone: remove it by hand", None, relpath))
        return problems

    def _repair(self, conn: sa.Connection, problems: list[Problem]) -> None:
        """Act on ``problems`` under the write lock, re-checking each against the current state."""
        for p in problems:
            if p.kind == "missing_weights" and p.entry_id is not None:
                row = conn.execute(sa.select(_E.c.weights_sha256, _B.c.weights_sha256.label("base_sha"), _E.c.base_model)
                                   .outerjoin(_B, _E.c.base_model == _B.c.name).where(_E.c.id == p.entry_id)).first()
                if row is not None and not (self._blobs.state(row.weights_sha256) != "missing" and (
                        row.base_model is None or (row.base_sha is not None and self._blobs.state(row.base_sha) != "missing"))):
                    self._delete_rows(conn, [p.entry_id])  # also removes its own file if the base was what got lost
            elif p.kind == "missing_weights":
                # A lost base model; its dependants were reported, and deleted, before it.
                for base in conn.execute(sa.select(_B.c.name, _B.c.weights_sha256).where(_B.c.weights_path == p.path)).all():
                    if self._blobs.state(base.weights_sha256) == "missing":
                        conn.execute(sa.delete(_B).where(_B.c.name == base.name, ~sa.exists().where(_E.c.base_model == _B.c.name)))
            elif p.kind in ("hash_mismatch", "bad_embedding", "bad_path", "bad_file", "bad_row"):
                self._quarantine_rows(conn, [p.entry_id], p.detail)
            elif p.kind == "check_value":
                sha = conn.execute(sa.select(_E.c.weights_sha256).where(_E.c.id == p.entry_id)).scalar()
                if sha is not None and self._blobs.state(sha) == "ok" and self._blobs.hash_matches(sha):
                    fd = self._blobs.open(sha)
                    try:
                        mapped = MappedWeights(fd, self._blobs.relpath(sha))
                    finally:
                        os.close(fd)
                    digest = check_digest(mapped.view)
                    mapped.close()
                    for table in (_E, _B):
                        conn.execute(sa.update(table).where(table.c.weights_sha256 == sha).values(weights_check=digest))
            elif p.kind == "orphan_file":
                sha = p.path.split("/")[-1].removesuffix(".safetensors")
                if not self._is_referenced(conn, sha):
                    self._blobs.unlink(sha)
            elif p.kind == "temp_file" and is_abandoned_tmp(self._blobs.path(p.path)):
                self._blobs.unlink_scanned(p.path)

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
        usable = [(r.id, v) for r in rows if (v := _row_vector(r.embedding, state.embedding_dim)) is not None]
        ids = index_ids(index)
        order = np.argsort(ids)
        if not np.array_equal(ids[order], np.array([i for i, _ in usable], dtype=np.int64)):
            return Problem("index", "index file holds other entry ids than the database")
        if usable:
            expected = normalize(np.stack([v for _, v in usable]))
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
