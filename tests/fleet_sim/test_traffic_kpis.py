"""Clearance waits per resource and segment, and headways at the shovels (issue 15).

Hand-built records with the expected numbers worked out by hand in each test
(percentiles by linear interpolation, as ``numpy.percentile``), and one short
run on the stress site for the relations the report must keep: the waits per
resource add up to the trucks' clearance wait, every key is a resource name
the dispatcher gives, and the arrivals at the shovels agree with the cycles'
own account of them.
"""

from __future__ import annotations

import re

import pytest

from dispatcher.protocol import Keys
from dispatcher.server import in_process
from dispatcher.site import stress_site
from fleet_sim.config import ShiftPlan, trucks_from_site
from fleet_sim.kpi import (
    headway_stats,
    segment_of,
    shovel_arrivals,
    wait_by_resource,
    wait_by_segment,
)
from fleet_sim.link import BusLink
from fleet_sim.model import Simulation
from fleet_sim.records import ServiceRecord, SimResult, TripRecord, WaitRecord
from fleet_sim.report import summary_table

RESOURCE = re.compile(r"(junction:.+|single:.+|lane:.+:[+-]|unnamed)")
SEGMENT = re.compile(r"(segment:.+|junction:.+|unnamed)")

WAITS = (
    WaitRecord("t1", "lane:ramp:1:+", 0.0, 10.0),
    WaitRecord("t2", "lane:ramp:1:-", 5.0, 25.0),
    WaitRecord("t1", "single:ramp:1", 30.0, 60.0),
    WaitRecord("t3", "junction:4", 0.0, 4.0),
    WaitRecord("t3", "junction:4", 10.0, 18.0),
    WaitRecord("t1", "junction:4", 100.0, 116.0),
    WaitRecord("t2", "", 0.0, 3.0),
    WaitRecord("t3", "lane:ramp:1:+", 50.0, 50.0),  # 0 s: not a wait
)


def leg(truck: str, leg_name: str, depart: float, arrive: float) -> TripRecord:
    return TripRecord(truck, "k", f"k.{leg_name}", 1, leg_name, leg_name == "haul", depart,
                      arrive, arrive - depart, arrive - depart, 100.0, 0)


def test_waits_per_resource_by_hand() -> None:
    got = wait_by_resource(WAITS)
    assert list(got) == ["junction:4", "lane:ramp:1:+", "lane:ramp:1:-", "single:ramp:1",
                         "unnamed"]
    # junction:4 waited 4, 8 and 16 s: p95 at rank 0.95 x 2 = 1.9, 8 + 0.9 x (16 - 8)
    assert got["junction:4"] == pytest.approx(
        {"waits": 3, "wait_s": 28.0, "p95_s": 15.2, "max_s": 16.0})
    assert got["lane:ramp:1:+"] == {"waits": 1, "wait_s": 10.0, "p95_s": 10.0, "max_s": 10.0}
    assert got["lane:ramp:1:-"] == {"waits": 1, "wait_s": 20.0, "p95_s": 20.0, "max_s": 20.0}
    assert got["single:ramp:1"] == {"waits": 1, "wait_s": 30.0, "p95_s": 30.0, "max_s": 30.0}
    assert got["unnamed"] == {"waits": 1, "wait_s": 3.0, "p95_s": 3.0, "max_s": 3.0}


def test_waits_per_segment_gather_both_lanes_and_the_single_lane() -> None:
    got = wait_by_segment(WAITS)
    assert list(got) == ["junction:4", "segment:ramp:1", "unnamed"]
    # ramp:1 waited 10, 20 (its lanes) and 30 s (single): p95 at rank 1.9, 20 + 0.9 x 10
    assert got["segment:ramp:1"] == pytest.approx(
        {"waits": 3, "wait_s": 60.0, "p95_s": 29.0, "max_s": 30.0})
    assert got["junction:4"] == wait_by_resource(WAITS)["junction:4"]
    assert [segment_of(r) for r in ("lane:a:b:-", "single:x", "junction:n1", "", "other")] == [
        "segment:a:b", "segment:x", "junction:n1", "unnamed", "other"]


def test_no_waits_and_only_zero_waits_report_nothing() -> None:
    assert wait_by_resource([]) == {} and wait_by_segment([]) == {}
    assert wait_by_resource([WaitRecord("t1", "junction:1", 7.0, 7.0)]) == {}


def test_traffic_report_carries_the_waits_and_they_add_up() -> None:
    res = SimResult(120.0, 1, ("t1", "t2", "t3"), (), (), 0, traffic=True, waits=WAITS,
                    clearance_wait_s={"t1": 56.0, "t2": 23.0, "t3": 12.0})
    traffic = res.report()["traffic"]
    assert traffic["wait_by_resource"] == wait_by_resource(WAITS)
    assert traffic["wait_by_segment"] == wait_by_segment(WAITS)
    total = sum(v["wait_s"] for v in traffic["wait_by_resource"].values())
    assert total == pytest.approx(traffic["clearance_wait_s_total"]) == pytest.approx(91.0)
    empty = SimResult(120.0, 1, ("t1",), (), (), 0, traffic=True).traffic_report()
    assert empty["wait_by_resource"] == {} and empty["wait_by_segment"] == {}


