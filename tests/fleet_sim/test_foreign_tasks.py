"""Foreign tasks (issue 11, item 4): a sim truck drives a task its mine control did not
issue, as a real truck would, is free again afterwards, and the load is reported apart."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import pytest

from dispatcher.protocol import (
    Error,
    ErrorCode,
    HaulTask,
    Header,
    Keys,
    Point,
    Route,
    TaskStatus,
    TripReport,
    TruckState,
    decode,
    encode,
)
from dispatcher.server import in_process
from dispatcher.site import Site
from dispatcher.transport import InMemoryBus
from fleet_sim import control
from fleet_sim.config import Feed, ShiftPlan, StationSpec, TruckSpec, trucks_from_site
from fleet_sim.kinematics import leg_times
from fleet_sim.link import BusLink, DispatchLink, Incoming, RouteIn, StatusIn
from fleet_sim.model import Simulation
from fleet_sim.report import summary_table, write_outputs
from planner.vehicle import VehicleProfile

WAIT_S = 60.0  # generous: a cold numba compile on a busy machine
LOADED, EMPTY = VehicleProfile().laden(), VehicleProfile().empty()
PLACES = {"park": (0.0, 0.0, 0.0), "shovel": (1000.0, 0.0, 0.0), "crusher": (1000.0, 800.0, 0.0),
          "bench": (990.0, 20.0, 0.0), "tip": (1010.0, 780.0, 0.0)}
Pt = tuple[float, float, float]


# -- a scripted dispatcher ------------------------------------------------------------------
def header() -> Header:
    return Header(sender="fake", seq=1, stamp=datetime(2026, 1, 1, tzinfo=UTC))


def route(truck: str, task: str, leg: Literal["to_origin", "haul"], pts: list[Pt]) -> Route:
    profile = LOADED if leg == "haul" else EMPTY
    return Route(header=header(), route_id=f"{task}.{leg}", revision=1, task_id=task,
                 truck_id=truck, leg=leg, terrain_version="v", algorithm="scripted",
                 profile="loaded" if leg == "haul" else "empty", optimal=True,
                 waypoints=tuple(pts), length_m=leg_times(pts, profile).length_m, cost=0.0,
                 eta_s=leg_times(pts, profile).total_s, max_grade_pct=0.0, nodes_expanded=0,
                 plan_ms=0.0)


class FakeDispatcher(DispatchLink):
    """Straight-line routes. A named task goes to its truck at once; an unnamed one waits
    for a free truck (last state idle, on no task, none given), oldest first. ``done``
    follows the haul's TripReport and the idle state, except for the operator's tasks:
    none is ever sent for them, so a sim that waited for one would time out. A named task
    for a truck in ``held`` is refused ``conflict`` (held by a task of an earlier run)."""

    periodic_states = False

    def __init__(self) -> None:
        self.deliver: Callable[[Incoming], None] = lambda m: None
        self.last: dict[str, TruckState] = {}
        self.states: list[TruckState] = []
        self.trips: list[TripReport] = []
        self.queue: list[HaulTask] = []
        self.busy: dict[str, str] = {}  # truck -> task given
        self.hauled: set[str] = set()
        self.silent: set[str] = set()  # the operator's tasks: no `done`
        self.held: set[str] = set()

    def operator(self, task: HaulTask) -> None:
        """An operator's unnamed task, queued like any other."""
        self.silent.add(task.task_id)
        self.queue.append(task)
        self._dispatch()

    def start(self, truck_ids: Iterable[str], deliver: Callable[[Incoming], None]) -> None:
        self.deliver = deliver

    def send_task(self, task: HaulTask) -> None:
        if task.truck_id in self.held:
            self.deliver(StatusIn(TaskStatus(
                header=header(), task_id=task.task_id, status="failed",
                error=Error(code=ErrorCode.CONFLICT, field="truck_id",
                            message=f"truck {task.truck_id} is busy with task old-1"))))
        elif task.truck_id is not None:
            self._give(task, task.truck_id)
        else:
            self.queue.append(task)
            self._dispatch()

    def publish_state(self, state: TruckState) -> None:
        self.states.append(state)
        self.last[state.truck_id] = state
        task = self.busy.get(state.truck_id)
        if task in self.hauled and state.done_with(task or ""):
            del self.busy[state.truck_id]
            if task not in self.silent:
                self.deliver(StatusIn(TaskStatus(header=header(), task_id=task or "",
                                                 status="done", truck_id=state.truck_id)))
        self._dispatch()

    def publish_trip(self, trip: TripReport) -> None:
        self.trips.append(trip)
        if trip.leg == "haul" and trip.task_id:
            self.hauled.add(trip.task_id)

    def close(self) -> None:
        pass

    def _dispatch(self) -> None:
        free = [t for t, s in self.last.items()
                if t not in self.busy and s.status == "idle" and s.task_id is None]
        while self.queue and free:
            self._give(self.queue.pop(0), free.pop(0))

    def _give(self, task: HaulTask, truck: str) -> None:
        self.busy[truck] = task.task_id
        s = self.last[truck]
        o, d = PLACES[task.origin.location or ""], PLACES[task.destination.location or ""]
        self.deliver(RouteIn(truck, route(truck, task.task_id, "to_origin", [(s.x, s.y, s.z), o])))
        self.deliver(RouteIn(truck, route(truck, task.task_id, "haul", [o, d])))


