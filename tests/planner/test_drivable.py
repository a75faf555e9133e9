"""planner.drivable: grid routes turned into polylines a truck can steer.

The checks use their own geometry (circumradius from the perpendicular
bisectors, grade, nearest cell), not the module's.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy import ndimage

from fleet_sim.kinematics import leg_times
from planner.drivable import Drivable, drivable_path, polyline_metrics, turn_radii
from planner.errors import PlannerError
from planner.motion import route_drive_s
from planner.search import PlanOptions, plan
from planner.synthetic import builtin_terrain
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

EXACT = PlanOptions(algorithm="exact")
PROFILE = VehicleProfile()
CRUISE = VehicleProfile(accel_mps2=math.inf, brake_mps2=math.inf)
END_M = 30.0


# -- independent geometry ---------------------------------------------------------------------


def circumradius(a: NDArray[np.float64], b: NDArray[np.float64],
                 c: NDArray[np.float64]) -> float:
    """Radius of the circle through three points: the perpendicular bisectors' intersection."""
    m = np.array([[b[0] - a[0], b[1] - a[1]], [c[0] - a[0], c[1] - a[1]]])
    rhs = 0.5 * np.array([(b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2,
                          (c[0] - a[0]) ** 2 + (c[1] - a[1]) ** 2])
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    scale = math.hypot(*m[0]) * math.hypot(*m[1])
    if abs(det) <= 1e-12 * scale:
        return math.inf
    centre = np.linalg.solve(m, rhs)  # relative to a
    return float(math.hypot(*centre))


def horizontal(p: NDArray[np.float64], q: NDArray[np.float64]) -> float:
    return math.hypot(q[0] - p[0], q[1] - p[1])


def cells_at(t: Terrain, x: float, y: float) -> set[tuple[int, int]]:
    """Every cell whose closed square holds the point (two or four on a boundary)."""
    u = (x - t.origin[0]) / t.cell_x
    v = (y - t.origin[1]) / t.cell_y
    cols = {math.floor(u + 0.5), math.ceil(u - 0.5)}
    rows = {math.floor(v + 0.5), math.ceil(v - 0.5)}
    return {(c, r) for c in cols for r in rows}


def grid_length(t: Terrain, cells: NDArray[np.int64]) -> float:
    d = np.diff(np.asarray(cells, dtype=np.float64), axis=0)
    return float(np.hypot(d[:, 0] * t.cell_x, d[:, 1] * t.cell_y).sum())


def centre(t: Terrain, cell: NDArray[np.int64]) -> tuple[float, float, float]:
    c, r = int(cell[0]), int(cell[1])
    return (t.origin[0] + c * t.cell_x, t.origin[1] + r * t.cell_y, float(t.z[r, c]))


def check_drivable(t: Terrain, cells: NDArray[np.int64], d: Drivable,
                   profile: VehicleProfile = PROFILE) -> None:
    """Every promise of a drivable polyline, checked from scratch."""
    p = d.points
    assert p.ndim == 2 and p.shape[1] == 3 and not p.flags.writeable
    assert d.speed_cap_mps.shape == (len(p) - 1,) and not d.speed_cap_mps.flags.writeable
    np.testing.assert_allclose(p[0], centre(t, cells[0]), atol=1e-9)
    np.testing.assert_allclose(p[-1], centre(t, cells[-1]), atol=1e-9)
    for x, y, _ in p:  # every point's nearest cell is on the grid and unblocked
        for c, r in cells_at(t, x, y):
            assert 0 <= c < t.cols and 0 <= r < t.rows, (x, y)
            assert not t.blocked[r, c], (x, y)
    for a, b in itertools.pairwise(p):  # grades
        h = horizontal(a, b)
        if h > 1e-9:
            assert abs(b[2] - a[2]) / h <= profile.grade_limit + 0.005, (a, b)
    s = np.concatenate([[0.0], np.cumsum([horizontal(a, b) for a, b in itertools.pairwise(p)])])
    radius = profile.turning_radius_m
    for i in range(1, len(p) - 1):  # curvature
        a, b, c = p[i - 1], p[i], p[i + 1]
        if min(horizontal(a, b), horizontal(b, c), horizontal(a, c)) < 1.0:
            continue
        if s[i - 1] < END_M or s[i + 1] > s[-1] - END_M:
            continue
        if any(math.hypot(b[0] - tt.x, b[1] - tt.y) <= 2 * radius for tt in d.tight_turns):
            continue
        assert circumradius(a, b, c) >= radius - 1e-6, (i, a, b, c, circumradius(a, b, c))
    for tt in d.tight_turns:
        assert 0.0 <= tt.radius_m < radius


# -- the demo site -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_routes() -> tuple[Terrain, list[tuple[str, str, NDArray[np.int64], Drivable]]]:
    t = builtin_terrain("demo").replace()
    out = []
    for a, b in itertools.permutations(sorted(t.locations), 2):
        cells = plan(t, a, b, PROFILE, EXACT).path
        out.append((a, b, cells, drivable_path(t, cells, PROFILE)))
    return t, out


def test_demo_routes_are_drivable(demo_routes: tuple[Terrain, list]) -> None:
    t, routes = demo_routes
    for _, _, cells, d in routes:
        check_drivable(t, cells, d)
        assert d.length_m <= grid_length(t, cells)
        assert d.min_turn_radius_m is not None
        if t.speed_cap is None:
            assert np.isinf(d.speed_cap_mps).all()


def test_demo_metrics_match_the_simulation(demo_routes: tuple[Terrain, list]) -> None:
    _, routes = demo_routes
    for _, _, _, d in routes:
        length, cost, eta, grade = polyline_metrics(d.points, d.speed_cap_mps, PROFILE)
        lt = leg_times(d.points, CRUISE)  # the cruise ETA: no acceleration or braking
        assert eta == pytest.approx(lt.total_s, rel=1e-9)
        drive = leg_times(d.points, PROFILE, d.speed_cap_mps.tolist())
        assert route_drive_s(d.points, PROFILE, d.speed_cap_mps) == pytest.approx(
            drive.total_s, rel=1e-12)
        assert drive.total_s > eta
        assert length == pytest.approx(lt.length_m, rel=1e-9)
        assert cost == pytest.approx(PROFILE.v0_mps * lt.total_s, rel=1e-9)
        assert grade == pytest.approx(float(np.abs(lt.grade).max()) * 100, rel=1e-9)
        assert grade <= PROFILE.grade_limit * 100 + 0.5


def test_turn_radii_agree_with_an_independent_circumradius(
        demo_routes: tuple[Terrain, list]) -> None:
    _, routes = demo_routes
    p = routes[0][3].points
    mine = turn_radii(p)
    assert mine.shape == (len(p) - 2,)
    for i, r in enumerate(mine.tolist()):
        ref = circumradius(p[i], p[i + 1], p[i + 2])
        if math.isfinite(r) and r < 1e6:
            assert r == pytest.approx(ref, rel=1e-6)


# -- small terrains ------------------------------------------------------------------------


def random_terrain(seed: int, size: int = 36, cell: float = 3.0) -> Terrain:
    rng = np.random.default_rng(seed)
    z = ndimage.gaussian_filter(rng.normal(size=(size, size)), 3.0) * 25.0
    blobs = ndimage.gaussian_filter(rng.random((size, size)), 1.2) > 0.56
    return Terrain(z, blocked=blobs, cell_x=cell, cell_y=cell * (1.0 + 0.2 * (seed % 2)))


@pytest.mark.parametrize("seed", range(6))
def test_random_terrains(seed: int) -> None:
    t = random_terrain(seed)
    rng = np.random.default_rng(100 + seed)
    rows, cols = np.nonzero(~t.blocked)
    options = EXACT if seed < 4 else PlanOptions(algorithm="improved", connectivity=4 * (seed - 3))
    done = 0
    for _ in range(40):
        i, j = rng.choice(len(rows), size=2, replace=False)
        try:
            cells = plan(t, (int(cols[i]), int(rows[i])), (int(cols[j]), int(rows[j])),
                         PROFILE, options).path
        except PlannerError:
            continue
        for spacing in (5.0, 2.0):
            d = drivable_path(t, cells, PROFILE, spacing_m=spacing)
            check_drivable(t, cells, d)
            checked = set(range(len(d.points) - 1)) - set(d.unchecked_segments)
            steps = np.hypot(*np.diff(d.points[:, :2], axis=0).T)
            assert all(steps[k] <= spacing + 1e-9 for k in checked)
        done += 1
    assert done >= 5


def hairpin_terrain() -> Terrain:
    """A flat 80 x 80 m yard, 2 m cells, a wall from the bottom to y = 60 m at x = 40 m."""
    blocked = np.zeros((40, 40), dtype=bool)
    blocked[:31, 20] = True
    return Terrain(np.zeros((40, 40)), blocked=blocked, cell_x=2.0, cell_y=2.0)


def test_a_hairpin_is_reported_where_it_is() -> None:
    t = hairpin_terrain()
    cells = plan(t, (17, 2), (23, 2), PROFILE, EXACT).path
    d = drivable_path(t, cells, PROFILE)
    check_drivable(t, cells, d)
    assert d.tight_turns
    near = [tt for tt in d.tight_turns if math.hypot(tt.x - 40.0, tt.y - 61.0) <= 8.0]
    assert near, d.tight_turns
    assert all(tt.radius_m < PROFILE.turning_radius_m for tt in near)
    assert d.min_turn_radius_m is not None and d.min_turn_radius_m < PROFILE.turning_radius_m


def test_a_bend_round_an_obstacle_needs_no_tight_turn() -> None:
    """A 90° bend round a block's corner with room to swing wide: arcs of the turning radius."""
    blocked = np.zeros((60, 60), dtype=bool)
    blocked[16:, :30] = True
    t = Terrain(np.zeros((60, 60)), blocked=blocked, cell_x=2.0, cell_y=2.0)
    cells = plan(t, (2, 5), (45, 55), PROFILE, EXACT).path
    d = drivable_path(t, cells, PROFILE)
    check_drivable(t, cells, d)
    assert d.tight_turns == ()
    assert d.min_turn_radius_m == pytest.approx(PROFILE.turning_radius_m, rel=1e-9)


def test_speed_caps_are_the_lowest_of_the_cells_touched() -> None:
    rng = np.random.default_rng(3)
    base = random_terrain(3)
    cap = rng.choice([4.0, 7.5, 11.0, np.inf], size=base.shape).astype(np.float32)
    t = base.replace(speed_cap=cap)
    rows, cols = np.nonzero(~t.blocked)
    n = 0
    for _ in range(20):
        i, j = rng.choice(len(rows), size=2, replace=False)
        try:
            cells = plan(t, (int(cols[i]), int(rows[i])), (int(cols[j]), int(rows[j])),
                         PROFILE, EXACT).path
        except PlannerError:
            continue
        d = drivable_path(t, cells, PROFILE)
        for k, (a, b) in enumerate(itertools.pairwise(d.points)):
            mid = 0.5 * (a + b)
            touched = [t.cell_of_world(q[0], q[1]) for q in (a, b, mid)]
            expect = min(float(cap[r, c]) for c, r in touched)
            assert d.speed_cap_mps[k] == expect
        _, _, eta_capped, _ = polyline_metrics(d.points, d.speed_cap_mps, PROFILE)
        _, _, eta_free, _ = polyline_metrics(d.points, None, PROFILE)
        assert eta_capped >= eta_free
        n += 1
    assert n >= 5
    no_caps = drivable_path(base, cells, PROFILE)
    assert np.isinf(no_caps.speed_cap_mps).all()


def test_polyline_metrics_with_caps_by_hand() -> None:
    p = VehicleProfile()
    pts = [(0.0, 0.0, 0.0), (10.0, 0.0, 0.5), (10.0, 0.0, 0.5), (20.0, 0.0, 0.5)]
    length, cost, eta, grade = polyline_metrics(pts, [5.0, np.inf, np.inf], p)
    step = math.hypot(10.0, 0.5)
    v1 = min(p.v0_mps / (1 + 0.05 / p.rolling_resistance), 5.0)
    assert length == pytest.approx(step + 10.0)
    assert eta == pytest.approx(step / v1 + 10.0 / p.v0_mps)
    assert cost == pytest.approx(p.v0_mps * eta)
    assert grade == pytest.approx(5.0)
    assert polyline_metrics([(1.0, 2.0, 3.0)], None, p) == (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="entries"):
        polyline_metrics(pts, [1.0], p)
    with pytest.raises(ValueError, match="finite"):
        polyline_metrics([(0.0, 0.0, math.nan), (1.0, 0.0, 0.0)], None, p)


# -- straight routes and edge cases ---------------------------------------------------------


def collinear(p: NDArray[np.float64]) -> bool:
    a, b = p[0, :2], p[-1, :2]
    d = (b - a) / horizontal(a, b)
    off = [(q[0] - a[0]) * d[1] - (q[1] - a[1]) * d[0] for q in p[:, :2]]
    return max(abs(o) for o in off) < 1e-9


@pytest.mark.parametrize(("start", "goal"), [((0, 3), (30, 14)), ((0, 0), (39, 0)),
                                             ((39, 39), (2, 39)), ((5, 5), (25, 25))])
def test_a_straight_route_is_one_line(start: tuple[int, int], goal: tuple[int, int]) -> None:
    t = Terrain(np.zeros((40, 40)), cell_x=4.0, cell_y=4.0)
    cells = plan(t, start, goal, PROFILE, EXACT).path
    d = drivable_path(t, cells, PROFILE)
    check_drivable(t, cells, d)
    assert collinear(d.points)
    assert d.min_turn_radius_m is None and d.tight_turns == ()
    assert d.length_m == pytest.approx(math.dist(d.points[0, :2], d.points[-1, :2]))
    assert d.length_m <= grid_length(t, cells)


def test_one_and_two_cells() -> None:
    t = Terrain(np.arange(12.0).reshape(3, 4) * 0.1, cell_x=4.0, cell_y=4.0)
    one = drivable_path(t, [(2, 1)], PROFILE)
    assert one.points.tolist() == [[8.0, 4.0, t.z[1, 2]]]
    assert one.speed_cap_mps.shape == (0,) and one.min_turn_radius_m is None
    assert one.tight_turns == ()
    two = drivable_path(t, [(2, 1), (3, 1)], PROFILE)
    assert two.points.tolist() == [[8.0, 4.0, t.z[1, 2]], [12.0, 4.0, t.z[1, 3]]]
    diag = drivable_path(t, [(0, 0), (1, 1)], PROFILE)
    check_drivable(t, np.array([(0, 0), (1, 1)]), diag)
    assert len(diag.points) == 3  # 5.7 m: cut in two
    same = drivable_path(t, [(1, 1), (1, 1), (2, 1)], PROFILE)
    assert len(same.points) == 2


def test_a_step_with_no_drivable_line_is_kept_and_flagged() -> None:
    """A diagonal within the grade limit between two cells whose corner cells are far off."""
    z = np.array([[0.0, 2.0, 0.0], [-2.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
    t = Terrain(z, cell_x=4.0, cell_y=4.0)
    d = drivable_path(t, [(0, 0), (1, 1)], PROFILE)
    assert d.unchecked_segments == (0,)
    assert d.points.tolist() == [[0.0, 0.0, 0.0], [4.0, 4.0, 0.5]]  # the grid step, whole
    check_drivable(t, np.array([(0, 0), (1, 1)]), d)


def test_a_route_back_to_its_start_and_a_single_row() -> None:
    t = Terrain(np.zeros((3, 5)), cell_x=2.0, cell_y=2.0)
    back = drivable_path(t, [(1, 1), (2, 1), (2, 2), (1, 1)], PROFILE)
    assert back.points.tolist() == [[2.0, 2.0, 0.0]]
    row = Terrain(np.linspace(0.0, 1.0, 12)[None, :], cell_x=3.0, cell_y=3.0)
    cells = np.array([(c, 0) for c in range(12)])
    d = drivable_path(row, cells, PROFILE)
    check_drivable(row, cells, d)
    assert collinear(d.points) and d.min_turn_radius_m is None


def test_a_route_along_the_grid_edge() -> None:
    """Along the bottom row and up the last column, everything else blocked."""
    blocked = np.zeros((10, 30), dtype=bool)
    blocked[1:, :29] = True
    t = Terrain(np.zeros((10, 30)), blocked=blocked, cell_x=4.0, cell_y=4.0)
    cells = plan(t, (0, 0), (29, 9), PROFILE, EXACT).path
    d = drivable_path(t, cells, PROFILE)
    check_drivable(t, cells, d)
    assert len(d.tight_turns) == 1  # the grid's corner leaves no room to turn
    tt = d.tight_turns[0]
    assert math.hypot(tt.x - 116.0, tt.y) < 4.0 and tt.radius_m < PROFILE.turning_radius_m
    open_t = Terrain(np.zeros((10, 30)), cell_x=4.0, cell_y=4.0)
    free = drivable_path(open_t, cells, PROFILE)  # nothing in the way: one straight line
    check_drivable(open_t, cells, free)
    assert len(free.points) > 2 and collinear(free.points)


@pytest.mark.parametrize(("cells", "match"), [
    (np.zeros((3, 3)), "rows"),
    (np.zeros((0, 2)), "rows"),
    ([(0, 0), (math.nan, 1)], "finite"),
    ([(0, 0), (0.5, 1)], "integers"),
    ([(0, 0), (0, 10)], "outside"),
    ([(0, 0), (2, 0)], "neighbours"),
    ([(0, 0), (1, 1)], "blocked"),
    ("ab", "integers"),
])
def test_bad_input(cells: object, match: str) -> None:
    blocked = np.zeros((4, 4), dtype=bool)
    blocked[1, 1] = True
    t = Terrain(np.zeros((4, 4)), blocked=blocked)
    with pytest.raises(ValueError, match=match):
        drivable_path(t, cells, PROFILE)  # type: ignore[arg-type]


def test_bad_spacing() -> None:
    t = Terrain(np.zeros((4, 4)))
    for spacing in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="spacing_m"):
            drivable_path(t, [(0, 0), (1, 0)], PROFILE, spacing_m=spacing)
