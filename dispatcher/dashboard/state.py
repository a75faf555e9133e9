"""What the dashboard knows: bus messages folded into one snapshot, plus a metrics history.

:class:`DashboardState` subscribes to a site's keys on a :class:`dispatcher.transport.Bus`
(truck states, routes, the traffic desk's clearances, task statuses, dispatcher
metrics, and the liveliness of dispatchers and trucks) and keeps the latest of each.
:meth:`DashboardState.sample` appends one point to a bounded history of the fleet-wide
numbers; a point taken while no dispatcher is alive, or none has sent metrics for
``stale_s``, holds ``None`` values: that is the gap a chart shows across a restart.

Threads: the bus's delivery thread calls the handlers (decode, update under
a lock, return); any thread may call :meth:`~DashboardState.snapshot`,
:meth:`~DashboardState.history`, :meth:`~DashboardState.routes` and
:meth:`~DashboardState.sample`. Nothing here imports Zenoh or the service.

Time comes from the injected ``clock`` (UTC epoch seconds, default
:func:`time.time`): the page shows wall times, and tests step a fake clock.
Message header stamps are not used for freshness: the simulation stamps its
messages with *sim* time.
"""

from __future__ import annotations

import itertools
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pydantic import ValidationError

from dispatcher.dashboard.clearances import (
    clearance_json,
    is_waiting,
    replaces,
    still_holds,
    traffic_json,
)
from dispatcher.protocol import Clearance, Keys, Metrics, Route, TaskStatus, TruckState, decode
from dispatcher.transport import Bus, Closeable

__all__ = ["HISTORY_FIELDS", "DashboardState", "TerrainInfo"]

log = logging.getLogger(__name__)

Clock = Callable[[], float]
JSON = dict[str, Any]

HISTORY_FIELDS: tuple[str, ...] = (
    "routes_per_s", "requests_per_s", "plan_p50", "plan_p95", "plan_p99", "e2e_p50",
    "e2e_p95", "e2e_p99", "queue_depth", "cache_hit_rate", "trucks_alive")
"""The numbers of one history point besides ``seq``, ``t`` and ``online`` (None in a gap)."""

_FINISHED = ("done", "failed")


@dataclass(frozen=True)
class TerrainInfo:
    """Where the terrain picture lies in world metres, and the named locations.

    ``extent`` is ``(xmin, xmax, ymin, ymax)`` of the cell *edges* (cell centres
    are at ``origin + index * cell``), the same extent the PNG covers.
    """

    name: str
    version: str
    cols: int
    rows: int
    extent: tuple[float, float, float, float]
    locations: dict[str, tuple[float, float]] = field(default_factory=dict)

    @classmethod
    def from_terrain(cls, terrain: Any) -> TerrainInfo:
        """From a :class:`planner.terrain.Terrain`."""
        locs = {name: (float(terrain.world(c, r)[0]), float(terrain.world(c, r)[1]))
                for name, (c, r) in sorted(terrain.locations.items())}
        return cls(name=terrain.name or "terrain", version=terrain.version,
                   cols=int(terrain.cols), rows=int(terrain.rows),
                   extent=terrain.extent,
                   locations=locs)

    def to_json(self) -> JSON:
        return {"name": self.name, "version": self.version, "cols": self.cols,
                "rows": self.rows, "extent": list(self.extent),
                "locations": {k: list(v) for k, v in self.locations.items()}}


@dataclass
class _Dispatcher:
    dispatcher_id: str
    alive: bool = False
    since: float | None = None  # when it last became alive (or went, when not alive)
    last: Metrics | None = None
    last_at: float | None = None
    # (uptime_s, routes_published, requests, cache_hits, cache_misses) of recent messages
    window: deque[tuple[float, int, int, int, int]] = field(default_factory=deque)
    restarts: int = 0


