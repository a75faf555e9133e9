"""Operator messages: cancelling a task, asking what the dispatchers hold, terrain outcomes.

The operator's console (``pitdispatch task``, ``terrain``, ``trucks``; the
HTTP API) speaks these beside the messages of :mod:`dispatcher.protocol.messages`:

- ``get tasks/{id}/cancel`` with a :class:`TaskCancel`: the dispatcher holding
  the task ends it ``failed`` with the error code ``cancelled`` and replies with
  that :class:`~dispatcher.protocol.TaskStatus`; a finished task is answered
  ``conflict`` (it stands as it ended), an unknown one ``unknown_task``;
- ``get query/tasks`` and ``get query/trucks``: one :class:`TaskList` or
  :class:`TruckList` from each dispatcher, of what it holds (a client merges
  them: a task under two dispatchers' replies is the one with the higher epoch);
- ``terrain/applied/{dispatcher_id}``: after each terrain update a dispatcher
  publishes a :class:`TerrainApplied` (the new version, and which of its trucks
  had a leg planned again), so whoever sent the update learns its outcome;
- ``get terrain/history``: a :class:`TerrainHistory` from each dispatcher.

Lists are bounded (:data:`MAX_LISTED`): a reply says when it left entries out.
"""

from __future__ import annotations

from typing import Literal

from pydantic import AwareDatetime, Field, model_validator

from dispatcher.protocol.errors import Error
from dispatcher.protocol.messages import (
    DurationS,
    ElevationM,
    Fraction,
    Header,
    Id,
    Message,
    PayloadT,
    Revision,
    SpeedMps,
    TaskState,
    TaskStatus,
    TerrainUpdate,
    TruckStatus,
    WorldM,
)

__all__ = [
    "MAX_LISTED",
    "TaskCancel",
    "TaskList",
    "TaskQuery",
    "TerrainApplied",
    "TerrainHistory",
    "TerrainHistoryEntry",
    "TruckInfo",
    "TruckList",
]

MAX_LISTED = 5000
"""Entries of one list reply, at most (tasks, trucks, terrain edits)."""


class TaskCancel(Message):
    """Cancel a task (query ``tasks/{task_id}/cancel``); ``reason`` goes into its error."""

    header: Header | None = None
    task_id: Id
    reason: str | None = Field(default=None, max_length=500)


class TaskList(Message):
    """The tasks one dispatcher holds, newest first, filtered as the query asked.

    The query's payload may be empty (everything, up to ``limit`` 100) or a
    JSON object ``{"status": [...], "limit": N}``: :class:`TaskQuery`.
    """

    header: Header
    dispatcher_id: Id
    tasks: tuple[TaskStatus, ...] = Field(default=(), max_length=MAX_LISTED)
    truncated: bool = False


class TaskQuery(Message):
    """What a ``query/tasks`` asks for: statuses to keep (all when empty), at most ``limit``."""

    status: tuple[TaskState, ...] = ()
    limit: int = Field(default=100, ge=1, le=MAX_LISTED)


class TruckInfo(Message):
    """One truck as a dispatcher sees it: its last reported state and its task.

    ``eta_s`` is the time left on the truck's task, estimated from the planned
    legs' ETAs and the reported progress along the leg being driven (None
    without a task). ``alive``: its liveliness token is up.
    """

    truck_id: Id
    alive: bool
    status: TruckStatus | None = None
    """The truck's own last reported status (None: it never reported)."""
    task_id: Id | None = None
    task_status: TaskState | None = None
    x: WorldM | None = None
    y: WorldM | None = None
    z: ElevationM | None = None
    speed_mps: SpeedMps | None = None
    loaded: bool = False
    payload_t: PayloadT = 0.0
    route_id: Id | None = None
    revision: Revision | None = None
    progress: Fraction = 0.0
    eta_s: DurationS | None = None
    held: bool = True
    """Whether this dispatcher holds the truck (with several dispatchers each holds some)."""


class TruckList(Message):
    """The trucks one dispatcher knows (its site's fleet), by id."""

    header: Header
    dispatcher_id: Id
    trucks: tuple[TruckInfo, ...] = Field(default=(), max_length=MAX_LISTED)


TerrainOutcome = Literal["applied", "unchanged", "repeat", "failed"]


class TerrainApplied(Message):
    """What one dispatcher made of a terrain update (``terrain/applied/{dispatcher_id}``).

    ``applied``: a new version (``version_after``), ``changed_cells`` changed,
    and ``rerouted`` names this dispatcher's trucks whose unfinished legs cross
    the change and are planned again (their new routes follow on their route
    keys); ``unchanged``: the update changes no cell; ``repeat``: the same
    update was applied before; ``failed``: refused, with ``error``.
    """

    header: Header
    dispatcher_id: Id
    update_id: Id
    outcome: TerrainOutcome
    version_before: str | None = None
    version_after: str | None = None
    changed_cells: int = Field(default=0, ge=0)
    rerouted: tuple[Id, ...] = Field(default=(), max_length=MAX_LISTED)
    error: Error | None = None

    @model_validator(mode="after")
    def _error_iff_failed(self) -> TerrainApplied:
        if (self.outcome == "failed") != (self.error is not None):
            raise ValueError("a TerrainApplied has an error exactly when it failed")
        return self


class TerrainHistoryEntry(Message):
    """One applied terrain update, in the order the dispatcher applied them (``seq`` from 1)."""

    seq: int = Field(ge=1)
    update: TerrainUpdate
    version_before: str
    version_after: str
    changed_cells: int = Field(ge=0)
    applied_at: AwareDatetime


class TerrainHistory(Message):
    """The terrain edits one dispatcher applied since its site's terrain was loaded, oldest
    first (the newest :data:`MAX_LISTED`; ``truncated`` when older ones were left out)."""

    header: Header
    dispatcher_id: Id
    base_version: str
    current_version: str
    entries: tuple[TerrainHistoryEntry, ...] = Field(default=(), max_length=MAX_LISTED)
    truncated: bool = False
