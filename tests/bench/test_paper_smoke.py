"""``python -m bench.paper --quick`` runs end to end and its outputs hang together.

A subprocess from the repository root, as ``make paper`` runs it, on the reduced
setting (the 50 x 50 paper map only, 5 random pairs, 1 repetition), writing into
``tmp_path``. The checks are relations (exact's gap is 0, no search beats the
optimum, a 4-move route never beats the 8-move optimum), not golden numbers.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PAPER_ENDPOINTS = [(1, 1, 0.0), (48, 48, 0.0), (31, 1, 15.0), (6, 26, 17.0), (45, 16, 12.0),
                   (7, 14, 26.0), (11, 26, 15.0), (44, 48, 20.0)]
ALGS = ("astar", "bidirectional", "improved", "exact")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("paper")
    img = out / "img"
    proc = subprocess.run(
        [sys.executable, "-m", "bench.paper", "--quick", "--out", str(out), "--img", str(img)],
        cwd=REPO, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, img, json.loads((out / "paper.json").read_text())


def _all_runs(m: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    runs: list[tuple[str, str, dict[str, Any]]] = []
    for part in ("fixed", "random"):
        for table, rows in m[part].items():
            for row in rows:
                runs.extend((table, lab, r) for lab, r in row.items())
    return runs


def test_outputs_exist(quick_run: tuple[Path, Path, dict[str, Any]]) -> None:
    out, img, res = quick_run
    report = (out / "paper.md").read_text()
    for heading in ("## Headline claims", "### Table I", "### Table II", "random pairs",
                    "### 4 moves instead of 8", "### The elevation-aware heuristic",
                    "### Variants: balance, heuristic and alpha"):
        assert heading in report
    for name in ("paper_map.png", "paper_bars.png", "paper_pairs.png"):
        data = (img / name).read_bytes()
        assert data.startswith(PNG_SIGNATURE) and len(data) > 10_000, name
    assert [m["map"] for m in res["maps"]] == ["paper50"]
    assert res["claims"], "no claims evaluated"


def test_map_matches_the_paper(quick_run: tuple[Path, Path, dict[str, Any]]) -> None:
    _, _, res = quick_run
    m = res["maps"][0]
    d = m["describe"]
    assert (m["rows"], m["cols"]) == (50, 50)
    assert d["endpoint_z_m"] == pytest.approx([z for _, _, z in PAPER_ENDPOINTS], abs=1e-9)
    assert d["z_min_m"] >= 0.0
    assert 25.0 <= d["z_max_m"] <= 40.0
    assert d["blocked_cells"] > 0
    ends = [tuple(r["start"]) for r in m["routes"]] + [tuple(r["goal"]) for r in m["routes"]]
    assert sorted(ends) == sorted((x, y) for x, y, _ in PAPER_ENDPOINTS)
    assert len(m["random_pairs"]) == m["random_stats"]["accepted"] == 5


def test_tables_are_consistent(quick_run: tuple[Path, Path, dict[str, Any]]) -> None:
    _, _, res = quick_run
    m = res["maps"][0]
    assert len(m["table1"]) == 9
    assert [str(r["alpha"]) for r in m["table1"]][-1] == "dynamic"
    base = m["fixed"]["base"]
    assert len(base) == 4 and all(set(ALGS) <= set(row) for row in base)
    for row in base:  # Table II rows carry their routes, for the figures
        assert all(len(row[a]["cells"]) == row[a]["steps"] + 1 for a in ALGS)
    for table, lab, r in _all_runs(m):
        assert r["nodes"] > 0, (table, lab)
        assert r["gap_pct"] >= 0.0, (table, lab, r["gap_pct"])
        if lab == "exact" or (lab == "astar" and table in ("base", "conn4", "variants")):
            assert r["gap_pct"] == 0.0, (table, lab, r["gap_pct"])
        if table == "conn4":  # 4 moves are a subset of 8: never cheaper than the 8-move optimum
            assert r["vs_opt8_pct"] >= 0.0, (lab, r["vs_opt8_pct"])
            if lab.startswith("astar"):  # with 4 moves eq. 7's Manhattan term is admissible
                assert r["gap_pct"] == 0.0, (lab, r["gap_pct"])
        assert r["length_cells"] >= r["steps"] - 1e-9  # every move is at least one cell
        assert r["ms"] is not None and r["ms"] > 0
    for row in m["table1"]:
        assert row["gap_pct"] >= 0.0
    summary = m["random_summary"]["base"]
    assert summary["exact"]["gap_max_pct"] == 0.0
    assert summary["exact"]["optimal_share"] == 1.0
