"""A shift in process: the real dispatcher on an in-memory bus (``in_process``), and the
run outputs: plots, summary table."""

from __future__ import annotations

import dataclasses
import itertools
import json
import queue
from pathlib import Path

import matplotlib.image
import pytest

from dispatcher.protocol import HaulTask, Header, Keys, Point, TruckState
from dispatcher.server import in_process
from dispatcher.site import Site
from dispatcher.site import TruckSpec as SiteTruck
from fleet_sim.config import Feed, ShiftPlan, StationSpec, trucks_from_site
from fleet_sim.link import BusLink, Incoming, RouteIn, StatusIn
from fleet_sim.model import EPOCH, Simulation
from fleet_sim.records import SimResult
from fleet_sim.report import PLOTS, summary_table, write_outputs
from planner.answer import answer

WAIT_S = 60.0  # generous: a cold numba compile on a busy machine


def demo_plan(site: Site) -> ShiftPlan:
    return ShiftPlan.from_mapping(site.shift, list(site.terrain.locations))


def run(site: Site, *, seed: int = 1, trucks: int = 4, hours: float = 1.0,
        jitter: bool = True, periodic_states: bool = False,
        plan: ShiftPlan | None = None) -> SimResult:
    base = demo_plan(site)
    stations = {}
    if jitter:
        stations = {f.shovel: StationSpec(f.shovel, "shovel", jitter=0.15) for f in base.feeds}
    p = plan or ShiftPlan(feeds=base.feeds, stations=stations)
    with in_process(site) as bus:
        link = BusLink(bus, Keys("mine", site.name), periodic_states=periodic_states)
        return Simulation(trucks_from_site(site, trucks), p, link, seed=seed).run(hours * 3600)


def test_travel_time_equals_eta_and_tonnes_are_trips_times_payload(demo_site: Site) -> None:
    res = run(demo_site, jitter=False)
    assert len(res.dumps) >= 4
    for t in res.trips:
        assert t.replans == 0
        assert abs(t.travel_time_s - t.planned_eta_s) <= 0.005 * t.planned_eta_s, t
    fleet = res.report()["fleet"]
    assert fleet["eta_error_pct"] < 0.5
    assert fleet["tonnes"] == pytest.approx(fleet["trips"] * 220.0)


def test_routes_are_the_planners_own(demo_site: Site) -> None:
    got: queue.Queue[Incoming] = queue.Queue()
    with in_process(demo_site) as bus:
        link = BusLink(bus, Keys("mine", demo_site.name))
        link.start(["truck-1"], got.put)
        x, y, z = demo_site.terrain.world(*demo_site.terrain.cell_of_location("park"))
        link.publish_state(TruckState(header=Header(sender="truck-1", seq=1, stamp=EPOCH),
                                      truck_id="truck-1", x=x, y=y, z=z))
        link.send_task(HaulTask(task_id="t0", origin=Point(location="shovel-1"),
                                destination=Point(location="crusher"), truck_id="truck-1",
                                payload_t=220.0))
        routes = []
        while len(routes) < 2:  # the dispatcher's statuses come too
            m = got.get(timeout=WAIT_S)
            if isinstance(m, RouteIn):
                routes.append(m)
        link.close()
    opts = demo_site.planner.options()
    expect = {"to_origin": answer(demo_site.terrain, "park", "shovel-1",
                                  demo_site.profile("empty"), opts),
              "haul": answer(demo_site.terrain, "shovel-1", "crusher",
                             demo_site.profile("loaded"), opts)}
    for m in routes:
        r, want = m.route, expect[m.route.leg or ""]
        assert r.waypoints == want.waypoints and r.eta_s == pytest.approx(want.planned_eta_s)
        assert r.cruise_eta_s == pytest.approx(want.eta_s)
        assert r.profile == want.profile and r.truck_id == "truck-1"
        assert r.route_id == f"t0.{r.leg}" and r.task_id == "t0" and r.revision == 1


