"""The MovingAI grid benchmarks as an oracle: published octile optimal lengths.

On a flat map (z = 0, unit cells) every slope factor is 1, so the planner's
cost and 3-D length both equal the octile length (straight 1, diagonal sqrt 2,
no corner cutting), which the ``.scen`` files list rounded to a few decimals.
The files are copied from ``../shared/benchmarks/movingai`` into ``tests/data``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from planner import PlanOptions, Terrain, plan
from planner.loaders import Scenario, load_terrain, read_scenarios

DATA = Path(__file__).resolve().parent.parent / "data" / "movingai"
REL = 1e-4
MAZE_SAMPLE = 300
MAZE_SEED = 20240611

ARENA = read_scenarios(DATA / "arena.map.scen")
_MAZE_ALL = read_scenarios(DATA / "maze512-32-9.map.scen")
MAZE_IDX = sorted(np.random.default_rng(MAZE_SEED).choice(
    len(_MAZE_ALL), size=MAZE_SAMPLE, replace=False).tolist())
MAZE = {i: _MAZE_ALL[i] for i in MAZE_IDX}


@pytest.fixture(scope="module")
def arena() -> Terrain:
    return load_terrain(DATA / "arena.map")


@pytest.fixture(scope="module")
def maze() -> Terrain:
    return load_terrain(DATA / "maze512-32-9.map")


def close(value: float, expected: float) -> bool:
    return math.isclose(value, expected, rel_tol=REL, abs_tol=REL)


def check_scenario(terrain: Terrain, sc: Scenario, algorithm: str) -> None:
    assert (terrain.cols, terrain.rows) == (sc.width, sc.height)
    r = plan(terrain, sc.start, sc.goal, options=PlanOptions(algorithm=algorithm))  # type: ignore[arg-type]
    assert r.cells[0] == sc.start and r.cells[-1] == sc.goal
    assert close(r.length_m, sc.optimal_length), (sc, r.length_m)
    assert r.cost == pytest.approx(r.length_m, rel=1e-12, abs=1e-12)
    assert r.max_grade_pct == 0.0
    assert r.optimal


def test_data_files_are_complete() -> None:
    assert len(ARENA) == 160
    assert len(_MAZE_ALL) == 8010
    assert len(set(MAZE_IDX)) == MAZE_SAMPLE
    # the sample spans the difficulty buckets, not just the short ones
    assert max(MAZE[i].optimal_length for i in MAZE_IDX) > 500


@pytest.mark.parametrize("algorithm", ["exact", "astar"])
@pytest.mark.parametrize("index", range(len(ARENA)), ids=lambda i: f"arena{i}")
def test_arena_optimal(arena: Terrain, index: int, algorithm: str) -> None:
    check_scenario(arena, ARENA[index], algorithm)


@pytest.mark.parametrize("index", MAZE_IDX, ids=lambda i: f"maze{i}")
def test_maze_optimal(maze: Terrain, index: int) -> None:
    check_scenario(maze, MAZE[index], "exact")


@pytest.mark.parametrize("algorithm", ["bidirectional", "improved"])
def test_arena_inexact_never_beat_optimum(arena: Terrain, algorithm: str) -> None:
    for sc in ARENA:
        r = plan(arena, sc.start, sc.goal, options=PlanOptions(algorithm=algorithm))  # type: ignore[arg-type]
        assert r.cells[0] == sc.start and r.cells[-1] == sc.goal
        assert r.length_m >= sc.optimal_length * (1 - REL) - REL, (sc, r.length_m)
        assert not r.optimal
