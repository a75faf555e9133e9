"""Leases, task ownership and fencing: the SQL both stores run the same way.

A lease is a row ``(name, holder, epoch, expires_at)``: ``dispatcher:<id>``
says a dispatcher is a member of the site, ``truck:<id>`` which dispatcher
may give that truck work. A lease is taken when it is free, expired, or
already the taker's; its ``epoch`` goes up each time it changes holder. A
task row carries its ``owner`` (the dispatcher that may write it), its
``epoch`` (up by one at each claim) and the truck it is on: the one its last
fenced write named, else the one the task names.

A fenced write (:class:`~dispatcher.store.base.Fence`) checks, in its own
transaction, that the task is still the writer's at the writer's epoch and,
when it names a truck, that the writer holds that truck's lease; otherwise
:class:`~dispatcher.store.base.Fenced`. So a dispatcher whose leases expired
(a pause, a cut) cannot assign a truck another one has taken, nor write over
a task another has claimed.

Times are seconds on the store's clock (``now``, given by each store: the
host's for SQLite, the server's for PostgreSQL), so dispatchers on several
hosts need no synchronised clocks. The statements use ``%s`` placeholders;
:func:`sql` turns them into SQLite's ``?``.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Collection, Iterable
from contextlib import AbstractContextManager
from typing import Any, Protocol

from dispatcher.store.base import Fence, Fenced, Lease, StoredTask

__all__ = ["MIGRATION_V2", "OPEN", "Conn", "LeasedStore", "acquire", "check_fence", "claim",
           "leases", "release", "renew", "sql"]

OPEN = "t.status IS NULL OR t.status NOT IN ('done', 'failed')"
"""An open task, over ``tasks t`` (word for word in the stores' partial index)."""

MIGRATION_V2 = (
    "ALTER TABLE tasks ADD COLUMN owner TEXT",           # NULL: a task from before leases
    "ALTER TABLE tasks ADD COLUMN epoch BIGINT NOT NULL DEFAULT 1",
    "ALTER TABLE tasks ADD COLUMN truck_id TEXT",        # the truck it is on, if any
    "ALTER TABLE tasks ADD COLUMN named_truck TEXT",     # the truck the task names, if any
    "ALTER TABLE terrain_updates ADD COLUMN digest TEXT",  # terrain_digest(message)
    "CREATE UNIQUE INDEX terrain_updates_digest ON terrain_updates (digest)",
    """CREATE TABLE leases (
        name TEXT PRIMARY KEY,           -- dispatcher:<id> or truck:<id>
        holder TEXT NOT NULL,
        epoch BIGINT NOT NULL,           -- up by one each time the holder changes
        expires_at DOUBLE PRECISION NOT NULL  -- seconds on the store's clock
    )""",
)
"""Schema 1 -> 2: task ownership, leases, terrain edits known by their digest (a new store
runs schema 1, then these)."""


class Conn(Protocol):
    """What both drivers' connections offer: ``execute`` returning a cursor."""

    def execute(self, query: Any, params: Any = ..., /) -> Any: ...


def sql(statement: str, placeholder: str) -> str:
    """``statement`` with its ``%s`` placeholders as ``placeholder``."""
    return statement if placeholder == "%s" else statement.replace("%s", placeholder)


def _in(values: Collection[str], ph: str) -> str:
    return ", ".join([ph] * len(values))


def acquire(conn: Conn, ph: str, holder: str, names: Iterable[str], ttl_s: float,
            now: float) -> dict[str, int]:
    """Take each lease that is free, expired or ``holder``'s; its epoch for each one taken."""
    taken: dict[str, int] = {}
    statement = sql(
        "INSERT INTO leases (name, holder, epoch, expires_at) VALUES (%s, %s, 1, %s) "
        "ON CONFLICT (name) DO UPDATE SET holder = excluded.holder, "
        "epoch = CASE WHEN leases.holder = excluded.holder THEN leases.epoch "
        "ELSE leases.epoch + 1 END, expires_at = excluded.expires_at "
        "WHERE leases.holder = excluded.holder OR leases.expires_at <= %s RETURNING epoch", ph)
    for name in names:
        row = conn.execute(statement, (name, holder, now + ttl_s, now)).fetchone()
        if row is not None:
            taken[name] = int(row[0])
    return taken


def renew(conn: Conn, ph: str, holder: str, names: Collection[str], ttl_s: float,
          now: float) -> set[str]:
    """Extend ``holder``'s unexpired leases among ``names``; the names renewed.

    An expired lease is not renewed even if nobody took it: others may have acted on
    its expiry (claimed the holder's tasks), so the holder must take it again.
    """
    if not names:
        return set()
    rows = conn.execute(sql(
        f"UPDATE leases SET expires_at = %s WHERE holder = %s AND expires_at > %s "
        f"AND name IN ({_in(names, '%s')}) RETURNING name", ph),
        (now + ttl_s, holder, now, *names)).fetchall()
    return {str(r[0]) for r in rows}


def release(conn: Conn, ph: str, holder: str, names: Collection[str]) -> None:
    """Let ``holder``'s leases among ``names`` expire now (the next taker bumps the epoch)."""
    if names:
        conn.execute(sql(f"UPDATE leases SET expires_at = 0 WHERE holder = %s "
                         f"AND name IN ({_in(names, '%s')})", ph), (holder, *names))


def leases(conn: Conn, now: float) -> list[Lease]:
    """Every lease, with the seconds it has left (0 or less: expired)."""
    rows = conn.execute("SELECT name, holder, epoch, expires_at FROM leases ORDER BY name")
    return [Lease(str(n), str(h), int(e), float(x) - now) for n, h, e, x in rows.fetchall()]


def check_fence(conn: Conn, ph: str, task_id: str, fence: Fence, now: float) -> None:
    """Raise :class:`Fenced` unless the write ``fence`` guards may go ahead (see the module).

    ``KeyError`` for an unknown task id. A task from before leases (no owner) is
    taken by the first fenced write.
    """
    row = conn.execute(sql("SELECT owner, epoch FROM tasks WHERE task_id = %s", ph),
                       (task_id,)).fetchone()
    if row is None:
        raise KeyError(task_id)
    owner, epoch = row[0], int(row[1])
    if owner is not None and (owner, epoch) != (fence.owner, fence.epoch):
        raise Fenced(task_id, f"task {task_id} is {owner}'s at epoch {epoch}, not "
                              f"{fence.owner}'s at {fence.epoch}")
    if fence.truck_id is not None:
        held = conn.execute(sql("SELECT holder FROM leases WHERE name = %s AND expires_at > %s",
                                ph), (f"truck:{fence.truck_id}", now)).fetchone()
        if held is None or held[0] != fence.owner:
            who = "nobody" if held is None else held[0]
            raise Fenced(task_id, f"truck {fence.truck_id}'s lease is {who}'s, not "
                                  f"{fence.owner}'s")
    conn.execute(sql("UPDATE tasks SET owner = %s, truck_id = coalesce(%s, named_truck) "
                     "WHERE task_id = %s", ph), (fence.owner, fence.truck_id, task_id))


def claim(conn: Conn, ph: str, to: str, *, trucks: Collection[str],
          departed: Collection[str]) -> list[str]:
    """Make open tasks ``to``'s, each at the next epoch; their ids, oldest first.

    Claimed: every open task on ``trucks`` (whose leases ``to`` has just
    taken), whoever had it; and those on no truck whose owner is in
    ``departed`` or unknown (a restart names its own id there, which fences an
    older process of the same id).
    """
    on_truck = f"truck_id IN ({_in(trucks, '%s')})" if trucks else "FALSE"
    gone = f" OR owner IN ({_in(departed, '%s')})" if departed else ""
    rows = conn.execute(sql(
        f"UPDATE tasks SET owner = %s, epoch = epoch + 1 WHERE ({OPEN.replace('t.', '')}) "
        f"AND ({on_truck} OR (truck_id IS NULL AND (owner IS NULL{gone}))) "
        "RETURNING seq, task_id", ph), (to, *trucks, *departed)).fetchall()
    return [str(task_id) for _, task_id in sorted(rows)]


class LeasedStore:
    """The lease methods of :class:`~dispatcher.store.base.TaskStore`, written once for both
    stores over four hooks: their placeholder, their write and read transactions, their
    clock (on the connection: the server's for PostgreSQL), and how they read tasks by id."""

    PLACEHOLDER = "%s"

    @abstractmethod
    def _write(self) -> AbstractContextManager[Any]: ...

    @abstractmethod
    def _read(self) -> AbstractContextManager[Any]: ...

    @abstractmethod
    def _clock(self, conn: Any) -> float: ...

    @abstractmethod
    def _tasks_by_id(self, conn: Any, ids: list[str]) -> list[StoredTask]: ...

    def acquire_leases(self, holder: str, names: Iterable[str], ttl_s: float) -> dict[str, int]:
        with self._write() as conn:
            return acquire(conn, self.PLACEHOLDER, holder, names, ttl_s, self._clock(conn))

    def renew_leases(self, holder: str, names: Collection[str], ttl_s: float) -> set[str]:
        with self._write() as conn:
            return renew(conn, self.PLACEHOLDER, holder, names, ttl_s, self._clock(conn))

    def release_leases(self, holder: str, names: Collection[str]) -> None:
        with self._write() as conn:
            release(conn, self.PLACEHOLDER, holder, names)

    def leases(self) -> list[Lease]:
        with self._read() as conn:
            return leases(conn, self._clock(conn))

    def claim_tasks(self, to: str, *, trucks: Collection[str],
                    departed: Collection[str]) -> list[StoredTask]:
        with self._write() as conn:
            ids = claim(conn, self.PLACEHOLDER, to, trucks=trucks, departed=departed)
            return self._tasks_by_id(conn, ids) if ids else []

    def _require_task(self, conn: Any, task_id: str, fence: Fence | None) -> None:
        """KeyError for an unknown task; with a fence, :func:`check_fence`."""
        if fence is not None:
            check_fence(conn, self.PLACEHOLDER, task_id, fence, self._clock(conn))
        elif conn.execute(sql("SELECT 1 FROM tasks WHERE task_id = %s", self.PLACEHOLDER),
                          (task_id,)).fetchone() is None:
            raise KeyError(task_id)
