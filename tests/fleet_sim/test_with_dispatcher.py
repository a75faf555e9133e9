"""The simulation against the real dispatcher, in-process over an InMemoryBus."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from dispatcher.protocol import Keys, TripReport, decode
from dispatcher.site import Site
from dispatcher.transport import InMemoryBus
from fleet_sim.config import ShiftPlan, StationSpec, trucks_from_site
from fleet_sim.link import BusLink
from fleet_sim.model import Simulation
from fleet_sim.records import SimResult


def shift(site: Site, jitter: float = 0.0) -> ShiftPlan:
    base = ShiftPlan.from_mapping(site.shift, list(site.terrain.locations))
    stations = {f.shovel: StationSpec(f.shovel, "shovel", jitter=jitter) for f in base.feeds}
    return ShiftPlan(feeds=base.feeds, stations=stations)


def run(site: Site, bus: InMemoryBus, *, seed: int, trucks: int = 3, hours: float = 0.75,
        jitter: float = 0.15) -> SimResult:
    sim = Simulation(trucks_from_site(site, trucks), shift(site, jitter), BusLink(bus, Keys()),
                     seed=seed)
    return sim.run(hours * 3600)


def test_travel_time_equals_planned_eta(demo_site: Site,
                                        dispatcher_bus: Callable[[], InMemoryBus]) -> None:
    bus = dispatcher_bus()
    seen: list[TripReport] = []
    bus.subscribe(Keys().truck_trips_all(), lambda k, p: seen.append(decode(TripReport, p)))
    res = run(demo_site, bus, seed=1, jitter=0.0)
    assert len(res.dumps) >= 3
    for t in res.trips:
        assert t.replans == 0
        assert abs(t.travel_time_s - t.planned_eta_s) <= 0.005 * t.planned_eta_s, t
    assert res.report()["fleet"]["eta_error_pct"] < 0.5
    rep = res.report()["fleet"]
    assert rep["tonnes"] == pytest.approx(rep["trips"] * 220.0)


def test_same_seed_same_report(demo_site: Site,
                               dispatcher_bus: Callable[[], InMemoryBus]) -> None:
    reports: list[dict[str, Any]] = [run(demo_site, dispatcher_bus(), seed=s).report()
                                     for s in (7, 7, 8)]
    assert reports[0] == reports[1]
    assert reports[0]["fleet"]["trips"] > 0
    assert reports[0] != reports[2]  # the load-time jitter is drawn from the seed


def test_run_shift_writes_report_trips_and_plots(demo_site: Site, tmp_path,
                                                 dispatcher_bus: Callable[[], InMemoryBus]
                                                 ) -> None:
    import csv
    import json

    from fleet_sim.run import run_shift

    out = tmp_path / "run"
    report = run_shift(demo_site, dispatcher_bus(), Keys(), trucks=2, hours=0.5, seed=1,
                       out_dir=out, progress=False)
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    fleet = on_disk["fleet"]
    for k in ("tonnes", "tonnes_per_hour", "trips", "eta_error_pct"):
        assert k in fleet
    assert fleet["tonnes_per_hour"] == pytest.approx(fleet["tonnes"] / 0.5)
    assert set(on_disk["trucks"]) == {"truck-1", "truck-2"}
    rows = list(csv.DictReader((out / "trips.csv").open()))
    assert len(rows) == fleet["legs"] > 0
    assert {"planned_eta_s", "travel_time_s", "revision"} <= set(rows[0])
    for png in ("routes.png", "cycle.png", "tonnes.png", "eta.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    for k in ("cycle", "match_factor", "shovel_hang_s", "utilisation_pct"):
        assert k in fleet
    assert set(on_disk["shovels"]) == {"shovel-1", "shovel-2", "shovel-3"}


def test_dispatcher_mode_lets_the_dispatcher_pick_trucks(
        demo_site: Site, dispatcher_bus: Callable[[], InMemoryBus]) -> None:
    base = shift(demo_site)
    plan = ShiftPlan(feeds=base.feeds, stations=base.stations, mode="dispatcher")
    trucks = trucks_from_site(demo_site, 3)
    sim = Simulation(trucks, plan, BusLink(dispatcher_bus(), Keys()), seed=1)
    res = sim.run(0.75 * 3600)
    fleet = res.report()["fleet"]
    assert fleet["trips"] >= 3 and fleet["failed_tasks"] == 0
    assert fleet["tonnes"] == pytest.approx(fleet["trips"] * 220.0)
    assert {d.truck_id for d in res.dumps} == {t.truck_id for t in trucks}
    assert all(t.task_id.startswith("sim-") for t in res.trips)


def test_fleet_sim_does_not_import_the_dispatcher_service() -> None:
    import subprocess
    import sys

    code = ("import sys, fleet_sim, fleet_sim.run; "
            "bad = [m for m in ('dispatcher.service', 'dispatcher.site', 'dispatcher.pool') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
