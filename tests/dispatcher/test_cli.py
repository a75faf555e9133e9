"""``pitdispatch plan`` and ``matrix``, and the flags of every command, through ``main(argv)``.

Outputs are checked against relations and against :func:`planner.plan` called
directly with the same inputs, not against golden numbers. ``sim`` is run only
as far as its checks, with the shift (and the bus) replaced, so no dispatcher
or network is involved. Two tests run the console script and ``python -m
dispatcher.cli`` in a subprocess.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import dispatcher.cli.plan
import dispatcher.cli.sim
import fleet_sim.run
from dispatcher.cli import build_parser, main
from dispatcher.settings import ServiceSettings
from dispatcher.site import builtin_site, load_site
from fleet_sim.model import DispatcherTimeout
from planner import PlanOptions, PlanResult, Terrain, VehicleProfile, plan
from planner.errors import InvalidOptions, UnknownLocation
from planner.hillshade import hillshade
from planner.loaders import load_terrain, save_npz
from planner.matrix import travel_matrix

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ROUTE = ("--from", "shovel-1", "--to", "crusher")
DEMO_SITE_FILE = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "demo.toml"


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    rc, out, err = run(capsys, *argv, "--json")
    assert rc == 0, err
    assert out.count("\n") == 1, "--json prints exactly one line"
    return json.loads(out)


def assert_error(rc: int, out: str, err: str, code: str) -> None:
    assert rc == 1
    assert out == ""
    assert err.count("\n") == 1, f"one line on stderr, got {err!r}"
    assert err.startswith(f"pitdispatch: error [{code}]: "), err
    assert "Traceback" not in err


@pytest.fixture(scope="module")
def demo() -> Terrain:
    """The demo site's terrain (its roads applied), which ``--site demo`` plans on."""
    return builtin_site("demo").terrain