def haul(task_id: str, origin: str, destination: str) -> HaulTask:
    return HaulTask(task_id=task_id, origin=Point(location=origin),
                    destination=Point(location=destination))


def plan(mode: Literal["named", "dispatcher"]) -> ShiftPlan:
    return ShiftPlan(feeds=(Feed("shovel", "crusher"),), mode=mode, stations={
        "shovel": StationSpec("shovel", "shovel", fixed_s=100.0),
        "crusher": StationSpec("crusher", "dump", fixed_s=50.0)})


def one_truck() -> list[TruckSpec]:
    return [TruckSpec("truck-1", PLACES["park"], 220.0)]


# -- the model against the scripted dispatcher ----------------------------------------------
def test_foreign_task_before_any_station_is_known(caplog: pytest.LogCaptureFixture,
                                                  tmp_path: Path) -> None:
    """The operator's task takes the only truck at t=0: the sim's own unnamed task waits in
    the dispatcher without holding the clock, no ``done`` is awaited, and with no station
    known yet the truck loads and dumps at once, in the default times."""
    link = FakeDispatcher()
    link.operator(haul("op-1", "bench", "tip"))
    sim = Simulation(one_truck(), plan("dispatcher"), link, seed=0, reply_timeout_s=2.0)
    with caplog.at_level(logging.INFO, logger="fleet_sim"):
        res = sim.run(3 * 3600)
    (f,) = res.foreign
    assert (f.task_id, f.truck_id, f.tonnes) == ("op-1", "truck-1", 220.0)
    assert (f.shovel, f.destination) == ("(no shovel)", "(no dump)")
    assert (f.queued_shovel_s, f.load_s, f.queued_dump_s, f.dump_s) == (0.0, 180.0, 0.0, 60.0)
    assert f.empty_s == pytest.approx(leg_times([PLACES["park"], PLACES["bench"]], EMPTY).total_s)
    assert "no shovel station known" in caplog.text and "no dump station known" in caplog.text
    # the own task issued at t=0 went to the truck as soon as it was free: no other issued
    assert res.dumps[0].task_id == "sim-00001" and res.dumps[0].depart_s == f.t_s
    assert len(sim.control.tasks) - len(res.dumps) <= 1
    rep = res.report()
    assert rep["foreign"] == {"tasks": 1, "tonnes": 220.0,
                              "trucks": {"truck-1": {"tasks": 1, "tonnes": 220.0}}}
    assert rep["fleet"]["tonnes"] == 220.0 * rep["fleet"]["trips"] > 0
    assert "op-1" not in {d.task_id for d in res.dumps}
    assert write_outputs(res, tmp_path, plots=False)["foreign"] == rep["foreign"]
    assert "foreign tasks" in summary_table(rep)
    assert "foreign" not in summary_table({**rep, "foreign": {"tasks": 0, "tonnes": 0.0}})
    # the dispatcher saw the task as any other: states with its id, then idle, empty, free
    mine = [s for s in link.states if s.task_id == "op-1"]
    assert [s.status for s in mine] == ["to_origin", "queued", "loading", "hauling", "queued",
                                        "dumping"]
    after = link.states[link.states.index(mine[-1]) + 1]
    assert (after.status, after.loaded, after.task_id) == ("idle", False, None)
    assert [(t.task_id, t.leg, t.loaded) for t in link.trips[:2]] == [
        ("op-1", "to_origin", False), ("op-1", "haul", True)]


