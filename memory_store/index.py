"""The FAISS index over entry embeddings and its file.

``IndexIDMap2(IndexFlatIP)`` over L2-normalised vectors: inner product = cosine, ids = entry ids,
exact search. From ``COARSE_FROM`` entries, searches scan a ``CoarseIndex`` of 8-bit codes first, kept
in memory only, whose re-ranked answer is used only where it is provably the exact one. The file starts with a header (magic, generation, count, dim, sha256 of the payload)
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


def search(index: faiss.Index, units: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``index.search(units, k)`` of query rows of the index's dimension, through FAISS's own C++
    call: the Python wrapper's checks and conversions cost as much as a small index's scan."""
    units = np.ascontiguousarray(units, dtype=np.float32)
    n = units.shape[0]
    cosines, ids = np.empty((n, k), dtype=np.float32), np.empty((n, k), dtype=np.int64)
    index.search_c(n, faiss.swig_ptr(units), k, faiss.swig_ptr(cosines), faiss.swig_ptr(ids))
    return cosines, ids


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


# Below this many entries the exact scan is as fast as the compressed one (its matrix stays in the caches).
COARSE_FROM = 4096
_SLACK = 1e-4  # float32 rounding of a 384-term dot product of unit vectors is below 3e-5


class CoarseIndex:
    """A certified first pass for the exact index: 8-bit scalar-quantized codes of the same vectors
    (a quarter of the bytes to scan), re-ranked exactly.

    ``reconstruction_error[i]`` is the largest |x_i - decode(code(x))_i| over the stored vectors, so
    an approximate inner product is within ``eps(q) = sum_i |q_i| err_i`` of the exact one. The exact
    top k among the ``m`` best approximate candidates is the exact top k of the whole index when
    its k-th cosine is at least the m-th approximate score plus ``eps``: no other vector can then
    reach it. Otherwise ``search`` returns None and the caller scans exactly.
    """

    def __init__(self, index: faiss.IndexIDMap2):
        self._exact = index.index  # rows are re-ranked from the exact index's own vectors, by position
        self.ids = index_ids(index)
        dim = index.d
        self._codes = faiss.IndexScalarQuantizer(dim, faiss.ScalarQuantizer.QT_8bit, faiss.METRIC_INNER_PRODUCT)
        error = np.zeros(dim, dtype=np.float64)
        # In chunks (100k x 384 floats would be 150 MB at once). The quantizer's training is each
        # dimension's min and max (faiss's default range), so the chunks' minima and maxima suffice.
        n = len(self.ids)
        starts = range(0, n, 8192)

        def block(start: int) -> np.ndarray:
            return self._exact.reconstruct_n(start, min(8192, n - start))

        lows, highs = zip(*((b.min(axis=0), b.max(axis=0)) for b in map(block, starts)))
        self._codes.train(np.stack(lows + highs))
        for start in starts:
            vectors = block(start)
            self._codes.add(vectors)
            decoded = self._codes.sa_decode(self._codes.sa_encode(vectors))
            np.maximum(error, np.abs(decoded - vectors).max(axis=0), out=error)
        self.reconstruction_error = error

    @property
    def ntotal(self) -> int:
        return len(self.ids)

    def search(self, unit: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(cosines, ids) of the exact k nearest to the unit query ``unit`` (shape (1, d)), or None
        when the candidates cannot be certified to contain them."""
        total = self.ntotal
        m = min(total, max(32, 8 * k))
        if m >= total:
            return None
        approx, rows = self._codes.search(unit, m)
        rows = rows[0]
        exact = self._exact.reconstruct_batch(rows) @ unit[0]
        order = np.argsort(-exact, kind="stable")[:k]
        eps = float(np.abs(unit[0]).astype(np.float64) @ self.reconstruction_error) + _SLACK
        if exact[order[-1]] < float(approx[0, -1]) + eps:
            return None
        return exact[order][None, :], self.ids[rows[order]][None, :]
