"""``python -m bench.fields`` runs end to end on a small pit and its outputs hang together.

A subprocess from the repository root, as ``make bench`` runs the section, on a 300 x 300
pit with 4 landmark pairs and 1 repetition, writing into ``tmp_path``. The checks are
relations (read-out and landmark costs equal `exact`'s and the C reference's, landmark A*
never expands more than `exact`, the fields counted as built), not timings.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
REL_TOL = 1e-9


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("fields")
    proc = subprocess.run(
        [sys.executable, "-m", "bench.fields", "--quick", "--fields-pit", "300",
         "--landmark-pairs", "4", "--reps", "1", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, json.loads((out / "fields.json").read_text())["fields"]


def test_report_and_targets_are_written(run: tuple[Path, dict[str, Any]]) -> None:
    out, res = run
    text = (out / "fields.md").read_text()
    assert "### Targets (issue 12)" in text and "### Landmark A*" in text
    assert len(res["targets"]) == 6
    assert all(isinstance(t["holds"], bool) for t in res["targets"])


def test_every_read_out_costs_what_exact_and_the_c_reference_find(
        run: tuple[Path, dict[str, Any]]) -> None:
    _, res = run
    rows = res["readout"]["rows"]
    assert len(rows) == 30  # every ordered pair of the pit's six places
    for r in rows:
        assert abs(r["cost"] - r["exact_cost"]) <= REL_TOL * r["exact_cost"], r
        assert r["cells"] >= 2
    for r in res["cref"]:
        assert "error" not in r, r
        assert abs(r["cost"] - r["cref_cost"]) <= REL_TOL * r["cref_cost"], r


def test_landmark_searches_are_exact_and_expand_no_more_than_exact(
        run: tuple[Path, dict[str, Any]]) -> None:
    _, res = run
    lm = res["landmarks"]
    assert set(lm["sets"]) == {"places", f"places + {len(lm['picked'])} picked"}
    assert len(lm["picked"]) == 4
    for s in lm["sets"].values():
        assert len(s["rows"]) == 4
        for r in s["rows"]:
            assert r["rel_diff"] <= REL_TOL, r
            assert r["landmark_nodes"] <= r["exact_nodes"], r


def test_builds_count_their_fields(run: tuple[Path, dict[str, Any]]) -> None:
    _, res = run
    b = res["builds"]
    assert b["demo"]["fields"] == 6
    assert b["pit_one_profile"]["fields"] == 6
    assert b["pit_two_profiles"]["fields"] == 12
    assert b["pit_two_profiles"]["mb"] == pytest.approx(2 * b["pit_one_profile"]["mb"])
