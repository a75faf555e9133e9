"""Dispatcher metrics: the Prometheus text, the windowed percentiles, the Metrics message, HTTP."""

from __future__ import annotations

import socket
import threading
import urllib.error
import urllib.request
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import prometheus_client
import pytest
from prometheus_client.parser import text_string_to_metric_families

from dispatcher.metrics import LATENCY_BUCKETS_S, METRIC_NAMES, DispatcherMetrics, LatencyWindow
from dispatcher.protocol import ErrorCode, Header, Metrics, decode, encode

ID = "dispatcher-1"
Samples = dict[tuple[str, frozenset[tuple[str, str]]], float]


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def samples(m: DispatcherMetrics) -> Samples:
    out: Samples = {}
    for family in text_string_to_metric_families(m.text().decode()):
        for s in family.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def value(s: Samples, name: str, **labels: str) -> float:
    return s[(name, frozenset({"dispatcher": ID, **labels}.items()))]


def header(seq: int = 0) -> Header:
    return Header(sender=ID, seq=seq, stamp=datetime(2025, 1, 1, tzinfo=UTC))


def exercised(clock: FakeClock | None = None) -> DispatcherMetrics:
    m = DispatcherMetrics(ID, clock=clock or FakeClock(), process_metrics=False)
    m.request("route", "ok")
    m.request("route", "ok")
    m.request("route", "timeout")
    m.request("task", "accepted")
    m.error(ErrorCode.TIMEOUT)
    m.error("unreachable")
    m.error("unreachable")
    m.plan_done(0.4, 100)     # 0.4 ms: in the 0.5 ms bucket
    m.plan_done(30.0, 2500)   # 30 ms: in the 50 ms bucket
    m.e2e(2.0)
    m.cache(True)
    m.cache(False)
    m.cache(False)
    m.route_published()
    m.set_queue_depth(7)
    m.set_trucks_alive(12)
    m.set_tasks_active(3)
    m.set_workers(4)
    return m


def test_text_parses_and_has_every_name_with_its_value() -> None:
    s = samples(exercised())
    names = {name for name, _ in s}
    for n in METRIC_NAMES:
        assert n in names or f"{n}_count" in names, n
    assert value(s, "pitdispatch_requests_total", kind="route", outcome="ok") == 2
    assert value(s, "pitdispatch_requests_total", kind="route", outcome="timeout") == 1
    assert value(s, "pitdispatch_requests_total", kind="task", outcome="accepted") == 1
    assert value(s, "pitdispatch_errors_total", code="timeout") == 1
    assert value(s, "pitdispatch_errors_total", code="unreachable") == 2
    for code in ErrorCode:  # every code is exposed from the start
        assert ("pitdispatch_errors_total",
                frozenset({"dispatcher": ID, "code": code.value}.items())) in s
    assert value(s, "pitdispatch_errors_total", code="internal") == 0
    assert value(s, "pitdispatch_cache_hits_total") == 1
    assert value(s, "pitdispatch_cache_misses_total") == 2
    assert value(s, "pitdispatch_routes_published_total") == 1
    assert value(s, "pitdispatch_nodes_expanded_total") == 2600
    assert value(s, "pitdispatch_plan_seconds_count") == 2
    assert value(s, "pitdispatch_plan_seconds_sum") == pytest.approx(0.0304)
    assert value(s, "pitdispatch_plan_seconds_bucket", le="0.0005") == 1
    assert value(s, "pitdispatch_plan_seconds_bucket", le="0.025") == 1
    assert value(s, "pitdispatch_plan_seconds_bucket", le="0.05") == 2
    assert value(s, "pitdispatch_plan_seconds_bucket", le="+Inf") == 2
    assert value(s, "pitdispatch_e2e_seconds_count") == 1
    assert value(s, "pitdispatch_e2e_seconds_bucket", le="0.001") == 0
    assert value(s, "pitdispatch_e2e_seconds_bucket", le="0.0025") == 1
    assert value(s, "pitdispatch_queue_depth") == 7
    assert value(s, "pitdispatch_trucks_alive") == 12
    assert value(s, "pitdispatch_tasks_active") == 3
    assert value(s, "pitdispatch_workers") == 4


