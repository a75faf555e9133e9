"""Shift KPIs from a :class:`~fleet_sim.records.SimResult`: the ``report.json`` contents.

Definitions (all times in sim seconds, within the shift ``[0, duration_s]``):

cycle
    One delivered load, from the moment the truck sets off empty for the
    shovel to the end of its dump (:class:`~fleet_sim.records.DumpRecord`).
    Its parts, in this order: ``queue_shovel_s``, ``load_s``, ``loaded_haul_s``,
    ``queue_dump_s``, ``dump_s``, ``empty_return_s``; they add up to the cycle
    time, and so do their means. ``p95_s`` is the 95th percentile of the cycle
    times (``numpy.percentile``, linear interpolation).
shovel hang time
    Time a shovel of the shift plan sat idle with no truck to load:
    ``duration_s`` minus the time it spent loading within the shift.
match factor
    ``MF = (N_trucks x mean load time) / (N_loaders x mean truck cycle time)``,
    with the truck cycle time *without queueing* (empty return + load +
    loaded haul + dump), the "non-delayed" cycle of Douglas (1964) as given by
    Burt & Caccetta (2007, Int. J. Mining, Reclamation and Environment 21:4).
    ``N_trucks`` is the simulated fleet, ``N_loaders`` the shovels of the
    shift plan. MF < 1: under-trucked (shovels hang); MF > 1: over-trucked
    (trucks queue).
utilisation
    Share of the shift a truck was productive: driving (empty or loaded),
    being loaded or dumping. Queued and idle time is not productive. The
    fleet value is the mean over the trucks.
eta error
    Mean over the legs of ``|travel_time_s - planned_eta_s| / planned_eta_s``, in %.
headway (bunching)
    Per shovel, the times between consecutive truck arrivals there
    (:func:`shovel_arrivals`, :func:`headway_stats`): p10, p50, p90, mean and
    ``cv`` = population std / mean, the bunching index (about 1 for random,
    Poisson arrivals; 0 for perfectly even ones; above 1: trucks come in bunches).
clearance waits (traffic)
    The stands at the end of a clearance (:class:`~fleet_sim.records.WaitRecord`)
    per resource waited for (:func:`wait_by_resource`) and per road segment or
    junction (:func:`wait_by_segment`): count, total, p95 and max (stands of 0 s
    left out of the count).
route quality
    What the routes driven say of themselves (:func:`route_stats`): legs per
    ``algorithm`` and ``method``, how many knew their optimal cost, the mean
    and max ``gap_pct`` over those that did, the mean and max ``plan_ms``.

Caveats: only cycles completed within the shift count towards cycle times,
tonnes and the match factor, so a short shift under-counts long cycles; a
truck's first cycle starts at its start location (the demo's ``park``), not
at a dump, so its "empty return" is that first drive; loads and dumps still
under way at the end of the shift count towards hang time and utilisation
up to the end of the shift only.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from fleet_sim.records import DumpRecord, ServiceRecord, SimResult, TripRecord, WaitRecord

__all__ = ["BREAKDOWN", "PRODUCTIVE", "UNNAMED", "headway_stats", "match_factor", "report",
           "route_stats", "segment_of", "shovel_arrivals", "wait_by_resource",
           "wait_by_segment"]

BREAKDOWN: tuple[str, ...] = ("queue_shovel_s", "load_s", "loaded_haul_s", "queue_dump_s",
                              "dump_s", "empty_return_s")
"""The parts of a cycle, in the order a report lists them."""

PRODUCTIVE: tuple[str, ...] = ("to_origin", "loading", "hauling", "dumping")
"""Truck statuses that count as utilised."""

UNNAMED = "unnamed"
"""The key of the waits whose clearance named no resource (``WaitRecord.resource == ""``)."""


def cycle_parts(d: DumpRecord) -> dict[str, float]:
    """The breakdown of one cycle (keys :data:`BREAKDOWN`)."""
    return {"queue_shovel_s": d.queued_shovel_s, "load_s": d.load_s,
            "loaded_haul_s": d.haul_s, "queue_dump_s": d.queued_dump_s, "dump_s": d.dump_s,
            "empty_return_s": d.empty_s}


def cycle_stats(dumps: Sequence[DumpRecord]) -> dict[str, Any]:
    """Count, mean and p95 of the cycle time, and the mean of each part."""
    if not dumps:
        return {"count": 0, "mean_s": None, "p95_s": None,
                "breakdown_mean_s": dict.fromkeys(BREAKDOWN)}
    cycles = np.array([d.cycle_s for d in dumps])
    rows = [cycle_parts(d) for d in dumps]
    parts = {k: float(np.mean([r[k] for r in rows])) for k in BREAKDOWN}
    return {"count": len(dumps), "mean_s": float(cycles.mean()),
            "p95_s": float(np.percentile(cycles, 95)), "breakdown_mean_s": parts}


def match_factor(n_trucks: int, n_loaders: int, dumps: Sequence[DumpRecord]) -> float | None:
    """``(n_trucks x mean load time) / (n_loaders x mean non-delayed cycle time)``.

    The non-delayed cycle leaves out both queues (see the module docstring).
    None when no cycle was completed or there is no loader.
    """
    if not dumps or n_loaders <= 0:
        return None
    load = float(np.mean([d.load_s for d in dumps]))
    cycle = float(np.mean([d.empty_s + d.load_s + d.haul_s + d.dump_s for d in dumps]))
    return (n_trucks * load) / (n_loaders * cycle) if cycle > 0 else None


def shovel_arrivals(services: Iterable[ServiceRecord],
                    trips: Iterable[TripRecord]) -> dict[str, list[float]]:
    """Per shovel, the sorted instants trucks arrived there, one per load started.

    A truck's arrival is the end of its last leg before the load started (the
    drive to the shovel): the load's start minus its queue at the shovel.

    Notes
    -----
    Derived from the :class:`~fleet_sim.records.ServiceRecord` of each load
    rather than from the :class:`~fleet_sim.records.DumpRecord` of each cycle:
    a cycle cut by the end of the shift, or a foreign task's, has a load but no
    dump record, and leaving it out would merge two headways into one. A
    shovel serves its queue in order (one ``simpy.Resource``), so the trucks
    still queued at the end (not counted: no load started) arrived after every
    counted one; the arrivals are the first ones, without gaps. A load with no
    leg before it (a truck that started at the shovel) arrives at its start.

    >>> leg = ("t1", "k", "k.e", 1, "to_origin", False, 0.0, 40.0, 40.0, 40.0, 400.0, 0)
    >>> shovel_arrivals([ServiceRecord("s", "shovel", "t1", 55.0, 155.0)], [TripRecord(*leg)])
    {'s': [40.0]}
    """
    ends: dict[str, list[float]] = {}
    for t in trips:
        ends.setdefault(t.truck_id, []).append(t.arrive_s)
    for v in ends.values():
        v.sort()
    out: dict[str, list[float]] = {}
    for s in services:
        if s.kind != "shovel":
            continue
        before = ends.get(s.truck_id, [])
        i = bisect.bisect_right(before, s.start_s)
        out.setdefault(s.station, []).append(before[i - 1] if i else s.start_s)
    return {k: sorted(v) for k, v in sorted(out.items())}


def headway_stats(arrivals: Sequence[float]) -> dict[str, Any] | None:
    """The distribution of the times between consecutive ``arrivals`` (any order), in s.

    Returns
    -------
    dict or None
        ``{"n", "p10", "p50", "p90", "mean", "cv"}``: ``n`` headways (one less
        than the arrivals), percentiles by ``numpy.percentile`` (linear), ``cv``
        = population std / mean (None when the mean is 0). None with fewer than
        two arrivals.

    Notes
    -----
    ``cv`` is the bunching index: about 1 when trucks arrive at random
    (exponential headways), 0 when they arrive evenly spaced. Over a short
    shift it rests on few headways.

    >>> h = headway_stats([300.0, 0.0, 100.0])
    >>> h["n"], h["p50"], h["mean"], round(h["cv"], 4)
    (2, 150.0, 150.0, 0.3333)
    >>> headway_stats([5.0]) is None
    True
    """
    if len(arrivals) < 2:
        return None
    gaps = np.diff(np.sort(np.asarray(arrivals, dtype=np.float64)))
    mean = float(gaps.mean())
    return {"n": len(gaps), "p10": float(np.percentile(gaps, 10)),
            "p50": float(np.percentile(gaps, 50)), "p90": float(np.percentile(gaps, 90)),
            "mean": mean, "cv": float(gaps.std()) / mean if mean > 0 else None}


def _wait_stats(durations: Sequence[float]) -> dict[str, Any]:
    d = np.asarray(durations, dtype=np.float64)
    return {"waits": len(d), "wait_s": float(d.sum()), "p95_s": float(np.percentile(d, 95)),
            "max_s": float(d.max())}


def _waits_by(waits: Iterable[WaitRecord], key: Callable[[str], str]) -> dict[str, Any]:
    groups: dict[str, list[float]] = {}
    for w in waits:
        if w.end_s > w.start_s:  # a stand of 0 s: the clearance grew at the same instant
            groups.setdefault(key(w.resource), []).append(w.end_s - w.start_s)
    return {k: _wait_stats(v) for k, v in sorted(groups.items())}


def segment_of(resource: str) -> str:
    """What a resource name belongs to: ``segment:{id}`` for a lane or a single-lane
    segment, ``junction:{node}`` for a junction, :data:`UNNAMED` for ``""``; any other
    name as it is.

    >>> [segment_of(r) for r in ("lane:ramp:2:+", "single:ramp:2", "junction:7", "")]
    ['segment:ramp:2', 'segment:ramp:2', 'junction:7', 'unnamed']
    """
    if not resource:
        return UNNAMED
    if resource.startswith("lane:") and resource[-2:] in (":+", ":-"):
        return f"segment:{resource[5:-2]}"
    if resource.startswith("single:"):
        return f"segment:{resource[7:]}"
    return resource


def wait_by_resource(waits: Iterable[WaitRecord]) -> dict[str, Any]:
    """Per resource waited for (sorted; ``""`` as :data:`UNNAMED`): ``{"waits", "wait_s",
    "p95_s", "max_s"}`` of the stands' durations, in s (``p95_s`` by ``numpy.percentile``).

    Notes
    -----
    A stand of 0 s is left out (a truck at the end of its clearance as a leg
    starts, answered at the same sim instant: no wait), so ``waits`` counts
    real waits and a resource with none is not listed; the totals are the same
    either way, so they add up to the trucks' ``clearance_wait_s``.

    >>> w = [WaitRecord("t1", "single:r", 0.0, 10.0), WaitRecord("t2", "", 5.0, 7.0),
    ...      WaitRecord("t1", "", 20.0, 20.0)]
    >>> wait_by_resource(w)["unnamed"]
    {'waits': 1, 'wait_s': 2.0, 'p95_s': 2.0, 'max_s': 2.0}
    """
    return _waits_by(waits, lambda r: r or UNNAMED)


def wait_by_segment(waits: Iterable[WaitRecord]) -> dict[str, Any]:
    """:func:`wait_by_resource` with the resources gathered by :func:`segment_of`: both lanes
    of a segment together, under ``segment:{id}``."""
    return _waits_by(waits, segment_of)


def _busy_within(services: Iterable[ServiceRecord], until: float) -> float:
    return float(sum(max(0.0, min(s.end_s, until) - s.start_s) for s in services
                     if s.start_s < until))


def _travel(trips: Sequence[TripRecord]) -> dict[str, Any]:
    timed = [t for t in trips if t.planned_eta_s > 0]
    err = (float(np.mean([abs(t.travel_time_s - t.planned_eta_s) / t.planned_eta_s
                          for t in timed]) * 100) if timed else 0.0)
    return {"legs": len(trips), "distance_m": float(sum(t.length_m for t in trips)),
            "driving_s": float(sum(t.travel_time_s for t in trips)),
            "loaded_travel_s": float(sum(t.travel_time_s for t in trips if t.loaded)),
            "empty_travel_s": float(sum(t.travel_time_s for t in trips if not t.loaded)),
            "eta_error_pct": err}


def _counts(values: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items()))


def route_stats(trips: Sequence[TripRecord]) -> dict[str, Any]:
    """The quality of the routes driven, one per leg (its final revision); plain JSON types.

    Returns
    -------
    dict
        ``legs``; ``algorithms`` and ``methods``: ``{name: legs}``;
        ``optimal_cost_known``: legs whose route gave ``optimal_cost``;
        ``gap_pct_mean``, ``gap_pct_max``: over those legs (None if there are
        none); ``plan_ms_mean``, ``plan_ms_max`` (None without legs).

    Notes
    -----
    A leg answered from the dispatcher's route cache carries the plan's own
    ``plan_ms``, so a plan counts once per leg it answered, not once. Legs
    whose optimum is unknown are left out of the gap, not counted as 0 %.

    >>> leg = ("t1", "k", "k.haul", 1, "haul", True, 0.0, 9.0, 9.0, 9.0, 40.0, 0)
    >>> s = route_stats([TripRecord(*leg, algorithm="exact", plan_ms=2.0, cost=11.0,
    ...                             optimal_cost=10.0, gap_pct=10.0),
    ...                  TripRecord(*leg, algorithm="exact", plan_ms=4.0)])
    >>> s["legs"], s["methods"], s["optimal_cost_known"], s["gap_pct_max"], s["plan_ms_mean"]
    (2, {'search': 2}, 1, 10.0, 3.0)
    """
    gaps = [t.gap_pct for t in trips if t.optimal_cost is not None and t.gap_pct is not None]
    plan_ms = [t.plan_ms for t in trips]
    return {"legs": len(trips), "algorithms": _counts(t.algorithm for t in trips),
            "methods": _counts(t.method for t in trips),
            "optimal_cost_known": sum(1 for t in trips if t.optimal_cost is not None),
            "gap_pct_mean": float(np.mean(gaps)) if gaps else None,
            "gap_pct_max": float(max(gaps)) if gaps else None,
            "plan_ms_mean": float(np.mean(plan_ms)) if plan_ms else None,
            "plan_ms_max": float(max(plan_ms)) if plan_ms else None}


def report(result: SimResult) -> dict[str, Any]:
    """Per-truck, per-shovel and fleet KPIs of a run (plain JSON types).

    Returns
    -------
    dict
        ``{"duration_s", "seed", "fleet": {...}, "feeds": {"shovel->dest": {...}},
        "shovels": {name: {...}}, "trucks": {truck_id: {...}}}``. ``fleet`` keeps ``tonnes``,
        ``tonnes_per_hour``, ``trips`` (loads dumped) and ``eta_error_pct``
        under those names; see docs/FLEET_SIM.md for every key.
    """
    dur = result.duration_s
    hours = dur / 3600.0
    trips_of: dict[str, list[TripRecord]] = {t: [] for t in result.truck_ids}
    dumps_of: dict[str, list[DumpRecord]] = {t: [] for t in result.truck_ids}
    for tr in result.trips:
        trips_of.setdefault(tr.truck_id, []).append(tr)
    for d in result.dumps:
        dumps_of.setdefault(d.truck_id, []).append(d)

    def truck_kpis(tid: str) -> dict[str, Any]:
        dumps = dumps_of[tid]
        tonnes = float(sum(d.tonnes for d in dumps))
        status = dict(result.status_s.get(tid, {}))
        productive = sum(status.get(s, 0.0) for s in PRODUCTIVE)
        cyc = cycle_stats(dumps)
        return {"tonnes": tonnes, "tonnes_per_hour": tonnes / hours if hours > 0 else 0.0,
                "trips": len(dumps), **_travel(trips_of[tid]),
                "queued_s": status.get("queued", 0.0), "idle_s": status.get("idle", 0.0),
                "utilisation_pct": productive / dur * 100 if dur > 0 else 0.0,
                "cycle_mean_s": cyc["mean_s"], "cycle_p95_s": cyc["p95_s"],
                "status_s": {k: status[k] for k in sorted(status)}}

    trucks = {tid: truck_kpis(tid) for tid in result.truck_ids}
    shovels: dict[str, Any] = {}
    arrivals = shovel_arrivals(result.services, result.trips)
    for name in result.shovels:
        served = [s for s in result.services if s.station == name and s.kind == "shovel"]
        busy = _busy_within(served, dur)
        shovels[name] = {"loads_started": sum(1 for s in served if s.start_s < dur),
                         "loading_s": busy, "hang_s": dur - busy,
                         "hang_pct": (dur - busy) / dur * 100 if dur > 0 else 0.0,
                         "headway_s": headway_stats(arrivals.get(name, []))}
    tonnes = float(sum(d.tonnes for d in result.dumps))
    fleet: dict[str, Any] = {
        "tonnes": tonnes, "tonnes_per_hour": tonnes / hours if hours > 0 else 0.0,
        "trips": len(result.dumps), **_travel(result.trips),
        "queued_s": float(sum(t["queued_s"] for t in trucks.values())),
        "trucks": len(result.truck_ids), "failed_tasks": result.failed_tasks,
        "cancelled_tasks": len(result.cancelled),
        "utilisation_pct": (float(np.mean([t["utilisation_pct"] for t in trucks.values()]))
                            if trucks else 0.0),
        "cycle": cycle_stats(result.dumps),
        "shovel_hang_s": float(sum(s["hang_s"] for s in shovels.values())),
        "match_factor": match_factor(len(result.truck_ids), len(result.shovels), result.dumps),
        "loaders": len(result.shovels),
    }
    feeds: dict[str, Any] = {}
    for d in result.dumps:
        feeds.setdefault(f"{d.shovel}->{d.destination}", []).append(d)
    by_feed = {k: {"tonnes": float(sum(d.tonnes for d in v)), "trips": len(v),
                   "cycle": cycle_stats(v)} for k, v in sorted(feeds.items())}
    return {"duration_s": dur, "seed": result.seed, "fleet": fleet, "feeds": by_feed,
            "shovels": shovels, "trucks": trucks}
