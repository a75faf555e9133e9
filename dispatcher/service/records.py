"""The task book's records: a task, its legs and a truck, and how they are stored.

Owned by the control thread (:mod:`dispatcher.service.tasks`). A leg's
``message`` is the Route last published for it; with a store, every change
to a record is written there before it is published
(:mod:`dispatcher.store`), and :func:`resumed_task` rebuilds the record of an
open task claimed after a restart or a takeover.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from dispatcher.protocol import Error, HaulTask, TaskState, TaskStatus, TruckState
from dispatcher.service.deadlines import Progress
from dispatcher.store import StoredLeg, StoredTask
from planner import Cell, VehicleProfile

__all__ = ["LIVE", "Leg", "TaskRecord", "TruckRecord", "resumed_task", "stored_leg"]

LIVE: tuple[TaskState, ...] = ("planned", "assigned", "in_progress")
"""The statuses of a task that has its truck and is not finished."""


@dataclass(eq=False)
class Leg:
    """One route of a task, kept to re-plan it when the terrain changes."""

    route_id: str
    task_id: str
    truck_id: str
    leg: str
    goal: Cell
    profile: VehicleProfile
    revision: int = 0  # of the latest published (or ready) route; 0: none yet
    eta_s: float = 0.0
    terrain_version: str = ""
    cells: tuple[Cell, ...] = ()  # of the latest route
    done: bool = False
    start: Cell | None = None  # where its latest plan started
    message: bytes = b""  # the latest Route, encoded


@dataclass(eq=False)
class TaskRecord:
    task: HaulTask
    content: str
    status: TaskState = "accepted"
    truck_id: str | None = None
    legs: list[Leg] = field(default_factory=list)
    error: Error | None = None
    eta_s: float | None = None
    hauled: bool = False  # the haul leg's TripReport came: done once the truck is idle again
    last_status: TaskStatus | None = None  # the latest published
    loaded_seen: bool = False  # its truck reported itself loaded on it
    epoch: int = 1  # its fencing epoch in the store (up by one each time it is claimed)
    progress: Progress | None = None  # since it was assigned (dispatcher.service.deadlines)


@dataclass(eq=False)
class TruckRecord:
    truck_id: str
    start: str
    alive: bool = False
    was_alive: bool = False
    state: TruckState | None = None
    task_id: str | None = None  # a task of this dispatcher (or a candidate reservation)
    # a task another dispatcher gave it (seen in its statuses or in the truck's own state);
    # ``foreign_started``: the truck has reported working on it, so an idle report ends it
    foreign_task: str | None = None
    foreign_started: bool = False
    offline_since: float | None = None  # time.monotonic() when its token went
    stuck_at: tuple[float, float, str] | None = None  # where it got nowhere (x, y, status)

    @property
    def stuck(self) -> bool:
        """A task was taken off it for getting nowhere, and it has not moved since."""
        return self.stuck_at is not None
    @property
    def offline(self) -> bool:
        """Seen alive once, and its token has gone since."""
        return self.was_alive and not self.alive


def stored_leg(leg: Leg) -> StoredLeg:
    """What the store keeps of a published leg."""
    assert leg.start is not None and leg.revision > 0
    return StoredLeg(route_id=leg.route_id, leg=leg.leg, revision=leg.revision,
                     terrain_version=leg.terrain_version, goal=leg.goal, start=leg.start,
                     profile=leg.profile.name, eta_s=leg.eta_s, cells=leg.cells,
                     message=leg.message, done=leg.done)


def resumed_task(stored: StoredTask, profile_for: Callable[[str, bool], VehicleProfile]
                 ) -> TaskRecord:
    """The record of a stored task, as it was when it was last written.

    ``profile_for(truck_id, loaded)`` gives a leg's vehicle profile (the site's
    for the truck). A task whose haul leg was driven is ``hauled``. Legs stored
    for an unnamed task whose assignment was never recorded (a store failure
    between the two writes) are left out: it is planned again.
    """
    status = stored.status
    rec = TaskRecord(task=stored.task, content=stored.content,
                     status=status.status if status is not None else "accepted",
                     truck_id=status.truck_id if status is not None else None,
                     error=status.error if status is not None else None,
                     eta_s=status.eta_s if status is not None else None)
    rec.last_status, rec.epoch = status, stored.epoch
    truck_id = rec.truck_id or stored.task.truck_id
    for s in stored.legs:
        if truck_id is None:  # planned but never assigned: planned again
            break
        rec.legs.append(Leg(s.route_id, stored.task.task_id, truck_id, s.leg, s.goal,
                            profile_for(truck_id, s.leg == "haul"), revision=s.revision,
                            eta_s=s.eta_s, terrain_version=s.terrain_version, cells=s.cells,
                            done=s.done, start=s.start, message=s.message))
    rec.hauled = any(leg.leg == "haul" and leg.done for leg in rec.legs)
    return rec
