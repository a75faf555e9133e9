"""The store seam: what the dispatcher writes before it acknowledges, and reads on restart.

::

    TaskStore                  add_task / record_status / put_leg / leg_done / task /
    │                          open_tasks / history / add_terrain_update / terrain_updates
    ├── SqliteStore            one SQLite file in WAL mode (dispatcher.store.sqlite)
    └── PostgresStore          one PostgreSQL database (dispatcher.store.postgres)

    StoreError                 the store cannot be opened or used (names the file or server)

A write returns only once it is durable across a crash of the process, so the
service may acknowledge what it has written. An unknown task or route id is a
``KeyError``, a leg that is not a leg a ``ValueError``; everything the database
itself raises becomes :class:`StoreError` at the implementation's boundary.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from dispatcher.protocol import HaulTask, TaskStatus, TerrainUpdate

__all__ = ["LEGS", "Cell", "StoreError", "StoredLeg", "StoredTask", "StoredTerrainUpdate",
           "TaskStore"]

Cell = tuple[int, int]
LEGS = ("to_origin", "haul")
"""A task's legs, in the order they are driven (and listed in :attr:`StoredTask.legs`)."""


class StoreError(Exception):
    """The store cannot be opened or used: not a store, a newer schema, an unwritable place.

    The message names the file (or, for a server, the database) and says what is wrong.
    """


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
    (the task is done when the truck is idle after that).
    """

    task: HaulTask
    content: str
    status: TaskStatus | None
    hauled: bool
    legs: tuple[StoredLeg, ...]


@dataclass(frozen=True)
class StoredTerrainUpdate:
    """A terrain update as applied: ``seq`` 1, 2, 3 ... and the versions it went between."""

    seq: int
    update: TerrainUpdate
    version_before: str
    version_after: str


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
    def add_task(self, task: HaulTask) -> StoredTask | None:
        """Insert a new task; None if it was new, else the stored task, unchanged.

        The caller compares ``content`` to tell a harmless repeat from a conflict.
        Atomic: of two dispatchers adding the same id at once, exactly one gets None.
        """

    @abstractmethod
    def record_status(self, status: TaskStatus, *, hauled: bool | None = None) -> None:
        """Append ``status`` to its task's history and make it the latest.

        ``hauled`` is stored when given and left as it was when None. Raises
        ``KeyError`` for an unknown task id.
        """

    @abstractmethod
    def put_leg(self, task_id: str, leg: StoredLeg) -> None:
        """Insert the leg, or replace the one with the same ``route_id`` (one per route id).

        Raises ``KeyError`` for an unknown task id and ``ValueError`` when the
        route id already belongs to another task.
        """

    @abstractmethod
    def leg_done(self, route_id: str) -> None:
        """Mark the leg driven (its TripReport came); ``KeyError`` for an unknown route id."""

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
                           version_after: str) -> int:
        """Append an applied terrain update; returns its ``seq`` (1, 2, 3 ...).

        Atomic with a look at the last entry: when that is the same change (the
        same versions before and after: another dispatcher on this store logged
        the update it applied too), nothing is appended and its ``seq`` returned.
        """

    @abstractmethod
    def terrain_updates(self, after_seq: int = 0) -> list[StoredTerrainUpdate]:
        """The terrain updates with ``seq > after_seq``, in the order applied."""

    @abstractmethod
    def close(self) -> None:
        """Release the database; a second call does nothing, any other call then fails."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