@pytest.fixture(scope="module")
def walled(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12 x 12 terrain file rising gently east, split by a wall at column 6.

    ``a`` and ``c`` are west of the wall, ``b`` east of it, ``blk`` on a blocked cell.
    """
    z = np.tile(np.arange(12, dtype=np.float64) * 0.1, (12, 1))  # 5 % grade
    z[:, 3] += 0.08  # a bump, so routes are not trivial
    blocked = np.zeros((12, 12), dtype=bool)
    blocked[:, 6] = True
    blocked[3, 2] = True
    t = Terrain(z, blocked, cell_x=2.0, cell_y=2.0, origin=(100.0, 50.0),
                locations={"a": (0, 0), "c": (5, 11), "b": (10, 10), "blk": (2, 3)})
    path = tmp_path_factory.mktemp("terrain") / "walled.npz"
    save_npz(t, path)
    return path


@pytest.fixture(scope="module")
def steep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A site file on the demo terrain with its own truck (10 %, 100 t) and planner (exact)."""
    path = tmp_path_factory.mktemp("site") / "steep.toml"
    path.write_text('name = "steep"\n[terrain]\nbuiltin = "demo"\n'
                    "[truck]\ngrade_limit = 0.10\npayload_kg = 100000.0\n"
                    '[planner]\nalgorithm = "exact"\nmax_time_s = 5.0\n')
    return path


# -- plan -----------------------------------------------------------------------------

def test_plan_by_names_prints_a_short_summary(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run(capsys, "plan", "--site", "demo", *ROUTE)
    assert rc == 0, err
    assert err == ""
    lines = out.splitlines()
    assert lines[0].startswith("shovel-1 -> crusher on demo")
    for key in ("algorithm", "cells", "length", "ETA", "cost", "max grade", "expanded",
                "plan time", "optimal"):
        assert any(line.split()[0:len(key.split())] == key.split() for line in lines[1:]), key
    assert "improved" in out and " m\n" in out
    assert len(lines) <= 14, "the summary must not print the path"


def test_plan_json_has_every_result_field_and_the_profile_used(
        capsys: pytest.CaptureFixture[str], demo: Terrain) -> None:
    obj = run_json(capsys, "plan", *ROUTE, "--grade-limit", "12", "--rolling-resistance",
                   "0.04", "--payload-t", "200", "--top-speed-kmh", "54")
    names = {f.name for f in dataclasses.fields(PlanResult)} - {"path", "points", "speed_limits"}
    assert names | {"cells", "waypoints", "gap_pct", "speed_limits_mps"} <= set(obj)
    prof = obj["profile"]
    assert prof["grade_limit"] == 0.12
    assert prof["rolling_resistance"] == 0.04
    assert prof["payload_kg"] == 200_000.0
    assert prof["top_speed_mps"] == pytest.approx(15.0)
    assert prof["name"] == "loaded" and prof["loaded"] is True
    assert set(VehicleProfile().as_dict()) <= set(prof)
    assert prof["turning_radius_m"] == 15.0
    direct = plan(demo, "shovel-1", "crusher",
                  VehicleProfile(grade_limit=0.12, rolling_resistance=0.04, payload_kg=200_000.0,
                                 top_speed_mps=15.0), PlanOptions(algorithm="improved"))
    # the demo site has roads, so the route is drivable: the grid path and its cost are the
    # search's, the waypoints, cost and ETA the polyline's
    assert obj["drivable"] is True and obj["min_turn_radius_m"] is not None
    assert obj["search_cost"] == pytest.approx(direct.cost, rel=1e-12)
    assert [tuple(c) for c in obj["cells"]] == list(direct.cells)
    assert obj["length_m"] < direct.length_m
    assert len(obj["speed_limits_mps"]) == len(obj["waypoints"]) - 1
    assert obj["max_grade_pct"] <= 12.0 + 1e-9
    assert obj["algorithm"] == "improved" and obj["optimal"] is False
    assert obj["terrain_version"] == demo.version


def test_plan_by_world_metres_snaps_to_the_nearest_cell(
        capsys: pytest.CaptureFixture[str], demo: Terrain) -> None:
    s, g = demo.locations["shovel-1"], demo.locations["crusher"]
    sx, sy, _ = demo.world(*s)
    gx, gy, _ = demo.world(*g)
    by_name = run_json(capsys, "plan", *ROUTE, "--algorithm", "exact")
    by_xy = run_json(capsys, "plan", "--from", f"{sx + 1.3},{sy - 1.1}", "--to",
                     f" {gx} , {gy} ", "--algorithm", "exact")
    assert tuple(by_xy["cells"][0]) == s and tuple(by_xy["cells"][-1]) == g
    assert by_xy["cost"] == pytest.approx(by_name["cost"], rel=1e-12)


def test_plan_by_cells(capsys: pytest.CaptureFixture[str], demo: Terrain) -> None:
    s, g = demo.locations["shovel-1"], demo.locations["crusher"]
    obj = run_json(capsys, "plan", "--cells", "--from", f"{s[0]},{s[1]}", "--to",
                   f"{g[0]},{g[1]}", "--algorithm", "exact")
    assert tuple(obj["cells"][0]) == s and tuple(obj["cells"][-1]) == g
    direct = plan(demo, s, g, options=PlanOptions(algorithm="exact"))
    # on the demo's roads the published route is the polyline smoothed from the optimal
    # grid path: the grid optimum is its search cost
    assert obj["drivable"] is True
    assert obj["search_cost"] == pytest.approx(direct.cost, rel=1e-12)
    assert obj["optimal"] is True


def test_empty_truck_is_faster_on_the_same_route(capsys: pytest.CaptureFixture[str]) -> None:
    loaded = run_json(capsys, "plan", *ROUTE, "--algorithm", "exact", "--profile", "loaded")
    empty = run_json(capsys, "plan", *ROUTE, "--algorithm", "exact", "--profile", "empty")
    assert empty["cells"] == loaded["cells"]  # the cost does not depend on the load
    assert 0 < empty["eta_s"] < loaded["eta_s"]
    assert empty["profile"]["loaded"] is False and empty["profile"]["name"] == "empty"
    assert empty["profile"]["mass_kg"] < loaded["profile"]["mass_kg"]


def test_plot_writes_a_png(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out_png = tmp_path / "route.png"
    rc, out, err = run(capsys, "plan", *ROUTE, "--plot", str(out_png))
    assert rc == 0, err
    data = out_png.read_bytes()
    assert data.startswith(PNG_SIGNATURE) and len(data) > 10_000
    assert str(out_png) in out


def test_plot_into_a_missing_directory_is_a_planner_error(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert_error(*run(capsys, "plan", *ROUTE, "--plot", str(tmp_path / "no" / "r.png")),
                 "bad_request")


def test_terrain_npz_file(capsys: pytest.CaptureFixture[str], walled: Path) -> None:
    obj = run_json(capsys, "plan", "--terrain", str(walled), "--from", "a", "--to", "c")
    direct = plan(load_terrain(walled), "a", "c")
    assert obj["cost"] == pytest.approx(direct.cost, rel=1e-12)
    assert tuple(obj["cells"][0]) == (0, 0) and tuple(obj["cells"][-1]) == (5, 11)
    # world metres honour the file's origin and cell size
    xy = run_json(capsys, "plan", "--terrain", str(walled), "--from", "100,50", "--to", "110,72")
    assert xy["cells"] == obj["cells"]


def test_terrain_npy_file_with_cell_size(capsys: pytest.CaptureFixture[str],
                                         tmp_path: Path) -> None:
    path = tmp_path / "flat.npy"
    np.save(path, np.zeros((10, 10)))
    obj = run_json(capsys, "plan", "--terrain", str(path), "--cell-size", "5", "--cells",
                   "--from", "0,0", "--to", "9,9", "--algorithm", "exact")
    assert obj["length_m"] == pytest.approx(9 * 5 * math.sqrt(2))
    assert len(obj["cells"]) == 10
    assert obj["waypoints"][-1] == [45.0, 45.0, 0.0]


def test_pairs_prints_one_line_per_pair_and_goes_on_after_a_failure(
        capsys: pytest.CaptureFixture[str], demo: Terrain, tmp_path: Path) -> None:
    sx, sy, _ = demo.world(*demo.locations["shovel-2"])
    pairs = tmp_path / "pairs.csv"
    pairs.write_text(f'from,to\nshovel-1,crusher\nnowhere,crusher\n"{sx},{sy}",dump-1\n')
    rc, out, err = run(capsys, "plan", "--pairs", str(pairs), "--algorithm", "exact")
    assert rc == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 3
    assert [(d["from"], d["to"]) for d in lines] == [
        ("shovel-1", "crusher"), ("nowhere", "crusher"), (f"{sx},{sy}", "dump-1")]
    assert lines[1]["error"]["code"] == "unknown_location"
    assert "nowhere" in lines[1]["error"]["message"]
    assert "error" not in lines[0] and "error" not in lines[2]
    first = plan(demo, "shovel-1", "crusher", options=PlanOptions(algorithm="exact"))
    assert lines[0]["search_cost"] == pytest.approx(first.cost, rel=1e-12)  # drivable route
    assert tuple(lines[2]["cells"][0]) == demo.locations["shovel-2"]
    assert lines[2]["profile"]["grade_limit"] == VehicleProfile().grade_limit


def test_pairs_needs_its_header(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("shovel-1,crusher\n")
    assert_error(*run(capsys, "plan", "--pairs", str(pairs)), "bad_request")
    assert_error(*run(capsys, "plan", "--pairs", str(tmp_path / "missing.csv")), "bad_request")


@pytest.mark.parametrize(("row", "shown"), [
    ("13,70", '"13,70",crusher'),  # two columns, each half of a point
    ("13,70,crusher", '"13,70",crusher'),  # the destination fell into an ignored column
    ("crusher,13", '"384,384",crusher'),  # one bare number: the general rule
])
def test_pairs_file_with_an_unquoted_point_is_refused_naming_the_line(
        capsys: pytest.CaptureFixture[str], tmp_path: Path, row: str, shown: str) -> None:
    pairs = tmp_path / "pairs.csv"
    pairs.write_text(f"from,to\nshovel-1,crusher\n# a comment\n{row}\n")
    rc, out, err = run(capsys, "plan", "--pairs", str(pairs))
    assert_error(rc, out, err, "bad_request")  # out == "": the good first row is not planned
    assert f"{pairs} line 4:" in err
    assert shown in err


def test_pairs_file_with_a_short_row_is_refused_naming_the_line(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("to,from\nshovel-1,crusher\nshovel-1\n")
    rc, out, err = run(capsys, "plan", "--pairs", str(pairs))
    assert_error(rc, out, err, "bad_request")
    assert "line 3" in err


# -- sites, and what they bring ----------------------------------------------------------

def test_plan_on_a_site_file_uses_its_truck_and_planner_defaults(
        capsys: pytest.CaptureFixture[str], steep: Path) -> None:
    site = load_site(steep)
    obj = run_json(capsys, "plan", "--site", str(steep), *ROUTE)
    assert obj["algorithm"] == "exact" and obj["optimal"] is True  # the site's [planner]
    assert obj["profile"]["grade_limit"] == 0.10 and obj["profile"]["payload_kg"] == 100_000.0
    assert obj["max_grade_pct"] <= 10.0 + 1e-9
    direct = plan(site.terrain, "shovel-1", "crusher", site.profiles["loaded"],
                  PlanOptions(algorithm="exact"))
    assert obj["cost"] == pytest.approx(direct.cost, rel=1e-12)
    assert obj["eta_s"] == pytest.approx(direct.eta_s, rel=1e-12)
    flags = run_json(capsys, "plan", "--site", str(steep), *ROUTE, "--algorithm", "improved",
                     "--grade-limit", "12", "--profile", "empty")
    assert flags["algorithm"] == "improved"  # a flag beats the site
    assert flags["profile"]["grade_limit"] == 0.12
    assert flags["profile"]["payload_kg"] == 100_000.0  # the rest is still the site's truck
    assert flags["profile"]["name"] == "empty" and flags["profile"]["loaded"] is False


def test_the_shipped_demo_site_file_plans_as_the_builtin_demo(
        capsys: pytest.CaptureFixture[str]) -> None:
    by_file = run_json(capsys, "plan", "--site", str(DEMO_SITE_FILE), *ROUTE)
    by_name = run_json(capsys, "plan", "--site", "demo", *ROUTE)
    assert by_file["terrain_version"] == by_name["terrain_version"]
    assert by_file["cells"] == by_name["cells"]
    assert by_file["cost"] == pytest.approx(by_name["cost"], rel=1e-12)
    rc, out, err = run(capsys, "plan", "--site", str(DEMO_SITE_FILE), *ROUTE)
    assert rc == 0, err
    assert out.startswith("shovel-1 -> crusher on demo")


def test_matrix_on_a_site_file_uses_its_truck_and_stays_exact(
        capsys: pytest.CaptureFixture[str], steep: Path, tmp_path: Path) -> None:
    site = load_site(steep)
    obj = run_json(capsys, "matrix", "--site", str(steep), "--locations", "crusher,shovel-1")
    assert obj["algorithm"] == "exact" and obj["optimal"] is True
    assert obj["profile"]["grade_limit"] == 0.10
    direct = plan(site.terrain, "crusher", "shovel-1", site.profiles["loaded"],
                  PlanOptions(algorithm="exact"))
    assert obj["eta_s"][0][1] == pytest.approx(direct.eta_s, rel=1e-12)
    improved = tmp_path / "improved.toml"
    improved.write_text(steep.read_text().replace('"exact"', '"improved"'))
    assert run_json(capsys, "matrix", "--site", str(improved),
                    "--locations", "crusher,park")["algorithm"] == "exact"


# -- grades are per cent on the command line -------------------------------------------------

@pytest.mark.parametrize("value", ["0.15", "0.5", "0.99"])
def test_a_grade_limit_below_1_is_refused_as_a_fraction_given_for_per_cent(
        capsys: pytest.CaptureFixture[str], value: str) -> None:
    rc, out, err = run(capsys, "plan", "--grade-limit", value, *ROUTE)
    assert_error(rc, out, err, "bad_request")
    assert "per cent" in err and f"did you mean {float(value) * 100:g}?" in err


def test_grade_limit_help_says_per_cent_and_that_site_files_use_fractions(
        capsys: pytest.CaptureFixture[str]) -> None:
    text = help_of("plan")["grade_limit"]
    assert "PER CENT" in text and "12 = 12 %" in text
    assert "site file" in text and "fraction" in text
    assert "default" in text and "15" in text


# -- matrix ---------------------------------------------------------------------------

def test_matrix_table(capsys: pytest.CaptureFixture[str], demo: Terrain) -> None:
    rc, out, err = run(capsys, "matrix", "--site", "demo")
    assert rc == 0, err
    assert "travel time (min:s)" in out and "distance (km)" in out
    names = sorted(demo.locations)
    table = out.splitlines()
    for name in names:
        rows = [line for line in table if line.startswith(name + " ")]
        assert len(rows) == 2, name  # one row in each table
    header = next(line for line in table if line.startswith("from \\ to"))
    assert header.split()[3:] == names
    assert "0:00" in out and "0.00" in out


def test_matrix_json_is_square_and_symmetric(capsys: pytest.CaptureFixture[str],
                                             demo: Terrain) -> None:
    obj = run_json(capsys, "matrix", "--profile", "empty")
    names = obj["names"]
    assert names == sorted(demo.locations)
    n = len(names)
    assert obj["algorithm"] == "exact" and obj["optimal"] is True
    assert obj["profile"]["name"] == "empty"
    for key in ("eta_s", "length_m", "cost"):
        m = obj[key]
        assert len(m) == n and all(len(row) == n for row in m)
        for i in range(n):
            assert m[i][i] == 0
            for j in range(n):
                if i != j:
                    assert m[i][j] > 0
                    assert m[i][j] == pytest.approx(m[j][i], rel=1e-9)
    direct = plan(demo, names[0], names[1], VehicleProfile().empty(),
                  PlanOptions(algorithm="exact"))
    assert obj["eta_s"][0][1] == pytest.approx(direct.eta_s, rel=1e-12)


def test_matrix_marks_pairs_without_a_route(capsys: pytest.CaptureFixture[str],
                                            walled: Path) -> None:
    obj = run_json(capsys, "matrix", "--terrain", str(walled))
    assert obj["names"] == ["a", "b", "blk", "c"]
    eta = obj["eta_s"]
    assert eta[0][1] is None and eta[1][0] is None  # across the wall
    assert eta[0][3] > 0 and eta[3][0] > 0
    assert all(eta[2][j] is None for j in (0, 1, 3))  # a blocked location
    assert eta[2][2] == 0
    rc, out, err = run(capsys, "matrix", "--terrain", str(walled), "--locations", "a,b")
    assert rc == 0, err
    assert " - " in out or out.rstrip().endswith("-")


def test_travel_matrix_refuses_unknown_or_no_names(demo: Terrain) -> None:
    with pytest.raises(UnknownLocation):
        travel_matrix(demo, names=["crusher", "nowhere"])
    with pytest.raises(InvalidOptions):
        travel_matrix(demo, names=[])
    m = travel_matrix(demo, names=["crusher", "crusher"])
    assert m.eta_s == ((0.0, 0.0), (0.0, 0.0))


# -- errors ---------------------------------------------------------------------------

@pytest.mark.parametrize(("argv", "code"), [
    (["plan", "--from", "nowhere", "--to", "crusher"], "unknown_location"),
    (["plan", "--from", "shovel-1", "--to", "nowhere"], "unknown_location"),
    (["plan", "--cells", "--from", "500,0", "--to", "1,1"], "out_of_bounds"),
    (["plan", "--from", "99999,0", "--to", "crusher"], "out_of_bounds"),
    (["plan", "--from=-5000,-5000", "--to", "crusher"], "out_of_bounds"),
    (["plan", *ROUTE, "--max-expansions", "1"], "timeout"),  # planner: budget_exceeded
    (["plan", *ROUTE, "--alpha", "2"], "bad_request"),
    (["plan", *ROUTE, "--alpha", "lots"], "bad_request"),
    (["plan", *ROUTE, "--algorithm", "exact", "--alpha", "0.5"], "bad_request"),
    (["plan", *ROUTE, "--grade-limit", "150"], "bad_request"),
    (["plan", *ROUTE, "--efficiency", "0"], "bad_request"),
    (["plan", "--from", "1,2,3", "--to", "crusher"], "bad_request"),
    (["plan", "--cells", "--from", "1.5,2", "--to", "crusher"], "bad_request"),
    (["plan", "--from", "13", "--to", "crusher"], "bad_request"),  # half a point, not a name
    (["plan", "--grade-limit", "0.15", *ROUTE], "bad_request"),
    (["plan", "--site", "/nonexistent/pit.toml", *ROUTE], "bad_request"),
    (["matrix", "--site", "/nonexistent/pit.toml"], "bad_request"),
    (["plan", "--site", "nowhere", *ROUTE], "bad_request"),
    (["plan", "--terrain", "/nonexistent/pit.npz", "--from", "a", "--to", "b"], "bad_request"),
    (["matrix", "--terrain", "/nonexistent/pit.npz"], "bad_request"),  # planner: bad_terrain
    (["matrix", "--locations", "crusher,nowhere"], "unknown_location"),
])
def test_errors_print_one_line_and_exit_1(capsys: pytest.CaptureFixture[str], argv: list[str],
                                          code: str) -> None:
    assert_error(*run(capsys, *argv), code)


@pytest.mark.parametrize(("start", "goal", "code"), [
    ("blk", "a", "start_blocked"),
    ("a", "blk", "goal_blocked"),
    ("a", "b", "unreachable"),
])
def test_errors_on_a_terrain_file(capsys: pytest.CaptureFixture[str], walled: Path, start: str,
                                  goal: str, code: str) -> None:
    assert_error(*run(capsys, "plan", "--terrain", str(walled), "--from", start, "--to", goal),
                 code)


def test_npy_without_cell_size_is_a_bad_request_naming_the_file(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "flat.npy"
    np.save(path, np.zeros((4, 4)))
    rc, out, err = run(capsys, "plan", "--terrain", str(path), "--cells", "--from", "0,0",
                       "--to", "3,3")
    assert_error(rc, out, err, "bad_request")  # the planner's bad_terrain, on the wire's codes
    assert str(path) in err and "--cell-size" in err


@pytest.mark.parametrize("argv", [
    ["plan", "--site", "demo", "--terrain", "x.npz", *ROUTE],
    ["plan", "--from", "shovel-1"],
    ["plan", "--pairs", "p.csv", *ROUTE],
    ["plan", "--cell-size", "4", *ROUTE],
    ["plan", *ROUTE, "--algorithm", "dijkstra"],
    ["plan", *ROUTE, "--max-expansions", "many"],
    ["nosuchcommand"],
    [],
])
def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "usage:" in capsys.readouterr().err


def test_unknown_exceptions_propagate(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> PlanResult:
        raise RuntimeError("a bug")

    monkeypatch.setattr(dispatcher.cli.plan, "answer", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["plan", *ROUTE])


# -- --help shows every default ---------------------------------------------------------

COMMANDS = ("plan", "matrix", "serve", "sim", "dashboard", "demo")
NO_DEFAULT = {"start", "goal", "pairs"}  # what to plan: there is nothing to default to


def subparser(command: str) -> argparse.ArgumentParser:
    action = next(a for a in build_parser()._actions
                  if isinstance(a, argparse._SubParsersAction))
    return action.choices[command]


def help_of(command: str) -> dict[str, str]:
    """``dest -> help text`` as ``--help`` prints it (whitespace folded)."""
    p = subparser(command)
    formatter = p._get_formatter()
    return {a.dest: " ".join(formatter._expand_help(a).split()) for a in p._actions
            if a.option_strings and a.help}


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_the_default_of_every_option_that_takes_a_value(command: str) -> None:
    texts = help_of(command)
    for action in subparser(command)._actions:
        if action.nargs == 0 or not action.option_strings or action.dest in NO_DEFAULT:
            continue  # flags (store_true, count, help) and the route itself
        text = texts[action.dest]
        assert "default" in text, (command, action.option_strings, text)
        if action.default is not None:
            shown = f"{action.default:g}" if isinstance(action.default, float) else \
                str(action.default)
            assert shown in text, (command, action.option_strings, text)


def test_serve_flags_default_to_none_and_help_reads_service_settings() -> None:
    def default(name: str) -> Any:
        return ServiceSettings.model_fields[name].get_default(call_default_factory=True)

    for action in subparser("serve")._actions:
        if action.dest not in ("help", "verbose"):
            assert action.default is None, action.dest  # flags > environment > file
    texts = help_of("serve")
    assert f"default {default('site')}" in texts["site"]
    assert f"default {default('prefix')}" in texts["prefix"]
    assert f"default {default('dispatcher_id')}" in texts["dispatcher_id"]
    assert f"default {default('zenoh_mode')}" in texts["mode"]
    assert f"default {default('queue_bound')}" in texts["queue_bound"]
    assert f"default {default('plan_timeout_s'):g}" in texts["plan_timeout"]
    assert ", ".join(default("listen")) in texts["listen"]
    workers = texts["workers"]
    assert "0 = threads in this process" in workers and "crash isolation" in workers
    if default("workers") == 0:
        assert "0 = threads in this process (default)" in workers
    else:
        assert f"(default {default('workers')})" in workers


# -- sim: checked before a shift starts; one code per failure ----------------------------------

def refuse_to_start(*args: object, **kwargs: object) -> dict:
    raise AssertionError("the shift must not start")


@pytest.mark.parametrize(("flags", "says"), [
    (["--hours", "0"], "--hours"),
    (["--hours", "-2"], "--hours"),
    (["--hours", "nan"], "--hours"),
    (["--trucks", "99"], "the site has 12 trucks"),
    (["--trucks", "0"], "--trucks"),
    (["--speedup", "0"], "--speedup"),
])
def test_sim_refuses_flags_no_shift_can_use_before_starting_anything(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, flags: list[str],
        says: str) -> None:
    monkeypatch.setattr(fleet_sim.run, "run_shift", refuse_to_start)
    rc, out, err = run(capsys, "sim", "--site", "demo", "--embedded", "--no-progress", *flags)
    assert_error(rc, out, err, "bad_request")  # was: error [timeout]
    assert says in err


class NoBus:
    """Stands in for the Zenoh client session: the shift is replaced too."""

    def __enter__(self) -> NoBus:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


@pytest.mark.parametrize(("exc", "code"), [
    (ValueError("[shift]: unknown key 'x'"), "bad_request"),
    (TimeoutError("no dispatcher alive within 10 s"), "timeout"),
    (DispatcherTimeout("the dispatcher stopped answering"), "timeout"),
])
def test_sim_failures_during_the_shift_map_to_one_code_each(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        exc: Exception, code: str) -> None:
    def shift(*args: object, **kwargs: object) -> dict:
        raise exc

    monkeypatch.setattr(dispatcher.cli.sim, "client_bus", lambda args: NoBus())
    monkeypatch.setattr(fleet_sim.run, "run_shift", shift)
    rc, out, err = run(capsys, "sim", "--connect", "tcp/127.0.0.1:1", "--no-progress")
    assert_error(rc, out, err, code)
    assert str(exc) in err


# -- hillshade (drawn under every plot) -----------------------------------------------

def test_hillshade_flat_and_facing_the_light() -> None:
    flat = hillshade(np.full((4, 5), 7.0), 2.0, 3.0, altitude_deg=30)
    assert flat.shape == (4, 5)
    assert np.allclose(flat, 0.5)
    rises_north = np.mgrid[0:20, 0:20][0] * 1.0  # z grows with the row: faces south
    south_lit = hillshade(rises_north, 1.0, 1.0, azimuth_deg=180)
    north_lit = hillshade(rises_north, 1.0, 1.0, azimuth_deg=0)
    assert (south_lit[1:-1, 1:-1] > north_lit[1:-1, 1:-1]).all()
    rough = hillshade(np.random.default_rng(0).normal(0, 5, (30, 30)), 1.0, 1.0)
    assert rough.min() >= 0.0 and rough.max() <= 1.0
    with pytest.raises(InvalidOptions):
        hillshade(np.zeros(5), 1.0, 1.0)


# -- the installed entry point --------------------------------------------------------

def test_console_script_runs_without_importing_zenoh() -> None:
    exe = shutil.which("pitdispatch", path=str(Path(sys.executable).parent))
    assert exe is not None, "the pitdispatch console script is not installed in this venv"
    env = {**os.environ, "PYTHONPROFILEIMPORTTIME": "1"}
    proc = subprocess.run([exe, "plan", *ROUTE, "--json"], capture_output=True, text=True,
                          env=env, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    obj = json.loads(proc.stdout)
    assert obj["cells"] and obj["profile"]["name"] == "loaded"
    imported = [line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines()
                if line.startswith("import time:")]
    assert "planner.search" in imported, "import profiling did not run"
    assert not [m for m in imported if m.split(".")[0] == "zenoh"]
    assert not [m for m in imported if m.startswith(("dispatcher.server", "dispatcher.service"))]
    bad = subprocess.run([exe, "plan", "--from", "nowhere", "--to", "crusher"],
                         capture_output=True, text=True, timeout=120, check=False)
    assert bad.returncode == 1
    assert bad.stderr.startswith("pitdispatch: error [unknown_location]: ")



def test_python_m_dispatcher_cli_is_the_console_script() -> None:
    bad = subprocess.run([sys.executable, "-m", "dispatcher.cli", "plan", "--from", "nowhere",
                          "--to", "crusher"], capture_output=True, text=True, timeout=120,
                         check=False)
    assert bad.returncode == 1, bad.stderr
    assert bad.stderr.startswith("pitdispatch: error [unknown_location]: ")


# -- --connect-timeout ---------------------------------------------------------------------

def test_connect_timeout_configures_a_zenoh_session_so_embedded_refuses_it(
        capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fleet_sim.run, "run_shift", refuse_to_start)
    rc, out, err = run(capsys, "sim", "--embedded", "--connect-timeout", "5", "--no-progress")
    assert_error(rc, out, err, "bad_request")
    assert "--connect-timeout" in err and "--embedded" in err


@pytest.mark.parametrize("command", ["serve", "sim", "dashboard"])
@pytest.mark.parametrize("value", ["-1", "nan", "inf", "soon"])
def test_connect_timeout_is_a_number_of_seconds_at_least_0(
        capsys: pytest.CaptureFixture[str], command: str, value: str) -> None:
    with pytest.raises(SystemExit) as e:
        main([command, "--connect-timeout", value])
    assert e.value.code == 2
    assert "a number of seconds >= 0" in capsys.readouterr().err


def test_client_bus_waits_the_given_timeout_or_the_settings_default(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import dispatcher.transport.zenoh_bus as zenoh_bus
    from dispatcher.cli.args import client_bus

    opened: list[dict[str, Any]] = []
    monkeypatch.setattr(zenoh_bus, "ZenohBus", lambda cfg, base_file: opened.append(cfg))
    for flag, want_ms in ((None, ServiceSettings().connect_timeout_s * 1000), (0.0, 0),
                          (2.5, 2500)):
        client_bus(argparse.Namespace(connect=["tcp/127.0.0.1:7447"], zenoh_config=None,
                                      connect_timeout=flag))
        assert opened[-1]["connect"]["timeout_ms"] == want_ms
