"""The dispatcher's traffic desk: truck states in, clearances out (issue 15).

On a site with ``[traffic]``, every :class:`~dispatcher.protocol.TruckState` of a
truck driving one of this dispatcher's legs (``to_origin`` or ``hauling``, on
the route and revision it names) moves that truck along its route in the
:class:`~dispatcher.traffic.TrafficManager`; then every truck's clearance is
extended and each one that changed is published on
``trucks/{id}/clearance``. A truck that stops driving (at a station, idle,
offline) or reports a route this dispatcher no longer has leaves the manager
and so frees what it held; the first such state is answered too (after the clearances
the leave changed), with the truck's last clearance-to-where-it-is, so a simulation in
virtual time can wait for it. Runs on the control thread, like the task book.

Tickets (who waited first, ``loaded_priority_s``) count the reporting trucks'
clocks: the stamp of the state that made the grant (sim time in a simulation,
so a shift in virtual time keeps the priority it means). A truck that reports
a position beyond its clearance is counted (``traffic`` ``overrun``) and kept at
the clearance's end.
"""

from __future__ import annotations

import logging

import numpy as np
from numpy.typing import NDArray

from dispatcher.metrics import DispatcherMetrics
from dispatcher.protocol import Clearance, Keys, Route, RouteSpan, TruckState, decode, encode
from dispatcher.protocol.traffic import MAX_HELD
from dispatcher.service.planning import Headers
from dispatcher.site import Site
from dispatcher.traffic import Clearance as ManagerClearance
from dispatcher.traffic import Resource, Span, TrafficManager, TrafficMap, TrafficRules
from dispatcher.transport import Bus
from planner.answer import road_graph_of

__all__ = ["TrafficDesk", "resource_name"]

log = logging.getLogger(__name__)

DRIVING = ("to_origin", "hauling")


def resource_name(r: Resource) -> str:
    """``junction:{node}``, ``single:{segment_id}`` or ``lane:{segment_id}:{+|-}``."""
    if r[0] == "lane":
        return f"lane:{r[1]}:{'+' if r[2] > 0 else '-'}"
    return f"{r[0]}:{r[1]}"


