"""Atomic file writes: temporary file, fsync, rename, directory fsync.

A reader therefore sees either the old file or the complete new one, and after a crash a file is
either fully there or absent; at worst a temporary file is left behind. (The FAISS index skips the
fsyncs: it is rebuilt from the database whenever its checksum fails.) Each writer holds an
exclusive ``flock`` on its temporary file while it exists, which is how ``verify`` tells a temporary
file abandoned by a dead process (lock free) from one a live writer is still filling (lock held).
"""

from __future__ import annotations

import fcntl
import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from memory_store._crash import crash_point

TMP_PREFIX = ".tmp-"


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes | memoryview, label: str, durable: bool = True) -> None:
    """Write ``data`` to ``path`` atomically, and durably unless ``durable`` is False (for a file
    that can be rebuilt and carries its own checksum). ``label`` names the crash points."""
    tmp = path.parent / f"{TMP_PREFIX}{path.name}.{os.getpid()}.{secrets.token_hex(4)}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with os.fdopen(fd, "wb", closefd=False) as f:
            f.write(data)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        crash_point(f"{label}_tmp_written")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        os.close(fd)  # releases the flock
    crash_point(f"{label}_renamed")
    if durable:
        fsync_dir(path.parent)


def is_abandoned_tmp(path: Path) -> bool:
    """True when ``path`` is a temporary file whose writer is gone (nobody holds its lock)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except FileNotFoundError:  # renamed or removed by its writer meanwhile
        return False
    except OSError:  # a symbolic link or worse: not a temporary file of ours
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    finally:
        os.close(fd)
    return True


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive advisory lock between processes on this machine (held until the block ends).
    The lock file is never opened through a symbolic link (one could point anywhere)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
