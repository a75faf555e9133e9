"""The SQLite store: one file, ``<data_dir>/pitdispatch.sqlite3``, in WAL mode.

Messages (HaulTask, TaskStatus, TerrainUpdate) are kept as their wire JSON
(:func:`dispatcher.protocol.encode`) and validated again with
:func:`dispatcher.protocol.decode` when read; a route as the bytes that were
sent. A leg's cells are a BLOB of little-endian int32 ``(col, row)`` pairs,
start to goal: 8 bytes a cell. The schema is ``_SCHEMA`` then
:data:`~dispatcher.store.leasing.MIGRATION_V2`; its version is the
``schema_version`` row of the ``meta`` table.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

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

__all__ = ["BUSY_TIMEOUT_S", "SCHEMA_VERSION", "STORE_FILE", "SqliteStore", "open_store"]

log = logging.getLogger(__name__)

STORE_FILE = "pitdispatch.sqlite3"
"""The store's file name inside the data directory (with ``-wal`` and ``-shm`` beside it)."""
SCHEMA_VERSION = 2
BUSY_TIMEOUT_S = 5.0
"""How long a write waits for another connection's write transaction to end."""

_SCHEMA = (  # statements, one by one: executescript would commit the transaction first
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE tasks (
        seq INTEGER PRIMARY KEY,         -- order of arrival: open_tasks is oldest first
        task_id TEXT NOT NULL UNIQUE,
        message BLOB NOT NULL,           -- the HaulTask's wire JSON
        content TEXT NOT NULL,           -- HaulTask.content_key()
        status TEXT,                     -- the latest status's state, NULL before the first
        last_status INTEGER REFERENCES statuses (seq),
        hauled INTEGER NOT NULL DEFAULT 0
    )""",
    f"CREATE INDEX tasks_open ON tasks (seq) WHERE {OPEN.replace('t.', '')}",
    """CREATE TABLE statuses (
        seq INTEGER PRIMARY KEY,
        task_id TEXT NOT NULL REFERENCES tasks (task_id),
        message BLOB NOT NULL            -- the TaskStatus's wire JSON
    )""",
    "CREATE INDEX statuses_task ON statuses (task_id, seq)",
    f"""CREATE TABLE legs (
        route_id TEXT PRIMARY KEY,
        task_id TEXT NOT NULL REFERENCES tasks (task_id),
        leg TEXT NOT NULL CHECK (leg IN {LEGS}),
        revision INTEGER NOT NULL CHECK (revision >= 1),
        terrain_version TEXT NOT NULL,
        goal_col INTEGER NOT NULL, goal_row INTEGER NOT NULL,
        start_col INTEGER NOT NULL, start_row INTEGER NOT NULL,
        profile TEXT NOT NULL,
        eta_s REAL NOT NULL,
        cells BLOB NOT NULL,             -- little-endian int32 (col, row) pairs
        message BLOB NOT NULL,           -- the latest Route as sent
        done INTEGER NOT NULL DEFAULT 0
    )""",
    "CREATE INDEX legs_task ON legs (task_id)",
    """CREATE TABLE terrain_updates (
        seq INTEGER PRIMARY KEY,         -- 1, 2, 3 ... (never deleted, so never reused)
        message BLOB NOT NULL,           -- the TerrainUpdate's wire JSON
        version_before TEXT NOT NULL,
        version_after TEXT NOT NULL
    )""",
)
_TASK_SQL = ("SELECT t.task_id, t.message, t.content, s.message, t.hauled, t.owner, "
             "t.epoch FROM tasks t "
             "LEFT JOIN statuses s ON s.seq = t.last_status WHERE {where} ORDER BY t.seq")
_LEG_SQL = ("SELECT l.task_id, l.route_id, l.leg, l.revision, l.terrain_version, l.goal_col, "
            "l.goal_row, l.start_col, l.start_row, l.profile, l.eta_s, l.cells, l.message, "
            "l.done FROM tasks t CROSS JOIN legs l ON l.task_id = t.task_id WHERE {where} "
            "ORDER BY t.seq, CASE l.leg WHEN 'to_origin' THEN 0 ELSE 1 END, l.route_id")
# CROSS JOIN: SQLite then reads the tasks first (by the index that ``where`` uses), never every leg


def open_store(data_dir: str | os.PathLike[str]) -> SqliteStore:
    """Open (creating it and the directory if missing) the store ``data_dir/pitdispatch.sqlite3``.

    Raises
    ------
    StoreError
        The directory cannot be made, or the file is not a store of this schema.
    """
    directory = Path(data_dir)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"cannot create the store's directory {directory}: {exc}") from exc
    return SqliteStore(directory / STORE_FILE)


def _wal(conn: sqlite3.Connection) -> str:
    """Put the file in WAL mode; the journal mode it is in after.

    Setting the mode takes a lock that the busy timeout does not wait for: a
    store opening a new file while another creates it retries, for at most
    :data:`BUSY_TIMEOUT_S`.
    """
    deadline = time.monotonic() + BUSY_TIMEOUT_S
    while True:
        try:
            return str(conn.execute("PRAGMA journal_mode = WAL").fetchone()[0])
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() >= deadline:
                raise
            time.sleep(0.01)  # bounded retry of a lock with no wait of its own


class SqliteStore(LeasedStore, TaskStore):
    """A :class:`TaskStore` in one SQLite file; constructing it opens the file.

    Opening sets WAL mode, ``synchronous=NORMAL``, foreign keys and a busy
    timeout, then creates the schema in a new (or empty) file or checks the
    version of an existing one. Use it as a context manager, or call :meth:`close`.

    Parameters
    ----------
    path
        The database file. Its directory must exist and be writable (SQLite
        keeps ``-wal`` and ``-shm`` files beside it).

    Raises
    ------
    StoreError
        The file cannot be opened, is not a pitdispatch store, or has a schema
        newer than this code knows.

    Notes
    -----
    Durability: with WAL and ``synchronous=NORMAL`` a commit writes the
    transaction to the WAL file (to the OS, without waiting for the disk)
    before the method returns, so it survives a crash of the process (kill -9,
    an abort); on a power cut or an OS crash the last transactions before it
    may be lost, never the file's consistency (the WAL is synced at checkpoints).

    Threads: one connection (``check_same_thread=False``) behind a lock, so any
    thread may call any method; calls are serialised. Several stores (in this
    process, other processes on the host) may open one file: writes start with
    ``BEGIN IMMEDIATE`` and wait up to :data:`BUSY_TIMEOUT_S` for each other.
    A store is not to be used across ``fork``; the file is not for a network
    filesystem (WAL needs shared memory between the processes).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection | None = self._open()

    def __repr__(self) -> str:
        return f"SqliteStore({str(self.path)!r})"

    # -- opening -----------------------------------------------------------------------------
    def _open(self) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                   check_same_thread=False)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open the store {self.path}: {exc}") from exc
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            conn.execute("PRAGMA foreign_keys = ON")
            mode = _wal(conn)
            if mode != "wal":
                raise StoreError(f"the store {self.path} cannot be put in WAL mode "
                                 f"(journal mode {mode!r})")
            conn.execute("PRAGMA synchronous = NORMAL")
            self._check_schema(conn)
        except sqlite3.Error as exc:
            conn.close()
            raise StoreError(f"{self.path} is not a usable pitdispatch store: {exc}") from exc
        except BaseException:
            conn.close()
            raise
        return conn

    def _check_schema(self, conn: sqlite3.Connection) -> None:
        # one transaction, so of two processes opening a new file only one creates the schema
        conn.execute("BEGIN IMMEDIATE")
        try:
            tables = {row[0] for row in conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table'")}
            if not tables:
                for statement in (*_SCHEMA, *MIGRATION_V2):
                    conn.execute(statement)
                conn.execute("INSERT INTO meta VALUES ('schema_version', ?)",
                             (str(SCHEMA_VERSION),))
                log.info("created the store %s (schema %d)", self.path, SCHEMA_VERSION)
            elif "meta" not in tables:
                raise StoreError(f"{self.path} is an SQLite database but not a pitdispatch "
                                 "store (it has no meta table)")
            else:
                self._check_version(conn)
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise

    def _check_version(self, conn: sqlite3.Connection) -> None:
        row = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        version = int(row[0]) if row is not None and str(row[0]).isdigit() else None
        if version is None:
            raise StoreError(f"{self.path} is not a pitdispatch store (no schema version)")
        if version > SCHEMA_VERSION:
            raise StoreError(f"the store {self.path} has schema version {version}, newer than "
                             f"this pitdispatch's {SCHEMA_VERSION}; upgrade pitdispatch")
        if version == 1:  # leases came in schema 2: the tasks get an owner, an epoch, a truck
            for statement in MIGRATION_V2:
                conn.execute(statement)
            conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'",
                         (str(SCHEMA_VERSION),))
            log.info("migrated the store %s from schema 1 to %d", self.path, SCHEMA_VERSION)

    # -- transactions ------------------------------------------------------------------------
    @contextmanager
    def _transaction(self, begin: str) -> Iterator[sqlite3.Connection]:
        """One transaction under the lock; database and decoding errors become StoreError."""
        with self._lock:
            conn = self._conn
            if conn is None:
                raise StoreError(f"the store {self.path} is closed")
            try:
                conn.execute(begin)
                try:
                    yield conn
                    conn.execute("COMMIT")
                except BaseException:
                    if conn.in_transaction:
                        conn.execute("ROLLBACK")
                    raise
            except (sqlite3.Error, ValidationError) as exc:
                raise StoreError(f"the store {self.path}: {exc}") from exc

    # -- tasks -----------------------------------------------------------------------------------
    def add_task(self, task: HaulTask, owner: str | None = None) -> StoredTask | None:
        with self._transaction("BEGIN IMMEDIATE") as conn:
            cur = conn.execute(
                "INSERT INTO tasks (task_id, message, content, owner, truck_id, named_truck) "
                "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (task_id) DO NOTHING",
                (task.task_id, encode(task), task.content_key(), owner, task.truck_id,
                 task.truck_id))
            if cur.rowcount == 1:
                return None
            return self._tasks(conn, "t.task_id = ?", (task.task_id,))[0]

    def record_status(self, status: TaskStatus, *, hauled: bool | None = None,
                      fence: Fence | None = None) -> None:
        with self._transaction("BEGIN IMMEDIATE") as conn:
            self._require_task(conn, status.task_id, fence)
            seq = conn.execute("INSERT INTO statuses (task_id, message) VALUES (?, ?)",
                               (status.task_id, encode(status))).lastrowid
            conn.execute("UPDATE tasks SET status = ?, last_status = ?, "
                         "hauled = coalesce(?, hauled) WHERE task_id = ?",
                         (status.status, seq, hauled, status.task_id))

    def put_leg(self, task_id: str, leg: StoredLeg, *, fence: Fence | None = None) -> None:
        with self._transaction("BEGIN IMMEDIATE") as conn:
            self._require_task(conn, task_id, fence)
            row = conn.execute("SELECT task_id FROM legs WHERE route_id = ?",
                               (leg.route_id,)).fetchone()
            if row is not None and row[0] != task_id:
                raise ValueError(f"route {leg.route_id!r} is a leg of task {row[0]!r}, "
                                 f"not of {task_id!r}")
            conn.execute(
                "INSERT INTO legs (route_id, task_id, leg, revision, terrain_version, goal_col, "
                "goal_row, start_col, start_row, profile, eta_s, cells, message, done) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (route_id) DO UPDATE SET leg = excluded.leg, "
                "revision = excluded.revision, terrain_version = excluded.terrain_version, "
                "goal_col = excluded.goal_col, goal_row = excluded.goal_row, "
                "start_col = excluded.start_col, start_row = excluded.start_row, "
                "profile = excluded.profile, eta_s = excluded.eta_s, cells = excluded.cells, "
                "message = excluded.message, done = excluded.done",
                (leg.route_id, task_id, leg.leg, leg.revision, leg.terrain_version, *leg.goal,
                 *leg.start, leg.profile, leg.eta_s, cells_blob(leg.cells), leg.message,
                 leg.done))

    def leg_done(self, route_id: str, *, fence: Fence | None = None) -> None:
        with self._transaction("BEGIN IMMEDIATE") as conn:
            row = conn.execute("SELECT task_id FROM legs WHERE route_id = ?",
                               (route_id,)).fetchone()
            if row is None:
                raise KeyError(route_id)
            self._require_task(conn, row[0], fence)
            conn.execute("UPDATE legs SET done = 1 WHERE route_id = ?", (route_id,))

    def task(self, task_id: str) -> StoredTask | None:
        with self._transaction("BEGIN") as conn:
            found = self._tasks(conn, "t.task_id = ?", (task_id,))
        return found[0] if found else None

    def open_tasks(self) -> list[StoredTask]:
        with self._transaction("BEGIN") as conn:
            return self._tasks(conn, OPEN, ())

    def history(self, task_id: str) -> list[TaskStatus]:
        with self._transaction("BEGIN") as conn:
            rows = conn.execute("SELECT message FROM statuses WHERE task_id = ? ORDER BY seq",
                                (task_id,)).fetchall()
            return [decode(TaskStatus, message) for (message,) in rows]

    # -- terrain -----------------------------------------------------------------------------
    def add_terrain_update(self, update: TerrainUpdate, version_before: str,
                           version_after: str) -> int | None:
        digest = terrain_digest(update)
        with self._transaction("BEGIN IMMEDIATE") as conn:
            known = conn.execute("SELECT seq FROM terrain_updates WHERE digest = ?",
                                 (digest,)).fetchone()
            if known is not None:
                return int(known[0])  # logged by another dispatcher
            last = conn.execute("SELECT version_after FROM terrain_updates "
                                "ORDER BY seq DESC LIMIT 1").fetchone()
            if last is not None and last[0] != version_before:
                return None  # the log has moved on
            cur = conn.execute("INSERT INTO terrain_updates (message, version_before, "
                               "version_after, digest) VALUES (?, ?, ?, ?)",
                               (encode(update), version_before, version_after, digest))
            assert cur.lastrowid is not None
            return cur.lastrowid

    def terrain_updates(self, after_seq: int = 0) -> list[StoredTerrainUpdate]:
        with self._transaction("BEGIN") as conn:
            rows = conn.execute("SELECT seq, message, version_before, version_after "
                                "FROM terrain_updates WHERE seq > ? ORDER BY seq",
                                (after_seq,)).fetchall()
            return terrain_updates_of_rows(rows)

    def close(self) -> None:
        with self._lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    # -- the hooks of LeasedStore ------------------------------------------------------------
    PLACEHOLDER = "?"

    def _write(self) -> AbstractContextManager[sqlite3.Connection]:
        return self._transaction("BEGIN IMMEDIATE")

    def _read(self) -> AbstractContextManager[sqlite3.Connection]:
        return self._transaction("BEGIN")

    def _clock(self, conn: sqlite3.Connection) -> float:
        return time.time()  # one host: the file is never on a network filesystem

    def _tasks_by_id(self, conn: sqlite3.Connection, ids: list[str]) -> list[StoredTask]:
        return self._tasks(conn, f"t.task_id IN ({', '.join('?' * len(ids))})", tuple(ids))

    # -- helpers -----------------------------------------------------------------------------
    @staticmethod
    def _tasks(conn: sqlite3.Connection, where: str, params: tuple[Any, ...]) -> list[StoredTask]:
        """The tasks matching ``where`` (over ``tasks t``) with their legs, oldest first."""
        legs = conn.execute(_LEG_SQL.format(where=where), params).fetchall()
        return tasks_of_rows(conn.execute(_TASK_SQL.format(where=where), params), legs)
