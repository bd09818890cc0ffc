"""Content-addressed safetensors files: validation, fingerprints, writing and memory-mapped reading.

A file is named by the sha256 of its bytes (``ab/abcdef....safetensors``), so identical weights are
stored once. Every path is derived from a validated sha256, never taken from the database, and
every file is opened below the weights folder without following a symbolic link (``O_NOFOLLOW``
on the sub-folder and the file, regular files only), so a store received from someone else cannot
make the store read, write or delete anything outside its weights folder.

Files are parsed here (the safetensors layout: a length, a JSON header, the tensor bytes), from
one read-only memory map whose bytes are hashed before a tensor made from them is handed out:
the bytes checked are the bytes served. The check is an XXH3-128 digest of the whole file
(``check``, about ten times faster than sha256; see results/memory/) where the database holds
one, else the sha256. No pickle anywhere: a store cannot execute code.
"""

from __future__ import annotations

import errno
import hashlib
import json
import mmap
import os
import re
import stat
import struct
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping

import torch
import xxhash
from safetensors.torch import save as safetensors_save

from memory_store.errors import CorruptEntryError, InvalidInputError, StorageError
from memory_store.fileio import TMP_PREFIX, atomic_write, fsync_dir

SUFFIX = ".safetensors"
FORMAT = "agentic-vla-memory/1"
_HEADER_KEY = "agentic_vla_memory"
_SHA = re.compile(r"[0-9a-f]{64}")
_SUBDIR = re.compile(r"[0-9a-f]{2}")
_POPULATE_FROM = 8 * 2**20
_MAX_HEADER = 100 * 2**20  # a safetensors header larger than this is not one of ours
_OPEN_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC  # NONBLOCK: a FIFO must not hang us
_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
# safetensors dtype codes -> torch dtypes (those _STORABLE_DTYPES can write).
_DTYPES = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "F8_E4M3": torch.float8_e4m3fn, "F8_E5M2": torch.float8_e5m2, "I64": torch.int64, "I32": torch.int32,
    "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8, "BOOL": torch.bool,
}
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
    return _fingerprint((name, list(t.shape), t.dtype) for name, t in state_dict.items())


def _fingerprint(triples) -> str:
    spec = sorted((name, shape, str(dtype).removeprefix("torch.")) for name, shape, dtype in triples)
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


def check_digest(data: bytes | memoryview) -> str:
    """The fast integrity check of a weights file's bytes (hex XXH3-128), kept beside its sha256."""
    return xxhash.xxh3_128_hexdigest(data)


def valid_sha(sha: object) -> bool:
    return isinstance(sha, str) and _SHA.fullmatch(sha) is not None


