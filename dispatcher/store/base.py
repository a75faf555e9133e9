"""The store seam: what the dispatcher writes before it acknowledges, and reads on restart.

::

    TaskStore                  add_task / record_status / put_leg / leg_done / task /
    │                          open_tasks / history / add_terrain_update / terrain_updates /
    │                          acquire_leases / renew_leases / release_leases / leases /
    │                          claim_tasks
    ├── SqliteStore            one SQLite file in WAL mode (dispatcher.store.sqlite)
    └── PostgresStore          one PostgreSQL database (dispatcher.store.postgres)

    StoreError                 the store cannot be opened or used (names the file or server)
    Fenced                     a fenced write refused: the task or its truck is another's

A write returns only once it is durable across a crash of the process, so the
service may acknowledge what it has written. An unknown task or route id is a
``KeyError``, a leg that is not a leg a ``ValueError``; everything the database
itself raises becomes :class:`StoreError` at the implementation's boundary.
"""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from collections.abc import Collection, Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from dispatcher.errors import Unavailable
from dispatcher.protocol import HaulTask, TaskStatus, TerrainUpdate, encode

__all__ = ["LEGS", "Cell", "Fence", "Fenced", "Lease", "StoreError", "StoredLeg", "StoredTask",
           "StoredTerrainUpdate", "TaskStore", "terrain_digest"]

Cell = tuple[int, int]
LEGS = ("to_origin", "haul")
"""A task's legs, in the order they are driven (and listed in :attr:`StoredTask.legs`)."""


class StoreError(Unavailable):
    """The store cannot be opened or used: not a store, a newer schema, an unwritable place.

    The message names the file (or, for a server, the database) and says what is wrong.
    On the wire it is ``unavailable`` (:mod:`dispatcher.errors`): try again later.
    """

    task_id: str | None = None
    """Set by the task book on a write for a task (which task to take up again)."""

    def __init__(self, message: str) -> None:
        super().__init__(message)


class Fenced(Exception):
    """A fenced write was refused: the task was claimed by another dispatcher (or at a
    later epoch), or the writer does not hold the truck's lease. Nothing was written."""

    def __init__(self, task_id: str, why: str) -> None:
        super().__init__(why)
        self.task_id = task_id


@dataclass(frozen=True)
class Fence:
    """Who writes a task: its ``owner`` at ``epoch``, for ``truck_id`` (None: no truck yet).

    A write with a fence goes ahead only while the task is ``owner``'s at
    ``epoch`` and ``owner`` holds ``truck_id``'s lease (:mod:`dispatcher.store.leasing`);
    it also records the task as on ``truck_id`` (None: on the truck it names, if any).
    """

    owner: str
    epoch: int
    truck_id: str | None


@dataclass(frozen=True)
class Lease:
    """A lease as read: ``remaining_s`` on the store's clock (0 or less: expired)."""

    name: str
    holder: str
    epoch: int
    remaining_s: float

    @property
    def live(self) -> bool:
        return self.remaining_s > 0


@dataclass(frozen=True)
class StoredLeg:
    """One leg of a task as last published: the latest route for ``route_id``."""

    route_id: str
    leg: str
    revision: int
    terrain_version: str
    goal: Cell
    start: Cell
    profile: str
    eta_s: float
    cells: tuple[Cell, ...]
    message: bytes
    done: bool = False

    def __post_init__(self) -> None:
        if self.leg not in LEGS:
            raise ValueError(f"leg {self.leg!r} of route {self.route_id!r} is not one of {LEGS}")
        if self.revision < 1:
            raise ValueError(f"route {self.route_id!r} has revision {self.revision}; "
                             "revisions start at 1")


@dataclass(frozen=True)
class StoredTask:
    """An accepted task with its latest status and its legs (``to_origin``, then ``haul``).

    ``content`` is :meth:`HaulTask.content_key`, so a repeat of the task is
    recognised as harmless by comparing it; ``status`` is None until the first
    status is recorded; ``hauled`` is set once the haul leg's TripReport came
    (the task is done when the truck is idle after that); ``owner`` and ``epoch``
    are who may write it (:class:`Fence`; owner None: stored before leases).
    """

    task: HaulTask
    content: str
    status: TaskStatus | None
    hauled: bool
    legs: tuple[StoredLeg, ...]
    owner: str | None = None
    epoch: int = 1


@dataclass(frozen=True)
class StoredTerrainUpdate:
    """A terrain update as applied: ``seq`` 1, 2, 3 ... and the versions it went between."""

    seq: int
    update: TerrainUpdate
    version_before: str
    version_after: str

    @property
    def digest(self) -> str:
        return terrain_digest(self.update)


