"""The FAISS index over entry embeddings and its file.

``IndexIDMap2(IndexFlatIP)`` over L2-normalised vectors: inner product = cosine, ids = entry ids,
exact search. The file starts with a header (magic, generation, count, dim, sha256 of the payload)
followed by ``faiss.serialize_index``; a file that fails any check is treated as missing, because
the database, not this file, is the source of truth.
"""

from __future__ import annotations

import hashlib
import os
import stat
import struct
from pathlib import Path

import faiss
import numpy as np

from memory_store.fileio import atomic_write, file_lock

_MAGIC = b"AVMEMIX1"
_HEADER = struct.Struct("<8sQQI32s")


class IndexFileError(Exception):
    """The index file is missing or unusable; the message says why."""


def normalize(vectors: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm, float32. One function, so stored and query vectors agree bit for bit."""
    vectors = np.asarray(vectors, dtype=np.float32)
    # What np.linalg.norm(axis=1) computes (the root of add.reduce of the squares), without its Python overhead.
    return vectors / np.sqrt(np.add.reduce(vectors * vectors, axis=1, keepdims=True))


def empty_index(dim: int) -> faiss.IndexIDMap2:
    return faiss.IndexIDMap2(faiss.IndexFlatIP(dim))


def index_ids(index: faiss.IndexIDMap2) -> np.ndarray:
    return faiss.vector_to_array(index.id_map).astype(np.int64)


def index_vectors(index: faiss.IndexIDMap2) -> np.ndarray:
    """The stored vectors, row-aligned with ``index_ids``."""
    return index.index.reconstruct_n(0, index.ntotal)


class IndexFile:
    def __init__(self, path: Path):
        self.path = path
        self.lock_path = path.with_name(path.name + ".lock")

    def locked(self):
        """Held while an index is rebuilt and written, so that two processes do not interleave."""
        return file_lock(self.lock_path)

    def _read(self, size: int | None = None) -> bytes:
        """The file's bytes (the first ``size`` of them), never through a symbolic link or from
        anything but a regular file. Raises IndexFileError."""
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
        except FileNotFoundError:
            raise IndexFileError("missing") from None
        except OSError as exc:
            raise IndexFileError(f"cannot be opened ({exc.strerror}; a symbolic link is never followed)") from None
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise IndexFileError("not a regular file")
            with os.fdopen(fd, "rb", closefd=False) as f:
                return f.read() if size is None else f.read(size)
        finally:
            os.close(fd)

    def peek_generation(self) -> int | None:
        """The generation in the file's header (unchecked), or None without a readable header."""
        try:
            header = self._read(_HEADER.size)
        except IndexFileError:
            return None
        if len(header) < _HEADER.size or header[:8] != _MAGIC:
            return None
        return _HEADER.unpack(header)[1]

    def load(self) -> tuple[faiss.IndexIDMap2, int]:
        """(index, generation) read from the file. Raises ``IndexFileError`` if unusable."""
        data = self._read()
        if len(data) < _HEADER.size:
            raise IndexFileError("truncated header")
        magic, generation, count, dim, digest = _HEADER.unpack_from(data)
        payload = memoryview(data)[_HEADER.size :]
        if magic != _MAGIC:
            raise IndexFileError("not a memory-store index file")
        if hashlib.sha256(payload).digest() != digest:
            raise IndexFileError("checksum mismatch")
        try:
            index = faiss.deserialize_index(np.frombuffer(payload, dtype=np.uint8))
        except RuntimeError as exc:
            raise IndexFileError(f"FAISS cannot read it ({exc})") from exc
        if not isinstance(index, faiss.IndexIDMap2) or index.ntotal != count or index.d != dim:
            raise IndexFileError("header does not match content")
        return index, generation

    def save(self, index: faiss.IndexIDMap2, generation: int) -> None:
        payload = faiss.serialize_index(index).tobytes()
        header = _HEADER.pack(_MAGIC, generation, index.ntotal, index.d, hashlib.sha256(payload).digest())
        # Not fsynced: the index is derived from the database, and a file torn by a power cut fails
        # its checksum and is rebuilt. Syncing 150 MB per insert at 100k entries would cost seconds.
        atomic_write(self.path, header + payload, label="index", durable=False)
