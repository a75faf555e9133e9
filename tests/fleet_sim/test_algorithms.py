"""``pitdispatch sim --algorithm``: the same shift per planner algorithm, and the comparison.

Real shifts against the embedded dispatcher, through ``main(argv)``, short and in
virtual time. Relations, not golden numbers: each report's tonnes per hour is
recomputed from its trucks and its trips.csv, the algorithm each report names is
the one its routes said, and an exact route is no dearer than its optimum.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

import dispatcher.cli.sim
import fleet_sim.run
from dispatcher.cli import main
from dispatcher.cli.sim import _with_algorithm
from dispatcher.site import PlannerDefaults, Site
from fleet_sim.report import compare_reports, comparison_table

SHIFT = ("--site", "demo", "--embedded", "--hours", "0.5", "--trucks", "3", "--seed", "3",
         "--no-progress")


def read_trips(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def delivered_bounds(rows: list[dict[str, str]]) -> tuple[int, int]:
    """Loads dumped, from trips.csv alone: (surely, at most).

    A haul leg a truck drove on from (its next leg set off) was dumped: a truck
    sets off again only after its dump and ``done``. Each truck's last haul leg,
    with nothing after it, may have been cut by the end of the shift.
    """
    by_truck: dict[str, list[dict[str, str]]] = {}
    for r in rows:
        by_truck.setdefault(r["truck_id"], []).append(r)
    surely = at_most = 0
    for legs in by_truck.values():
        legs.sort(key=lambda r: float(r["depart_s"]))
        hauls = [i for i, r in enumerate(legs) if r["leg"] == "haul"]
        at_most += len(hauls)
        surely += sum(1 for i in hauls if i + 1 < len(legs))
    return surely, at_most


def optional(text: str) -> float | None:
    return None if text == "" else float(text)


def check_run(report: dict[str, Any], out: Path, algorithm: str, payload_t: float) -> None:
    """One run's report against its own trips.csv and the algorithm asked for."""
    hours = report["duration_s"] / 3600
    fleet = report["fleet"]
    per_truck = sum(t["tonnes"] for t in report["trucks"].values())
    assert fleet["tonnes_per_hour"] == pytest.approx(per_truck / hours)
    assert fleet["tonnes"] == pytest.approx(fleet["trips"] * payload_t)
    rows = read_trips(out / "trips.csv")
    surely, at_most = delivered_bounds(rows)
    assert surely <= fleet["trips"] <= at_most
    assert fleet["tonnes_per_hour"] * hours == pytest.approx(fleet["trips"] * payload_t)
    # the algorithm the report names is the one the routes said
    assert report["run"]["algorithm"] == algorithm
    routes = report["routes"]
    assert routes["legs"] == len(rows) == fleet["legs"] > 0
    assert routes["algorithms"] == {algorithm: len(rows)}
    assert {r["algorithm"] for r in rows} == {algorithm}
    assert sum(routes["methods"].values()) == len(rows)
    assert set(routes["methods"]) <= {"search", "field", "landmarks"}
    # the route quality recomputed from the rows; None where no optimum is known
    gaps = [g for r in rows if (g := optional(r["gap_pct"])) is not None
            and optional(r["optimal_cost"]) is not None]
    assert routes["optimal_cost_known"] == sum(1 for r in rows if r["optimal_cost"] != "")
    if gaps:
        assert routes["gap_pct_mean"] == pytest.approx(sum(gaps) / len(gaps))
        assert routes["gap_pct_max"] == pytest.approx(max(gaps))
        assert min(gaps) >= 0.0
    else:
        assert routes["gap_pct_mean"] is None and routes["gap_pct_max"] is None
    for r in rows:
        known = optional(r["optimal_cost"])
        if known is not None:  # no grid path is cheaper than the grid optimum
            # a drivable route's polyline may be (it cuts corners): its grid path is not
            grid_cost = optional(r["search_cost"]) or float(r["cost"])
            assert grid_cost >= known * (1 - 1e-9)
            if algorithm == "exact":
                assert grid_cost == pytest.approx(known, rel=1e-6)
    plan_ms = [float(r["plan_ms"]) for r in rows]
    assert routes["plan_ms_mean"] == pytest.approx(sum(plan_ms) / len(plan_ms))


