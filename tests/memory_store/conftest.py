"""Fixtures: a store location per backend (a SQLite folder, or a database on a real PostgreSQL server).

The PostgreSQL server is, in order: the one at ``$AGENTIC_VLA_TEST_POSTGRES_URL``; a throwaway
cluster started from the Debian binaries (``/usr/lib/postgresql/*/bin``) in a temporary folder for
the session; otherwise the PostgreSQL tests are skipped with the reason.
"""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest
import sqlalchemy as sa

from memory_store import MemoryStore


POSTGRES_URL_ENV = "AGENTIC_VLA_TEST_POSTGRES_URL"


@dataclass
class StoreLocation:
    """Where a test's store lives: a folder, or a database URL plus a weights folder."""

    target: str
    weights_dir: str | None

    def open(self, **kwargs) -> MemoryStore:
        return MemoryStore(self.target, self.weights_dir, **kwargs)

    @property
    def cli_args(self) -> list[str]:
        return [self.target] + ([self.weights_dir] if self.weights_dir else [])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_cluster(workdir: Path) -> tuple[str, list[str], Path]:
    """initdb + pg_ctl start as the ``postgres`` user; returns (url, runner prefix, bindir)."""
    initdbs = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not initdbs:
        pytest.skip(f"PostgreSQL tests skipped: no server binaries (apt-get install postgresql) and ${POSTGRES_URL_ENV} unset")
    bindir = Path(initdbs[-1]).parent
    runner: list[str] = []
    if os.geteuid() == 0:  # initdb refuses to run as root
        try:
            shutil.chown(workdir, "postgres", "postgres")
        except LookupError:
            pytest.skip("PostgreSQL tests skipped: running as root and there is no 'postgres' user to own the cluster")
        runner = ["runuser", "-u", "postgres", "--"]
    data = workdir / "data"
    port = _free_port()
    options = f"-p {port} -k {workdir} -c listen_addresses=127.0.0.1 -c fsync=off"
    for cmd in (
        [str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync"],
        [str(bindir / "pg_ctl"), "-D", str(data), "-l", str(workdir / "server.log"), "-w", "-o", options, "start"],
    ):
        done = subprocess.run(runner + cmd, capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"PostgreSQL tests skipped: {Path(cmd[0]).name} failed: {done.stderr.strip() or done.stdout.strip()}")
    return f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres", runner, bindir


@pytest.fixture(scope="session")
def postgres_server():
    """URL of a PostgreSQL server's maintenance database, on which test databases are created."""
    url = os.environ.get(POSTGRES_URL_ENV)
    if url:
        yield url
        return
    workdir = Path(tempfile.mkdtemp(prefix="memstore-pg-"))
    try:
        url, runner, bindir = _start_cluster(workdir)
        try:
            yield url
        finally:
            subprocess.run(runner + [str(bindir / "pg_ctl"), "-D", str(workdir / "data"), "-m", "immediate", "stop"], capture_output=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgresql"])
def location(request, tmp_path):
    """A fresh store location on each backend."""
    if request.param == "sqlite":
        yield StoreLocation(str(tmp_path / "store"), None)
        return
    server = sa.make_url(request.getfixturevalue("postgres_server"))
    name = f"memtest_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(server, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    yield StoreLocation(server.set(database=name).render_as_string(hide_password=False), str(tmp_path / "weights"))
    with admin.connect() as conn:
        conn.exec_driver_sql(f'DROP DATABASE "{name}" WITH (FORCE)')
    admin.dispose()


@pytest.fixture
def sqlite_location(tmp_path):
    return StoreLocation(str(tmp_path / "store"), None)


@pytest.fixture
def store(location):
    s = location.open()
    yield s
    s.close()