def test_buckets_span_a_tenth_of_a_millisecond_to_five_seconds() -> None:
    assert LATENCY_BUCKETS_S[0] == 0.0001 and LATENCY_BUCKETS_S[-1] == 5.0
    assert list(LATENCY_BUCKETS_S) == sorted(set(LATENCY_BUCKETS_S))
    s = samples(DispatcherMetrics(ID, process_metrics=False))
    les = sorted(float(dict(labels)["le"]) for name, labels in s
                 if name == "pitdispatch_e2e_seconds_bucket")
    assert les == [*LATENCY_BUCKETS_S, float("inf")]


def test_own_registry_never_the_global_one() -> None:
    a = exercised()
    b = DispatcherMetrics("dispatcher-2", process_metrics=False)
    assert a.registry is not b.registry is not prometheus_client.REGISTRY
    global_text = prometheus_client.generate_latest(prometheus_client.REGISTRY).decode()
    assert "pitdispatch_" not in global_text
    sb = samples(b)
    assert sb[("pitdispatch_cache_hits_total", frozenset({"dispatcher": "dispatcher-2"}.items()))
              ] == 0


def test_process_metrics_are_optional() -> None:
    with_process = DispatcherMetrics(ID).text().decode()
    without = DispatcherMetrics(ID, process_metrics=False).text().decode()
    if Path("/proc/self/stat").exists():  # prometheus-client reads them from /proc
        assert "process_cpu_seconds_total" in with_process
    assert "process_" not in without


# -- percentiles -----------------------------------------------------------------------------
def test_percentiles_match_numpy() -> None:
    rng = np.random.default_rng(5)
    plan_ms = rng.lognormal(2.0, 1.0, size=1500)
    e2e_ms = rng.exponential(8.0, size=700)
    m = DispatcherMetrics(ID, clock=FakeClock(), process_metrics=False)
    for v in plan_ms:
        m.plan_done(float(v), 1)
    for v in e2e_ms:
        m.e2e(float(v))
    for got, data in ((m.plan_percentiles(), plan_ms), (m.e2e_percentiles(), e2e_ms)):
        want = np.percentile(data, [50, 95, 99])
        assert got.count == len(data)
        assert [got.p50, got.p95, got.p99] == pytest.approx(want.tolist(), rel=1e-12)


def test_window_keeps_the_last_2048_samples() -> None:
    m = DispatcherMetrics(ID, clock=FakeClock(), process_metrics=False)
    data = np.arange(3000, dtype=float)
    for v in data:
        m.e2e(float(v))
    p = m.e2e_percentiles()
    assert p.count == 2048
    assert [p.p50, p.p95, p.p99] == pytest.approx(np.percentile(data[-2048:], [50, 95, 99]))


def test_window_forgets_samples_older_than_60_s() -> None:
    clock = FakeClock()
    m = DispatcherMetrics(ID, clock=clock, process_metrics=False)
    for v in (100.0, 200.0, 300.0):
        m.plan_done(v, 1)
    clock.t += 30
    for v in (1.0, 2.0):
        m.plan_done(v, 1)
    clock.t += 40  # the first three are now 70 s old, the last two 40 s
    p = m.plan_percentiles()
    assert p.count == 2
    assert [p.p50, p.p95, p.p99] == pytest.approx(np.percentile([1.0, 2.0], [50, 95, 99]))
    clock.t += 21
    assert m.plan_percentiles().count == 0 and m.plan_percentiles().p99 == 0.0
    # the histogram still counts every plan (it is cumulative)
    assert value(samples(m), "pitdispatch_plan_seconds_count") == 5


def test_latency_window_by_itself() -> None:
    clock = FakeClock(0.0)
    w = LatencyWindow(clock, max_samples=3, max_age_s=10.0)
    for v in (5.0, 6.0, 7.0, 8.0):
        w.add(v)
    assert w.values() == [6.0, 7.0, 8.0]
    with pytest.raises(ValueError):
        LatencyWindow(clock, max_samples=0)