def test_headways_by_hand() -> None:
    # arrivals at 0, 100 and 300 s: headways 100 and 200, mean 150, std 50
    h = headway_stats([300.0, 0.0, 100.0])
    assert h == pytest.approx({"n": 2, "p10": 110.0, "p50": 150.0, "p90": 190.0,
                               "mean": 150.0, "cv": 50.0 / 150.0})
    even = headway_stats([0.0, 60.0, 120.0, 180.0])
    assert even is not None and even["cv"] == 0.0 and even["n"] == 3
    assert headway_stats([]) is None and headway_stats([42.0]) is None
    together = headway_stats([5.0, 5.0])  # two at once: one headway of 0, no cv
    assert together is not None and together["mean"] == 0.0 and together["cv"] is None


def test_arrivals_are_the_legs_ending_before_each_load() -> None:
    trips = (
        leg("t1", "to_origin", 0.0, 40.0),  # at A at 40, loaded 40-220 at once
        leg("t1", "haul", 220.0, 300.0),
        leg("t1", "to_origin", 330.0, 400.0),  # back at A at 400, queued to 430
        leg("t2", "to_origin", 0.0, 100.0),  # at A at 100, queued to 220 behind t1
        leg("t3", "to_origin", 0.0, 50.0),  # at B at 50
    )
    services = (
        ServiceRecord("A", "shovel", "t1", 40.0, 220.0),
        ServiceRecord("A", "shovel", "t2", 220.0, 400.0),
        ServiceRecord("B", "shovel", "t3", 50.0, 230.0),
        ServiceRecord("crusher", "dump", "t1", 300.0, 330.0),  # not a shovel
        ServiceRecord("A", "shovel", "t1", 430.0, 610.0),
        ServiceRecord("B", "shovel", "t4", 500.0, 680.0),  # no leg before: arrives at 500
    )
    assert shovel_arrivals(services, trips) == {"A": [40.0, 100.0, 400.0], "B": [50.0, 500.0]}
    # the report: every shovel of the plan, whether or not any cycle was completed
    res = SimResult(700.0, 1, ("t1", "t2", "t3", "t4"), trips, (), 0, services=services,
                    shovels=("A", "B", "C"))
    shovels = res.report()["shovels"]
    # A: headways 60 and 300, mean 180, std 120
    assert shovels["A"]["headway_s"] == pytest.approx(
        {"n": 2, "p10": 84.0, "p50": 180.0, "p90": 276.0, "mean": 180.0, "cv": 120 / 180})
    assert shovels["B"]["headway_s"]["n"] == 1 and shovels["B"]["headway_s"]["mean"] == 450.0
    assert shovels["C"]["headway_s"] is None
    text = summary_table(res.report())
    assert "headway cv" in text and "0.67" in text and "clearance wait" not in text


def test_summary_names_the_segment_waited_for_longest() -> None:
    res = SimResult(120.0, 1, ("t1", "t2", "t3"), (), (), 0, traffic=True, waits=WAITS,
                    clearance_wait_s={"t1": 56.0, "t2": 23.0, "t3": 12.0})
    text = summary_table(res.report())
    assert "clearance wait (truck h)" in text and "segment:ramp:1 0.02" in text  # 60 s
    # a report.json written before these fields still prints
    rep = res.report()
    for s in rep["shovels"].values():
        s.pop("headway_s")
    del rep["traffic"]["wait_by_segment"]
    assert "clearance wait (truck h)" in summary_table(rep)


def test_a_short_stress_run_accounts_for_every_wait_and_arrival() -> None:
    site = stress_site(4)
    plan = ShiftPlan.from_mapping(site.shift, list(site.terrain.locations))
    with in_process(site) as bus:
        link = BusLink(bus, Keys("mine", site.name), periodic_states=False)
        res = Simulation(trucks_from_site(site, 4), plan, link, seed=1,
                         traffic=True).run(1200.0)
    traffic = res.report()["traffic"]
    assert traffic["clearance_wait_s_total"] > 0  # one lane both ways: somebody waited
    for section, form in (("wait_by_resource", RESOURCE), ("wait_by_segment", SEGMENT)):
        keys = traffic[section]
        assert keys and all(form.fullmatch(k) for k in keys), keys
        assert sum(v["wait_s"] for v in keys.values()) == pytest.approx(
            traffic["clearance_wait_s_total"], abs=1e-6)
        assert all(v["waits"] >= 1 and v["max_s"] >= v["p95_s"] > 0 for v in keys.values())
    # each completed cycle's arrival at its shovel, from its own parts, is one counted
    arrivals = shovel_arrivals(res.services, res.trips)
    assert sum(map(len, arrivals.values())) == sum(
        1 for s in res.services if s.kind == "shovel")
    for d in res.dumps:
        at = d.t_s - d.dump_s - d.queued_dump_s - d.haul_s - d.load_s - d.queued_shovel_s
        assert min(abs(a - at) for a in arrivals[d.shovel]) <= 1e-6, (d, arrivals)