def terrain_digest(update: TerrainUpdate) -> str:
    """What identifies a terrain update in the log: the SHA-256 of its wire JSON (the same
    message sent twice is one edit; two with other ids, ops or headers are two)."""
    return hashlib.sha256(encode(update)).hexdigest()


class TaskStore(ABC):
    """Durable tasks, statuses, legs and terrain edits; a context manager that closes itself.

    Notes
    -----
    Every write is one transaction, committed before the method returns. An
    implementation may be called from any thread; several stores (processes or
    hosts) may share one database, and :meth:`add_task` is the one write whose
    outcome they race for.
    """

    @abstractmethod
    def add_task(self, task: HaulTask, owner: str | None = None) -> StoredTask | None:
        """Insert a new task, ``owner``'s at epoch 1; None if it was new, else the stored
        task, unchanged.

        The caller compares ``content`` to tell a harmless repeat from a conflict.
        Atomic: of two dispatchers adding the same id at once, exactly one gets None.
        """

    @abstractmethod
    def record_status(self, status: TaskStatus, *, hauled: bool | None = None,
                      fence: Fence | None = None) -> None:
        """Append ``status`` to its task's history and make it the latest.

        ``hauled`` is stored when given and left as it was when None. Raises
        ``KeyError`` for an unknown task id, :class:`Fenced` when ``fence`` refuses.
        """

    @abstractmethod
    def put_leg(self, task_id: str, leg: StoredLeg, *, fence: Fence | None = None) -> None:
        """Insert the leg, or replace the one with the same ``route_id`` (one per route id).

        Raises ``KeyError`` for an unknown task id, ``ValueError`` when the
        route id already belongs to another task, :class:`Fenced` when ``fence`` refuses.
        """

    @abstractmethod
    def leg_done(self, route_id: str, *, fence: Fence | None = None) -> None:
        """Mark the leg driven (its TripReport came); ``KeyError`` for an unknown route id,
        :class:`Fenced` when ``fence`` refuses."""

    @abstractmethod
    def task(self, task_id: str) -> StoredTask | None:
        """The stored task, or None if there is none with this id."""

    @abstractmethod
    def open_tasks(self) -> list[StoredTask]:
        """Tasks whose latest status is neither done nor failed (or none yet), oldest first."""

    @abstractmethod
    def history(self, task_id: str) -> list[TaskStatus]:
        """Every status recorded for the task, oldest first (empty for an unknown id)."""

    @abstractmethod
    def add_terrain_update(self, update: TerrainUpdate, version_before: str,
                           version_after: str) -> int | None:
        """Append a terrain update applied on ``version_before``; its ``seq`` (1, 2, 3 ...).

        The log is the one order every dispatcher on the store applies edits in.
        Atomic: when the update (:func:`terrain_digest`) is in the log already
        (another dispatcher logged it), nothing is appended and its ``seq``
        returned; when the last entry did not end at ``version_before`` (the log
        has moved on: an empty one takes any), nothing is appended and None
        returned: the caller applies the newer entries, then this update again.
        """

    @abstractmethod
    def terrain_updates(self, after_seq: int = 0) -> list[StoredTerrainUpdate]:
        """The terrain updates with ``seq > after_seq``, in the order applied."""

    # -- leases (dispatcher.store.leasing) ---------------------------------------------------
    @abstractmethod
    def acquire_leases(self, holder: str, names: Iterable[str], ttl_s: float) -> dict[str, int]:
        """Take each named lease that is free, expired or ``holder``'s, for ``ttl_s``; the
        epoch of each one taken (one transaction)."""

    @abstractmethod
    def renew_leases(self, holder: str, names: Collection[str], ttl_s: float) -> set[str]:
        """Extend ``holder``'s unexpired leases among ``names`` by ``ttl_s``; those renewed."""

    @abstractmethod
    def release_leases(self, holder: str, names: Collection[str]) -> None:
        """Let ``holder``'s leases among ``names`` expire now."""

    @abstractmethod
    def leases(self) -> list[Lease]:
        """Every lease, by name, with its time left on the store's clock."""

    @abstractmethod
    def claim_tasks(self, to: str, *, trucks: Collection[str],
                    departed: Collection[str]) -> list[StoredTask]:
        """Make open tasks ``to``'s at the next epoch (:func:`~dispatcher.store.leasing.claim`
        says which); the claimed tasks as stored after, oldest first (one transaction)."""

    @abstractmethod
    def close(self) -> None:
        """Release the database; a second call does nothing, any other call then fails."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