def test_foreign_task_uses_the_nearest_known_stations_then_the_queued_own_task() -> None:
    """Named mode; the foreign routes come mid-task (stations known by then): the truck
    finishes its task, drives the foreign one (loads at the shovel nearest to where its
    first leg ends, dumps at the dump nearest to where the haul ends), then the own task
    routed meanwhile, and only then asks for another."""
    link = FakeDispatcher()
    sim = Simulation(one_truck(), plan("named"), link, seed=0, reply_timeout_s=2.0)

    def operator() -> Any:
        yield sim.env.timeout(30.0)  # truck-1 is driving sim-00001 to the shovel
        sim.inbox.put(RouteIn("truck-1", route("truck-1", "op-1", "to_origin",
                                               [PLACES["crusher"], PLACES["bench"]])))
        sim.inbox.put(RouteIn("truck-1", route("truck-1", "op-1", "haul",
                                               [PLACES["bench"], PLACES["tip"]])))
    sim.env.process(operator())
    res = sim.run(2 * 3600)
    (f,) = res.foreign
    first, second = res.dumps[:2]
    assert (f.shovel, f.destination, f.load_s, f.dump_s) == ("shovel", "crusher", 100.0, 50.0)
    assert f.depart_s == first.t_s and second.depart_s == f.t_s
    assert (first.task_id, second.task_id) == ("sim-00001", "sim-00002")
    assert [t.task_id for t in res.trips[:6]] == ["sim-00001"] * 2 + ["op-1"] * 2 + \
        ["sim-00002"] * 2
    assert len(sim.control.tasks) - len(res.dumps) <= 1  # one own task in flight, not two
    assert res.failed_tasks == 0