# -- the Metrics message ----------------------------------------------------------------------
def test_snapshot_is_a_valid_metrics_message() -> None:
    clock = FakeClock(500.0)
    m = exercised(clock)
    clock.t += 12.5
    snap = m.snapshot(header(3), "abcd1234", workers=2)
    assert isinstance(snap, Metrics)
    assert snap.dispatcher_id == ID and snap.header.seq == 3
    assert snap.uptime_s == pytest.approx(12.5)
    assert snap.terrain_version == "abcd1234" and snap.workers == 2
    assert snap.requests == {"route:ok": 2, "route:timeout": 1, "task:accepted": 1}
    assert snap.errors == {"timeout": 1, "unreachable": 2}
    assert (snap.cache_hits, snap.cache_misses) == (1, 2)
    assert (snap.queue_depth, snap.trucks_alive, snap.tasks_active) == (7, 12, 3)
    assert (snap.nodes_expanded, snap.routes_published) == (2600, 1)
    assert snap.plan_ms.count == 2
    assert snap.plan_ms.p50 == pytest.approx(float(np.percentile([0.4, 30.0], 50)))
    assert snap.e2e_ms.count == 1 and snap.e2e_ms.p99 == pytest.approx(2.0)
    assert decode(Metrics, encode(snap)) == snap
    # snapshot also updates the workers gauge
    assert value(samples(m), "pitdispatch_workers") == 2


def test_fresh_snapshot_is_all_zero() -> None:
    m = DispatcherMetrics(ID, clock=FakeClock(), process_metrics=False)
    snap = m.snapshot(header(), "v", workers=0)
    assert snap.requests == {} and snap.errors == {}
    assert snap.plan_ms.count == 0 and snap.e2e_ms.count == 0 and snap.uptime_s == 0


def test_counts_are_exact_under_concurrent_updates() -> None:
    m = DispatcherMetrics(ID, process_metrics=False)
    n, per = 8, 2000

    def hammer() -> None:
        for i in range(per):
            m.request("route", "ok")
            m.cache(i % 2 == 0)
            m.plan_done(1.0, 3)

    threads = [threading.Thread(target=hammer) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    snap = m.snapshot(header(), "v", workers=0)
    assert snap.requests == {"route:ok": n * per}
    assert snap.cache_hits == snap.cache_misses == n * per // 2
    assert snap.nodes_expanded == 3 * n * per
    s = samples(m)
    assert value(s, "pitdispatch_requests_total", kind="route", outcome="ok") == n * per
    assert value(s, "pitdispatch_plan_seconds_count") == n * per
    assert snap.plan_ms.count == 2048


# -- HTTP -----------------------------------------------------------------------------------------
def fetch(url: str) -> tuple[int, str, bytes]:
    with urllib.request.urlopen(url, timeout=5) as resp:
        return resp.status, resp.headers.get("Content-Type", ""), resp.read()


def test_http_metrics_on_a_chosen_free_port() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    m = exercised()
    server = m.serve_http(port, addr="127.0.0.1")
    try:
        assert server.port == port
        assert server.url == f"http://127.0.0.1:{port}/metrics"
        status, ctype, body = fetch(server.url)
        assert status == 200 and ctype.startswith("text/plain")
        fams = {f.name for f in text_string_to_metric_families(body.decode())}
        assert "pitdispatch_requests" in fams and "pitdispatch_plan_seconds" in fams
        m.request("route", "ok")  # live: the next scrape sees it
        text = fetch(server.url)[2].decode()
        line = 'pitdispatch_requests_total{dispatcher="dispatcher-1",kind="route",outcome="ok"} 3.0'
        assert line in text
    finally:
        server.close()
    with pytest.raises(urllib.error.URLError):
        fetch(server.url)
    server.close()  # idempotent


def test_http_metrics_on_port_zero_and_close() -> None:
    m = DispatcherMetrics(ID, process_metrics=False)
    with m.serve_http(0) as server:
        assert server.port > 0 and server.addr == "127.0.0.1"
        assert fetch(server.url)[0] == 200
    assert not server.thread.is_alive()
    # the listening socket is gone: the port can be bound again (connections the
    # server closed may linger in TIME_WAIT, which SO_REUSEADDR allows)
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", server.port))
        s.listen()
