"""DashboardState over an InMemoryBus with real protocol messages."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from dash_helpers import FakeClock, header

from dispatcher.dashboard import DashboardState, TerrainInfo
from dispatcher.metrics import DispatcherMetrics
from dispatcher.protocol import (
    Clearance,
    Error,
    ErrorCode,
    HaulTask,
    Header,
    Keys,
    Point,
    Route,
    TaskStatus,
    TruckState,
    encode,
)
from dispatcher.site import Site
from dispatcher.transport import InMemoryBus

KEYS = Keys("mine", "demo")
WAIT_S = 10.0


@pytest.fixture
def net() -> Iterator[tuple[InMemoryBus, InMemoryBus]]:
    """(the dashboard's session, a publisher's session) on one in-memory network."""
    a = InMemoryBus()
    b = a.connect()
    yield a, b
    b.close()
    a.close()


def make_state(bus: InMemoryBus, clock: FakeClock, **kw: Any) -> DashboardState:
    st = DashboardState(KEYS, clock=clock, **kw)
    st.attach(bus)
    return st


def route(route_id: str, truck: str, task: str, leg: str, *, revision: int = 1,
          n: int = 3, eta_s: float = 100.0, **kw: Any) -> Route:
    pts = tuple((float(i), float(2 * i), 0.0) for i in range(n))
    return Route(header=header("d1"), route_id=route_id, revision=revision, task_id=task,
                 truck_id=truck, leg=leg, terrain_version="v1", algorithm="improved",  # type: ignore[arg-type]
                 profile="loaded", optimal=False, waypoints=pts, length_m=float(n),
                 cost=kw.pop("cost", 1.0), eta_s=eta_s, max_grade_pct=3.0, nodes_expanded=10,
                 plan_ms=1.0, **kw)


QUALITY_FIELDS = ("plans", "gap_pct", "fields_ready", "fields_pending", "field_mb")


def older(payload: bytes, *names: str) -> bytes:
    """``payload`` as a dispatcher older than route quality sends it: without ``names``."""
    body = json.loads(payload)
    for name in names:
        body.pop(name, None)
    return json.dumps(body).encode()


def until(st: DashboardState, pred: Any, what: str) -> dict[str, Any]:
    snap = st.wait_for(pred, WAIT_S)
    assert snap is not None, f"timed out waiting for {what}: {st.snapshot()}"
    return snap


def metrics_message(m: DispatcherMetrics) -> bytes:
    return encode(m.snapshot(header(m.dispatcher_id), "v1", workers=2))


def test_trucks_routes_and_eta(net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock())
    pub.put(KEYS.truck_route("truck-1"), encode(route("r-a", "truck-1", "t1", "to_origin")))
    pub.put(KEYS.truck_route("truck-1"), encode(route("r-b", "truck-1", "t1", "haul")))
    pub.put(KEYS.truck_state("truck-1"), encode(TruckState(
        header=header("truck-1"), truck_id="truck-1", x=10.0, y=20.0, status="to_origin",
        route_id="r-a", revision=1, progress=0.25, speed_mps=5.0)))
    snap = until(st, lambda s: s["trucks"] and s["trucks"][0]["x"] == 10.0, "the truck")
    t = snap["trucks"][0]
    assert (t["truck_id"], t["status"], t["leg"], t["loaded"]) == ("truck-1", "to_origin",
                                                                  "to_origin", False)
    assert t["eta_s"] == pytest.approx(75.0)  # the leg's eta_s, scaled by what is left
    assert snap["route_ids"] == {"truck-1": ["r-a", "r-b"]}
    rev, routes = st.routes()
    assert routes["r-a"]["points"] == [[0.0, 0.0], [1.0, 2.0], [2.0, 4.0]]

    # a higher revision replaces, a stale one is ignored
    pub.put(KEYS.truck_route("truck-1"), encode(route("r-a", "truck-1", "t1", "to_origin",
                                                      revision=2, n=5)))
    pub.put(KEYS.truck_route("truck-1"), encode(route("r-a", "truck-1", "t1", "to_origin",
                                                      revision=1, n=7)))
    pub.put(KEYS.truck_state("truck-1"), encode(TruckState(
        header=header("truck-1"), truck_id="truck-1", x=11.0, y=20.0, status="hauling",
        loaded=True, payload_t=220.0, route_id="r-b", revision=1, progress=0.5)))
    snap = until(st, lambda s: s["trucks"][0]["x"] == 11.0, "the second state")
    assert st.routes()[1]["r-a"]["revision"] == 2
    assert len(st.routes()[1]["r-a"]["points"]) == 5
    assert st.routes()[0] > rev
    assert snap["trucks"][0]["payload_t"] == 220.0 and snap["trucks"][0]["eta_s"] == 50.0

    # the next task's route drops the old task's routes
    pub.put(KEYS.truck_route("truck-1"), encode(route("r-c", "truck-1", "t2", "to_origin")))
    snap = until(st, lambda s: s["route_ids"]["truck-1"] == ["r-c"], "the new task's route")
    assert set(st.routes()[1]) == {"r-c"}


def test_truck_liveliness_marks_offline(net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock())
    token = pub.token(KEYS.alive_truck("truck-2"))
    pub.put(KEYS.truck_state("truck-2"), encode(TruckState(
        header=header("truck-2"), truck_id="truck-2", x=1.0, y=2.0, status="loading")))
    until(st, lambda s: s["trucks_alive"] == 1 and s["trucks"][0]["status"] == "loading",
          "truck-2 alive and loading")
    token.close()
    snap = until(st, lambda s: s["trucks_alive"] == 0, "truck-2 gone")
    t = snap["trucks"][0]
    assert t["status"] == "offline" and t["reported_status"] == "loading" and t["alive"] is False


def test_tasks_latest_status_errors_and_bound(net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    clock = FakeClock()
    st = make_state(dash_bus, clock, max_tasks=3)
    for status in ("accepted", "planned", "in_progress"):
        pub.put(KEYS.task_status("t1"), encode(TaskStatus(
            header=header("d1"), task_id="t1", status=status, truck_id="truck-1",  # type: ignore[arg-type]
            eta_s=300.0)))
    err = Error(code=ErrorCode.UNREACHABLE, message="no route from shovel-9 to crusher")
    pub.put(KEYS.task_status("t2"), encode(TaskStatus(header=header("d1"), task_id="t2",
                                                      status="failed", error=err)))
    snap = until(st, lambda s: s["task_counts"] == {"failed": 1, "in_progress": 1},
                 "two tasks")
    assert [t["task_id"] for t in snap["tasks"]] == ["t1", "t2"]  # active first
    assert snap["tasks"][0]["eta_s"] == 300.0
    assert snap["tasks"][1]["error"] == {"code": "unreachable",
                                         "message": "no route from shovel-9 to crusher"}
    for i in range(3, 7):  # finished tasks beyond max_tasks are forgotten, oldest first
        clock.t += 1
        pub.put(KEYS.task_status(f"t{i}"), encode(TaskStatus(header=header("d1"),
                                                             task_id=f"t{i}", status="done")))
    snap = until(st, lambda s: "t6" in {t["task_id"] for t in s["tasks"]}, "task t6")
    assert {t["task_id"] for t in snap["tasks"]} == {"t1", "t5", "t6"}


def test_rates_and_a_gap_across_a_dispatcher_restart(
        net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    clock = FakeClock()
    st = make_state(dash_bus, clock, rate_window_s=10.0, stale_s=3.0)
    assert st.sample()["online"] is False  # nothing yet: a gap

    up = [0.0]
    m = DispatcherMetrics("d1", clock=lambda: up[0], process_metrics=False)
    token = pub.token(KEYS.alive_dispatcher("d1"))
    until(st, lambda s: s["online"], "d1 online")
    up[0] = 1.0
    pub.put(KEYS.metrics("d1"), metrics_message(m))
    up[0] = 2.0
    for _ in range(4):
        m.route_published()
        m.plan_done(8.0, 100)
        m.cache(hit=False)
    m.cache(hit=True)
    m.error(ErrorCode.OVERLOADED)
    m.set_queue_depth(3)
    pub.put(KEYS.metrics("d1"), metrics_message(m))
    snap = until(st, lambda s: s["metrics"] and s["metrics"]["routes_published"] == 4,
                 "d1's metrics")
    agg = snap["metrics"]
    assert agg["routes_per_s"] == pytest.approx(4 / 2.0)  # counters are 0 at uptime 0
    assert agg["plan_ms"]["p50"] == pytest.approx(8.0) and agg["plan_ms"]["count"] == 4
    assert agg["cache_hit_rate"] == pytest.approx(1 / 5)
    assert agg["errors"]["overloaded"] == 1 and agg["errors_total"] == 1
    assert agg["queue_depth"] == 3
    first = st.sample()
    assert first["online"] and first["routes_per_s"] == pytest.approx(2.0)
    assert first["plan_p95"] == pytest.approx(8.0)

    # the dispatcher goes: offline since now, the next points are a gap
    clock.t += 1
    went_at = clock.t
    token.close()
    snap = until(st, lambda s: not s["online"], "d1 offline")
    assert snap["offline_since"] == went_at and snap["metrics"] is None
    clock.t += 1
    gap = st.sample()
    assert gap["online"] is False and gap["routes_per_s"] is None and gap["plan_p95"] is None

    # it comes back (a new process: uptime starts again); numbers return, the gap is recorded
    clock.t += 5
    back_at = clock.t
    up[0] = 0.0
    m2 = DispatcherMetrics("d1", clock=lambda: up[0], process_metrics=False)
    up[0] = 0.5
    m2.route_published()
    token = pub.token(KEYS.alive_dispatcher("d1"))
    pub.put(KEYS.metrics("d1"), metrics_message(m2))
    snap = until(st, lambda s: s["metrics"] and s["metrics"]["routes_published"] == 1,
                 "d1 back")
    assert snap["online"] and snap["offline_since"] is None
    assert snap["gaps"] == [[went_at, back_at]]
    assert snap["dispatchers"][0]["restarts"] == 1
    assert snap["metrics"]["routes_per_s"] == pytest.approx(1 / 0.5)  # never negative
    after = st.sample()
    assert after["online"] and after["routes_per_s"] == pytest.approx(2.0)
    hist = st.history()
    assert [p["online"] for p in hist] == [False, True, False, True]
    assert [p["seq"] for p in hist] == [1, 2, 3, 4]
    assert st.history(after_seq=3) == [after]
    token.close()


def test_silent_dispatcher_is_stale(net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    clock = FakeClock()
    st = make_state(dash_bus, clock, stale_s=3.0)
    m = DispatcherMetrics("d1", clock=lambda: 5.0, process_metrics=False)
    token = pub.token(KEYS.alive_dispatcher("d1"))
    pub.put(KEYS.metrics("d1"), metrics_message(m))
    until(st, lambda s: s["metrics"] is not None, "metrics")
    clock.t += 3.5  # alive, but no metrics for longer than stale_s
    snap = st.snapshot()
    assert snap["online"] and snap["stale"] and snap["metrics"] is None
    assert st.sample()["online"] is False
    token.close()


def test_bad_payloads_are_counted_not_fatal(net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock())
    pub.put(KEYS.truck_state("truck-1"), b'{"not": "a state"}')
    pub.put(KEYS.metrics("d1"), b"\xff")
    pub.put(KEYS.truck_state("truck-1"), encode(TruckState(header=header("truck-1"),
                                                           truck_id="truck-1", x=3.0, y=4.0)))
    snap = until(st, lambda s: bool(s["trucks"]), "the good state")
    assert snap["bad_messages"] == 2 and snap["trucks"][0]["x"] == 3.0


def test_long_routes_are_thinned_keeping_the_ends(
        net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock(), max_route_points=50)
    pub.put(KEYS.truck_route("truck-1"), encode(route("r-long", "truck-1", "t1", "haul",
                                                      n=1001)))
    until(st, lambda s: bool(s["route_ids"]), "the route")
    pts = st.routes()[1]["r-long"]["points"]
    assert 2 <= len(pts) <= 51
    assert pts[0] == [0.0, 0.0] and pts[-1] == [1000.0, 2000.0]


def test_terrain_info_matches_the_grid(dash_site: Site) -> None:
    t = dash_site.terrain
    info = TerrainInfo.from_terrain(t)
    xmin, xmax, ymin, ymax = info.extent
    assert (xmax - xmin) == pytest.approx(t.cols * t.cell_x)
    assert (ymax - ymin) == pytest.approx(t.rows * t.cell_y)
    c, r = t.locations["crusher"]
    assert info.locations["crusher"] == (t.world(c, r)[0], t.world(c, r)[1])


def test_with_the_real_dispatcher(dash_site: Site) -> None:
    """A haul task through the real in-process dispatcher shows up as task, routes, metrics."""
    from dispatcher.server import in_process

    with in_process(dash_site) as bus:
        st = DashboardState(KEYS)
        st.attach(bus)
        token = bus.token(KEYS.alive_truck("truck-1"))
        until(st, lambda s: s["online"] and s["trucks_alive"] == 1, "dispatcher and truck")
        task = HaulTask(task_id="dash-t1", origin=Point(location="shovel-1"),
                        destination=Point(location="crusher"), truck_id="truck-1")
        bus.put(KEYS.task("dash-t1"), encode(task))
        snap = until(st, lambda s: len(s["route_ids"].get("truck-1", [])) == 2
                     and s["metrics"] is not None
                     and s["metrics"]["routes_published"] >= 2, "the task's two routes")
        assert snap["tasks"][0]["task_id"] == "dash-t1"
        assert snap["tasks"][0]["status"] in ("assigned", "in_progress")
        legs = {r["leg"] for r in st.routes()[1].values()}
        assert legs == {"to_origin", "haul"}
        assert {r["method"] for r in st.routes()[1].values()} <= {"search", "field", "landmarks"}
        quality = snap["metrics"]
        assert quality["plans_total"] >= 1 and quality["plans_total"] == sum(
            quality["plans"].values())
        assert quality["gap_pct"] is not None and quality["fields"] is not None
        assert snap["metrics"]["dispatchers"] == ["embedded"]
        assert snap["metrics"]["plan_ms"]["count"] >= 1
        st.detach()
        token.close()


def test_a_quick_restart_past_the_old_uptime_is_seen_by_its_message_numbers(
        net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock())
    up = [0.0]
    m = DispatcherMetrics("d1", clock=lambda: up[0], process_metrics=False)
    stamp = datetime(2026, 1, 1, tzinfo=UTC)
    up[0] = 3.0
    pub.put(KEYS.metrics("d1"), encode(m.snapshot(Header(sender="d1", seq=40, stamp=stamp),
                                                  "v1", workers=2)))
    until(st, lambda s: s["dispatchers"] and s["dispatchers"][0]["uptime_s"] == 3.0,
          "d1's metrics")
    up[0] = 5.0  # the new process is already older than the old one was: its seq says new
    pub.put(KEYS.metrics("d1"), encode(m.snapshot(Header(sender="d1", seq=0, stamp=stamp),
                                                  "v1", workers=2)))
    snap = until(st, lambda s: s["dispatchers"][0]["uptime_s"] == 5.0, "the second message")
    assert snap["dispatchers"][0]["restarts"] == 1


def test_route_quality_per_dispatcher_and_summed_like_the_other_tiles(
        net: tuple[InMemoryBus, InMemoryBus]) -> None:
    """Two dispatchers with known gaps, plans and fields, and one older than those figures."""
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock())
    gaps = {"d1": [0.0, 0.0, 0.5, 1.0, 3.0], "d2": [0.0, 8.0, 12.0]}
    methods = {"d1": ["search", "field", "field", "field", "landmarks", "search"],
               "d2": ["search", "search", "field"]}
    fields = {"d1": (6, 2, 1, 3_500_000), "d2": (4, 0, 0, 1_250_000)}
    tokens, messages = [], {}
    for did in ("d1", "d2", "d3"):
        m = DispatcherMetrics(did, clock=lambda: 5.0, process_metrics=False)
        for i, method in enumerate(methods.get(did, ["search"])):
            gap = gaps[did][i] if did in gaps and i < len(gaps[did]) else None
            m.plan_done(2.0, 50, method, gap)
        if did in fields:
            m.set_fields(*fields[did])
        messages[did] = metrics_message(m)
        tokens.append(pub.token(KEYS.alive_dispatcher(did)))
    messages["d3"] = older(messages["d3"], *QUALITY_FIELDS)  # and its plans did not count
    for did, payload in messages.items():
        pub.put(KEYS.metrics(did), payload)
    snap = until(st, lambda s: s["metrics"] is not None
                 and s["metrics"]["dispatchers"] == ["d1", "d2", "d3"], "three dispatchers")
    agg = snap["metrics"]

    # the same figures recomputed here: counts and sums over the dispatchers that send them,
    # percentiles the largest of theirs, each numpy's percentile of that dispatcher's gaps
    assert agg["gap_pct"]["count"] == len(gaps["d1"]) + len(gaps["d2"])
    for q in (50, 95, 99):
        want = max(float(np.percentile(g, q)) for g in gaps.values())
        assert agg["gap_pct"][f"p{q}"] == pytest.approx(want)
    want_plans = Counter(methods["d1"]) + Counter(methods["d2"])
    assert agg["plans"] == dict(sorted(want_plans.items()))
    assert agg["plans_total"] == len(methods["d1"]) + len(methods["d2"])
    assert agg["fields"] == {"ready": 10, "pending": 2, "mb": pytest.approx(4.75)}

    per = {d["dispatcher_id"]: d["quality"] for d in snap["dispatchers"]}
    assert per["d1"]["gap_pct"]["p95"] == pytest.approx(float(np.percentile(gaps["d1"], 95)))
    assert per["d1"]["plans"] == dict(Counter(methods["d1"]))
    assert per["d2"]["fields"] == {"ready": 4, "pending": 0, "mb": pytest.approx(1.25)}
    assert per["d3"] == {"gap_pct": None, "plans": None, "plans_total": None, "fields": None}
    json.dumps(snap, allow_nan=False)  # what the server sends: no NaN, no infinity
    for token in tokens:
        token.close()


def test_an_older_dispatcher_gives_none_not_zeros(net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock())
    m = DispatcherMetrics("d1", clock=lambda: 5.0, process_metrics=False)
    m.plan_done(2.0, 50)
    token = pub.token(KEYS.alive_dispatcher("d1"))
    payload = older(metrics_message(m), *QUALITY_FIELDS)
    assert set(QUALITY_FIELDS).isdisjoint(json.loads(payload))
    pub.put(KEYS.metrics("d1"), payload)
    snap = until(st, lambda s: s["metrics"] is not None, "d1's metrics")
    agg = snap["metrics"]
    assert (agg["gap_pct"], agg["plans"], agg["plans_total"], agg["fields"]) == (
        None, None, None, None)
    assert agg["plan_ms"]["count"] == 1  # the rest as before

    # the same dispatcher upgraded, before its first plan: zeros, and no percentiles
    fresh = DispatcherMetrics("d1", clock=lambda: 6.0, process_metrics=False)
    pub.put(KEYS.metrics("d1"), metrics_message(fresh))
    snap = until(st, lambda s: s["metrics"]["plans"] is not None, "the new figures")
    agg = snap["metrics"]
    assert agg["gap_pct"] == {"count": 0, "p50": None, "p95": None, "p99": None}
    assert (agg["plans"], agg["plans_total"]) == ({}, 0)
    assert agg["fields"] == {"ready": 0, "pending": 0, "mb": 0.0}
    token.close()


def test_routes_carry_method_and_gap_to_the_truck_table(
        net: tuple[InMemoryBus, InMemoryBus]) -> None:
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock())
    pub.put(KEYS.truck_route("truck-1"), encode(route(
        "r-a", "truck-1", "t1", "to_origin", method="landmarks", cost=105.0,
        optimal_cost=100.0, gap_pct=5.0)))
    # an older dispatcher's route: no method, no optimum on the wire
    old = older(encode(route("r-b", "truck-2", "t2", "haul")), "method")
    assert b'"method"' not in old and b'"gap_pct"' not in old
    pub.put(KEYS.truck_route("truck-2"), old)
    for truck, rid in (("truck-1", "r-a"), ("truck-2", "r-b")):
        pub.put(KEYS.truck_state(truck), encode(TruckState(
            header=header(truck), truck_id=truck, x=1.0, y=2.0, status="hauling",
            route_id=rid, revision=1, progress=0.5)))
    snap = until(st, lambda s: len(s["trucks"]) == 2 and all(t["leg"] for t in s["trucks"]),
                 "two trucks on their routes")
    routes = st.routes()[1]
    assert {k: routes["r-a"][k] for k in ("method", "cost", "optimal_cost", "gap_pct")} == {
        "method": "landmarks", "cost": 105.0, "optimal_cost": 100.0, "gap_pct": 5.0}
    assert (routes["r-b"]["method"], routes["r-b"]["optimal_cost"],
            routes["r-b"]["gap_pct"]) == (None, None, None)
    t1, t2 = snap["trucks"]
    assert (t1["method"], t1["gap_pct"]) == ("landmarks", 5.0)
    assert (t2["method"], t2["gap_pct"]) == (None, None)


def clearance(truck: str, route_id: str, until_m: float, *, revision: int = 1,
              waiting_for: str | None = None, deadlock: tuple[str, ...] = (),
              holds: tuple[str, ...] = ()) -> Clearance:
    return Clearance(header=header("d1"), truck_id=truck, route_id=route_id,
                     revision=revision, until_m=until_m, stop=(until_m, 2 * until_m, 0.0),
                     holds=holds, waiting_for=waiting_for, deadlock=deadlock)


def driving(truck: str, route_id: str, *, revision: int = 1, speed_mps: float = 0.0,
            status: str = "hauling", distance_m: float | None = 1.0) -> TruckState:
    return TruckState(header=header(truck), truck_id=truck, x=1.0, y=2.0,
                      status=status, route_id=route_id, revision=revision,  # type: ignore[arg-type]
                      speed_mps=speed_mps, progress=0.1, distance_m=distance_m)


def by_truck(snap: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {t["truck_id"]: t for t in snap["trucks"]}


def test_clearances_show_who_waits_for_what(net: tuple[InMemoryBus, InMemoryBus]) -> None:
    """Real Clearance messages, as the traffic desk publishes them, reach the truck rows."""
    dash_bus, pub = net
    st = make_state(dash_bus, FakeClock())
    for truck, rid in (("truck-1", "r-1"), ("truck-2", "r-2"), ("truck-3", "r-3")):
        pub.put(KEYS.truck_route(truck), encode(route(rid, truck, f"t-{truck}", "haul", n=5)))
    pub.put(KEYS.truck_state("truck-1"), encode(driving("truck-1", "r-1")))  # standing
    pub.put(KEYS.truck_state("truck-2"), encode(driving("truck-2", "r-2", speed_mps=6.0)))
    pub.put(KEYS.truck_state("truck-3"), encode(driving("truck-3", "r-3", speed_mps=6.0)))
    pub.put(KEYS.truck_clearance("truck-1"), encode(clearance(
        "truck-1", "r-1", 1.5, waiting_for="single:ramp", holds=("lane:haul-2:+",))))
    # rolling up to a stop short of the junction: cleared, not waiting yet
    pub.put(KEYS.truck_clearance("truck-2"), encode(clearance(
        "truck-2", "r-2", 3.0, waiting_for="junction:7")))
    pub.put(KEYS.truck_clearance("truck-3"), encode(clearance("truck-3", "r-3", 4.0)))
    pub.put(KEYS.truck_clearance("truck-3"), b'{"truck_id": "truck-3"}')  # counted, dropped
    snap = until(st, lambda s: s["traffic"]["cleared"] == 3 and s["bad_messages"] == 1,
                 "three clearances and a bad one")
    t = by_truck(snap)
    assert t["truck-1"]["waiting"] is True
    assert t["truck-1"]["clearance"] == {
        "route_id": "r-1", "revision": 1, "until_m": 1.5, "stop": [1.5, 3.0, 0.0],
        "holds": ["lane:haul-2:+"], "waiting_for": "single:ramp", "deadlock": []}
    assert (t["truck-2"]["waiting"], t["truck-2"]["clearance"]["waiting_for"]) == (
        False, "junction:7")
    assert (t["truck-3"]["waiting"], t["truck-3"]["clearance"]["until_m"]) == (False, 4.0)
    assert t["truck-1"]["distance_m"] == 1.0
    assert snap["traffic"] == {"cleared": 3, "waiting": 1, "deadlocked": 0, "deadlock": []}
    json.dumps(snap, allow_nan=False)

    # the route polylines carry the metres along them, to cut the cleared stretch out of
    along = st.routes()[1]["r-1"]["along_m"]
    assert along == pytest.approx([i * 5 ** 0.5 for i in range(5)], abs=0.05)

    # one per truck: the latest replaces it, an older revision's coming late does not
    pub.put(KEYS.truck_state("truck-3"), encode(driving("truck-3", "r-3", revision=2,
                                                        speed_mps=0.0)))
    pub.put(KEYS.truck_clearance("truck-3"), encode(clearance(
        "truck-3", "r-3", 2.5, revision=2, waiting_for="single:ramp",
        deadlock=("truck-1", "truck-3"))))
    pub.put(KEYS.truck_clearance("truck-3"), encode(clearance("truck-3", "r-3", 9.0)))
    pub.put(KEYS.truck_clearance("truck-1"), encode(clearance(
        "truck-1", "r-1", 1.6, waiting_for="single:ramp", deadlock=("truck-1", "truck-3"))))
    snap = until(st, lambda s: s["traffic"]["deadlocked"] == 2
                 and by_truck(s)["truck-1"]["clearance"]["until_m"] == 1.6, "a deadlock")
    t = by_truck(snap)
    assert (t["truck-3"]["clearance"]["revision"], t["truck-3"]["clearance"]["until_m"]) == (2, 2.5)
    assert snap["traffic"] == {"cleared": 3, "waiting": 2, "deadlocked": 2,
                               "deadlock": ["truck-1", "truck-3"]}

    # dropped when the truck stops driving its leg, goes offline, or its task's route goes
    token = pub.token(KEYS.alive_truck("truck-2"))
    pub.put(KEYS.truck_state("truck-1"), encode(driving("truck-1", "r-1", status="queued")))
    token.close()
    pub.put(KEYS.truck_route("truck-3"), encode(route("r-9", "truck-3", "t-next", "to_origin")))
    snap = until(st, lambda s: s["traffic"]["cleared"] == 0, "every clearance dropped")
    assert all(t["clearance"] is None and t["waiting"] is False for t in snap["trucks"])
    assert snap["traffic"] == {"cleared": 0, "waiting": 0, "deadlocked": 0, "deadlock": []}
    assert snap["bad_messages"] == 1
    # the desk's answer to the state of a truck leaving the roads comes after that state
    pub.put(KEYS.truck_clearance("truck-1"), encode(clearance("truck-1", "r-1", 40.0)))
    pub.put(KEYS.truck_state("truck-3"), encode(driving("truck-3", "r-9", status="loading")))
    snap = until(st, lambda s: any(r["truck_id"] == "truck-3" and r["status"] == "loading"
                                   for r in s["trucks"]), "truck-3 loading (after it)")
    assert snap["traffic"]["cleared"] == 0  # truck-1 is queued: nothing to show