class BlobStore:
    """The weights folder: ``<root>/<first two hex digits>/<sha256>.safetensors``.

    Methods take a sha256 and derive the path from it; a sha256 that is not 64 lowercase hex
    digits is refused, and a symbolic link or special file where a weights file or its
    sub-folder should be is treated as a foreign file: never followed, read, written or deleted.
    """

    def __init__(self, root: Path):
        self.root = root

    @staticmethod
    def relpath(sha: str) -> str:
        if not valid_sha(sha):
            raise CorruptEntryError(f"{str(sha)[:80]!r} is not a sha256: the store names weights files by their sha256")
        return f"{sha[:2]}/{sha}{SUFFIX}"

    def checked_relpath(self, sha: str, recorded: str, what: str) -> str:
        """The relative path of ``sha``'s file, after checking that the database row records that
        very path (a row pointing anywhere else is damaged or hostile: its path is never used)."""
        relpath = self.relpath(sha)
        if recorded != relpath:
            raise CorruptEntryError(f"{what}: its row names weights path {str(recorded)[:120]!r} instead of {relpath} "
                                    "(a path outside the store's layout is never followed)")
        return relpath

    def path(self, relpath: str) -> Path:
        return self.root / relpath

    @contextmanager
    def _subdir(self, sha: str, create: bool = False) -> Iterator[int]:
        """A descriptor of the sha's sub-folder, opened without following a symbolic link."""
        root = os.open(self.root, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            name = sha[:2]
            try:
                fd = os.open(name, _DIR_FLAGS, dir_fd=root)
            except FileNotFoundError:
                if not create:
                    raise
                try:
                    os.mkdir(name, 0o755, dir_fd=root)
                except FileExistsError:
                    pass
                os.fsync(root)
                fd = os.open(name, _DIR_FLAGS, dir_fd=root)
            except OSError as exc:
                if exc.errno in (errno.ELOOP, errno.ENOTDIR):
                    raise CorruptEntryError(f"weights sub-folder {self.root / name} is a symbolic link or not a folder: "
                                            "it is never followed") from None
                raise
        finally:
            os.close(root)
        try:
            yield fd
        finally:
            os.close(fd)

    def open(self, sha: str) -> int:
        """A read-only descriptor of the regular file holding ``sha`` (CorruptEntryError if it is
        missing, a symbolic link or anything but a regular file)."""
        relpath = self.relpath(sha)
        try:
            with self._subdir(sha) as sub:
                fd = os.open(relpath.split("/")[1], _OPEN_FLAGS, dir_fd=sub)
        except FileNotFoundError:
            raise CorruptEntryError(f"weights file {relpath} is missing") from None
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise CorruptEntryError(f"weights file {relpath} is a symbolic link: it is never followed") from None
            raise CorruptEntryError(f"weights file {relpath} cannot be opened ({exc.strerror})") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise CorruptEntryError(f"weights file {relpath} is not a regular file")
        return fd

    def stat_paths(self, sha: str) -> tuple[str, str]:
        """(the sub-folder's path, the file's path) of ``sha``, for ``lstat``."""
        relpath = self.relpath(sha)
        root = os.fspath(self.root)
        return f"{root}/{sha[:2]}", f"{root}/{relpath}"

    def lstat(self, sha: str, paths: tuple[str, str] | None = None) -> os.stat_result | None:
        """The status of ``sha``'s file (``paths``: its ``stat_paths``), links not followed: None
        unless its sub-folder is a folder and it a regular file (else ``open`` would refuse it)."""
        sub, path = paths or self.stat_paths(sha)
        try:
            if not stat.S_ISDIR(os.lstat(sub).st_mode):
                return None
            status = os.lstat(path)
        except OSError:
            return None
        return status if stat.S_ISREG(status.st_mode) else None

    def state(self, sha: str) -> str:
        """"ok" (a regular file), "missing" or "foreign" (a link, a special file, a bad sha)."""
        try:
            os.close(self.open(sha))
        except CorruptEntryError as exc:
            return "missing" if str(exc).endswith("is missing") else "foreign"
        return "ok"

    def exists(self, sha: str) -> bool:
        return self.state(sha) == "ok"

    def write(self, sha: str, data: bytes) -> None:
        """Write (or rewrite: a corrupt copy is healed) the file holding ``data``, durably."""
        relpath = self.relpath(sha)
        try:
            with self._subdir(sha, create=True):
                pass  # created if needed, and checked not to be a symbolic link
            atomic_write(self.path(relpath), data, label="weights")
        except OSError as exc:
            raise StorageError(f"cannot write weights file {self.path(relpath)}: {exc.strerror or exc}; "
                               "the store is unchanged") from None

    def unlink(self, sha: str) -> None:
        """Remove ``sha``'s file (a symbolic link in its place is removed itself, never its target;
        nothing happens through a sub-folder that is a link)."""
        if not valid_sha(sha):
            return
        try:
            with self._subdir(sha) as sub:
                os.unlink(f"{sha}{SUFFIX}", dir_fd=sub)
        except (FileNotFoundError, CorruptEntryError):
            pass

    def unlink_scanned(self, relpath: str) -> None:
        """Remove a weights or temporary file that ``scan`` found (paths of that shape only)."""
        parts = relpath.split("/")
        if len(parts) == 1 and parts[0].startswith(TMP_PREFIX):
            dir_path, name = self.root, parts[0]
        elif len(parts) == 2 and _SUBDIR.fullmatch(parts[0]) and "/" not in parts[1] and parts[1] not in ("", ".", ".."):
            dir_path, name = self.root / parts[0], parts[1]
            if os.path.islink(dir_path) or not dir_path.is_dir():
                return
        else:
            return
        try:
            fd = os.open(dir_path, _DIR_FLAGS)
        except OSError:
            return
        try:
            os.unlink(name, dir_fd=fd)
        except FileNotFoundError:
            pass
        finally:
            os.close(fd)

    def sha256(self, sha: str) -> str:
        fd = self.open(sha)
        try:
            with os.fdopen(fd, "rb", closefd=False) as f:
                return hashlib.file_digest(f, "sha256").hexdigest()
        finally:
            os.close(fd)

    def hash_matches(self, sha: str) -> bool:
        return self.sha256(sha) == sha

    def scan(self) -> Iterator[tuple[str, str]]:
        """Every file under the root as (relative path, kind): "weights" (a regular file named by a
        sha256 in its sub-folder), "temp" (a temporary file of an interrupted write) or "foreign"
        (anything else: symbolic links, special files, unknown names). Nothing is followed."""
        own = {"index.faiss", "index.faiss.lock"}
        with os.scandir(self.root) as top:
            entries = sorted(top, key=lambda e: e.name)
        for entry in entries:
            if entry.is_dir(follow_symlinks=False) and _SUBDIR.fullmatch(entry.name):
                with os.scandir(entry.path) as sub:
                    for item in sorted(sub, key=lambda e: e.name):
                        rel = f"{entry.name}/{item.name}"
                        regular = item.is_file(follow_symlinks=False)
                        sha = item.name.removesuffix(SUFFIX)
                        if regular and item.name.startswith(TMP_PREFIX):
                            yield rel, "temp"
                        elif regular and item.name.endswith(SUFFIX) and valid_sha(sha) and sha[:2] == entry.name:
                            yield rel, "weights"
                        else:
                            yield rel, "foreign"
            elif entry.name in own and entry.is_file(follow_symlinks=False):
                continue
            elif entry.name.startswith(TMP_PREFIX) and entry.is_file(follow_symlinks=False):
                yield entry.name, "temp"
            else:
                yield entry.name, "foreign"


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: torch.dtype
    shape: tuple[int, ...]
    start: int  # byte offsets in the file
    end: int


class MappedWeights:
    """One weights file, memory-mapped read-only and parsed; its bytes are verified with ``verify``
    (or piece by piece with ``hasher`` in file order) before any tensor made from them is served."""

    def __init__(self, fd: int, relpath: str, sha: str | None = None):
        self.relpath, self.sha = relpath, sha
        st = os.fstat(fd)
        size = st.st_size
        self._identity = (st.st_dev, st.st_ino)
        self._stamp = (size, st.st_mtime_ns, st.st_ctime_ns)
        # A change within one timestamp tick of the stamp would leave it equal: such a file is not trusted by its stamp.
        self._settled = time.time_ns() - max(st.st_mtime_ns, st.st_ctime_ns) > RACY_NS
        if size < 8:
            raise CorruptEntryError(f"weights file {relpath} is truncated ({size} bytes)")
        self.size = size
        # Pre-faulting the page tables pays off for large files only (a small one faults in a few steps).
        populate = getattr(mmap, "MAP_POPULATE", 0) if size >= _POPULATE_FROM else 0
        self._map = mmap.mmap(fd, size, flags=mmap.MAP_SHARED | populate, prot=mmap.PROT_READ)
        self.view = memoryview(self._map)
        self._bytes = None  # the whole map as one uint8 tensor, made on first use
        self.row = None  # the base model's row, when this file is one
        self.kept = False  # kept mapped by its store between reads (see release)
        self.users = 0  # readers of a kept map that have not released it yet
        self.paths = None  # of a kept map: BlobStore.stat_paths
        try:
            layout = _LAYOUTS.get((sha, size)) if sha is not None else None
            self.specs, self.names, self.base, self.data_start = layout or _parse(self.view, relpath)
            self.layout_key = (sha, size) if layout else None  # parsed from a verified file of this content
        except BaseException:
            self.close()
            raise

    def same_file(self, status: os.stat_result | None) -> bool:
        """Whether ``status`` (of the file's path now) is this very file, unchanged since it was
        mapped: same device, inode, size, modification and status-change times. The map then shows
        the bytes the path holds, and the stamp rule of ``known_intact`` applies as to a new map."""
        if status is None or (status.st_dev, status.st_ino) != self._identity \
                or (status.st_size, status.st_mtime_ns, status.st_ctime_ns) != self._stamp:
            return False
        self._settled = time.time_ns() - max(status.st_mtime_ns, status.st_ctime_ns) > RACY_NS
        return True

    def known_intact(self, check: str | None) -> bool:
        """Whether this very file (device, inode) passed ``check`` earlier in this process and has
        not changed since: same size, modification and status-change times."""
        return check is not None and self._settled and _INTACT.get(self._identity) == (*self._stamp, check)

    def verified(self, check: str | None = None) -> None:
        """Record that this file's bytes passed their check: the next file of the same content
        (same sha256 and size) skips parsing its header, and with its ``check`` value this file
        is ``known_intact`` until it changes. Only verified layouts are remembered."""
        if check is not None and self._settled:
            _INTACT[self._identity] = (*self._stamp, check)
            while len(_INTACT) > _INTACT_CACHE:
                _INTACT.pop(next(iter(_INTACT)))
        if self.sha is not None:
            _LAYOUTS[(self.sha, self.size)] = (self.specs, self.names, self.base, self.data_start)
            self.layout_key = (self.sha, self.size)  # its header is now a verified layout too
            while len(_LAYOUTS) > _LAYOUT_CACHE:
                _LAYOUTS.pop(next(iter(_LAYOUTS)))

    def digest_matches(self, sha: str, check: str | None) -> bool:
        """Whether the whole file hashes to ``check`` (XXH3-128), or to ``sha`` without a check value."""
        ok = check_digest(self.view) == check if check is not None else hashlib.sha256(self.view).hexdigest() == sha
        if ok:
            self.verified(check)
        return ok

    def tensor(self, spec: TensorSpec) -> torch.Tensor:
        """A read-only tensor over the mapped bytes (no copy): clone it to keep it past the file."""
        if spec.end == spec.start:
            return torch.empty(spec.shape, dtype=spec.dtype)
        if self._bytes is None:
            with warnings.catch_warnings():  # the buffer is read-only on purpose: the tensor must not be written
                warnings.simplefilter("ignore", UserWarning)
                self._bytes = torch.frombuffer(self._map, dtype=torch.uint8)
        raw = self._bytes[spec.start : spec.end]
        if spec.start % _itemsize(spec.dtype):  # misaligned for its dtype (not written by safetensors): copy
            raw = raw.clone()
        return raw.view(spec.dtype).view(spec.shape)

    def flat(self, spec: TensorSpec) -> torch.Tensor:
        """Tensor ``spec`` as a 1-D read-only view of the mapped bytes. The caller silences torch's
        warning that the buffer is not writable (it is not, on purpose)."""
        count = (spec.end - spec.start) // _itemsize(spec.dtype)
        if count == 0:
            return torch.empty(0, dtype=spec.dtype)
        if spec.start % _itemsize(spec.dtype):
            return self.tensor(spec).reshape(-1)
        return torch.frombuffer(self._map, dtype=spec.dtype, count=count, offset=spec.start)

    def release(self) -> None:
        """A reader is done with the file: close it unless its store keeps it or another reader uses it."""
        self.users = max(0, self.users - 1)
        if not self.kept and not self.users:
            self.close()

    def close(self) -> None:
        self.kept = False
        self._bytes = None
        try:
            self.view.release()
            self._map.close()
        except BufferError:  # a tensor still views it: the map goes with that tensor
            pass


# Files whose bytes passed their check value in this process, by (device, inode): (size, mtime,
# ctime, check value). Any write through the file system moves the ctime, which user code cannot
# set back, so a file with the same stamp holds the bytes that were checked; it is not hashed
# again on later reads in this process (docs/memory.md says what this does not cover).
_INTACT: dict[tuple[int, int], tuple] = {}
_INTACT_CACHE = 4096
# A file changed less than this before it was stamped is hashed on every read: file systems keep
# times in coarse ticks (a few ms on Linux, 2 s on FAT), and a change in the stamp's tick keeps it.
RACY_NS = 2_000_000_000

# Parsed headers of verified files by (sha256, size): content-addressed, so a layout never changes.
_LAYOUTS: dict[tuple[str, int], tuple] = {}
_LAYOUT_FINGERPRINTS: dict[tuple[str, int], str] = {}  # the architecture fingerprints of those layouts
_LAYOUT_CACHE = 256
_ITEMSIZE = {dtype: torch.empty((), dtype=dtype).element_size() for dtype in _DTYPES.values()}


def _itemsize(dtype: torch.dtype) -> int:
    return _ITEMSIZE[dtype]


def _parse(view: memoryview, relpath: str) -> tuple[dict[str, TensorSpec], list[str], str | None, int]:
    """(specs by name, the state dict's names in order, base model name, data offset) of a store
    weights file, or CorruptEntryError saying why it is not one."""
    def bad(why: str) -> CorruptEntryError:
        return CorruptEntryError(f"weights file {relpath} is not a memory-store weights file ({why})")

    (length,) = struct.unpack_from("<Q", view, 0)
    if length > min(_MAX_HEADER, len(view) - 8):
        raise bad("header length out of range")
    try:
        header = json.loads(bytes(view[8 : 8 + length]))
        meta = json.loads(header.pop("__metadata__")[_HEADER_KEY])
        names, base = meta["names"], meta["base"]
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError):
        raise bad(f"no {_HEADER_KEY} header: a plain safetensors file or a damaged one") from None
    if meta.get("format") != FORMAT or not isinstance(names, list) or not all(isinstance(n, str) for n in names) \
            or not (base is None or isinstance(base, str)):
        raise bad("unknown format or malformed names")
    data_start, data_len = 8 + length, len(view) - 8 - length
    specs: dict[str, TensorSpec] = {}
    spans = []
    for name, info in header.items():
        try:
            dtype = _DTYPES[info["dtype"]]
            shape = tuple(int(d) for d in info["shape"])
            start, end = (int(o) for o in info["data_offsets"])
        except (KeyError, TypeError, ValueError):
            raise bad(f"tensor {name[:60]!r} is described wrongly") from None
        numel = 1
        for d in shape:
            if d < 0:
                raise bad(f"tensor {name[:60]!r} has a negative dimension")
            numel *= d
        if not 0 <= start <= end <= data_len or end - start != numel * _itemsize(dtype):
            raise bad(f"tensor {name[:60]!r} has offsets that do not fit its shape or the file")
        specs[name] = TensorSpec(name, dtype, shape, data_start + start, data_start + end)
        spans.append((start, end))
    position = 0
    for start, end in sorted(spans):
        if start != position:
            raise bad("its tensors overlap or leave gaps")
        position = end
    if position != data_len:
        raise bad("bytes after its last tensor")
    if len(set(names)) != len(names) or not set(specs) <= set(names) or (base is None and set(specs) != set(names)):
        raise bad("its tensors do not match its list of names")
    return specs, names, base, data_start