class TrafficDesk:
    """Clearances for the trucks of one dispatcher's legs; see the module docstring."""

    def __init__(self, site: Site, rules: TrafficRules, *, bus: Bus, keys: Keys,
                 headers: Headers, metrics: DispatcherMetrics) -> None:
        assert site.terrain.roads is not None, "a site with [traffic] has roads"
        self.bus, self.keys, self.headers, self.metrics = bus, keys, headers, metrics
        self._now = 0.0  # the stamp of the latest state, in seconds
        self._deadlock: frozenset[str] = frozenset()  # the cycle of waits last seen
        self.manager = TrafficManager(rules)
        graph = road_graph_of(site.terrain, site.profile("loaded"))
        self.map = TrafficMap(graph, site.terrain.roads, junction_margin_m=rules.junction_margin_m)
        # truck -> (route id, revision, waypoints, metres along them at each)
        self._routes: dict[str, tuple[str, int, NDArray[np.float64], NDArray[np.float64]]] = {}
        self._sent: dict[str, tuple[float, str | None]] = {}
        self._spans: dict[bytes, list[Span]] = {}  # route points -> their spans
        self._seen: dict[str, ManagerClearance] = {}  # the clearance last compared, per truck

    def on_state(self, state: TruckState, route_message: bytes | None) -> None:
        """A truck's report; ``route_message``: the encoded Route of the leg it names (None:
        not one of this dispatcher's, or no route yet). A driving truck's report is
        answered with its clearance (``answers_seq``), after those it changed."""
        tid = state.truck_id
        self._now = max(self._now, state.header.stamp.timestamp())
        known = self._routes.get(tid)
        if state.status not in DRIVING:
            if known is not None:  # it leaves the roads: free what it held, then say so
                at = self.manager.position(tid)
                self.leave(tid)
                self._stand(state, known[0], known[1], at)
            return
        if known is not None and route_message and known[:2] == (state.route_id,
                                                                   state.revision):
            self._advance(tid, state)  # the route it is known on: no need to decode it
            return
        route = decode(Route, route_message) if route_message else None
        if (route is None or route.cancelled
                or (route.route_id, route.revision) != (state.route_id, state.revision)):
            self.leave(tid)
            if state.route_id is not None and state.revision is not None:
                # not (yet) a route this desk knows: stop where it stands until it is
                self._stand(state, state.route_id, state.revision, state.distance_m or 0.0)
            return
        pts = route.points
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        self._routes[tid] = (route.route_id, route.revision, pts, cum)
        self.manager.assign(tid, f"{route.route_id}#{route.revision}", self._itinerary(pts),
                            loaded=state.loaded, at_s=self._distance(state, cum))
        self._sent.pop(tid, None)
        self._seen.pop(tid, None)
        self._advance(tid, state)

    def _stand(self, state: TruckState, route_id: str, revision: int, until_m: float) -> None:
        """Answer ``state`` with a clearance to where the truck stands (no spans, nothing
        held)."""
        self._put(Clearance(header=self.headers.next(), truck_id=state.truck_id,
                            route_id=route_id, revision=revision, until_m=until_m,
                            stop=(state.x, state.y, state.z), answers_seq=state.header.seq))

    def _itinerary(self, pts: NDArray[np.float64]) -> list[Span]:
        """The spans of a route's points, memoised by their values (a shift drives the same
        few paths again and again; a route's spans take ~20 ms to find), at most 256."""
        key = pts.tobytes()
        spans = self._spans.get(key)
        if spans is None:
            if len(self._spans) >= 256:
                self._spans.clear()
            spans = self._spans[key] = self.map.itinerary(pts)
        return spans

    def _advance(self, tid: str, state: TruckState) -> None:
        """Move the truck to where the state says; grant; answer the state."""
        try:
            self.manager.advance(tid, self._distance(state, self._routes[tid][3]))
        except ValueError as exc:
            self.metrics.request("traffic", "overrun")
            log.warning("traffic: %s", exc)
        self.grant(answer=(tid, state.header.seq))

    @staticmethod
    def _distance(state: TruckState, cum: NDArray[np.float64]) -> float:
        s = state.distance_m if state.distance_m is not None else state.progress * cum[-1]
        return min(float(s), float(cum[-1]))

    def leave(self, truck_id: str) -> None:
        """The truck is off the roads (or off this dispatcher's legs): what it held is free."""
        if self._routes.pop(truck_id, None) is not None:
            self.manager.remove(truck_id)
            self._sent.pop(truck_id, None)
            self._seen.pop(truck_id, None)
            self.grant()

    def grant(self, answer: tuple[str, int] | None = None) -> None:
        """Extend every clearance; publish those that changed, then (``answer``: a truck and
        the seq of its state) that truck's, changed or not."""
        clearances = self.manager.grant(self._now)
        cycle = tuple(self.manager.deadlocked())
        if cycle and frozenset(cycle) != self._deadlock:
            self.metrics.request("traffic", "deadlock")
            log.error("traffic: a cycle of waits: %s", " -> ".join(cycle))
        self._deadlock = frozenset(cycle)
        for tid, c in clearances.items():
            if answer is not None and tid == answer[0]:
                continue
            if c is self._seen.get(tid) and not (cycle and tid in cycle):
                continue  # the manager did not look at it this time: unchanged
            self._seen[tid] = c
            waiting = resource_name(c.waiting_for) if c.waiting_for else None
            if self._sent.get(tid) != (c.until_s, waiting) or (cycle and tid in cycle):
                self._publish(tid, c, None, cycle if tid in cycle else ())
        if answer is not None and answer[0] in clearances:
            self._publish(answer[0], clearances[answer[0]], answer[1],
                          cycle if answer[0] in cycle else ())

    def _publish(self, tid: str, c: ManagerClearance, answers_seq: int | None,
                 deadlock: tuple[str, ...] = ()) -> None:
        route_id, revision, pts, cum = self._routes[tid]
        stop = tuple(float(np.interp(c.until_s, cum, pts[:, k])) for k in range(3))
        waiting = resource_name(c.waiting_for) if c.waiting_for else None
        rear = self.manager.position(tid) - self.manager.rules.truck_length_m
        spans = tuple(RouteSpan(from_m=max(0.0, sp.s0), to_m=sp.s1,
                                resource=resource_name(sp.resource) if sp.resource else None,
                                direction=sp.direction)  # type: ignore[arg-type]
                      for sp in self.manager.spans(tid)
                      if sp.s1 >= rear and sp.s0 <= c.until_s)[:MAX_HELD]
        self._put(Clearance(header=self.headers.next(), truck_id=tid, route_id=route_id,
                            revision=revision, until_m=float(c.until_s),
                            stop=stop,  # type: ignore[arg-type]
                            holds=tuple(resource_name(r) for r in c.holds),
                            waiting_for=waiting, spans=spans, deadlock=deadlock,
                            answers_seq=answers_seq))
        self._sent[tid] = (c.until_s, waiting)

    def _put(self, msg: Clearance) -> None:
        self.bus.put(self.keys.truck_clearance(msg.truck_id), encode(msg))
