"""Tests of the synthetic open-pit generator, against an independent reachability oracle."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from planner import PlanOptions, Unreachable, plan
from planner.errors import TerrainError
from planner.synthetic import (
    SITES,
    ZONE_FACE,
    ZONE_RAMP,
    OpenPit,
    build_open_pit,
    builtin_pit,
    builtin_terrain,
)
from planner.terrain import Terrain

LIMIT = 0.15
NAMES = ("shovel-1", "shovel-2", "shovel-3", "crusher", "dump-1", "park")
# the four "forward" neighbour offsets (drow, dcol); the graph is undirected
OFFSETS = ((0, 1), (1, 0), (1, 1), (1, -1))


# -- the oracle: legal moves as a sparse graph, written independently of the generator ---


def _slices(shape: tuple[int, int], dr: int, dc: int) -> tuple[tuple[slice, slice],
                                                               tuple[slice, slice]]:
    """Source and destination windows of all moves by ``(dr, dc)`` with ``dr >= 0``."""
    rows, cols = shape
    src = (slice(0, rows - dr), slice(max(0, -dc), cols - max(0, dc)))
    dst = (slice(dr, rows), slice(max(0, dc), cols - max(0, -dc)))
    return src, dst


Window = tuple[slice, slice]


def legal_moves(z: NDArray[np.float64], blocked: NDArray[np.bool_], cell_x: float,
                cell_y: float, limit: float = LIMIT
                ) -> Iterator[tuple[tuple[int, int], Window, Window, NDArray[np.float64],
                                    NDArray[np.bool_]]]:
    """For each forward offset: ``(offset, src, dst, grade, legal)``.

    ``src``/``dst`` are the windows of the move's two ends, ``grade`` is
    ``|dz| / L`` per move and ``legal`` says whether a truck may make it.
    """
    for dr, dc in OFFSETS:
        a, b = _slices(z.shape, dr, dc)
        length = math.hypot(dr * cell_y, dc * cell_x)
        grade = np.abs(z[b] - z[a]) / length
        legal = ~blocked[a] & ~blocked[b] & (grade <= limit)
        if dr and dc:  # no corner cutting: both orthogonal cells passed beside are free
            legal &= ~blocked[b[0], a[1]] & ~blocked[a[0], b[1]]
        yield (dr, dc), a, b, grade, legal


def components(z: NDArray[np.float64], blocked: NDArray[np.bool_], cell_x: float,
               cell_y: float, limit: float = LIMIT) -> NDArray[np.int32]:
    """Connected-component label of every cell under the move rules."""
    rows, cols = z.shape
    idx = np.arange(rows * cols).reshape(rows, cols)
    src, dst = [], []
    for _, a, b, _, legal in legal_moves(z, blocked, cell_x, cell_y, limit):
        src.append(idx[a][legal])
        dst.append(idx[b][legal])
    i, j = np.concatenate(src), np.concatenate(dst)
    graph = coo_matrix((np.ones(i.size, dtype=np.int8), (i, j)), shape=(rows * cols,) * 2)
    _, labels = connected_components(graph.tocsr(), directed=False)
    return labels.reshape(rows, cols)


def label_of(labels: NDArray[np.int32], t: Terrain, name: str) -> int:
    c, r = t.locations[name]
    return int(labels[r, c])


# -- fixtures -------------------------------------------------------------------------------

CASES = {
    "50x50@5m": (50, 5.0),
    "120x80@3m": ((120, 80), 3.0),
    "200x200@4m": (200, 4.0),
    "500x500@2m": (500, 2.0),
    "300x300@1m": (300, 1.0),  # fine enough for faces at their angle, not single jumps
}


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def pit(request: pytest.FixtureRequest) -> OpenPit:
    size, cell = CASES[request.param]
    return build_open_pit(size, cell, seed=3)


@pytest.fixture(scope="module")
def labelled(pit: OpenPit) -> NDArray[np.int32]:
    t = pit.terrain
    return components(t.z, t.blocked, t.cell_x, t.cell_y)


# -- determinism ----------------------------------------------------------------------------


def test_same_seed_same_version_and_different_seed_different_version() -> None:
    a = build_open_pit(80, 4.0, seed=11).terrain
    b = build_open_pit(80, 4.0, seed=11).terrain
    c = build_open_pit(80, 4.0, seed=12).terrain
    assert a is not b
    assert a.version == b.version
    assert np.array_equal(a.z, b.z) and np.array_equal(a.blocked, b.blocked)
    assert dict(a.locations) == dict(b.locations)
    assert c.version != a.version


def test_a_generator_can_be_injected() -> None:
    a = build_open_pit(60, 4.0, seed=np.random.default_rng(5)).terrain
    b = build_open_pit(60, 4.0, seed=np.random.default_rng(5)).terrain
    assert a.version == b.version


# -- shape, locations, reachability ---------------------------------------------------------


def test_shape_and_cell_size(pit: OpenPit) -> None:
    t = pit.terrain
    assert t.cell_x == t.cell_y
    assert t.z.dtype == np.float64 and np.isfinite(t.z).all()
    assert pit.ramp.shape == t.shape and pit.zone.shape == t.shape
    assert not pit.ramp.flags.writeable and not pit.zone.flags.writeable
    assert pit.rim_z > pit.floor_z
    assert pit.bench_levels[0] == pit.floor_z and pit.bench_levels[-1] == pit.rim_z
    assert np.all(np.diff(pit.bench_levels) > 0)


def test_named_locations_exist_unblocked_and_mutually_reachable(
        pit: OpenPit, labelled: NDArray[np.int32]) -> None:
    t = pit.terrain
    assert set(NAMES) <= set(t.locations)
    assert len({t.locations[n] for n in NAMES}) == len(NAMES)
    for n in NAMES:
        c, r = t.locations[n]
        assert not t.blocked[r, c], n
        assert not pit.ramp[r, c], n
    assert len({label_of(labelled, t, n) for n in NAMES}) == 1


def test_location_levels(pit: OpenPit) -> None:
    t = pit.terrain

    def z(name: str) -> float:
        c, r = t.locations[name]
        return float(t.z[r, c])

    assert z("shovel-1") == pytest.approx(pit.floor_z, abs=1e-9)
    for n in ("crusher", "dump-1", "park"):
        assert z(n) == pytest.approx(pit.rim_z, abs=4.0), n  # the rim undulates a little
    for n in ("shovel-2", "shovel-3"):
        assert pit.floor_z + 1.0 < z(n) < pit.rim_z - 1.0, n
        assert min(abs(z(n) - lv) for lv in pit.bench_levels) < 1e-9, n  # on a bench
    if pit.n_benches >= 3:
        assert z("shovel-2") != z("shovel-3")


def test_obstacles_on_floor_and_rim_only_and_not_cutting_them(
        pit: OpenPit, labelled: NDArray[np.int32]) -> None:
    t = pit.terrain
    assert t.blocked.any()
    assert not (t.blocked & pit.ramp).any()
    zones = set(np.unique(pit.zone[t.blocked]).tolist())
    assert zones <= {0, pit.n_benches}
    # every free cell reachable without the obstacles is still reachable with them
    bare = components(t.z, np.zeros_like(t.blocked), t.cell_x, t.cell_y)
    was = bare == label_of(bare, t, "shovel-1")
    now = labelled == label_of(labelled, t, "shovel-1")
    assert np.array_equal(was & ~t.blocked, now)
    # and the whole rim is one piece
    rim = (pit.zone == pit.n_benches) & ~t.blocked
    assert np.all(now[rim])


# -- slopes ---------------------------------------------------------------------------------


def test_bench_faces_are_steep(pit: OpenPit) -> None:
    """Off the ramp, crossing the mid-height of any face takes a move over the limit."""
    t, levels = pit.terrain, pit.bench_levels
    rows, cols = t.shape
    yy, xx = np.mgrid[0:rows, 0:cols]
    radius = np.hypot(xx * t.cell_x + t.origin[0] - pit.centre[0],
                      yy * t.cell_y + t.origin[1] - pit.centre[1])
    for k in range(1, len(levels)):
        mid = 0.5 * (levels[k - 1] + levels[k])
        steep = legal = 0
        where: list[NDArray[np.float64]] = []
        for (dr, dc), a, b, grade, ok in legal_moves(t.z, t.blocked, t.cell_x, t.cell_y):
            cross = ~pit.ramp[a] & ~pit.ramp[b] & ((t.z[a] < mid) != (t.z[b] < mid))
            legal += int(np.count_nonzero(cross & ok))
            if not (dr and dc):
                hit = cross & (grade > LIMIT)
                steep += int(np.count_nonzero(hit))
                where.append(radius[a][hit])
        ring = 2 * math.pi * float(np.median(np.concatenate(where))) / t.cell_x
        # the face is a ring (less where the ramp crosses it) of steep moves...
        assert steep >= 0.4 * ring, k
        # ...and a legal move across it is a rare digitisation accident, never a road
        assert legal <= 0.01 * steep, k


def test_every_move_along_the_ramp_is_within_the_limit(pit: OpenPit) -> None:
    t = pit.terrain
    worst = 0.0
    for _, a, b, grade, _ in legal_moves(t.z, t.blocked, t.cell_x, t.cell_y):
        on = pit.ramp[a] & pit.ramp[b]
        worst = max(worst, float(grade[on].max()))
    assert pit.ramp_grade < worst <= LIMIT


def test_ramp_centreline_grade_is_8_to_10_percent(pit: OpenPit) -> None:
    t = pit.terrain
    line = pit.ramp_centreline()
    cols = np.rint((line[:, 0] - t.origin[0]) / t.cell_x).astype(int)
    rows = np.rint((line[:, 1] - t.origin[1]) / t.cell_y).astype(int)
    assert pit.ramp[rows, cols].all()
    zr = t.z[rows, cols]
    assert np.all(np.abs(zr - line[:, 2]) <= 2 * pit.ramp_grade * t.cell_x)
    run = np.hypot(np.diff(line[:, 0]), np.diff(line[:, 1])).sum()
    assert run == pytest.approx(pit.ramp_length_m, rel=1e-3)
    mean = (zr[-1] - zr[0]) / run
    assert 0.08 <= mean <= 0.10
    assert zr[0] == pytest.approx(pit.floor_z, abs=1.0)
    assert zr[-1] == pytest.approx(pit.rim_z, abs=1.0)


def ramp_cross_section(pit: OpenPit) -> NDArray[np.bool_]:
    """The ramp cells half-way up, between two bench levels (a short angular sector)."""
    t, levels = pit.terrain, pit.bench_levels
    k = (len(levels) - 1) // 2
    h = levels[k + 1] - levels[k]
    return pit.ramp & (t.z >= levels[k] + 0.35 * h) & (t.z <= levels[k] + 0.65 * h)


def test_floor_reachable_from_rim_only_by_the_ramp(
        pit: OpenPit, labelled: NDArray[np.int32]) -> None:
    t = pit.terrain
    assert label_of(labelled, t, "shovel-1") == label_of(labelled, t, "crusher")
    cut = ramp_cross_section(pit)
    assert 0 < np.count_nonzero(cut) < 0.2 * np.count_nonzero(pit.ramp)
    labels = components(t.z, t.blocked | cut, t.cell_x, t.cell_y)
    assert label_of(labels, t, "shovel-1") != label_of(labels, t, "crusher")


def test_planner_routes_over_the_ramp_and_refuses_once_it_is_blocked(pit: OpenPit) -> None:
    t = pit.terrain
    route = plan(t, "shovel-1", "crusher", options=PlanOptions(algorithm="exact"))
    on_ramp = sum(bool(pit.ramp[r, c]) for c, r in route.cells)
    assert on_ramp > 0.3 * len(route.cells)
    cut = t.replace(blocked=t.blocked | ramp_cross_section(pit))
    for algorithm in ("exact", "improved"):
        with pytest.raises(Unreachable):
            plan(cut, "shovel-1", "crusher", options=PlanOptions(algorithm=algorithm))


def test_faces_are_jumps_on_coarse_grids_and_slopes_on_fine_ones() -> None:
    coarse = build_open_pit(60, 5.0, seed=1)  # a 70 deg, 10 m face is 3.6 m wide
    fine = build_open_pit(240, 1.0, seed=1)
    assert not (coarse.zone == ZONE_FACE).any()
    assert set(np.unique(coarse.terrain.z[~coarse.ramp & (coarse.zone < coarse.n_benches)])
               .tolist()) <= set(coarse.bench_levels)
    face = fine.zone == ZONE_FACE
    assert face.any()
    z = fine.terrain.z[face]
    off_level = np.min(np.abs(z[:, None] - np.array(fine.bench_levels)), axis=1)
    assert np.any(off_level > 2.0)  # cells part-way up a face


# -- property: any seed, a range of sizes and cells ---------------------------------------


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(50, 140), cols=st.integers(50, 140),
       cell=st.sampled_from([1.5, 2.0, 3.0, 4.0, 5.0]))
def test_property_locations_connected_and_ramp_gentle(seed: int, rows: int, cols: int,
                                                      cell: float) -> None:
    pit = build_open_pit((rows, cols), cell, seed=seed)
    t = pit.terrain
    assert t.shape == (rows, cols)
    labels = components(t.z, t.blocked, t.cell_x, t.cell_y)
    assert len({label_of(labels, t, n) for n in NAMES}) == 1
    for _, a, b, grade, _ in legal_moves(t.z, t.blocked, t.cell_x, t.cell_y):
        assert np.all(grade[pit.ramp[a] & pit.ramp[b]] <= LIMIT)
    assert np.count_nonzero(pit.zone == ZONE_RAMP) == np.count_nonzero(pit.ramp)
    cut = components(t.z, t.blocked | ramp_cross_section(pit), t.cell_x, t.cell_y)
    assert label_of(cut, t, "shovel-1") != label_of(cut, t, "crusher")


# -- built-in sites and errors ----------------------------------------------------------------


def test_builtin_demo_is_cached_and_named() -> None:
    assert "demo" in SITES
    t = builtin_terrain("demo")
    assert t is builtin_terrain("demo")
    assert t.name == "demo"
    assert builtin_pit("demo").terrain is t
    assert set(NAMES) <= set(t.locations)


def test_unknown_site_lists_the_known_ones() -> None:
    with pytest.raises(TerrainError, match="demo"):
        builtin_terrain("no-such-pit")


@pytest.mark.parametrize("kwargs", [
    {"size": 12, "cell_size": 5.0},
    {"size": 0},
    {"cell_size": -1.0},
    {"ramp_grade": 0.14},
    {"face_angle_deg": 5.0},
    {"ramp_width_m": 1.0},
])
def test_bad_arguments_raise_terrain_error(kwargs: dict) -> None:
    with pytest.raises(TerrainError):
        build_open_pit(**kwargs)


# -- more shovels and dumps; the built-in 2 km pit ------------------------------------------

DEMO_VERSION = "9160b3f453cfd866"
"""``builtin_terrain("demo").version`` before ``shovels``/``dumps`` existed: the defaults must
draw the same numbers in the same order. (A numpy build whose transcendental functions differ
in the last bit changes it too; see the Notes of build_open_pit.)"""
PIT_NAMES = (*(f"shovel-{i}" for i in range(1, 7)), "crusher", "dump-1", "dump-2", "park")


def zone_of(pit: OpenPit, name: str) -> int:
    c, r = pit.terrain.locations[name]
    return int(pit.zone[r, c])


def test_the_demo_terrain_is_what_it_was() -> None:
    assert builtin_terrain("demo").version == DEMO_VERSION
    assert build_open_pit(**SITES["demo"], shovels=3, dumps=1, name="demo").terrain.version \
        == DEMO_VERSION


def test_more_shovels_and_dumps_leave_the_first_six_in_place() -> None:
    base = build_open_pit(60, 5.0, seed=1)
    more = build_open_pit(60, 5.0, seed=1, shovels=8, dumps=4)  # 3 benches: shared
    extra = [*(f"shovel-{i}" for i in range(4, 9)), "dump-2", "dump-3", "dump-4"]
    assert sorted(more.terrain.locations) == sorted([*NAMES, *extra])
    assert {n: more.terrain.locations[n] for n in NAMES} == dict(base.terrain.locations)
    assert np.array_equal(more.terrain.z, base.terrain.z)
    t = more.terrain
    assert len(set(t.locations.values())) == len(t.locations)
    labels = components(t.z, t.blocked, t.cell_x, t.cell_y)  # an oracle beside _check_locations
    assert len({label_of(labels, t, n) for n in t.locations}) == 1
    for n in extra:
        assert 0 < zone_of(more, n) <= more.n_benches, n
        assert (zone_of(more, n) == more.n_benches) == n.startswith("dump-"), n


def test_the_builtin_pit_has_six_shovels_on_several_levels_and_two_dumps() -> None:
    pit = builtin_pit("pit")
    t = pit.terrain
    assert t.shape == (500, 500) and t.cell_x == t.cell_y == 4.0 and t.name == "pit"
    assert sorted(t.locations) == sorted(PIT_NAMES)
    assert pit.terrain is builtin_terrain("pit")
    shovels = {n: zone_of(pit, n) for n in PIT_NAMES if n.startswith("shovel-")}
    assert shovels["shovel-1"] == 0
    assert all(0 < k < pit.n_benches for n, k in shovels.items() if n != "shovel-1")
    assert len(set(shovels.values())) >= 3
    for n in ("crusher", "dump-1", "dump-2", "park"):
        assert zone_of(pit, n) == pit.n_benches, n
    xy = np.array([t.locations[n] for n in shovels], dtype=float) * t.cell_x
    gaps = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    assert gaps[np.triu_indices(len(xy), 1)].min() > 100.0  # spread, not bunched


@pytest.mark.parametrize("kwargs", [
    {"shovels": 2}, {"shovels": 0}, {"shovels": 4.0}, {"shovels": True}, {"dumps": 0},
    {"dumps": -1}, {"dumps": "2"},
])
def test_bad_counts_raise_terrain_error(kwargs: dict) -> None:
    with pytest.raises(TerrainError, match=r"shovels|dumps"):
        build_open_pit(40, 5.0, **kwargs)