def test_a_task_that_cannot_be_planned_fails_with_the_planners_code(demo_site: Site) -> None:
    got: queue.Queue[Incoming] = queue.Queue()
    with in_process(demo_site) as bus:
        link = BusLink(bus, Keys("mine", demo_site.name))
        link.start(["truck-1"], got.put)
        link.send_task(HaulTask(task_id="t1", origin=Point(location="nowhere"),
                                destination=Point(location="crusher"), truck_id="truck-1"))
        final = None
        while final is None:
            m = got.get(timeout=WAIT_S)
            if isinstance(m, StatusIn) and m.status.status == "failed":
                final = m.status
        link.close()
    assert final.task_id == "t1" and final.error is not None
    assert final.error.code.value == "unknown_location" and final.error.field == "origin"


def test_same_seed_same_report(demo_site: Site) -> None:
    reports = [run(demo_site, seed=s).report() for s in (5, 5, 6)]
    assert reports[0] == reports[1]
    assert reports[0] != reports[2]


def test_periodic_states_change_nothing_but_the_number_of_states(
        demo_site: Site, monkeypatch: pytest.MonkeyPatch) -> None:
    states: dict[bool, list[TruckState]] = {False: [], True: []}
    original = BusLink.publish_state

    def spy(self: BusLink, state: TruckState) -> None:
        states[self.periodic_states].append(state)
        original(self, state)

    monkeypatch.setattr(BusLink, "publish_state", spy)
    reports = {p: run(demo_site, periodic_states=p).report() for p in (False, True)}
    assert reports[False] == reports[True]
    # without periodic states, a truck's consecutive states always differ in status or task
    for truck in {s.truck_id for s in states[False]}:
        seq = [(s.status, s.task_id) for s in states[False] if s.truck_id == truck]
        assert all(a != b for a, b in itertools.pairwise(seq)), seq
    period = demo_plan(demo_site).state_period_s
    assert len(states[True]) >= len(states[False]) + 4 * int(3600 / period) - 4


def test_outputs_are_real_pngs_and_the_summary_names_the_kpis(demo_site: Site,
                                                              tmp_path: Path) -> None:
    res = run(demo_site, trucks=3, hours=1.0)
    report = write_outputs(res, tmp_path, meta={"site": "demo"}, terrain=demo_site.terrain)
    assert json.loads((tmp_path / "report.json").read_text()) == json.loads(json.dumps(report))
    for name in PLOTS:
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
        img = matplotlib.image.imread(tmp_path / name)
        assert img.shape[0] > 200 and img.shape[1] > 300, (name, img.shape)
        assert img[..., :3].std() > 0.05, name  # not a blank canvas
    text = summary_table(report)
    f = report["fleet"]
    assert f"{f['tonnes']:,.0f}" in text and f"{f['match_factor']:.2f}" in text
    for label in ("queue at shovel", "empty return", "shovel-1", "truck-3", "hang"):
        assert label in text
    assert "truck-3" not in summary_table(report, trucks=False)


def test_no_terrain_no_routes_plot(demo_site: Site, tmp_path: Path) -> None:
    res = run(demo_site, trucks=1, hours=0.3)
    write_outputs(res, tmp_path)
    assert not (tmp_path / "routes.png").exists() and (tmp_path / "cycle.png").exists()


def test_site_with_more_trucks_than_the_demo(demo_site: Site) -> None:
    big = dataclasses.replace(demo_site, fleet=tuple(
        SiteTruck(f"truck-{i}", "park", 220.0) for i in range(1, 31)))
    res = run(big, trucks=30, hours=0.5, plan=ShiftPlan(feeds=(Feed("shovel-3", "dump-1"),)))
    fleet = res.report()["fleet"]
    assert fleet["trucks"] == 30 and fleet["tonnes"] == pytest.approx(fleet["trips"] * 220.0)
    assert fleet["match_factor"] > 1  # 30 trucks on one shovel
