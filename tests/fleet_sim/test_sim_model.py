"""The simpy model against a scripted dispatcher: queueing, re-routes, bad routes."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest

from dispatcher.protocol import (
    HaulTask,
    Header,
    Keys,
    Route,
    TaskStatus,
    TripReport,
    TruckState,
    encode,
)
from dispatcher.transport import InMemoryBus
from fleet_sim import kpi
from fleet_sim.config import Feed, ShiftPlan, StationSpec, TruckSpec
from fleet_sim.kinematics import leg_times
from fleet_sim.link import BusLink, DispatchLink, Incoming, RouteIn
from fleet_sim.model import DispatcherTimeout, Simulation
from planner.vehicle import VehicleProfile

CRUISE = VehicleProfile(accel_mps2=math.inf, brake_mps2=math.inf)
LOADED, EMPTY = CRUISE.laden(), CRUISE.empty()
"""The scripted trucks drive the cruise model (no acceleration or braking limit), so the
queueing and KPI times here are hand-computable; test_kinematics covers the motion."""
PLACES = {"park": (0.0, 0.0, 0.0), "shovel": (1000.0, 0.0, 0.0), "crusher": (1000.0, 800.0, 0.0)}


def header() -> Header:
    return Header(sender="scripted", seq=1, stamp=datetime(2026, 1, 1, tzinfo=UTC))


def route(truck: str, task: str, leg: str, pts: list[tuple[float, float, float]], *,
          revision: int = 1, loaded: bool = False, **kw: Any) -> Route:
    return Route(header=header(), route_id=f"{task}.{leg}", revision=revision, task_id=task,
                 truck_id=truck, leg=leg, terrain_version="v", algorithm="scripted",  # type: ignore[arg-type]
                 profile="loaded" if loaded else "empty", optimal=True, waypoints=tuple(pts),
                 length_m=leg_times(pts, LOADED).length_m, cost=0.0,
                 eta_s=leg_times(pts, LOADED if loaded else EMPTY).total_s, max_grade_pct=0.0,
                 nodes_expanded=0, plan_ms=0.0, **kw)


class ScriptedLink(DispatchLink):
    """Answers each named task at once with straight-line routes; ``done`` after the haul."""

    def __init__(self, *, answer: bool = True) -> None:
        self.answer = answer
        self.deliver: Callable[[Incoming], None] = lambda m: None
        self.pos: dict[str, tuple[float, float, float]] = {}
        self.states: list[TruckState] = []
        self.trips: list[TripReport] = []
        self.tasks: list[HaulTask] = []

    def start(self, truck_ids: Iterable[str], deliver: Callable[[Incoming], None]) -> None:
        self.deliver = deliver

    def send_task(self, task: HaulTask) -> None:
        self.tasks.append(task)
        if not self.answer:
            return
        t = task.truck_id
        assert t is not None and task.origin.location and task.destination.location
        o, d = PLACES[task.origin.location], PLACES[task.destination.location]
        self.deliver(RouteIn(t, route(t, task.task_id, "to_origin", [self.pos[t], o])))
        self.deliver(RouteIn(t, route(t, task.task_id, "haul", [o, d], loaded=True)))

    def publish_state(self, state: TruckState) -> None:
        self.states.append(state)
        self.pos[state.truck_id] = (state.x, state.y, state.z)

    def publish_trip(self, trip: TripReport) -> None:
        self.trips.append(trip)
        if trip.leg == "haul":
            from fleet_sim.link import StatusIn
            self.deliver(StatusIn(TaskStatus(header=header(), task_id=trip.task_id or "",
                                             status="done", truck_id=trip.truck_id)))

    def close(self) -> None:
        pass


def plan(load_s: float = 100.0, dump_s: float = 50.0, **kw: Any) -> ShiftPlan:
    return ShiftPlan(feeds=(Feed("shovel", "crusher"),), stations={
        "shovel": StationSpec("shovel", "shovel", fixed_s=load_s, **kw),
        "crusher": StationSpec("crusher", "dump", fixed_s=dump_s)})


def trucks(n: int) -> list[TruckSpec]:
    return [TruckSpec(f"truck-{i}", PLACES["park"], 220.0, LOADED, EMPTY)
            for i in range(1, n + 1)]


def test_one_cycle_times_add_up() -> None:
    link = ScriptedLink()
    res = Simulation(trucks(1), plan(), link, seed=0).run(1500)
    to_origin = 1000 / EMPTY.v0_mps
    haul = 800 / LOADED.v0_mps
    d = res.dumps[0]
    assert d.t_s == pytest.approx(to_origin + 100 + haul + 50)
    assert res.report()["fleet"]["tonnes"] == 220.0 * len(res.dumps)
    seq = [s.status for s in link.states]
    changes = [a for i, a in enumerate(seq) if i == 0 or seq[i - 1] != a]
    assert changes[:9] == ["idle", "to_origin", "queued", "loading", "hauling", "queued",
                           "dumping", "idle", "to_origin"]


def test_second_truck_waits_exactly_the_first_load_time() -> None:
    res = Simulation(trucks(2), plan(load_s=100.0), ScriptedLink(), seed=0).run(400)
    first, second = sorted(res.dumps[:2], key=lambda d: d.queued_shovel_s)
    assert first.queued_shovel_s == 0.0
    assert second.queued_shovel_s == pytest.approx(first.load_s) == pytest.approx(100.0)


def test_state_published_at_period_with_interpolated_position() -> None:
    link = ScriptedLink()
    p = ShiftPlan(feeds=plan().feeds, stations=plan().stations, state_period_s=10.0)
    Simulation(trucks(1), p, link, seed=0).run(35)
    periodic = [s for s in link.states if s.status == "to_origin" and s.speed_mps > 0]
    assert [round(s.x, 6) for s in periodic] == [round(EMPTY.v0_mps * t, 6) for t in (10, 20, 30)]
    assert periodic[0].route_id == "sim-00001.to_origin" and periodic[0].revision == 1
    assert periodic[1].progress == pytest.approx(EMPTY.v0_mps * 20 / 1000)


def test_seeded_jitter_is_reproducible() -> None:
    def run(seed: int) -> dict[str, Any]:
        return Simulation(trucks(2), plan(jitter=0.2), ScriptedLink(), seed=seed).run(3000).report()
    assert run(3) == run(3)
    assert run(3) != run(4)


def inject(sim: Simulation, at: float, msg: Incoming) -> None:
    def proc() -> Any:
        yield sim.env.timeout(at)
        sim.inbox.put(msg)  # handled before the next event, at sim time `at`
    sim.env.process(proc())


def test_higher_revision_reroutes_mid_trip() -> None:
    link = ScriptedLink()
    sim = Simulation(trucks(1), plan(), link, seed=0)
    t = 30.0
    here = (EMPTY.v0_mps * t, 0.0, 0.0)
    new = [here, (here[0], 300.0, 0.0), PLACES["shovel"]]
    inject(sim, t, RouteIn("truck-1", route("truck-1", "sim-00001", "to_origin", new,
                                            revision=2)))
    res = sim.run(200)
    trip = res.trips[0]
    assert (trip.revision, trip.replans) == (2, 1)
    expect = t + leg_times(new, EMPTY).total_s
    assert trip.travel_time_s == pytest.approx(expect, rel=1e-9)
    assert trip.length_m == pytest.approx(here[0] + leg_times(new, EMPTY).length_m)
    assert trip.planned_eta_s == pytest.approx(1000 / EMPTY.v0_mps)  # the plan it set off on
    assert link.trips[0].revision == 2


def test_reroute_off_the_current_position_drives_there_first() -> None:
    sim = Simulation(trucks(1), plan(), ScriptedLink(), seed=0)
    new = [(100.0, 100.0, 0.0), PLACES["shovel"]]
    inject(sim, 10.0, RouteIn("truck-1", route("truck-1", "sim-00001", "to_origin", new,
                                               revision=2)))
    trip = sim.run(200).trips[0]
    here = (EMPTY.v0_mps * 10, 0.0, 0.0)
    assert trip.travel_time_s == pytest.approx(10 + leg_times([here, *new], EMPTY).total_s)


def test_bad_routes_ignored_with_a_logged_reason(caplog: pytest.LogCaptureFixture) -> None:
    sim = Simulation(trucks(1), plan(), ScriptedLink(), seed=0)
    leg = [(0.0, 0.0, 0.0), (10.0, 0.0, 0.0)]
    other = route("truck-9", "sim-00001", "to_origin", leg, revision=5)
    stale = route("truck-1", "sim-00001", "to_origin", leg, revision=1)
    empty = route("truck-1", "sim-00001", "to_origin", leg, revision=6).model_copy(
        update={"waypoints": ()})
    for i, r in enumerate((other, stale, empty)):
        inject(sim, 5.0 + i, RouteIn("truck-1", r))
    with caplog.at_level(logging.WARNING, logger="fleet_sim"):
        trip = sim.run(200).trips[0]
    text = caplog.text
    assert "ignored: it is for truck truck-9" in text
    assert "ignored: stale revision 1 (have 1)" in text
    assert "ignored: it has no waypoints" in text
    assert (trip.revision, trip.replans) == (1, 0)
    assert trip.travel_time_s == pytest.approx(1000 / EMPTY.v0_mps)


def test_bus_link_logs_undecodable_route(caplog: pytest.LogCaptureFixture) -> None:
    bus = InMemoryBus()
    got: list[Incoming] = []
    link = BusLink(bus, Keys())
    link.start(["truck-1"], got.append)
    good = route("truck-1", "t", "haul", [(0.0, 0.0, 0.0)])
    bad = encode(good).replace(b'"waypoints":[[0.0,0.0,0.0]]', b'"waypoints":[]')
    assert bad != encode(good)
    with caplog.at_level(logging.WARNING, logger="fleet_sim"):
        bus.put(Keys().truck_route("truck-1"), bad)
        bus.put(Keys().truck_route("truck-1"), encode(good))
        bus.close()  # joins the delivery thread: both puts are handled
    assert got == [RouteIn("truck-1", good)]
    assert "invalid route" in caplog.text and "waypoints" in caplog.text


def test_no_answer_raises_dispatcher_timeout() -> None:
    sim = Simulation(trucks(1), plan(), ScriptedLink(answer=False), seed=0, reply_timeout_s=0.1)
    with pytest.raises(DispatcherTimeout, match="sim-00001"):
        sim.run(100)


def test_realtime_clock_paces_the_same_model() -> None:
    import time
    link = ScriptedLink()
    t0 = time.monotonic()
    res = Simulation(trucks(1), plan(), link, seed=0, speedup=400.0).run(200)
    wall = time.monotonic() - t0
    assert 0.4 <= wall < 3.0  # 200 sim s at 400x is 0.5 s
    assert res.trips[0].travel_time_s == pytest.approx(1000 / EMPTY.v0_mps, rel=1e-9)


# -- KPIs against hand-computed scripted shifts ------------------------------------------
VE, VL = EMPTY.v0_mps, LOADED.v0_mps  # all scripted legs are flat: constant speeds
FIRST_EMPTY, EMPTY_RETURN, HAUL = 1000 / VE, 800 / VE, 800 / VL  # park->shovel, crusher->shovel


def one_truck_by_hand(duration: float, load: float = 100.0, dump: float = 50.0
                      ) -> tuple[list[float], list[tuple[float, float]]]:
    """Cycle times completed within ``duration`` and every load interval started in it."""
    cycles, loads, t, empty = [], [], 0.0, FIRST_EMPTY
    while True:
        start_load = t + empty
        if start_load >= duration:
            return cycles, loads
        loads.append((start_load, start_load + load))
        end = start_load + load + HAUL + dump
        if end > duration:
            return cycles, loads
        cycles.append(end - t)
        t, empty = end, EMPTY_RETURN


def test_one_truck_cycle_breakdown_is_the_scripted_durations() -> None:
    res = Simulation(trucks(1), plan(load_s=100.0, dump_s=50.0), ScriptedLink(), seed=0).run(1500)
    cycles, _ = one_truck_by_hand(1500)
    assert len(res.dumps) == len(cycles) == 5
    for i, d in enumerate(res.dumps):
        expect = {"queue_shovel_s": 0.0, "load_s": 100.0, "loaded_haul_s": HAUL,
                  "queue_dump_s": 0.0, "dump_s": 50.0,
                  "empty_return_s": FIRST_EMPTY if i == 0 else EMPTY_RETURN}
        assert kpi.cycle_parts(d) == pytest.approx(expect, rel=1e-12)
        assert sum(kpi.cycle_parts(d).values()) == pytest.approx(d.cycle_s, rel=1e-12)
        assert d.cycle_s == pytest.approx(cycles[i], rel=1e-12)
    cyc = res.report()["fleet"]["cycle"]
    assert cyc["count"] == 5
    assert cyc["mean_s"] == pytest.approx(np.mean(cycles), rel=1e-12)
    assert cyc["p95_s"] == pytest.approx(np.percentile(cycles, 95), rel=1e-12)
    assert sum(cyc["breakdown_mean_s"].values()) == pytest.approx(cyc["mean_s"], rel=1e-12)
    assert cyc["breakdown_mean_s"]["empty_return_s"] == pytest.approx(
        (FIRST_EMPTY + 4 * EMPTY_RETURN) / 5, rel=1e-12)


def test_one_truck_hang_time_is_the_shift_minus_the_load_times() -> None:
    for duration in (1500.0, 1400.0):  # 1400 s ends in the middle of the sixth load
        res = Simulation(trucks(1), plan(), ScriptedLink(), seed=0).run(duration)
        _, loads = one_truck_by_hand(duration)
        loading = sum(min(b, duration) - a for a, b in loads)
        rep = res.report()
        assert rep["shovels"]["shovel"]["hang_s"] == pytest.approx(duration - loading, rel=1e-12)
        assert rep["shovels"]["shovel"]["loads_started"] == len(loads)
        assert rep["fleet"]["shovel_hang_s"] == rep["shovels"]["shovel"]["hang_s"]
    assert loads[-1][1] > duration  # the second shift really cut a load short


def test_match_factor_from_its_definition() -> None:
    # one truck, no queues: MF = 1 x 100 / (1 x mean cycle)
    res = Simulation(trucks(1), plan(), ScriptedLink(), seed=0).run(1500)
    cycles, _ = one_truck_by_hand(1500)
    assert res.report()["fleet"]["match_factor"] == pytest.approx(100 / np.mean(cycles))
    # three trucks on one shovel queue; MF uses the cycle without queues, by hand
    res = Simulation(trucks(3), plan(), ScriptedLink(), seed=0).run(3000)
    per_truck = {t: sum(1 for d in res.dumps if d.truck_id == t) for t in res.truck_ids}
    firsts = sum(1 for n in per_truck.values() if n > 0)
    later = len(res.dumps) - firsts
    assert firsts == 3 and later > 0
    no_queue = (firsts * (FIRST_EMPTY + 100 + HAUL + 50)
                + later * (EMPTY_RETURN + 100 + HAUL + 50)) / len(res.dumps)
    fleet = res.report()["fleet"]
    assert fleet["match_factor"] == pytest.approx(3 * 100 / (1 * no_queue), rel=1e-12)
    assert fleet["match_factor"] > 1 and fleet["queued_s"] > 0  # over-trucked: trucks wait
    for d in res.dumps:
        assert sum(kpi.cycle_parts(d).values()) == pytest.approx(d.cycle_s, rel=1e-12)


def test_utilisation_and_time_in_status() -> None:
    res = Simulation(trucks(2), plan(load_s=100.0, dump_s=50.0), ScriptedLink(), seed=0).run(300)
    rep = res.report()
    for t in res.truck_ids:
        assert sum(rep["trucks"][t]["status_s"].values()) == pytest.approx(300.0)
    # both reach the shovel at 60 s; truck-2 waits for truck-1's 100 s load, nobody idles
    one, two = rep["trucks"]["truck-1"], rep["trucks"]["truck-2"]
    assert one["utilisation_pct"] == pytest.approx(100.0)
    assert two["queued_s"] == pytest.approx(100.0)
    assert two["utilisation_pct"] == pytest.approx(200 / 300 * 100)
    assert rep["fleet"]["utilisation_pct"] == pytest.approx((100 + 200 / 3) / 2)
    assert one["status_s"]["loading"] == pytest.approx(100.0)
    assert one["status_s"]["hauling"] == pytest.approx(HAUL)
    assert rep["shovels"]["shovel"]["hang_s"] == pytest.approx(300 - 2 * 100)  # two loads


def test_idle_truck_is_not_utilised() -> None:
    # a feed with a target of one load: the truck delivers it and parks, idle
    p = ShiftPlan(feeds=(Feed("shovel", "crusher", target_t=220.0),), stations=plan().stations)
    res = Simulation(trucks(1), p, ScriptedLink(), seed=0).run(1000)
    t = res.report()["trucks"]["truck-1"]
    cycles, _ = one_truck_by_hand(1000)
    assert t["trips"] == 1
    assert t["idle_s"] == pytest.approx(1000 - cycles[0])
    assert t["utilisation_pct"] == pytest.approx(cycles[0] / 1000 * 100)


@pytest.mark.parametrize("speedup", [None, 400.0])
def test_stop_ends_the_shift_at_the_sim_time_reached(speedup: float | None) -> None:
    import threading
    stop = threading.Event()

    def tick(now: float) -> None:
        if now >= 100:
            stop.set()

    res = Simulation(trucks(1), plan(), ScriptedLink(), seed=0, speedup=speedup).run(
        1500, progress=tick, stop=stop)
    assert 100 <= res.duration_s < 1500
    rep = res.report()
    assert sum(rep["trucks"]["truck-1"]["status_s"].values()) == pytest.approx(res.duration_s)
    # the first load is still under way: only the time before it hangs (in real time the
    # routes are applied when they are handled, a little after t=0, so the load starts later)
    (load,) = [s for s in res.services if s.kind == "shovel"]
    assert load.start_s == pytest.approx(FIRST_EMPTY, abs=0 if speedup is None else 20)
    assert rep["shovels"]["shovel"]["hang_s"] == pytest.approx(load.start_s)
