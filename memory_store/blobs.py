"""Content-addressed safetensors files: validation, fingerprints, writing and memory-mapped reading.

A file is named by the sha256 of its bytes (``ab/abcdef....safetensors``), so identical weights are
stored once and a file's integrity is checked by hashing it. Files are only ever read through
``safetensors.safe_open``: a store received from someone else cannot execute code (no pickle).
"""

from __future__ import annotations

import hashlib
import json
import os
from contextlib import ExitStack
from pathlib import Path
from typing import Iterator, Mapping

import torch
from safetensors import safe_open
from safetensors.torch import save as safetensors_save

from memory_store.errors import InvalidInputError
from memory_store.fileio import TMP_PREFIX, atomic_write, fsync_dir, sha256_file

SUFFIX = ".safetensors"
FORMAT = "agentic-vla-memory/1"
_HEADER_KEY = "agentic_vla_memory"
# The dtypes safetensors can store (complex128 and the like cannot be written).
_STORABLE_DTYPES = {
    torch.float64, torch.float32, torch.float16, torch.bfloat16, torch.float8_e4m3fn, torch.float8_e5m2,
    torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8, torch.bool,
}


def validate_state_dict(state_dict: object, what: str = "state_dict") -> dict[str, torch.Tensor]:
    """Check that ``state_dict`` is a non-empty ``{str: dense finite CPU-storable tensor}`` mapping.

    Returns detached CPU tensors in the caller's order. Raises ``InvalidInputError`` naming the bad key.
    """
    if not isinstance(state_dict, Mapping):
        raise InvalidInputError(f"{what} must be a mapping of parameter names to torch tensors, got {type(state_dict).__name__}")
    if not state_dict:
        raise InvalidInputError(f"{what} is empty: there are no weights to store")
    tensors: dict[str, torch.Tensor] = {}
    for name, value in state_dict.items():
        if not isinstance(name, str) or not name:
            raise InvalidInputError(f"{what} keys must be non-empty strings, got {name!r}")
        if not isinstance(value, torch.Tensor):
            raise InvalidInputError(f"{what}[{name!r}] is a {type(value).__name__}, expected a torch.Tensor")
        if value.layout != torch.strided or value.is_quantized or value.device.type == "meta":
            raise InvalidInputError(f"{what}[{name!r}] must be a dense tensor with data (layout {value.layout}, device {value.device})")
        if value.dtype not in _STORABLE_DTYPES:
            raise InvalidInputError(f"{what}[{name!r}] has dtype {value.dtype}, which safetensors cannot store; convert it")
        value = value.detach().cpu()
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise InvalidInputError(f"{what}[{name!r}] contains NaN or infinite values")
        tensors[name] = value
    return tensors


def fingerprint(state_dict: Mapping[str, torch.Tensor]) -> str:
    """The architecture fingerprint: sha256 of the sorted (name, shape, dtype) triples."""
    spec = sorted((name, list(t.shape), str(t.dtype).removeprefix("torch.")) for name, t in state_dict.items())
    return hashlib.sha256(json.dumps(spec, separators=(",", ":")).encode()).hexdigest()


def describe(state_dict: Mapping[str, torch.Tensor]) -> tuple[int, str]:
    """(parameter count, comma-separated sorted dtypes) of a state dict."""
    dtypes = sorted({str(t.dtype).removeprefix("torch.") for t in state_dict.values()})
    return sum(t.numel() for t in state_dict.values()), ",".join(dtypes)


def encode(tensors: Mapping[str, torch.Tensor], names: list[str], base: str | None) -> bytes:
    """safetensors bytes of ``tensors``. ``names`` (the full state dict's keys, in order) and ``base``
    go into the header so that the full state dict is rebuilt in the caller's order."""
    seen_storage: set[int] = set()
    flat: dict[str, torch.Tensor] = {}
    for name, t in tensors.items():
        # safetensors refuses tensors that share storage (tied weights) or are not contiguous.
        ptr = t.untyped_storage().data_ptr()
        flat[name] = t.contiguous() if ptr not in seen_storage and t.is_contiguous() else t.clone(memory_format=torch.contiguous_format)
        if t.numel():
            seen_storage.add(ptr)
    # One metadata key: safetensors writes a multi-key metadata map in random order, and the bytes
    # must be deterministic for identical weights to get the same content hash.
    header = json.dumps({"format": FORMAT, "names": names, "base": base}, sort_keys=True)
    return safetensors_save(flat, metadata={_HEADER_KEY: header})


class BlobStore:
    """The weights folder: ``<root>/<first two hex digits>/<sha256>.safetensors``."""

    def __init__(self, root: Path):
        self.root = root

    @staticmethod
    def relpath(sha: str) -> str:
        return f"{sha[:2]}/{sha}{SUFFIX}"

    def path(self, relpath: str) -> Path:
        return self.root / relpath

    def write(self, sha: str, data: bytes) -> None:
        """Write (or rewrite: a corrupt copy is healed) the file holding ``data``, durably."""
        path = self.path(self.relpath(sha))
        if not path.parent.is_dir():
            path.parent.mkdir(parents=True, exist_ok=True)
            fsync_dir(self.root)
        atomic_write(path, data, label="weights")

    def exists(self, relpath: str) -> bool:
        return self.path(relpath).is_file()

    def unlink(self, relpath: str) -> None:
        self.path(relpath).unlink(missing_ok=True)

    def hash_matches(self, relpath: str, sha: str) -> bool:
        return sha256_file(self.path(relpath)) == sha

    def scan(self) -> Iterator[tuple[str, bool]]:
        """Every weights or temporary file under the root as (relative path, is_temporary); the
        temporary files of index writes lie in the root itself."""
        for path in sorted(self.root.glob(TMP_PREFIX + "*")):
            yield path.name, True
        for sub in sorted(p for p in self.root.iterdir() if p.is_dir()):
            for path in sorted(sub.iterdir()):
                rel = f"{sub.name}/{path.name}"
                if path.name.startswith(TMP_PREFIX):
                    yield rel, True
                elif path.name.endswith(SUFFIX):
                    yield rel, False


class WeightsReader:
    """Memory-mapped access to an entry's tensors, falling back to its base model's file for the
    parameters the entry did not store. Use as a context manager (it holds open file handles)."""

    def __init__(self, path: Path, base_path: Path | None):
        self._stack = ExitStack()
        self._own = self._stack.enter_context(safe_open(str(path), framework="pt"))
        self._base = self._stack.enter_context(safe_open(str(base_path), framework="pt")) if base_path else None
        self._own_keys = set(self._own.keys())
        self.names: list[str] = json.loads(self._own.metadata()[_HEADER_KEY])["names"]

    def get(self, name: str) -> torch.Tensor:
        if name in self._own_keys:
            return self._own.get_tensor(name)
        return self._base.get_tensor(name)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {name: self.get(name) for name in self.names}

    def __enter__(self) -> "WeightsReader":
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()
