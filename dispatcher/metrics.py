"""Dispatcher metrics: a private prometheus-client registry, windowed latency percentiles,
and the :class:`~dispatcher.protocol.Metrics` message.

Every series carries the label ``dispatcher`` (the dispatcher id), so one
dashboard can tell several dispatchers apart:

==================================  =========  ===================================
name                                type       labels, meaning
==================================  =========  ===================================
pitdispatch_requests_total          counter    kind, outcome: requests handled
pitdispatch_errors_total            counter    code: error replies and statuses
pitdispatch_cache_hits_total        counter    route-cache hits
pitdispatch_cache_misses_total      counter    route-cache misses
pitdispatch_routes_published_total  counter    routes sent to trucks
pitdispatch_nodes_expanded_total    counter    search nodes expanded
pitdispatch_plan_seconds            histogram  search time per plan
pitdispatch_e2e_seconds             histogram  request in to reply out
pitdispatch_queue_depth             gauge      plans in flight
pitdispatch_trucks_alive            gauge      trucks with a live liveliness token
pitdispatch_tasks_active            gauge      tasks not yet done or failed
pitdispatch_workers                 gauge      planning workers
pitdispatch_plans_total             counter    method: plans by how they were answered
                                               (search, field, landmarks)
pitdispatch_route_gap_pct           histogram  a planned route's cost over the proven
                                               optimum, in %, where a field knows it
pitdispatch_fields                  gauge      state (ready, pending, skipped): distance
                                               fields of the current terrain version
pitdispatch_field_bytes             gauge      memory of the ready fields
==================================  =========  ===================================

Histogram buckets run from 0.1 ms to 5 s. The ``Metrics`` message carries
p50/p95/p99 of plan and end-to-end latency over a window: the samples of the
last ``window_s`` seconds (60), at most the last ``window_samples`` (2048);
they are computed like ``numpy.percentile`` (linear interpolation).

The registry is this object's own, never prometheus-client's global one, so
several instances (tests, several dispatchers in one process) do not clash.
All methods are thread-safe. Time comes from the injected ``clock`` (seconds,
monotonic), used for uptime and the window.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    generate_latest,
    start_http_server,
)

from dispatcher.protocol import ErrorCode, Header, Metrics, Percentiles

__all__ = ["LATENCY_BUCKETS_S", "METRIC_NAMES", "DispatcherMetrics", "LatencyWindow",
           "MetricsServer"]

LATENCY_BUCKETS_S: tuple[float, ...] = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5,
    1.0, 2.5, 5.0)
"""Histogram bucket bounds in seconds, 0.1 ms to 5 s (plus +Inf)."""
GAP_BUCKETS_PCT: tuple[float, ...] = (0.0, 0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)
"""Bucket bounds of the route gap histogram, in % over the optimum (plus +Inf)."""
METHODS: tuple[str, ...] = ("search", "field", "landmarks")

METRIC_NAMES: tuple[str, ...] = (
    "pitdispatch_requests_total", "pitdispatch_errors_total", "pitdispatch_cache_hits_total",
    "pitdispatch_cache_misses_total", "pitdispatch_routes_published_total",
    "pitdispatch_nodes_expanded_total", "pitdispatch_plan_seconds", "pitdispatch_e2e_seconds",
    "pitdispatch_queue_depth", "pitdispatch_trucks_alive", "pitdispatch_tasks_active",
    "pitdispatch_workers", "pitdispatch_plans_total", "pitdispatch_route_gap_pct",
    "pitdispatch_fields", "pitdispatch_field_bytes")
"""Every series name this module exposes (histograms as their base name)."""

Clock = Callable[[], float]


class LatencyWindow:
    """Recent latency samples: the last ``max_age_s`` seconds, at most ``max_samples``.

    Not thread-safe by itself; :class:`DispatcherMetrics` locks around it.
    """

    def __init__(self, clock: Clock, *, max_samples: int = 2048, max_age_s: float = 60.0) -> None:
        if max_samples < 1 or not max_age_s > 0:
            raise ValueError("max_samples must be >= 1 and max_age_s > 0")
        self._clock = clock
        self.max_age_s = float(max_age_s)
        self._samples: deque[tuple[float, float]] = deque(maxlen=max_samples)

    def add(self, value: float) -> None:
        self._samples.append((self._clock(), float(value)))

    def values(self) -> list[float]:
        """The samples still in the window, oldest first (older ones are forgotten)."""
        cutoff = self._clock() - self.max_age_s
        while self._samples and self._samples[0][0] < cutoff:
            self._samples.popleft()
        return [v for _, v in self._samples]

    def percentiles(self) -> Percentiles:
        """Count, p50, p95 and p99 of the window (all 0 when it is empty)."""
        vals = self.values()
        if not vals:
            return Percentiles(count=0)
        p50, p95, p99 = (max(0.0, float(v)) for v in np.percentile(vals, [50, 95, 99]))
        return Percentiles(count=len(vals), p50=p50, p95=p95, p99=p99)


@dataclass
class MetricsServer:
    """A running ``/metrics`` HTTP server; :meth:`close` stops it."""

    server: Any
    thread: threading.Thread
    addr: str
    port: int

    @property
    def url(self) -> str:
        host = f"[{self.addr}]" if ":" in self.addr else self.addr
        return f"http://{host}:{self.port}/metrics"

    def close(self) -> None:
        """Stop serving, release the socket and wait for the server thread (idempotent)."""
        if self.thread.is_alive():
            self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5.0)

    def __enter__(self) -> MetricsServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DispatcherMetrics:
    """Counters, gauges and latency histograms of one dispatcher.

    Parameters
    ----------
    dispatcher_id
        Value of the ``dispatcher`` label and of ``Metrics.dispatcher_id``.
    clock
        Monotonic seconds; uptime and the percentile window use it.
    window_samples, window_s
        Size of the percentile window (samples, seconds).
    process_metrics
        Also expose prometheus-client's ``process_*`` series (CPU, memory,
        open files) in this registry.

    >>> m = DispatcherMetrics("dispatcher-1", process_metrics=False)
    >>> m.request("route", "ok"); m.plan_done(12.5, 340)
    >>> b"pitdispatch_nodes_expanded_total{dispatcher=\\"dispatcher-1\\"} 340.0" in m.text()
    True
    """

    def __init__(self, dispatcher_id: str, clock: Clock = time.monotonic, *,
                 window_samples: int = 2048, window_s: float = 60.0,
                 process_metrics: bool = True) -> None:
        self.dispatcher_id = dispatcher_id
        self._clock = clock
        self._started = clock()
        self._lock = threading.Lock()
        self.registry = CollectorRegistry(auto_describe=True)
        r, d = self.registry, ("dispatcher",)
        me = {"dispatcher": dispatcher_id}
        self._requests = Counter("pitdispatch_requests", "Requests handled, by kind and outcome",
                                 (*d, "kind", "outcome"), registry=r)
        self._errors = Counter("pitdispatch_errors", "Errors replied or reported, by code",
                               (*d, "code"), registry=r)
        self._hits = Counter("pitdispatch_cache_hits", "Route-cache hits", d,
                             registry=r).labels(**me)
        self._misses = Counter("pitdispatch_cache_misses", "Route-cache misses", d,
                               registry=r).labels(**me)
        self._published = Counter("pitdispatch_routes_published", "Routes published to trucks",
                                  d, registry=r).labels(**me)
        self._nodes = Counter("pitdispatch_nodes_expanded", "Search nodes expanded", d,
                              registry=r).labels(**me)
        self._plan = Histogram("pitdispatch_plan_seconds", "Search time of one plan, seconds",
                               d, buckets=LATENCY_BUCKETS_S, registry=r).labels(**me)
        self._e2e = Histogram("pitdispatch_e2e_seconds",
                              "Request received to reply sent, seconds", d,
                              buckets=LATENCY_BUCKETS_S, registry=r).labels(**me)
        self._queue = Gauge("pitdispatch_queue_depth", "Plans in flight", d,
                            registry=r).labels(**me)
        self._alive = Gauge("pitdispatch_trucks_alive", "Trucks alive (liveliness)", d,
                            registry=r).labels(**me)
        self._tasks = Gauge("pitdispatch_tasks_active", "Tasks neither done nor failed", d,
                            registry=r).labels(**me)
        self._workers = Gauge("pitdispatch_workers", "Planning workers", d,
                              registry=r).labels(**me)
        self._plans = Counter("pitdispatch_plans", "Plans by how they were answered",
                              (*d, "method"), registry=r)
        self._gap = Histogram("pitdispatch_route_gap_pct",
                              "A route's cost over the proven optimum, %", d,
                              buckets=GAP_BUCKETS_PCT, registry=r).labels(**me)
        self._fields = Gauge("pitdispatch_fields", "Distance fields of the current terrain",
                             (*d, "state"), registry=r)
        self._field_bytes = Gauge("pitdispatch_field_bytes", "Memory of the ready fields",
                                  d, registry=r).labels(**me)
        for method in METHODS:
            self._plans.labels(dispatcher=dispatcher_id, method=method)
        for state in ("ready", "pending", "skipped"):
            self._fields.labels(dispatcher=dispatcher_id, state=state)
        for code in ErrorCode:  # every code's series exists from the start, at 0
            self._errors.labels(dispatcher=dispatcher_id, code=code.value)
        if process_metrics:
            ProcessCollector(registry=r)
        # plain mirrors of the counters, for the Metrics message
        self._n_requests: dict[str, int] = {}
        self._n_errors: dict[str, int] = {}
        self._n_hits = self._n_misses = self._n_nodes = self._n_published = 0
        self._queue_depth = self._trucks_alive = self._tasks_active = 0
        self._dispatchers_alive = 1
        self._n_methods: dict[str, int] = {}
        self._field_counts = (0, 0, 0, 0)  # ready, pending, skipped, bytes
        self._route_ok: Any = None  # the requests{kind="route",outcome="ok"} child, once used
        self._plan_window = LatencyWindow(clock, max_samples=window_samples, max_age_s=window_s)
        self._e2e_window = LatencyWindow(clock, max_samples=window_samples, max_age_s=window_s)
        self._gap_window = LatencyWindow(clock, max_samples=window_samples, max_age_s=window_s)

    # -- events ---------------------------------------------------------------------------
    def request(self, kind: str, outcome: str) -> None:
        """One request of ``kind`` (route, task, terrain, ...) ended with ``outcome``."""
        with self._lock:
            self._requests.labels(self.dispatcher_id, kind, outcome).inc()
            key = f"{kind}:{outcome}"
            self._n_requests[key] = self._n_requests.get(key, 0) + 1

    def route_ok(self, e2e_ms: float) -> None:
        """A route request answered with a route, ``e2e_ms`` after it arrived.

        The same counts as ``request("route", "ok")`` and ``e2e(e2e_ms)``, in
        one lock (the hot path of cached replies).
        """
        with self._lock:
            if self._route_ok is None:
                self._route_ok = self._requests.labels(self.dispatcher_id, "route", "ok")
            self._route_ok.inc()
            self._n_requests["route:ok"] = self._n_requests.get("route:ok", 0) + 1
            self._e2e.observe(max(0.0, e2e_ms) / 1e3)
            self._e2e_window.add(e2e_ms)

    def error(self, code: ErrorCode | str) -> None:
        """One error with wire ``code`` was replied or reported."""
        value = code.value if isinstance(code, ErrorCode) else str(code)
        with self._lock:
            self._errors.labels(self.dispatcher_id, value).inc()
            self._n_errors[value] = self._n_errors.get(value, 0) + 1

    def plan_done(self, plan_ms: float, nodes: int, method: str = "search",
                  gap_pct: float | None = None) -> None:
        """A plan finished in ``plan_ms`` after expanding ``nodes``, answered by ``method``,
        ``gap_pct`` over the proven optimum where known."""
        with self._lock:
            self._plan.observe(max(0.0, plan_ms) / 1e3)
            self._nodes.inc(max(0, int(nodes)))
            self._n_nodes += max(0, int(nodes))
            self._plan_window.add(plan_ms)
            self._plans.labels(self.dispatcher_id, method).inc()
            self._n_methods[method] = self._n_methods.get(method, 0) + 1
            if gap_pct is not None:
                self._gap.observe(max(0.0, gap_pct))
                self._gap_window.add(max(0.0, gap_pct))

    def set_fields(self, ready: int, pending: int, skipped: int, nbytes: int) -> None:
        """The distance fields of the current terrain version: ready, pending, left out."""
        with self._lock:
            self._field_counts = (ready, pending, skipped, nbytes)
            for state, n in (("ready", ready), ("pending", pending), ("skipped", skipped)):
                self._fields.labels(self.dispatcher_id, state).set(n)
            self._field_bytes.set(nbytes)

    def e2e(self, ms: float) -> None:
        """A request was answered ``ms`` after it arrived."""
        with self._lock:
            self._e2e.observe(max(0.0, ms) / 1e3)
            self._e2e_window.add(ms)

    def cache(self, hit: bool) -> None:
        """One route-cache lookup."""
        with self._lock:
            if hit:
                self._hits.inc()
                self._n_hits += 1
            else:
                self._misses.inc()
                self._n_misses += 1

    def route_published(self) -> None:
        with self._lock:
            self._published.inc()
            self._n_published += 1

    def set_queue_depth(self, n: int) -> None:
        with self._lock:
            self._queue_depth = max(0, int(n))
            self._queue.set(self._queue_depth)

    def set_dispatchers_alive(self, n: int) -> None:
        """Dispatchers seen alive, this one included (on the Metrics message only)."""
        with self._lock:
            self._dispatchers_alive = max(1, int(n))

    def set_trucks_alive(self, n: int) -> None:
        with self._lock:
            self._trucks_alive = max(0, int(n))
            self._alive.set(self._trucks_alive)

    def set_tasks_active(self, n: int) -> None:
        with self._lock:
            self._tasks_active = max(0, int(n))
            self._tasks.set(self._tasks_active)

    def set_workers(self, n: int) -> None:
        with self._lock:
            self._workers.set(max(0, int(n)))

    # -- reading ------------------------------------------------------------------------
    def plan_percentiles(self) -> Percentiles:
        with self._lock:
            return self._plan_window.percentiles()

    def e2e_percentiles(self) -> Percentiles:
        with self._lock:
            return self._e2e_window.percentiles()

    def snapshot(self, header: Header, terrain_version: str, workers: int) -> Metrics:
        """The :class:`~dispatcher.protocol.Metrics` message now (also sets the workers gauge).

        ``requests`` is keyed ``"kind:outcome"``, ``errors`` by code; only
        non-zero counts appear.
        """
        with self._lock:
            self._workers.set(max(0, int(workers)))
            return Metrics(
                header=header, dispatcher_id=self.dispatcher_id,
                uptime_s=max(0.0, self._clock() - self._started),
                terrain_version=terrain_version, workers=max(0, int(workers)),
                requests=dict(self._n_requests), errors=dict(self._n_errors),
                plan_ms=self._plan_window.percentiles(), e2e_ms=self._e2e_window.percentiles(),
                cache_hits=self._n_hits, cache_misses=self._n_misses,
                queue_depth=self._queue_depth, nodes_expanded=self._n_nodes,
                routes_published=self._n_published, trucks_alive=self._trucks_alive,
                tasks_active=self._tasks_active, plans=dict(self._n_methods),
                gap_pct=self._gap_window.percentiles(), fields_ready=self._field_counts[0],
                fields_pending=self._field_counts[1], field_mb=self._field_counts[3] / 1e6,
                dispatchers_alive=self._dispatchers_alive)

    def text(self) -> bytes:
        """The registry in Prometheus text exposition format."""
        return generate_latest(self.registry)

    def serve_http(self, port: int, addr: str = "127.0.0.1") -> MetricsServer:
        """Serve ``/metrics`` over HTTP on ``addr:port`` (``port=0``: any free port).

        Returns a :class:`MetricsServer` whose ``port`` is the bound port;
        ``close()`` stops it. Raises ``OSError`` if the port is taken.
        """
        started = start_http_server(port, addr=addr, registry=self.registry)
        if not isinstance(started, tuple):  # prometheus-client < 0.20 returned None
            raise RuntimeError("prometheus-client >= 0.20 is needed (start_http_server must "
                               "return the server)")
        server, thread = started
        return MetricsServer(server=server, thread=thread, addr=addr,
                             port=int(server.server_port))
