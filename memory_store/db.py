"""Engines, transactions and schema upgrades for SQLite and PostgreSQL.

Writers serialise on the single ``store_state`` row: SQLite takes its write lock up front
(``BEGIN IMMEDIATE``, so a transaction never has to upgrade a read lock, which is what fails with
"database is locked" regardless of the busy timeout), PostgreSQL locks the row (``FOR UPDATE``).
Transient conflicts that remain are retried with jittered exponential backoff.
"""

from __future__ import annotations

import random
import time
from collections import namedtuple
from typing import Callable, Sequence, TypeVar

import sqlalchemy as sa
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory

import migrations
from memory_store import schema
from memory_store.errors import DatabaseBusyError, SchemaError, StoreNotWritableError

T = TypeVar("T")

BUSY_TIMEOUT_S = 30.0
CONNECT_TIMEOUT_S = 10  # PostgreSQL: seconds to establish a connection (libpq's minimum is 2)
WRITE_ATTEMPTS = 8
_WRITE_OPTION = "memory_store_write"
# PostgreSQL: serialization failure, deadlock, lock not available.
_TRANSIENT_SQLSTATES = {"40001", "40P01", "55P03"}
# Any key unique to this application: held while migrating so that concurrent openers do not race.
_MIGRATION_LOCK_KEY = 0x4D454D53544F5245


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    # Leave transaction control to the "begin" listener below (pysqlite's own would issue a plain BEGIN).
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")  # readers never block the writer, nor it them
    cursor.execute("PRAGMA synchronous=FULL")  # a committed entry survives a power cut
    cursor.execute(f"PRAGMA busy_timeout={int(BUSY_TIMEOUT_S * 1000)}")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.close()


def _sqlite_read_only_pragmas(dbapi_connection, _record) -> None:
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    cursor.execute(f"PRAGMA busy_timeout={int(BUSY_TIMEOUT_S * 1000)}")
    cursor.close()


def _sqlite_begin(conn: sa.Connection) -> None:
    conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get(_WRITE_OPTION) else "BEGIN")