class WeightsReader:
    """The tensors of an entry (its own file, falling back to its base model's file for the
    parameters it did not store), from verified memory maps. Use as a context manager."""

    def __init__(self, own: MappedWeights, base: MappedWeights | None):
        self.own, self.base = own, base
        self._own, self._base = own, base
        self._fingerprint = None
        self.names = own.names
        if own.base is not None and base is None:
            raise CorruptEntryError(f"weights file {own.relpath} needs its base model {own.base!r}")
        if base is not None:
            missing = [n for n in self.names if n not in own.specs and n not in base.specs]
            if missing:
                raise CorruptEntryError(f"weights file {own.relpath} and its base lack {missing[:3]}")

    def fingerprint(self) -> str:
        """The architecture fingerprint of the state dict these files hold, from their headers
        (for a plain file with a remembered layout, remembered with it)."""
        if self._fingerprint is None:
            key = self.own.layout_key if self.base is None else None
            self._fingerprint = _LAYOUT_FINGERPRINTS.get(key) if key is not None else None
            if self._fingerprint is None:
                self._fingerprint = _fingerprint((name, list(spec.shape), spec.dtype)
                                                 for name in self.names for spec in [self.spec(name)[1]])
                if key is not None:
                    _LAYOUT_FINGERPRINTS[key] = self._fingerprint
                    while len(_LAYOUT_FINGERPRINTS) > _LAYOUT_CACHE:
                        _LAYOUT_FINGERPRINTS.pop(next(iter(_LAYOUT_FINGERPRINTS)))
        return self._fingerprint

    def same_layout(self, other: "WeightsReader") -> bool:
        """Whether both are plain files with the same tensors at the same offsets."""
        return (self.base is None and other.base is None and self.own.data_start == other.own.data_start
                and self.own.specs == other.own.specs and self.names == other.names)

    def spec(self, name: str) -> tuple[MappedWeights, TensorSpec]:
        if name in self._own.specs:
            return self._own, self._own.specs[name]
        return self._base, self._base.specs[name]

    def get(self, name: str) -> torch.Tensor:
        """A copy of tensor ``name``."""
        mapped, spec = self.spec(name)
        return mapped.tensor(spec).clone()

    def view(self, name: str) -> torch.Tensor:
        """Tensor ``name`` over the mapped bytes (read-only, no copy)."""
        mapped, spec = self.spec(name)
        return mapped.tensor(spec)

    def flat(self, name: str) -> torch.Tensor:
        """Tensor ``name`` as a 1-D read-only view (see ``MappedWeights.flat``)."""
        mapped, spec = self.spec(name)
        return mapped.flat(spec)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {name: self.get(name) for name in self.names}

    def __enter__(self) -> "WeightsReader":
        return self

    def __exit__(self, *exc) -> None:
        self._own.release()
        if self._base is not None:
            self._base.release()
