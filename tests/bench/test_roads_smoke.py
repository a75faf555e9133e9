"""``python -m bench.roads`` runs end to end on a small pit and its outputs hang together.

A subprocess from the repository root, as ``make bench`` runs the section, on the demo site
and a 300 x 300 pit with roads, 1 repetition, writing into ``tmp_path`` (about 10 s). The
checks are relations (every pair and profile measured, failures counted and never dropped,
the percentages are what the lengths, ETAs and costs say, no grid route beats the exact
optimum, the bench's own assertions on the drivable routes ran), not timings; and
``bench.planner`` knows the section's options.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
PAIRS = 30  # ordered pairs of the six named places


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("roads")
    proc = subprocess.run(
        [sys.executable, "-m", "bench.roads", "--quick", "--roads-pit", "300", "--reps", "1",
         "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, json.loads((out / "roads.json").read_text())["roads"]


def test_report_is_written(run: tuple[Path, dict[str, Any]]) -> None:
    out, res = run
    text = (out / "roads.md").read_text()
    assert "## Roads and drivable routes (bench/roads.py)" in text
    for heading in ("### Set-up", "### Drivable against grid", "### Roads mode against",
                    "### Checks"):
        assert heading in text
    assert set(res["maps"]) == {"demo", "pit300"}


def test_every_pair_profile_and_algorithm_is_measured_or_counted_as_failed(
        run: tuple[Path, dict[str, Any]]) -> None:
    _, res = run
    for m in res["maps"].values():
        drv, roads = m["drivable"], m["roads"]
        assert len(drv) == PAIRS * 2 * 2 and len(roads) == PAIRS * 2
        for key, s in m["summary"]["drivable"].items():
            alg, prof = key.split("/")
            sel = [r for r in drv if r["algorithm"] == alg
                   and (r["natural"] if prof == "natural" else r["profile"] == prof)]
            assert s["routes"] == len(sel) == PAIRS
            assert s["failures"] == sum("error" in r for r in sel)
        for prof in ("loaded", "empty"):
            s = m["summary"]["roads"][prof]
            sel = [r for r in roads if r["profile"] == prof]
            assert s["failures"] == sum("error" in r for r in sel)
        assert m["checks"]["routes"] == sum("checks" in r for r in drv)


def test_percentages_follow_from_the_routes(run: tuple[Path, dict[str, Any]]) -> None:
    _, res = run
    for m in res["maps"].values():
        exact = {(r["from"], r["to"], r["profile"]): r for r in m["drivable"]
                 if r["algorithm"] == "exact"}
        for r in m["drivable"]:
            opt = exact[(r["from"], r["to"], r["profile"])]["grid_cost"]
            assert r["grid_cost"] >= opt * (1 - 1e-9), r  # exact is the grid optimum
            if "error" in r:
                continue
            assert r["length_m"] == pytest.approx(
                r["grid_length_m"] * (1 - r["shorter_pct"] / 100), rel=1e-9)
            assert r["eta_s"] == pytest.approx(r["grid_eta_s"] * (1 - r["faster_pct"] / 100),
                                               rel=1e-9)
            assert r["cost"] == pytest.approx(opt * (1 + r["gap_pct"] / 100), rel=1e-9)
            c = r["checks"]
            assert c["segments"] == c["points"] - 1 >= 0
            assert c["max_grade_pct"] <= 15.0 + 0.5 + 1e-9
            if c["min_radius_checked_m"] is not None:
                assert c["min_radius_checked_m"] >= 15.0 - 1e-6
            assert (r["min_turn_radius_m"] is None or r["min_turn_radius_m"] >= 15.0 - 1e-6
                    or r["tight_turns"]), r
        for r in m["roads"]:
            if "error" in r:
                continue
            assert r["eta_s"] > 0 and r["length_m"] > 0
            assert r["slower_pct"] == pytest.approx((r["eta_s"] / r["grid_eta_s"] - 1) * 100,
                                                    rel=1e-9, abs=1e-9)
            assert math.isfinite(r["matrix_eta_s"])  # a route was found: the table has one


def test_bench_planner_takes_the_section_options() -> None:
    code = ("from bench.planner import parse_args; a = parse_args(['--quick']); "
            "b = parse_args(['--no-roads', '--roads-pit', '64']); "
            "print(a.roads, a.roads_pit, b.roads, b.roads_pit)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == ["True", "500", "False", "64"]