@dataclass
class _Truck:
    truck_id: str
    state: TruckState | None = None
    state_at: float | None = None
    alive: bool | None = None  # None: no liveliness seen either way
    alive_since: float | None = None
    clearance: Clearance | None = None  # the latest one that still holds (_on_clearance)

    def shown_clearance(self) -> Clearance | None:
        """The clearance the page shows: none for a truck offline (one may come late)."""
        return self.clearance if self.alive is not False else None


@dataclass
class _Task:
    status: TaskStatus
    first_at: float
    updated_at: float


def _rate(window: deque[tuple[float, int, int, int, int]], col: int) -> float | None:
    if len(window) < 2:
        return None
    dt = window[-1][0] - window[0][0]
    if dt <= 0:
        return None
    return max(0.0, (window[-1][col] - window[0][col]) / dt)


def _natural(text: str) -> tuple[Any, ...]:
    """Sort key putting ``truck-2`` before ``truck-10``."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", text))


def _finite(v: float | None) -> float | None:
    return v if v is None or math.isfinite(v) else None


def _route_quality(ms: list[Metrics]) -> JSON:
    """Route quality and distance fields of some dispatchers' latest metrics, as JSON.

    ``gap_pct`` (route cost over the proven optimum, %: ``count`` summed, p50/p95/p99
    the largest of the dispatchers that had such routes, None when none had),
    ``plans`` (by method, summed), ``plans_total`` and ``fields`` (``ready``,
    ``pending``, ``mb``, summed). A dispatcher that does not send a figure (one
    older than these fields) is left out of it; a figure no dispatcher sends is None.
    """
    gaps = [m.gap_pct for m in ms if m.gap_pct is not None]
    gap: JSON | None = None
    if gaps:
        known = [g for g in gaps if g.count > 0]
        gap = {"count": sum(g.count for g in gaps)}
        for q in ("p50", "p95", "p99"):
            gap[q] = max(getattr(g, q) for g in known) if known else None
    planned = [m for m in ms if "plans" in m.model_fields_set]
    plans: dict[str, int] | None = None
    if planned:
        plans = {}
        for m in planned:
            for method, n in m.plans.items():
                plans[method] = plans.get(method, 0) + n
    fielded = [m for m in ms if "fields_ready" in m.model_fields_set]
    fields = None if not fielded else {
        "ready": sum(m.fields_ready for m in fielded),
        "pending": sum(m.fields_pending for m in fielded),
        "mb": sum(m.field_mb for m in fielded)}
    return {"gap_pct": gap, "plans": None if plans is None else dict(sorted(plans.items())),
            "plans_total": None if plans is None else sum(plans.values()), "fields": fields}


class DashboardState:
    """The latest of everything a site's bus carries, for one dashboard.

    Parameters
    ----------
    keys
        The site's key layout (prefix and site name).
    terrain
        The terrain picture's placement, sent to the page; None if unknown.
    clock
        UTC epoch seconds; every ``*_at`` time and history ``t`` comes from it.
    history_s, sample_s
        History length and the intended sampling period (seconds); the history
        keeps ``ceil(history_s / sample_s)`` points.
    rate_window_s
        Routes/s, requests/s and the cache hit rate are taken over the metrics
        messages of a dispatcher from the last ``rate_window_s`` of *its* uptime.
    stale_s
        A dispatcher whose last metrics are older than this counts as silent:
        its numbers leave the fleet-wide figures and the history gets a gap.
    max_tasks
        Finished tasks beyond this many are forgotten, oldest first.
    max_route_points
        Route polylines are thinned to at most this many points for the page.

    Notes
    -----
    - Several dispatchers: rates, queue depth, errors, task counts, plans by method
      and distance fields are summed; latency and route-gap percentiles are the
      *largest* of the dispatchers' (each already a 60 s window in the
      dispatcher), which is an upper bound, not a fleet percentile. Use
      Prometheus' histograms for exact fleet-wide quantiles.
    - A dispatcher older than route quality (``plans``, ``gap_pct``, the fields)
      does not send it: those figures are None (``method`` and ``gap_pct`` of its
      routes too), and with several dispatchers it is left out of their sums.
    - A dispatcher restart is seen as its ``uptime_s`` going down: its rate
      window starts again (no negative rates), and ``restarts`` counts it.
      A dispatcher's first message within ``rate_window_s`` of its start is
      measured from zero at uptime 0 (its counters start there), so a burst of
      work before its first metrics message is still counted.
    - Errors by code are the dispatchers' counts since they started; after a
      restart they start again from zero.
    - Per truck only the routes of its latest task are kept, and at most one clearance:
      the latest, dropped when the truck reports another route or revision, stops
      driving a leg, goes offline, or its route goes with its task
      (:mod:`dispatcher.dashboard.clearances`).
    """

    def __init__(self, keys: Keys, terrain: TerrainInfo | None = None, *,
                 clock: Clock = time.time, history_s: float = 600.0, sample_s: float = 1.0,
                 rate_window_s: float = 10.0, stale_s: float = 3.0, max_tasks: int = 200,
                 max_route_points: int = 400) -> None:
        if not (history_s > 0 and sample_s > 0 and rate_window_s > 0 and stale_s > 0):
            raise ValueError("history_s, sample_s, rate_window_s and stale_s must be > 0")
        if max_tasks < 1 or max_route_points < 2:
            raise ValueError("max_tasks must be >= 1 and max_route_points >= 2")
        self.keys = keys
        self.terrain = terrain
        self.sample_s = float(sample_s)
        self.rate_window_s = float(rate_window_s)
        self.stale_s = float(stale_s)
        self.max_tasks = int(max_tasks)
        self.max_route_points = int(max_route_points)
        self._clock = clock
        self._cond = threading.Condition()
        self._version = 0
        self._dispatchers: dict[str, _Dispatcher] = {}
        self._trucks: dict[str, _Truck] = {}
        self._tasks: dict[str, _Task] = {}
        self._routes: dict[str, JSON] = {}  # route_id -> geometry and facts
        self._truck_routes: dict[str, dict[str, str]] = {}  # truck -> route_id -> task_id
        self._route_rev = 0  # grows whenever _routes changes
        self._history: deque[JSON] = deque(maxlen=max(2, math.ceil(history_s / sample_s)))
        self._seq = 0
        self._ever_online = False
        self._offline_since: float | None = None
        self._gaps: deque[tuple[float, float]] = deque(maxlen=10)
        self._bad_messages = 0
        self._handles: list[Closeable] = []
        self.started_at = clock()

    # -- wiring ---------------------------------------------------------------------------
    def attach(self, bus: Bus) -> None:
        """Subscribe to the site's keys on ``bus`` (which stays the caller's to close)."""
        k = self.keys
        self._handles += [
            bus.subscribe(k.truck_states_all(), self._on_truck_state),
            bus.subscribe(k.truck_routes_all(), self._on_route),
            bus.subscribe(k.truck_clearances_all(), self._on_clearance),
            bus.subscribe(k.task_status_all(), self._on_task_status),
            bus.subscribe(k.metrics_all(), self._on_metrics),
            bus.watch_alive(k.alive_dispatchers_all(), self._on_dispatcher_alive),
            bus.watch_alive(k.alive_trucks_all(), self._on_truck_alive),
        ]

    def detach(self) -> None:
        """Withdraw the subscriptions (idempotent)."""
        for h in reversed(self._handles):
            h.close()
        self._handles.clear()

    # -- handlers (bus delivery thread) ---------------------------------------------------
    def _changed(self) -> None:  # with self._cond held
        self._version += 1
        self._cond.notify_all()

    def count_bad(self, key: str, exc: Exception) -> None:
        """Count (and log) a message on ``key`` that could not be used."""
        with self._cond:
            self._bad_messages += 1
        why = exc.errors()[0].get("msg", exc) if isinstance(exc, ValidationError) else exc
        log.warning("dashboard: ignored an invalid message on %s: %s", key, why)

    def set_terrain(self, terrain: TerrainInfo) -> None:
        """The map now shows ``terrain`` (its picture is ready): the next snapshot says so."""
        with self._cond:
            self.terrain = terrain
            self._changed()

    def _on_truck_state(self, key: str, payload: bytes) -> None:
        try:
            st = decode(TruckState, payload)
        except ValidationError as exc:
            self.count_bad(key, exc)
            return
        with self._cond:
            rec = self._trucks.setdefault(st.truck_id, _Truck(st.truck_id))
            rec.state, rec.state_at = st, self._clock()
            if rec.clearance is not None and not still_holds(rec.clearance, st):
                rec.clearance = None
            self._changed()

    def _on_clearance(self, key: str, payload: bytes) -> None:
        try:
            c = decode(Clearance, payload)
        except ValidationError as exc:
            self.count_bad(key, exc)
            return
        with self._cond:
            rec = self._trucks.setdefault(c.truck_id, _Truck(c.truck_id))
            if not replaces(c, rec.clearance):
                return  # an older revision's, come late
            # the desk answers a truck leaving the roads too (to where it stopped): a
            # truck at a station, idle or on another route has no clearance to show
            rec.clearance = c if rec.state is None or still_holds(c, rec.state) else None
            self._changed()

    def _on_route(self, key: str, payload: bytes) -> None:
        try:
            route = decode(Route, payload)
        except ValidationError as exc:
            self.count_bad(key, exc)
            return
        truck_id = route.truck_id or self.keys.chunk(key, 1)
        with self._cond:
            known = self._routes.get(route.route_id)
            if known is not None and known["revision"] >= route.revision:
                return  # a stale or repeated revision
            mine = self._truck_routes.setdefault(truck_id, {})
            rec = self._trucks.get(truck_id)
            for rid, task in list(mine.items()):  # keep only the latest task's routes
                if task != route.task_id:
                    del mine[rid]
                    self._routes.pop(rid, None)
                    if rec is not None and rec.clearance is not None \
                            and rec.clearance.route_id == rid:
                        rec.clearance = None
            mine[route.route_id] = route.task_id or ""
            self._routes[route.route_id] = self._route_json(route, truck_id)
            self._route_rev += 1
            self._changed()

    def _route_json(self, route: Route, truck_id: str) -> JSON:
        pts = route.waypoints
        step = max(1, math.ceil((len(pts) - 1) / (self.max_route_points - 1)))
        kept = list(range(0, len(pts), step))
        if kept[-1] != len(pts) - 1:
            kept.append(len(pts) - 1)
        # metres along the full waypoints (3-D, as TruckState.distance_m and
        # Clearance.until_m count them) at each kept point: the page cuts the cleared
        # stretch out of the thinned line with them
        along = [0.0, *itertools.accumulate(math.dist(a, b) for a, b in itertools.pairwise(pts))]
        return {"route_id": route.route_id, "revision": route.revision, "truck_id": truck_id,
                "task_id": route.task_id, "leg": route.leg, "length_m": route.length_m,
                "eta_s": route.eta_s, "max_grade_pct": route.max_grade_pct,
                "algorithm": route.algorithm, "cache_hit": route.cache_hit,
                "method": route.method if "method" in route.model_fields_set else None,
                "cost": route.cost, "optimal_cost": route.optimal_cost,
                "gap_pct": route.gap_pct,
                "points": [[round(pts[i][0], 1), round(pts[i][1], 1)] for i in kept],
                "along_m": [round(along[i], 1) for i in kept]}

    def _on_task_status(self, key: str, payload: bytes) -> None:
        try:
            st = decode(TaskStatus, payload)
        except ValidationError as exc:
            self.count_bad(key, exc)
            return
        now = self._clock()
        with self._cond:
            rec = self._tasks.get(st.task_id)
            if rec is None:
                self._tasks[st.task_id] = _Task(st, now, now)
            else:
                rec.status, rec.updated_at = st, now
            self._forget_tasks()
            self._changed()

    def _forget_tasks(self) -> None:
        finished = [t for t in self._tasks.values() if t.status.status in _FINISHED]
        extra = len(self._tasks) - self.max_tasks
        if extra > 0:
            for rec in sorted(finished, key=lambda t: t.updated_at)[:extra]:
                del self._tasks[rec.status.task_id]

    def _on_metrics(self, key: str, payload: bytes) -> None:
        try:
            m = decode(Metrics, payload)
        except ValidationError as exc:
            self.count_bad(key, exc)
            return
        with self._cond:
            rec = self._dispatchers.setdefault(m.dispatcher_id, _Dispatcher(m.dispatcher_id))
            if rec.last is not None and (m.uptime_s < rec.last.uptime_s
                                         or m.header.seq < rec.last.header.seq):
                # the dispatcher restarted (a new process counts its uptime and its message
                # numbers from zero; a quick restart may already be past the old uptime)
                rec.window.clear()  # counters start again
                rec.restarts += 1
            if not rec.window and m.uptime_s <= self.rate_window_s:
                # counters start at zero when the dispatcher starts: a first message
                # this early still gives the rate of what it did before it
                rec.window.append((0.0, 0, 0, 0, 0))
            rec.last, rec.last_at = m, self._clock()
            rec.window.append((m.uptime_s, m.routes_published, sum(m.requests.values()),
                               m.cache_hits, m.cache_misses))
            while rec.window and rec.window[0][0] < m.uptime_s - self.rate_window_s:
                rec.window.popleft()
            self._changed()

    def _on_dispatcher_alive(self, key: str, alive: bool) -> None:
        did = key.rsplit("/", 1)[-1]
        now = self._clock()
        with self._cond:
            rec = self._dispatchers.setdefault(did, _Dispatcher(did))
            was_online = self._online()
            rec.alive, rec.since = alive, now
            if not alive:
                rec.window.clear()
            online = self._online()
            if online and not was_online:
                if self._offline_since is not None:
                    self._gaps.append((self._offline_since, now))
                self._offline_since = None
                self._ever_online = True
            elif was_online and not online:
                self._offline_since = now
            self._changed()

    def _on_truck_alive(self, key: str, alive: bool) -> None:
        tid = key.rsplit("/", 1)[-1]
        with self._cond:
            rec = self._trucks.setdefault(tid, _Truck(tid))
            rec.alive, rec.alive_since = alive, self._clock()
            if not alive:
                rec.clearance = None  # off the bus, the truck stops (and the page shows none)
            self._changed()

    # -- reading --------------------------------------------------------------------------
    def _online(self) -> bool:
        return any(d.alive for d in self._dispatchers.values())

    def _fresh(self, now: float) -> list[_Dispatcher]:
        return [d for d in self._dispatchers.values()
                if d.alive and d.last is not None and d.last_at is not None
                and d.last_at >= now - self.stale_s]

    def _aggregate(self, now: float) -> JSON | None:
        fresh = self._fresh(now)
        if not fresh:
            return None
        ms = [d.last for d in fresh if d.last is not None]

        def total_rate(col: int) -> float | None:
            rates = [r for d in fresh if (r := _rate(d.window, col)) is not None]
            return sum(rates) if rates else None

        def pct(which: str) -> JSON:
            ps = [getattr(m, which) for m in ms]
            return {"count": sum(p.count for p in ps), "p50": max(p.p50 for p in ps),
                    "p95": max(p.p95 for p in ps), "p99": max(p.p99 for p in ps)}

        d_hits = sum(d.window[-1][3] - d.window[0][3] for d in fresh if d.window)
        d_miss = sum(d.window[-1][4] - d.window[0][4] for d in fresh if d.window)
        hits, misses = sum(m.cache_hits for m in ms), sum(m.cache_misses for m in ms)
        if d_hits + d_miss > 0:
            hit_rate: float | None = d_hits / (d_hits + d_miss)
        else:
            hit_rate = hits / (hits + misses) if hits + misses > 0 else None
        errors: dict[str, int] = {}
        for m in ms:
            for code, n in m.errors.items():
                errors[code] = errors.get(code, 0) + n
        return {
            "dispatchers": sorted(d.dispatcher_id for d in fresh),
            "routes_per_s": total_rate(1), "requests_per_s": total_rate(2),
            "plan_ms": pct("plan_ms"), "e2e_ms": pct("e2e_ms"),
            "cache_hit_rate": _finite(hit_rate), "cache_hits": hits, "cache_misses": misses,
            "queue_depth": sum(m.queue_depth for m in ms),
            "errors": dict(sorted(errors.items())), "errors_total": sum(errors.values()),
            "routes_published": sum(m.routes_published for m in ms),
            "nodes_expanded": sum(m.nodes_expanded for m in ms),
            "tasks_active": sum(m.tasks_active for m in ms),
            "trucks_alive_reported": max(m.trucks_alive for m in ms),
            "workers": sum(m.workers for m in ms),
            "uptime_s": min(m.uptime_s for m in ms),
            "terrain_version": ms[0].terrain_version,
            **_route_quality(ms),
        }

    def _trucks_alive(self) -> int:
        return sum(1 for t in self._trucks.values() if t.alive)

    def _truck_json(self, rec: _Truck) -> JSON:
        st = rec.state
        shown = rec.shown_clearance()
        out: JSON = {"truck_id": rec.truck_id, "alive": rec.alive, "updated_at": rec.state_at,
                     "clearance": None if shown is None else clearance_json(shown),
                     "waiting": is_waiting(shown, st)}
        if st is None:
            out.update(status="offline" if rec.alive is False else "unknown", x=None, y=None)
            return out
        route = self._routes.get(st.route_id or "")
        eta = (route["eta_s"] * (1.0 - st.progress)
               if route is not None and st.status in ("to_origin", "hauling") else None)
        out.update(
            status="offline" if rec.alive is False else st.status, reported_status=st.status,
            x=st.x, y=st.y, z=st.z, speed_mps=st.speed_mps, loaded=st.loaded,
            payload_t=st.payload_t, task_id=st.task_id, route_id=st.route_id,
            revision=st.revision, progress=st.progress, distance_m=st.distance_m, eta_s=eta,
            leg=route["leg"] if route is not None else None,
            method=route["method"] if route is not None else None,
            gap_pct=route["gap_pct"] if route is not None else None)
        return out

    def _task_json(self, rec: _Task) -> JSON:
        st = rec.status
        return {"task_id": st.task_id, "status": st.status, "truck_id": st.truck_id,
                "eta_s": st.eta_s, "route_ids": list(st.route_ids),
                "error": None if st.error is None else {"code": str(st.error.code),
                                                        "message": st.error.message},
                "first_at": rec.first_at, "updated_at": rec.updated_at}

    def snapshot(self, max_tasks: int = 40) -> JSON:
        """Everything but the history and the route polylines, as plain JSON values.

        Keys: ``now``, ``version``, ``site``, ``terrain``, ``online`` (some
        dispatcher alive), ``stale`` (alive but silent for ``stale_s``),
        ``ever_online``, ``offline_since``, ``gaps`` (recent ``[from, to]``
        outages), ``dispatchers`` (each with its own route ``quality``, as in
        ``metrics``, None before its first metrics), ``metrics`` (fleet-wide
        figures, None when no dispatcher is alive and fresh), ``trucks_alive``
        (from liveliness),
        ``trucks`` (each with its ``clearance``, as
        :func:`~dispatcher.dashboard.clearances.clearance_json`, None when it has
        none, and ``waiting``), ``traffic`` (fleet counts, as
        :func:`~dispatcher.dashboard.clearances.traffic_json`), ``tasks`` (active
        first, then the most recently finished, at most ``max_tasks``),
        ``task_counts``, ``route_ids`` (per truck), ``routes_rev``, ``bad_messages``.
        """
        now = self._clock()
        with self._cond:
            metrics = self._aggregate(now)
            online = self._online()
            tasks = sorted(self._tasks.values(),
                           key=lambda t: (t.status.status in _FINISHED, -t.updated_at))
            counts: dict[str, int] = {}
            for t in self._tasks.values():
                counts[t.status.status] = counts.get(t.status.status, 0) + 1
            return {
                "now": now, "version": self._version, "site": self.keys.site,
                "prefix": self.keys.prefix,
                "terrain": None if self.terrain is None else self.terrain.to_json(),
                "online": online, "stale": online and metrics is None,
                "ever_online": self._ever_online, "offline_since": self._offline_since,
                "gaps": [list(g) for g in self._gaps],
                "dispatchers": [
                    {"dispatcher_id": d.dispatcher_id, "alive": d.alive, "since": d.since,
                     "last_metrics_at": d.last_at, "restarts": d.restarts,
                     "uptime_s": d.last.uptime_s if d.last else None,
                     "terrain_version": d.last.terrain_version if d.last else None,
                     "quality": _route_quality([d.last]) if d.last else None}
                    for d in sorted(self._dispatchers.values(), key=lambda d: d.dispatcher_id)],
                "metrics": metrics,
                "trucks_alive": self._trucks_alive(),
                "trucks": [self._truck_json(t) for _, t in sorted(self._trucks.items(),
                                                                   key=lambda kv: _natural(kv[0]))],
                "tasks": [self._task_json(t) for t in tasks[:max_tasks]],
                "traffic": traffic_json((t.shown_clearance(), t.state)
                                        for t in self._trucks.values()),
                "task_counts": dict(sorted(counts.items())),
                "route_ids": {t: sorted(r) for t, r in sorted(self._truck_routes.items(),
                                                               key=lambda kv: _natural(kv[0]))},
                "routes_rev": self._route_rev,
                "bad_messages": self._bad_messages,
            }

    def routes(self) -> tuple[int, dict[str, JSON]]:
        """``(revision, {route_id: route})``: the routes kept now, with their polylines.

        ``revision`` grows whenever a route is added, replaced or dropped.
        """
        with self._cond:
            return self._route_rev, {k: dict(v) for k, v in self._routes.items()}

    def sample(self) -> JSON:
        """Append one history point taken now and return it.

        The numbers are None (a gap) when no dispatcher is alive and fresh.
        ``seq`` grows by one per point.
        """
        now = self._clock()
        with self._cond:
            agg = self._aggregate(now)
            self._seq += 1
            point: JSON = {"seq": self._seq, "t": now, "online": agg is not None}
            if agg is None:
                point.update(dict.fromkeys(HISTORY_FIELDS))
            else:
                point.update(
                    routes_per_s=agg["routes_per_s"], requests_per_s=agg["requests_per_s"],
                    plan_p50=agg["plan_ms"]["p50"], plan_p95=agg["plan_ms"]["p95"],
                    plan_p99=agg["plan_ms"]["p99"], e2e_p50=agg["e2e_ms"]["p50"],
                    e2e_p95=agg["e2e_ms"]["p95"], e2e_p99=agg["e2e_ms"]["p99"],
                    queue_depth=agg["queue_depth"], cache_hit_rate=agg["cache_hit_rate"],
                    trucks_alive=self._trucks_alive())
            self._history.append(point)
            self._changed()
            return dict(point)

    def history(self, after_seq: int = 0) -> list[JSON]:
        """The history points with ``seq > after_seq``, oldest first."""
        with self._cond:
            return [dict(p) for p in self._history if p["seq"] > after_seq]

    @property
    def version(self) -> int:
        """Grows by one on every change (a message, a liveliness event, a sample)."""
        with self._cond:
            return self._version

    def wait_for(self, predicate: Callable[[JSON], bool], timeout_s: float) -> JSON | None:
        """Block until ``predicate(snapshot())`` holds; return that snapshot, or None on timeout.

        The predicate is checked now and after every change, at most until
        ``timeout_s`` has passed (wall time).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                seen = self._version
            snap = self.snapshot()
            if predicate(snap):
                return snap
            with self._cond:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                if self._version == seen:
                    self._cond.wait(left)