def test_a_truck_held_by_an_earlier_run_holds_the_clock_once(
        caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """Named mode: the dispatcher refuses every task for the truck as busy, and no routes
    ever come (a task of an earlier run holds it). The clock waits for foreign routes once,
    then goes on; the retries every ``retry_s`` fail without waiting again."""
    monkeypatch.setattr(control, "FOREIGN_HOLD_S", 0.3)
    link = FakeDispatcher()
    link.held.add("truck-1")
    sim = Simulation(one_truck(), plan("named"), link, seed=0, reply_timeout_s=5.0)
    with caplog.at_level(logging.INFO, logger="fleet_sim"):
        res = sim.run(3600)
    assert res.dumps == () and res.foreign == ()
    assert res.failed_tasks == 61  # at t = 0, 60, ..., 3600 s
    assert caplog.text.count("waiting up to 0.3 s for a task") == 1
    assert caplog.text.count("no routes came for it; the clock goes on") == 1


# -- against the real dispatcher, in process ------------------------------------------------
@pytest.mark.parametrize("mode", ["dispatcher", "named"])
def test_operator_task_on_the_bus_is_driven_and_the_truck_works_on(
        demo_site: Site, mode: Literal["named", "dispatcher"]) -> None:
    """An operator puts an unnamed HaulTask on the bus a quarter of an hour into the shift;
    the dispatcher gives it to the first sim truck to come free.

    Which truck, and when, depends on when the put reaches the dispatcher (wall time, not
    sim time), so the test asserts relations, not numbers. The virtual clock waits for the
    task's routes once the truck is free: in dispatcher mode because the sim's own task
    for that truck awaits routes while a truck waits for work; in named mode because the
    dispatcher refuses the sim's named task for the truck as busy (``conflict``, one failed
    task) and the sim then holds the clock for the foreign routes (``FOREIGN_HOLD_S``)."""
    keys = Keys("mine", demo_site.name)
    base = ShiftPlan.from_mapping(demo_site.shift, list(demo_site.terrain.locations))
    p = ShiftPlan(feeds=base.feeds, stations=base.stations, mode=mode)
    task = haul("op-1", "shovel-1", "dump-1")  # a pair no feed hauls
    statuses: list[TaskStatus] = []
    done = threading.Event()

    def on_status(key: str, payload: bytes) -> None:
        s = decode(TaskStatus, payload)
        statuses.append(s)
        if s.task_id == task.task_id and s.status == "done":
            done.set()

    with in_process(demo_site) as bus:
        assert isinstance(bus, InMemoryBus)
        operator = bus.connect()  # another session on the same network, as a real one
        operator.subscribe(keys.task_status_all(), on_status)
        sim = Simulation(trucks_from_site(demo_site, 3), p,
                         BusLink(bus, keys, periodic_states=False), seed=1)
        put = threading.Event()

        def progress(now: float) -> None:  # on the driver thread: the operator acts at 900 s
            if now >= 900.0 and not put.is_set():
                put.set()
                operator.put(keys.task(task.task_id), encode(task))

        res = sim.run(2.5 * 3600, progress=progress)
        assert done.wait(WAIT_S), [s for s in statuses if s.task_id == task.task_id]
        (reply,) = operator.get(keys.task_status(task.task_id), b"", timeout_s=WAIT_S)
        operator.close()
    assert reply.ok and decode(TaskStatus, reply.payload).status == "done"
    (f,) = res.foreign
    truck = f.truck_id
    assert (f.task_id, f.tonnes, f.shovel, f.destination) == ("op-1", 220.0, "shovel-1", "dump-1")
    assert f.depart_s >= 900.0
    # it set off as soon as it had dumped its previous load: no idle time in between
    assert f.depart_s == max(d.t_s for d in res.dumps if d.truck_id == truck
                             and d.t_s <= f.depart_s)
    # the truck was not stranded: it delivered own loads after the foreign one
    assert any(d.truck_id == truck and d.depart_s >= f.t_s for d in res.dumps)
    rep = res.report()
    assert rep["foreign"] == {"tasks": 1, "tonnes": 220.0,
                              "trucks": {truck: {"tasks": 1, "tonnes": 220.0}}}
    fleet = rep["fleet"]
    assert fleet["tonnes"] == pytest.approx(fleet["trips"] * 220.0) and fleet["trips"] > 0
    assert all(d.task_id.startswith("sim-") for d in res.dumps)
    assert sum(fd["tonnes"] for fd in rep["feeds"].values()) == fleet["tonnes"]
    # no own tasks piled up: one in flight per truck at most (named: refusals aside)
    assert len(sim.control.tasks) - len(res.dumps) - res.failed_tasks <= 3
    # named: the sim's task for the truck, refused as busy while the foreign one was given
    assert res.failed_tasks == (0 if mode == "dispatcher" else 1)
    # no double assignment: between the foreign task's hand-over and its `done`, the
    # dispatcher gave that truck nothing else
    given = next(i for i, s in enumerate(statuses)
                 if s.task_id == "op-1" and s.status == "assigned")
    ended = next(i for i, s in enumerate(statuses) if s.task_id == "op-1" and s.status == "done")
    assert statuses[given].truck_id == truck
    assert not [s for s in statuses[given:ended] if s.truck_id == truck
                and s.task_id != "op-1" and s.status in ("assigned", "in_progress")]
    legs = [t for t in res.trips if t.task_id == "op-1"]
    assert [(t.leg, t.loaded, t.truck_id) for t in legs] == [("to_origin", False, truck),
                                                             ("haul", True, truck)]
    assert all(abs(t.travel_time_s - t.planned_eta_s) <= 0.005 * t.planned_eta_s for t in legs)
