"""The PostgreSQL store: one database shared by dispatchers on several machines (psycopg 3).

The same tables as :mod:`dispatcher.store.sqlite`, in the connection's current
schema, with the same encodings: messages as their wire JSON
(:func:`dispatcher.protocol.encode`, a ``BYTEA``), validated again with
:func:`dispatcher.protocol.decode` when read; a route as the bytes that were
sent; a leg's cells in :func:`~dispatcher.store.rows.cells_blob`'s format.
The schema is ``_SCHEMA`` then :data:`~dispatcher.store.leasing.MIGRATION_V2`;
its version is the ``schema_version`` row of the ``meta`` table.

The URL's password (``postgresql://user:PASSWORD@host/db`` or
``?password=...``) is in no log line and no error message: the store names
itself by :func:`display_url`, and a connection error whose text carries the
password has it replaced (and is not chained).
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, suppress
from typing import Any, NoReturn
from urllib.parse import unquote

import psycopg
from psycopg import IsolationLevel
from psycopg.conninfo import conninfo_to_dict
from pydantic import ValidationError

from dispatcher.protocol import HaulTask, TaskStatus, TerrainUpdate, decode, encode
from dispatcher.store.base import (
    LEGS,
    Fence,
    StoredLeg,
    StoredTask,
    StoredTerrainUpdate,
    StoreError,
    TaskStore,
    terrain_digest,
)
from dispatcher.store.leasing import MIGRATION_V2, OPEN, LeasedStore
from dispatcher.store.rows import cells_blob, tasks_of_rows, terrain_updates_of_rows

__all__ = ["CONNECT_TIMEOUT_S", "LOCK_TIMEOUT_S", "SCHEMA_VERSION", "PostgresStore",
           "display_url"]

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
CONNECT_TIMEOUT_S = 10
"""libpq's ``connect_timeout`` unless the URL or ``PGCONNECT_TIMEOUT`` sets one."""
LOCK_TIMEOUT_S = 5.0
"""How long a statement waits for another store's lock (a row, the schema, the edit log)."""