class Database:
    def __init__(self, url: str | sa.URL, read_only: bool = False):
        self.url = sa.make_url(url)
        self.read_only = read_only
        self.is_sqlite = self.url.get_backend_name() == "sqlite"
        if self.is_sqlite:
            self.engine = sa.create_engine(self.url, connect_args={"timeout": BUSY_TIMEOUT_S})
            sa.event.listen(self.engine, "connect", _sqlite_read_only_pragmas if read_only else _sqlite_pragmas)
            sa.event.listen(self.engine, "begin", _sqlite_begin)
        else:
            # A server that accepts and never answers must not hang the store (libpq waits forever otherwise).
            connect_args = {} if "connect_timeout" in self.url.query else {"connect_timeout": CONNECT_TIMEOUT_S}
            self.engine = sa.create_engine(self.url, pool_pre_ping=True, connect_args=connect_args)
        self._write_engine = self.engine.execution_options(**{_WRITE_OPTION: True})
        self._row_type = None  # see generation_and_rows
        self._hot = None

    def read(self, fn: Callable[[sa.Connection], T]) -> T:
        """Run ``fn`` in one read transaction (a consistent snapshot on SQLite)."""
        with self.engine.begin() as conn:
            return fn(conn)

    def write(self, fn: Callable[[sa.Connection], T]) -> T:
        """Run ``fn`` in a write transaction that holds the store's write lock, retrying conflicts.

        ``fn`` may run more than once, so it must not have effects outside the transaction that a
        retry would repeat wrongly.
        """
        if self.read_only:
            raise StoreNotWritableError("the store is read-only (its folder cannot be written): "
                                        "copy it to a writable folder to change it")
        for attempt in range(WRITE_ATTEMPTS):
            try:
                with self._write_engine.begin() as conn:
                    conn.execute(sa.select(schema.store_state.c.id).where(schema.store_state.c.id == 1).with_for_update())
                    return fn(conn)
            except sa.exc.OperationalError as exc:
                if not self._is_transient(exc):
                    raise
                if attempt == WRITE_ATTEMPTS - 1:
                    raise DatabaseBusyError(
                        f"the database stayed busy through {WRITE_ATTEMPTS} attempts ({exc.orig}); "
                        "another process holds a long write transaction"
                    ) from exc
                time.sleep(min(2.0, 0.05 * 2**attempt) * (0.5 + random.random()))
        raise AssertionError("unreachable")

    def _is_transient(self, exc: sa.exc.OperationalError) -> bool:
        if self.is_sqlite:
            message = str(exc.orig).lower()
            return "locked" in message or "busy" in message
        return getattr(exc.orig, "sqlstate", None) in _TRANSIENT_SQLSTATES

    def bump_generation(self, conn: sa.Connection) -> None:
        state = schema.store_state
        conn.execute(sa.update(state).where(state.c.id == 1).values(generation=state.c.generation + 1))

    def generation_and_rows(self, ids: Sequence[int]) -> tuple[int, list]:
        """(the store's generation, the active entry rows among ``ids``) in one snapshot: the hot
        path of every search. On SQLite it runs on the driver's connection directly (SQLAlchemy's
        statement machinery cost several times the queries themselves); the rows are namedtuples
        whose values went through the columns' own result processors, like SQLAlchemy rows."""
        entries, state = schema.entries, schema.store_state
        if not self.is_sqlite:
            def read(conn: sa.Connection):
                generation = conn.execute(sa.select(state.c.generation).where(state.c.id == 1)).scalar_one()
                rows = conn.execute(sa.select(entries).where(entries.c.id.in_(list(ids)), entries.c.quarantined_at.is_(None))).all() if ids else []
                return generation, rows
            return self.read(read)
        if self._row_type is None:
            dialect = self.engine.dialect
            self._row_type = namedtuple("EntryRow", [c.name for c in entries.columns])
            self._processors = [c.type._cached_result_processor(dialect, None) for c in entries.columns]
            self._columns = ", ".join(f'e."{c.name}"' for c in entries.columns)
        if self._hot is None:  # one driver connection kept for the searches of this (single-threaded) store
            self._hot = self.engine.raw_connection()
            self._hot_sql, self._hot_seen = {}, None
        connection = self._hot.dbapi_connection  # straight: the pool's proxy of a cursor costs as much as the query
        if not ids and self._hot_seen is not None:
            # This connection only reads, so an unchanged data_version means that no connection
            # committed anything since the generation was read on it: it is still the generation.
            if connection.execute("PRAGMA data_version").fetchone()[0] == self._hot_seen[0]:
                return self._hot_seen[1], []
        sql = self._hot_sql.get(len(ids))
        if sql is None:
            sql = self._hot_sql[len(ids)] = (
                f"SELECT s.generation, (SELECT data_version FROM pragma_data_version), {self._columns} "
                f"FROM store_state AS s LEFT JOIN entries AS e "
                f"ON e.id IN ({', '.join('?' * len(ids)) or 'NULL'}) AND e.quarantined_at IS NULL WHERE s.id = 1")
            while len(self._hot_sql) > 64:
                self._hot_sql.pop(next(iter(self._hot_sql)))
        # One statement is one snapshot (WAL), so no transaction is needed around it.
        found = connection.execute(sql, tuple(ids)).fetchall()
        generation, version = found[0][0], found[0][1]
        self._hot_seen = (version, int(generation))
        found = [values[2:] for values in found if values[2] is not None]
        processors = self._processors
        rows = [self._row_type(*(value if proc is None else proc(value) for value, proc in zip(values, processors)))
                for values in found]
        return int(generation), rows

    def has_store(self) -> bool:
        """Whether the database holds a memory store (its state table), without creating one."""
        with self.engine.connect() as conn:
            return sa.inspect(conn).has_table(schema.store_state.name)

    def upgrade(self) -> None:
        """Bring the schema to the head revision (a no-op, one read, when it is there already)."""
        script = ScriptDirectory.from_config(migrations.alembic_config())
        head = script.get_current_head()
        with self.engine.connect() as conn:
            current = MigrationContext.configure(conn).get_current_revision()
        if current == head:
            return
        if current is not None and current not in {rev.revision for rev in script.walk_revisions()}:
            raise SchemaError(
                f"the store's schema is at revision {current!r}, which this code does not know "
                f"(its newest is {head!r}): the store was written by a newer agentic-vla; upgrade it"
            )
        # Inside the write lock: two processes opening a new store at once must not both migrate.
        with self._write_engine.begin() as conn:
            if not self.is_sqlite:
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"), {"key": _MIGRATION_LOCK_KEY})
            migrations.upgrade(conn)

    def dispose(self) -> None:
        if self._hot is not None:
            self._hot.close()
            self._hot, self._hot_seen = None, None
        self.engine.dispose()
