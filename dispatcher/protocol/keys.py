"""Key expressions, built in one place. Every id is checked before it becomes a key chunk."""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["ID_PATTERN", "Keys", "check_id"]

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,63}$"
"""Ids: 1-64 characters, letters, digits and ``_ . : -``; never ``/ * $ # ?`` or spaces."""

_ID = re.compile(ID_PATTERN)


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid id, else raise ``ValueError`` naming the problem."""
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"{what} {value!r} is not a valid id: use 1-64 letters, digits or "
                         f"'_ . : -', starting with a letter or digit (no '/ * $ # ?')")
    return value


@dataclass(frozen=True)
class Keys:
    """The key layout of one site: ``{prefix}/{site}/...``.

    >>> k = Keys("mine", "demo")
    >>> k.truck_route("truck-1"), k.task_status("t-42"), k.tasks_all()
    ('mine/demo/trucks/truck-1/route', 'mine/demo/tasks/t-42/status', 'mine/demo/tasks/*')
    """

    prefix: str = "mine"
    site: str = "demo"

    def __post_init__(self) -> None:
        check_id(self.prefix, "key prefix")
        check_id(self.site, "site")

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.site}"

    def plan(self) -> str:
        return f"{self.root}/plan"

    def task(self, task_id: str) -> str:
        return f"{self.root}/tasks/{check_id(task_id, 'task_id')}"

    def tasks_all(self) -> str:
        return f"{self.root}/tasks/*"

    def task_status(self, task_id: str) -> str:
        return f"{self.root}/tasks/{check_id(task_id, 'task_id')}/status"

    def task_refused(self, task_id: str) -> str:
        """Where a repeat of a task with other content is refused (the original stands)."""
        return f"{self.root}/tasks/{check_id(task_id, 'task_id')}/refused"

    def task_status_all(self) -> str:
        return f"{self.root}/tasks/*/status"

    def task_cancel(self, task_id: str) -> str:
        """Queried with a TaskCancel; the reply is the task's final status or an Error."""
        return f"{self.root}/tasks/{check_id(task_id, 'task_id')}/cancel"

    def task_cancel_all(self) -> str:
        return f"{self.root}/tasks/*/cancel"

    def tasks_query(self) -> str:
        """Queried for a TaskList from each dispatcher (the tasks it holds)."""
        return f"{self.root}/query/tasks"

    def trucks_query(self) -> str:
        """Queried for a TruckList from each dispatcher (the trucks it knows)."""
        return f"{self.root}/query/trucks"

    def truck_route(self, truck_id: str) -> str:
        return f"{self.root}/trucks/{check_id(truck_id, 'truck_id')}/route"

    def truck_clearance(self, truck_id: str) -> str:
        """Where a dispatcher tells a truck how far it may drive (a Clearance)."""
        return f"{self.root}/trucks/{check_id(truck_id, 'truck_id')}/clearance"

    def truck_clearances_all(self) -> str:
        return f"{self.root}/trucks/*/clearance"

    def truck_routes_all(self) -> str:
        return f"{self.root}/trucks/*/route"

    def truck_state(self, truck_id: str) -> str:
        return f"{self.root}/trucks/{check_id(truck_id, 'truck_id')}/state"

    def truck_states_all(self) -> str:
        return f"{self.root}/trucks/*/state"

    def truck_trip(self, truck_id: str) -> str:
        return f"{self.root}/trucks/{check_id(truck_id, 'truck_id')}/trip"

    def truck_trips_all(self) -> str:
        return f"{self.root}/trucks/*/trip"

    def terrain_updates(self) -> str:
        return f"{self.root}/terrain/updates"

    def terrain_applied(self, dispatcher_id: str) -> str:
        """Where a dispatcher says what it made of each terrain update (TerrainApplied)."""
        return f"{self.root}/terrain/applied/{check_id(dispatcher_id, 'dispatcher_id')}"

    def terrain_applied_all(self) -> str:
        return f"{self.root}/terrain/applied/*"

    def terrain_history(self) -> str:
        """Queried for a TerrainHistory from each dispatcher."""
        return f"{self.root}/terrain/history"

    def metrics(self, dispatcher_id: str) -> str:
        return f"{self.root}/dispatchers/{check_id(dispatcher_id, 'dispatcher_id')}/metrics"

    def metrics_all(self) -> str:
        return f"{self.root}/dispatchers/*/metrics"

    def alive_dispatcher(self, dispatcher_id: str) -> str:
        return f"{self.root}/alive/dispatchers/{check_id(dispatcher_id, 'dispatcher_id')}"

    def alive_dispatchers_all(self) -> str:
        return f"{self.root}/alive/dispatchers/*"

    def alive_truck(self, truck_id: str) -> str:
        return f"{self.root}/alive/trucks/{check_id(truck_id, 'truck_id')}"

    def alive_trucks_all(self) -> str:
        return f"{self.root}/alive/trucks/*"

    def chunk(self, key: str, index: int) -> str:
        """The ``index``-th chunk after the site root (``0`` is e.g. ``trucks``)."""
        rest = key[len(self.root) + 1:] if key.startswith(self.root + "/") else ""
        parts = rest.split("/")
        if not rest or index >= len(parts):
            raise ValueError(f"key {key!r} is not under {self.root!r} or too short")
        return parts[index]