_SCHEMES = ("postgresql://", "postgres://")
_SCHEMA_LOCK = 0x7069_7464  # pg_advisory_xact_lock key ("pitd"): one schema creator at a time
_SCHEMA = (
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE tasks (
        seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,  -- arrival: open_tasks oldest first
        task_id TEXT NOT NULL UNIQUE,
        message BYTEA NOT NULL,          -- the HaulTask's wire JSON
        content TEXT NOT NULL,           -- HaulTask.content_key()
        status TEXT,                     -- the latest status's state, NULL before the first
        last_status BIGINT,
        hauled BOOLEAN NOT NULL DEFAULT FALSE
    )""",
    f"CREATE INDEX tasks_open ON tasks (seq) WHERE {OPEN.replace('t.', '')}",
    """CREATE TABLE statuses (
        seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
        task_id TEXT NOT NULL REFERENCES tasks (task_id),
        message BYTEA NOT NULL           -- the TaskStatus's wire JSON
    )""",
    "ALTER TABLE tasks ADD FOREIGN KEY (last_status) REFERENCES statuses (seq)",
    "CREATE INDEX statuses_task ON statuses (task_id, seq)",
    f"""CREATE TABLE legs (
        route_id TEXT PRIMARY KEY,
        task_id TEXT NOT NULL REFERENCES tasks (task_id),
        leg TEXT NOT NULL CHECK (leg IN {LEGS}),
        revision BIGINT NOT NULL CHECK (revision >= 1),
        terrain_version TEXT NOT NULL,
        goal_col BIGINT NOT NULL, goal_row BIGINT NOT NULL,
        start_col BIGINT NOT NULL, start_row BIGINT NOT NULL,
        profile TEXT NOT NULL,
        eta_s DOUBLE PRECISION NOT NULL,
        cells BYTEA NOT NULL,            -- little-endian int32 (col, row) pairs
        message BYTEA NOT NULL,          -- the latest Route as sent
        done BOOLEAN NOT NULL DEFAULT FALSE
    )""",
    "CREATE INDEX legs_task ON legs (task_id)",
    """CREATE TABLE terrain_updates (
        seq BIGINT PRIMARY KEY,          -- 1, 2, 3 ... in commit order, no gaps (see append)
        message BYTEA NOT NULL,          -- the TerrainUpdate's wire JSON
        version_before TEXT NOT NULL,
        version_after TEXT NOT NULL
    )""",
)
_TASK_SQL = ("SELECT t.task_id, t.message, t.content, s.message, t.hauled, t.owner, "
             "t.epoch FROM tasks t "
             "LEFT JOIN statuses s ON s.seq = t.last_status WHERE ({where}) ORDER BY t.seq")
_LEG_SQL = ("SELECT l.task_id, l.route_id, l.leg, l.revision, l.terrain_version, l.goal_col, "
            "l.goal_row, l.start_col, l.start_row, l.profile, l.eta_s, l.cells, l.message, "
            "l.done FROM tasks t JOIN legs l ON l.task_id = t.task_id WHERE ({where}) "
            "ORDER BY t.seq, CASE l.leg WHEN 'to_origin' THEN 0 ELSE 1 END, "
            'l.route_id COLLATE "C"')  # byte order, as SQLite's
_LEG_COLUMNS = ("route_id", "task_id", "leg", "revision", "terrain_version", "goal_col",
                "goal_row", "start_col", "start_row", "profile", "eta_s", "cells", "message",
                "done")
_PUT_LEG_SQL = (
    f"INSERT INTO legs ({', '.join(_LEG_COLUMNS)}) VALUES ({', '.join(['%s'] * 14)}) "
    "ON CONFLICT (route_id) DO UPDATE SET "
    + ", ".join(f"{c} = excluded.{c}" for c in _LEG_COLUMNS if c not in ("route_id", "task_id"))
    + " WHERE legs.task_id = excluded.task_id RETURNING 1")  # another task's: no row


def display_url(url: str) -> str:
    """``url`` without its password (in the user part or a ``password`` query parameter).

    >>> display_url("postgresql://disp:s3cret@db.pit:5432/mine?sslmode=require&password=x")
    'postgresql://disp@db.pit:5432/mine?sslmode=require'
    """
    scheme, sep, rest = url.partition("://")
    if not sep:
        return "(not a URL)"  # a key=value string would show its password
    netloc, query_sep, query = rest.partition("?")
    hosts, path_sep, path = netloc.partition("/")
    user, at, hostinfo = hosts.rpartition("@")
    netloc = f"{user.partition(':')[0]}@{hostinfo}" if at else hostinfo
    kept = [p for p in query.split("&") if p and p.partition("=")[0] != "password"]
    return (f"{scheme}://{netloc}{path_sep}{path}"
            + (f"{query_sep}{'&'.join(kept)}" if kept else ""))


def _secrets(url: str) -> set[str]:
    """The password(s) in ``url``, as written and percent-decoded (read by hand: it may be bad)."""
    rest = url.partition("://")[2]
    netloc, _, query = rest.partition("?")
    user = netloc.partition("/")[0].rpartition("@")[0]
    found = [user.partition(":")[2]]
    found += [v for k, _, v in (p.partition("=") for p in query.split("&")) if k == "password"]
    return {s for raw in found if raw for s in (raw, unquote(raw))}


class PostgresStore(LeasedStore, TaskStore):
    """A :class:`TaskStore` in a PostgreSQL database; constructing it connects.

    Connecting creates the schema in a database (its current schema) that has
    no tables, or checks the version of an existing one; of several stores
    starting at once on a new database one creates it, the others wait for it
    (a transaction-scoped advisory lock). Use it as a context manager, or call
    :meth:`close`.

    Parameters
    ----------
    url
        ``postgresql://[user[:password]@][host][:port][/dbname][?param=value...]``
        (or ``postgres://``), as libpq reads it; libpq's environment
        (``PGPASSWORD``, ``~/.pgpass``, ``PGSSLMODE`` ...) fills in the rest.

    Raises
    ------
    StoreError
        The server cannot be reached or refuses the login, the database is not
        a pitdispatch store, or its schema is newer than this code knows. The
        message names the server by :func:`display_url`.

    Notes
    -----
    Durability: every public write is one transaction committed before the
    method returns; with the server's default ``synchronous_commit = on`` the
    commit is flushed to the server's WAL, so it survives a crash of this
    process and of the server (a server configured otherwise decides).

    Threads: one connection behind a lock, so any thread may call any method;
    calls are serialised. Several stores (processes, hosts) may share one
    database: :meth:`add_task` is ``INSERT ... ON CONFLICT DO NOTHING`` at
    READ COMMITTED, so of two adding one id exactly one gets None; a leg keeps
    its task in the same statement that replaces it; terrain updates are
    appended under a table lock, so their ``seq`` follows commit order without
    gaps. Reads are REPEATABLE READ, READ ONLY: a task and its legs are from one
    snapshot. A statement waits at most :data:`LOCK_TIMEOUT_S` for another
    store's lock, then fails. A lost connection (a server restart) fails the
    call that finds it lost; the next call connects again. A store is not to be
    used across ``fork``.
    """

    def __init__(self, url: str) -> None:
        if not url.startswith(_SCHEMES):
            raise StoreError(f"a PostgreSQL store URL starts with postgresql://, not "
                             f"{display_url(url)!r}")
        self.url = display_url(url)
        """The URL without its password: how the store names itself."""
        self._conninfo = url
        self._secrets = _secrets(url)
        self._lock = threading.Lock()
        self._conn: psycopg.Connection[Any] | None = self._open()

    def __repr__(self) -> str:
        return f"PostgresStore({self.url!r})"

    # -- opening -----------------------------------------------------------------------------
    def _open(self) -> psycopg.Connection[Any]:
        try:
            defaults: dict[str, Any] = {"application_name": "pitdispatch",
                                        "connect_timeout": CONNECT_TIMEOUT_S}
            given = conninfo_to_dict(self._conninfo)
            env = {"application_name": "PGAPPNAME", "connect_timeout": "PGCONNECT_TIMEOUT"}
            options = {k: v for k, v in defaults.items() if k not in given
                       and env[k] not in os.environ}
            conn = psycopg.connect(self._conninfo, autocommit=False, **options)
        except psycopg.Error as exc:
            self._raise_connect_error(exc)
        try:
            conn.execute(f"SET lock_timeout = {int(LOCK_TIMEOUT_S * 1000)}")
            conn.commit()
            self._check_schema(conn)
        except psycopg.Error as exc:
            conn.close()
            raise StoreError(f"{self.url} is not a usable pitdispatch store: "
                             f"{self._scrub(exc)}") from exc
        except BaseException:
            conn.close()
            raise
        return conn

    def _raise_connect_error(self, exc: psycopg.Error) -> NoReturn:
        """StoreError for a failed connect; not chained when libpq's message has the password."""
        leaked = any(secret in str(e) for e in (exc, exc.__cause__, exc.__context__)
                     if e is not None for secret in self._secrets)
        error = StoreError(f"cannot connect to the store {self.url}: {self._scrub(exc)}")
        if leaked:  # e.g. libpq quoting a malformed URL whole
            raise error from None
        raise error from exc

    def _scrub(self, exc: BaseException) -> str:
        """``exc``'s message on one line, any password in it replaced by ``***``."""
        text = " ".join(str(exc).split()) or type(exc).__name__
        for secret in sorted(self._secrets, key=len, reverse=True):
            text = text.replace(secret, "***")
        return text

    def _check_schema(self, conn: psycopg.Connection[Any]) -> None:
        # one transaction behind an advisory lock: of several stores opening a new database
        # only one creates the schema, and the others then find it
        conn.isolation_level = IsolationLevel.READ_COMMITTED
        try:
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_SCHEMA_LOCK,))
            schema, = _one(conn.execute("SELECT current_schema()"))
            if schema is None:
                raise StoreError(f"{self.url} has no schema to create the store in "
                                 "(the search_path names none that exists)")
            tables = {row[0] for row in conn.execute(
                "SELECT tablename FROM pg_tables WHERE schemaname = current_schema()")}
            if not tables:
                for statement in (*_SCHEMA, *MIGRATION_V2):
                    conn.execute(statement)
                conn.execute("INSERT INTO meta VALUES ('schema_version', %s)",
                             (str(SCHEMA_VERSION),))
                log.info("created the store %s (schema %s, version %d)", self.url, schema,
                         SCHEMA_VERSION)
            elif "meta" not in tables:
                raise StoreError(f"{self.url} is a PostgreSQL database but not a pitdispatch "
                                 f"store (its schema {schema} has tables but no meta table)")
            else:
                self._check_version(conn)
            conn.commit()
        except BaseException:
            with suppress(psycopg.Error):  # the error that got here is the one to report
                conn.rollback()
            raise

    def _check_version(self, conn: psycopg.Connection[Any]) -> None:
        row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        version = int(row[0]) if row is not None and str(row[0]).isdigit() else None
        if version is None:
            raise StoreError(f"{self.url} is not a pitdispatch store (no schema version)")
        if version > SCHEMA_VERSION:
            raise StoreError(f"the store {self.url} has schema version {version}, newer than "
                             f"this pitdispatch's {SCHEMA_VERSION}; upgrade pitdispatch")
        if version == 1:  # leases came in schema 2: the tasks get an owner, an epoch, a truck
            for statement in MIGRATION_V2:
                conn.execute(statement)
            conn.execute("UPDATE meta SET value = %s WHERE key = 'schema_version'",
                         (str(SCHEMA_VERSION),))
            log.info("migrated the store %s from schema 1 to %d", self.url, SCHEMA_VERSION)

    # -- transactions ------------------------------------------------------------------------
    @contextmanager
    def _transaction(self, *, read_only: bool = False) -> Iterator[psycopg.Connection[Any]]:
        """One transaction under the lock; database and decoding errors become StoreError.

        Writes run at READ COMMITTED (each statement sees what others committed before
        it, which ``add_task``'s race needs), reads at REPEATABLE READ, READ ONLY.
        """
        with self._lock:
            conn = self._connection()
            try:
                conn.isolation_level = (IsolationLevel.REPEATABLE_READ if read_only
                                        else IsolationLevel.READ_COMMITTED)
                conn.read_only = read_only
                try:
                    yield conn
                    conn.commit()
                except BaseException:
                    with suppress(psycopg.Error):  # a lost connection: the first error counts
                        conn.rollback()
                    raise
            except (psycopg.Error, ValidationError) as exc:
                raise StoreError(f"the store {self.url}: {self._scrub(exc)}") from exc

    def _connection(self) -> psycopg.Connection[Any]:
        """The open connection (a new one if the last was lost); StoreError once closed.

        If connecting again fails, the lost connection stays, so the next call tries again.
        """
        conn = self._conn
        if conn is None:
            raise StoreError(f"the store {self.url} is closed")
        if conn.broken:
            log.warning("the store %s: the connection was lost; connecting again", self.url)
            fresh = self._open()
            conn.close()
            conn = self._conn = fresh
        return conn

    # -- tasks -----------------------------------------------------------------------------------
    def add_task(self, task: HaulTask, owner: str | None = None) -> StoredTask | None:
        with self._transaction() as conn:
            inserted = conn.execute(
                "INSERT INTO tasks (task_id, message, content, owner, truck_id, named_truck) "
                "VALUES (%s, %s, %s, %s, %s, %s) ON CONFLICT (task_id) DO NOTHING RETURNING seq",
                (task.task_id, encode(task), task.content_key(), owner, task.truck_id,
                 task.truck_id)).fetchone()
        if inserted is not None:
            return None
        # the winner has committed (the insert waited for it): read it in one snapshot
        found = self._read_tasks("t.task_id = %s", (task.task_id,))
        if not found:
            raise StoreError(f"the store {self.url}: task {task.task_id!r} conflicted on "
                             "insert but cannot be read")
        return found[0]

    def record_status(self, status: TaskStatus, *, hauled: bool | None = None,
                      fence: Fence | None = None) -> None:
        with self._transaction() as conn:
            self._require_task(conn, status.task_id, fence)
            seq, = _one(conn.execute(
                "INSERT INTO statuses (task_id, message) VALUES (%s, %s) RETURNING seq",
                (status.task_id, encode(status))))
            conn.execute("UPDATE tasks SET status = %s, last_status = %s, "
                         "hauled = coalesce(%s, hauled) WHERE task_id = %s",
                         (status.status, seq, hauled, status.task_id))

    def put_leg(self, task_id: str, leg: StoredLeg, *, fence: Fence | None = None) -> None:
        with self._transaction() as conn:
            self._require_task(conn, task_id, fence)
            replaced = conn.execute(_PUT_LEG_SQL, (
                leg.route_id, task_id, leg.leg, leg.revision, leg.terrain_version, *leg.goal,
                *leg.start, leg.profile, leg.eta_s, cells_blob(leg.cells), leg.message,
                leg.done)).fetchone()
            if replaced is None:
                owner, = _one(conn.execute("SELECT task_id FROM legs WHERE route_id = %s",
                                           (leg.route_id,)))
                raise ValueError(f"route {leg.route_id!r} is a leg of task {owner!r}, "
                                 f"not of {task_id!r}")

    def leg_done(self, route_id: str, *, fence: Fence | None = None) -> None:
        with self._transaction() as conn:
            row = conn.execute("SELECT task_id FROM legs WHERE route_id = %s",
                               (route_id,)).fetchone()
            if row is None:
                raise KeyError(route_id)
            self._require_task(conn, row[0], fence)
            conn.execute("UPDATE legs SET done = TRUE WHERE route_id = %s", (route_id,))

    def task(self, task_id: str) -> StoredTask | None:
        found = self._read_tasks("t.task_id = %s", (task_id,))
        return found[0] if found else None

    def open_tasks(self) -> list[StoredTask]:
        return self._read_tasks(OPEN, ())

    def history(self, task_id: str) -> list[TaskStatus]:
        with self._transaction(read_only=True) as conn:
            rows = conn.execute("SELECT message FROM statuses WHERE task_id = %s ORDER BY seq",
                                (task_id,)).fetchall()
            return [decode(TaskStatus, message) for (message,) in rows]

    # -- terrain -----------------------------------------------------------------------------
    def add_terrain_update(self, update: TerrainUpdate, version_before: str,
                           version_after: str) -> int | None:
        with self._transaction() as conn:
            # writers one at a time (readers go on): seq = max + 1 is then the commit order,
            # so a reader of terrain_updates(after_seq) never misses one committed late
            conn.execute("LOCK TABLE terrain_updates IN EXCLUSIVE MODE")
            digest = terrain_digest(update)
            known = conn.execute("SELECT seq FROM terrain_updates WHERE digest = %s",
                                 (digest,)).fetchone()
            if known is not None:
                return int(known[0])  # logged by another dispatcher
            last = conn.execute("SELECT version_after FROM terrain_updates "
                                "ORDER BY seq DESC LIMIT 1").fetchone()
            if last is not None and last[0] != version_before:
                return None  # the log has moved on
            seq, = _one(conn.execute(
                "INSERT INTO terrain_updates (seq, message, version_before, version_after, "
                "digest) SELECT coalesce(max(seq), 0) + 1, %s, %s, %s, %s FROM terrain_updates "
                "RETURNING seq", (encode(update), version_before, version_after, digest)))
            return int(seq)

    def terrain_updates(self, after_seq: int = 0) -> list[StoredTerrainUpdate]:
        with self._transaction(read_only=True) as conn:
            rows = conn.execute("SELECT seq, message, version_before, version_after "
                                "FROM terrain_updates WHERE seq > %s ORDER BY seq",
                                (after_seq,)).fetchall()
            return terrain_updates_of_rows(rows)

    def close(self) -> None:
        with self._lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    # -- the hooks of LeasedStore ------------------------------------------------------------
    def _write(self) -> AbstractContextManager[psycopg.Connection[Any]]:
        return self._transaction()

    def _read(self) -> AbstractContextManager[psycopg.Connection[Any]]:
        return self._transaction(read_only=True)

    def _clock(self, conn: psycopg.Connection[Any]) -> float:
        """The server's clock in seconds: leases need one clock for every host."""
        now, = _one(conn.execute("SELECT extract(epoch FROM clock_timestamp())::float8"))
        return float(now)

    def _tasks_by_id(self, conn: psycopg.Connection[Any], ids: list[str]) -> list[StoredTask]:
        return self._tasks(conn, "t.task_id = ANY(%s)", (ids,))

    # -- helpers -----------------------------------------------------------------------------
    def _read_tasks(self, where: str, params: tuple[Any, ...]) -> list[StoredTask]:
        with self._transaction(read_only=True) as conn:
            return self._tasks(conn, where, params)

    @staticmethod
    def _tasks(conn: psycopg.Connection[Any], where: str,
               params: tuple[Any, ...]) -> list[StoredTask]:
        """The tasks matching ``where`` (over ``tasks t``) with their legs, oldest first."""
        legs = conn.execute(_LEG_SQL.format(where=where), params).fetchall()
        return tasks_of_rows(conn.execute(_TASK_SQL.format(where=where), params), legs)


def _one(cur: psycopg.Cursor[Any]) -> tuple[Any, ...]:
    """The one row a statement returns (RETURNING, an aggregate)."""
    row = cur.fetchone()
    assert row is not None, "the statement returns one row"
    return tuple(row)
