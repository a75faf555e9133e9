"""The boundary to the dispatcher: :class:`DispatchLink`, and :class:`BusLink` over a Bus.

The simulation sends HaulTasks, TruckStates and TripReports and declares one
liveliness token per truck; it receives Routes and Clearances (per truck) and
TaskStatuses. Incoming messages are handed to a ``deliver`` callable as
:class:`RouteIn` / :class:`ClearanceIn` / :class:`StatusIn`; the link calls it on
the transport's thread, so ``deliver`` must only enqueue (the simulation passes a
``queue.Queue.put``).

Only ``dispatcher.protocol`` and the ``dispatcher.transport`` seam are imported from
the dispatcher: the simulation is a client like any other.
"""

from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from dispatcher.protocol import (
    Clearance,
    HaulTask,
    Keys,
    Route,
    TaskStatus,
    TripReport,
    TruckState,
    decode,
    encode,
)
from dispatcher.protocol.route_body import RouteReader
from dispatcher.transport import Bus, Closeable

__all__ = ["BusLink", "ClearanceIn", "DispatchLink", "Incoming", "RouteIn", "StatusIn"]

log = logging.getLogger(__name__)

STOP_POLL_S = 0.2
"""Wall seconds between looks at a ``stop`` event while waiting for a dispatcher."""


@dataclass(frozen=True)
class RouteIn:
    """A route received on truck ``truck_id``'s route key."""

    truck_id: str
    route: Route


@dataclass(frozen=True)
class StatusIn:
    status: TaskStatus


@dataclass(frozen=True)
class ClearanceIn:
    """A clearance received on a truck's clearance key."""

    clearance: Clearance


Incoming = RouteIn | StatusIn | ClearanceIn


class DispatchLink(ABC):
    """What the simulation needs from the dispatcher's side of the wire."""

    periodic_states: bool = True
    """Whether the simulation publishes every truck's state each ``state_period_s``
    (for listeners on a bus: the dispatcher, the dashboard). When False it
    publishes states on status changes only."""

    @abstractmethod
    def start(self, truck_ids: Iterable[str], deliver: Callable[[Incoming], None]) -> None:
        """Subscribe to the trucks' routes and all task statuses; declare the trucks alive."""

    @abstractmethod
    def send_task(self, task: HaulTask) -> None: ...

    @abstractmethod
    def publish_state(self, state: TruckState) -> None: ...

    @abstractmethod
    def publish_trip(self, trip: TripReport) -> None: ...

    @abstractmethod
    def close(self) -> None:
        """Withdraw the tokens and subscriptions (the bus itself belongs to the caller)."""


class BusLink(DispatchLink):
    """A :class:`DispatchLink` over a :class:`dispatcher.transport.Bus` (in memory or Zenoh).

    Payloads that do not decode are logged (with the key and the reason) and dropped.
    ``periodic_states``: publish every truck's state each ``state_period_s`` (for
    listeners such as a dashboard); off, states go out on status changes only,
    which is all a dispatcher reads (in process, nobody else listens).
    """

    def __init__(self, bus: Bus, keys: Keys, *, periodic_states: bool = True) -> None:
        self.bus = bus
        self.keys = keys
        self.periodic_states = periodic_states
        self._handles: list[Closeable] = []
        self._routes = RouteReader()  # on the bus's delivery thread only

    def start(self, truck_ids: Iterable[str], deliver: Callable[[Incoming], None]) -> None:
        k = self.keys
        ids = list(truck_ids)

        def on_route(key: str, payload: bytes) -> None:
            truck_id = k.chunk(key, 1)
            try:
                route = self._routes.decode(payload)
            except ValidationError as exc:
                log.warning("route on %s ignored: invalid route: %s", key,
                            "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
                                      for e in exc.errors()))
                return
            deliver(RouteIn(truck_id, route))

        def decoded(model: type[Any], wrap: Callable[[Any], Incoming], what: str
                    ) -> Callable[[str, bytes], None]:
            def on(key: str, payload: bytes) -> None:
                try:
                    msg = decode(model, payload)
                except ValidationError as exc:
                    log.warning("%s on %s ignored: %s", what, key, exc.errors()[0]["msg"])
                    return
                deliver(wrap(msg))
            return on

        on_status = decoded(TaskStatus, StatusIn, "task status")
        on_clearance = decoded(Clearance, ClearanceIn, "clearance")

        self._handles.append(self.bus.subscribe(k.task_status_all(), on_status))
        for t in ids:
            self._handles.append(self.bus.subscribe(k.truck_route(t), on_route))
            self._handles.append(self.bus.subscribe(k.truck_clearance(t), on_clearance))
        for t in ids:
            self._handles.append(self.bus.token(k.alive_truck(t)))

    def wait_for_dispatcher(self, timeout_s: float = 10.0,
                            stop: threading.Event | None = None) -> str | None:
        """Block until some dispatcher's liveliness token is seen; return its id.

        A dispatcher declares its token after its subscriptions, so once the
        token is seen a HaulTask sent from this session reaches it. With
        ``stop``, it is looked at every :data:`STOP_POLL_S`; None if it is set
        first (a signal before any dispatcher appeared).

        Raises
        ------
        TimeoutError
            If no dispatcher is alive within ``timeout_s``.
        """
        seen: list[str] = []
        ready = threading.Event()

        def on_alive(key: str, alive: bool) -> None:
            if alive:
                seen.append(key.rsplit("/", 1)[-1])
                ready.set()

        deadline = time.monotonic() + timeout_s
        handle = self.bus.watch_alive(self.keys.alive_dispatchers_all(), on_alive)
        log.info("waiting up to %g s for a dispatcher on %s", timeout_s, self.keys.root)
        try:
            while not ready.wait(max(0.0, min(STOP_POLL_S, deadline - time.monotonic()))):
                if stop is not None and stop.is_set():
                    return None
                if time.monotonic() >= deadline:
                    raise TimeoutError(f"no dispatcher alive on {self.keys.root} within "
                                       f"{timeout_s:g} s")
        finally:
            handle.close()
        return seen[0]

    def send_task(self, task: HaulTask) -> None:
        self.bus.put(self.keys.task(task.task_id), encode(task))

    def publish_state(self, state: TruckState) -> None:
        self.bus.put(self.keys.truck_state(state.truck_id), encode(state))

    def publish_trip(self, trip: TripReport) -> None:
        self.bus.put(self.keys.truck_trip(trip.truck_id), encode(trip))

    def close(self) -> None:
        for h in reversed(self._handles):
            h.close()
        self._handles.clear()
