"""What a simulated shift produced: plain, frozen records of trips, cycles and services.

The trucks write them (:class:`~fleet_sim.truck.Fleet` keeps the lists),
:class:`~fleet_sim.model.Simulation` gathers them into a :class:`SimResult`, and
:mod:`fleet_sim.kpi` and :mod:`fleet_sim.report` read them. They hold data only:
no simpy, no dispatcher, no clock, so the KPI and report code does not depend
on the model.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

__all__ = ["TRACE_COLUMNS", "DumpRecord", "PathUse", "ServiceRecord", "SimResult", "TraceRow",
           "TripRecord", "WaitRecord"]

TraceRow = tuple[float, str, float, float, float, float, str, str, float | None, str, str, int]
"""One truck at one instant: the columns of :data:`TRACE_COLUMNS`."""
TRACE_COLUMNS = ("t_s", "truck_id", "x", "y", "z", "speed_mps", "status", "route_id",
                 "distance_m", "segment_id", "lane", "direction")
"""The columns of ``trace.csv``. With traffic, from the truck's clearance: ``distance_m``
along the route, the road ``segment_id`` it is on (empty off the roads and in a
junction), ``lane`` (``+`` or ``-``: the lane of a two-lane segment driven along or
against the road's points, ``single``: a single-lane segment, ``junction``, or empty)
and ``direction`` (+1, -1; 0 in a junction or off the roads)."""


def _trace_kpis(trace: Sequence[TraceRow]) -> dict[str, Any]:
    """From a trace (rows in time order): ``min_gap_m``, the smallest distance between two
    trucks on one lane of one segment heading the same way (None: never two), and
    ``opposing_single_lane``, the samples at which trucks heading opposite ways were on one
    single-lane segment."""
    min_gap: float | None = None
    opposing = 0
    for _, rows in itertools.groupby(trace, key=lambda r: r[0]):
        lanes: dict[tuple[str, str, int], list[tuple[float, float]]] = {}
        singles: dict[str, set[int]] = {}
        for row in rows:
            segment, lane, direction = row[9], row[10], row[11]
            if not segment or row[6] not in ("to_origin", "hauling"):
                continue
            lanes.setdefault((segment, lane, direction), []).append((row[2], row[3]))
            if lane == "single":
                singles.setdefault(segment, set()).add(direction)
        opposing += sum(1 for d in singles.values() if len(d) > 1)
        for points in lanes.values():
            for a, b in itertools.combinations(points, 2):
                gap = math.dist(a, b)
                min_gap = gap if min_gap is None else min(min_gap, gap)
    return {"min_gap_m": min_gap, "opposing_single_lane": opposing}


@dataclass(frozen=True)
class TripRecord:
    """One driven leg. ``planned_eta_s`` is the ``eta_s`` of the revision the truck set
    off on; ``travel_time_s`` includes every re-route (``replans`` of them).

    The route's own account of itself, from the final revision driven (the
    one ``revision`` names): ``algorithm``, ``method`` (``search``, ``field``,
    ``landmarks``), ``plan_ms`` (the plan's time, the same for every leg a
    cached plan answers), ``cost``, and ``optimal_cost`` and ``gap_pct`` where
    the dispatcher knows the optimum (else None). ``search_cost``: for a drivable
    route, its grid path's cost, which ``optimal_cost`` and ``gap_pct`` compare
    (None: ``cost`` is the grid path's).
    """

    truck_id: str
    task_id: str
    route_id: str
    revision: int
    leg: str
    loaded: bool
    depart_s: float
    arrive_s: float
    planned_eta_s: float
    travel_time_s: float
    length_m: float
    replans: int
    algorithm: str = ""
    method: str = "search"
    plan_ms: float = 0.0
    cost: float = 0.0
    optimal_cost: float | None = None
    gap_pct: float | None = None
    search_cost: float | None = None


@dataclass(frozen=True)
class DumpRecord:
    """A payload delivered: ``tonnes`` from ``shovel`` to ``destination``; one full cycle.

    The cycle runs from ``depart_s`` (the truck sets off empty for the shovel)
    to ``t_s`` (the dump ends). Its parts, in order: ``empty_s`` (driving to
    the shovel: the empty return, or from the start location on a truck's
    first cycle), ``queued_shovel_s``, ``load_s``, ``haul_s`` (loaded),
    ``queued_dump_s`` and ``dump_s``; they add up to :attr:`cycle_s`.
    """

    truck_id: str
    task_id: str
    shovel: str
    destination: str
    tonnes: float
    t_s: float
    queued_shovel_s: float
    load_s: float
    queued_dump_s: float
    dump_s: float
    depart_s: float = 0.0
    empty_s: float = 0.0
    haul_s: float = 0.0

    @property
    def cycle_s(self) -> float:
        """The cycle time: from ``depart_s`` to the end of the dump, in sim seconds."""
        return self.t_s - self.depart_s


@dataclass(frozen=True)
class ServiceRecord:
    """One truck served at a station (loaded at a shovel, or dumped), ``start_s`` to ``end_s``.

    Recorded when service starts, so ``end_s`` may lie past the end of the shift.
    """

    station: str
    kind: Literal["shovel", "dump"]
    truck_id: str
    start_s: float
    end_s: float


@dataclass(frozen=True)
class WaitRecord:
    """A truck stood at the end of its clearance from ``start_s`` to ``end_s`` (traffic),
    waiting for ``resource`` (a :class:`~dispatcher.protocol.RouteSpan` resource name:
    ``junction:{node}``, ``single:{segment}``, ``lane:{segment}:{+|-}``; empty when the
    clearance did not name one, e.g. a wait for the dispatcher's first answer).

    A wait still open at the end of the shift ends at the shift's end.
    """

    truck_id: str
    resource: str
    start_s: float
    end_s: float


@dataclass(frozen=True)
class PathUse:
    """A distinct driven path (its final waypoints) and how many legs drove it."""

    waypoints: tuple[tuple[float, float, float], ...]
    loaded: bool
    legs: int


@dataclass(frozen=True)
class SimResult:
    """What a run produced; :meth:`report` gives the KPIs (see :mod:`fleet_sim.kpi`).

    ``status_s[truck][status]`` is the sim time the truck spent in each
    :data:`~dispatcher.protocol.TruckStatus` within the shift (it sums to
    ``duration_s``); ``shovels`` are the loading units of the shift plan.

    ``foreign`` are the loads of tasks this mine control did not issue (an
    operator's task the dispatcher gave to a sim truck), with the stations
    they were served at as ``shovel`` and ``destination``. They are not in
    ``dumps``, so not in tonnes, trips, cycles or the match factor; their legs
    are in ``trips`` and their time in ``status_s`` (travel, utilisation and
    the stations' busy time count them: the trucks did drive them).
    """

    duration_s: float
    seed: int | None
    truck_ids: tuple[str, ...]
    trips: tuple[TripRecord, ...]
    dumps: tuple[DumpRecord, ...]
    failed_tasks: int
    services: tuple[ServiceRecord, ...] = ()
    status_s: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    shovels: tuple[str, ...] = ()
    paths: tuple[PathUse, ...] = ()
    foreign: tuple[DumpRecord, ...] = ()
    cancelled: tuple[tuple[str, str, float], ...] = ()
    """``(truck_id, task_id, t_s)`` of each task a truck stopped on a cancelled route."""
    traffic: bool = False
    """Whether the trucks drove within the dispatcher's clearances."""
    clearance_wait_s: Mapping[str, float] = field(default_factory=dict)
    """Per truck, sim seconds it stood at the end of a clearance (traffic)."""
    trace: tuple[TraceRow, ...] = ()
    """With a trace period: every truck's position at each sample (``trace.csv``)."""
    deadlocks: int = 0
    """Distinct cycles of waits the dispatcher's clearances reported (traffic)."""
    waits: tuple[WaitRecord, ...] = ()
    """Every stand at the end of a clearance, with what it waited for (traffic)."""
    hard_stops: int = 0
    """Clearances a truck could not brake in time for (it stopped at once; traffic)."""

    def report(self) -> dict[str, Any]:
        """Per-truck, per-shovel and fleet KPIs (plain JSON): :func:`fleet_sim.kpi.report`,
        and :meth:`foreign_report` under ``"foreign"``."""
        # kpi imports this module for the record types: import it when called, not at
        # import time, so records stays the bottom layer
        from fleet_sim.kpi import report

        out = {**report(self), "foreign": self.foreign_report()}
        if self.traffic:
            out["traffic"] = self.traffic_report()
        return out

    def traffic_report(self) -> dict[str, Any]:
        """``clearance_wait_s`` per truck and in all, ``deadlocks`` (distinct cycles of
        waits the dispatcher reported), ``eta_error_pct`` per leg as a
        distribution: ``(travel - planned ETA) / planned ETA``, p50, p95 and max (legs
        re-planned on the way left out: their ETA was of another route), ``hard_stops``
        (clearances too short to brake for), and from the trace (None without one)
        ``min_gap_m`` and ``opposing_single_lane``.

        From :attr:`waits`: ``wait_by_resource`` (per resource waited for, ``""`` as
        ``unnamed``) and ``wait_by_segment`` (lanes and single lanes gathered under
        ``segment:{id}``, junctions under ``junction:{node}``), each
        ``{name: {"waits", "wait_s", "p95_s", "max_s"}}``
        (:func:`fleet_sim.kpi.wait_by_resource`, :func:`fleet_sim.kpi.wait_by_segment`)."""
        from fleet_sim.kpi import wait_by_resource, wait_by_segment  # see report()

        errs = [100.0 * (t.travel_time_s - t.planned_eta_s) / t.planned_eta_s
                for t in self.trips if t.replans == 0 and t.planned_eta_s > 0]
        dist = ({"p50": float(np.percentile(errs, 50)), "p95": float(np.percentile(errs, 95)),
                 "max": float(max(errs)), "legs": len(errs)} if errs else None)
        waits = {k: float(v) for k, v in sorted(self.clearance_wait_s.items())}
        out: dict[str, Any] = {"clearance_wait_s": waits,
                               "clearance_wait_s_total": float(sum(waits.values())),
                               "eta_error_pct": dist, "deadlocks": self.deadlocks,
                               "hard_stops": self.hard_stops, "min_gap_m": None,
                               "opposing_single_lane": None,
                               "wait_by_resource": wait_by_resource(self.waits),
                               "wait_by_segment": wait_by_segment(self.waits)}
        if self.trace:
            out.update(_trace_kpis(self.trace))
        return out

    def route_report(self) -> dict[str, Any]:
        """What the routes driven said of themselves: :func:`fleet_sim.kpi.route_stats`.

        Not part of :meth:`report`: ``plan_ms`` is wall time, and whether the
        optimum of a route is known can depend on what the dispatcher had
        computed by then, so it need not repeat with the seed.
        """
        from fleet_sim.kpi import route_stats

        return route_stats(self.trips)

    def foreign_report(self) -> dict[str, Any]:
        """``{"tasks", "tonnes", "trucks": {truck_id: {"tasks", "tonnes"}}}`` of the foreign
        loads (trucks that delivered none are left out)."""
        trucks: dict[str, dict[str, Any]] = {}
        for d in self.foreign:
            t = trucks.setdefault(d.truck_id, {"tasks": 0, "tonnes": 0.0})
            t["tasks"] += 1
            t["tonnes"] += d.tonnes
        return {"tasks": len(self.foreign), "tonnes": float(sum(d.tonnes for d in self.foreign)),
                "trucks": dict(sorted(trucks.items()))}

    def trip_rows(self) -> list[dict[str, Any]]:
        """The trips as plain dicts, one per leg (the rows of ``trips.csv``)."""
        return [asdict(t) for t in self.trips]