def test_improved_and_exact_run_the_same_shift_and_compare(
        demo_site: Site, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cmp"
    rc = main(["sim", *SHIFT, "--algorithm", "improved,exact", "--out", str(out)])
    printed, err = capsys.readouterr()
    assert rc == 0, err
    payload = demo_site.fleet[0].payload_t
    reports = {}
    for algorithm in ("improved", "exact"):
        d = out / algorithm
        for name in ("report.json", "trips.csv", "routes.png", "cycle.png", "tonnes.png",
                     "eta.png"):
            assert (d / name).is_file(), (algorithm, name)
        reports[algorithm] = json.loads((d / "report.json").read_text())
        check_run(reports[algorithm], d, algorithm, payload)
    assert not (out / "report.json").exists()  # each run in its own directory
    a, b = reports["improved"], reports["exact"]
    for key in ("seed", "trucks", "hours", "site", "mode", "speedup"):  # the same shift
        assert a["run"][key] == b["run"][key], key
    assert a["duration_s"] == b["duration_s"] == 1800.0
    cmp = json.loads((out / "compare.json").read_text())
    assert cmp["baseline"] == "improved"
    assert [r["algorithm"] for r in cmp["runs"]] == ["improved", "exact"]
    for row in cmp["runs"]:
        rep = reports[row["algorithm"]]
        assert row["tonnes"] == rep["fleet"]["tonnes"]
        assert row["tonnes_per_hour"] == rep["fleet"]["tonnes_per_hour"]
        assert row["trips"] == rep["fleet"]["trips"]
        assert row["cycle_mean_s"] == rep["fleet"]["cycle"]["mean_s"]
        assert row["routes"] == rep["routes"]
    base = a["fleet"]["tonnes_per_hour"]
    assert cmp["runs"][0]["tonnes_per_hour_vs_baseline_pct"] == 0.0
    assert cmp["runs"][1]["tonnes_per_hour_vs_baseline_pct"] == pytest.approx(
        (b["fleet"]["tonnes_per_hour"] - base) / base * 100)
    head = next(line for line in printed.splitlines() if line.startswith("algorithm"))
    for column in ("tonnes", "t/h", "t/h vs improved %", "trips", "cycle (min)", "legs",
                   "optimum known", "gap mean %", "gap max %", "plan ms mean"):
        assert column in head
    rows = {line.split()[0] for line in printed.splitlines()[4:] if line.strip()}
    assert {"improved", "exact"} <= rows
    assert str(out / "compare.json") in printed


def test_one_algorithm_is_one_run_that_names_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "one"
    rc = main(["sim", "--site", "demo", "--embedded", "--hours", "0.2", "--trucks", "1",
               "--no-progress", "--algorithm", "exact", "--out", str(out)])
    printed, err = capsys.readouterr()
    assert rc == 0, err
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["algorithm"] == "exact"
    assert set(report["routes"]["algorithms"]) == {"exact"}
    assert not (out / "compare.json").exists() and not (out / "exact").exists()
    assert printed.splitlines()[0].endswith("algorithm exact")


def refuse_to_start(*args: object, **kwargs: object) -> Any:
    raise AssertionError("nothing may start")


@pytest.mark.parametrize("where", [["--connect", "tcp/127.0.0.1:1"], []])
def test_algorithm_with_a_running_dispatcher_is_refused(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        where: list[str]) -> None:
    monkeypatch.setattr(dispatcher.cli.sim, "client_bus", refuse_to_start)
    monkeypatch.setattr(fleet_sim.run, "run_shift", refuse_to_start)
    rc = main(["sim", *where, "--algorithm", "exact", "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 1 and out == ""
    assert err.startswith("pitdispatch: error [bad_request]: ") and err.count("\n") == 1
    assert "--algorithm" in err and "--embedded" in err


@pytest.mark.parametrize(("value", "says"), [
    ("fastest", "unknown algorithm 'fastest'"),
    ("improved,dijkstra", "unknown algorithm 'dijkstra'"),
    ("exact,exact", "'exact,exact' names an algorithm twice"),
    ("improved,", "unknown algorithm ''"),
])
def test_argparse_refuses_an_unknown_or_repeated_algorithm(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, value: str,
        says: str) -> None:
    monkeypatch.setattr(fleet_sim.run, "run_shift", refuse_to_start)
    with pytest.raises(SystemExit) as e:
        main(["sim", "--embedded", "--algorithm", value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "argument --algorithm: " in err and says in err
    if "unknown" in says:
        assert "choose from astar, bidirectional, improved, exact" in err


def test_another_algorithm_takes_its_own_alpha(demo_site: Site) -> None:
    import dataclasses

    site = dataclasses.replace(demo_site, planner=PlannerDefaults(algorithm="improved",
                                                                  alpha=0.5))
    exact = _with_algorithm(site, "exact")  # alpha 0.5 is refused with exact
    assert exact.planner.algorithm == "exact" and exact.planner.alpha is None
    assert exact.terrain is site.terrain and exact.fleet == site.fleet
    assert _with_algorithm(site, "improved") is site


def _report(tph: float, algorithm: str) -> dict[str, Any]:
    return {"run": {"site": "s", "hours": 2.0, "algorithm": algorithm}, "seed": 1,
            "duration_s": 7200.0, "routes": None,
            "fleet": {"tonnes": tph * 2, "tonnes_per_hour": tph, "trips": 1, "trucks": 2,
                      "cycle": {"mean_s": None}}}


def test_compare_reports_takes_the_first_as_baseline() -> None:
    cmp = compare_reports({"improved": _report(1000.0, "improved"),
                           "exact": _report(1100.0, "exact"), "astar": _report(900.0, "astar")})
    assert cmp["baseline"] == "improved" and cmp["hours"] == 2.0 and cmp["trucks"] == 2
    assert [r["tonnes_per_hour_vs_baseline_pct"] for r in cmp["runs"]] == pytest.approx(
        [0.0, 10.0, -10.0])
    text = comparison_table(cmp)
    assert "+10.00" in text and "-10.00" in text and "t/h vs improved %" in text
    nothing = compare_reports({"astar": _report(0.0, "astar"), "exact": _report(5.0, "exact")})
    assert [r["tonnes_per_hour_vs_baseline_pct"] for r in nothing["runs"]] == [None, None]
    last = comparison_table(nothing).splitlines()[-1].split()
    assert last[0] == "exact" and last[3] == "-"  # no baseline to compare against
    with pytest.raises(ValueError, match="no reports"):
        compare_reports({})
