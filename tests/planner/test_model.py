"""The paper's formulas (METHOD.md, eq. 3-7) on cases small enough to compute by hand.

Every expected number below is written out from the formulas, not taken from
the code: v0 = min(eta P / (m g f), v_max), v_i = v0 / (1 + |i| / f), step cost
sqrt(L^2 + dz^2) * (1 + |dz| / L / f).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from planner import (
    ALGORITHMS,
    InvalidOptions,
    PlanOptions,
    Terrain,
    Unreachable,
    VehicleProfile,
    move_graph,
    plan,
)

# Default truck: 160 t empty + 220 t payload, 1.8 MW, eta 0.85, f 0.03, 60 km/h.
# Loaded: eta P / (m g f) = 0.85 * 1.8e6 / (380_000 * 9.81 * 0.03) = 1_530_000 / 111_834
V0_LOADED = 1_530_000 / 111_834  # 13.680991... m/s, below the cap
# Empty: 1_530_000 / (160_000 * 9.81 * 0.03) = 1_530_000 / 47_088 = 32.49 m/s > cap
V_MAX = 60 / 3.6  # 16.666... m/s


def opts(algorithm: str, **kw: object) -> PlanOptions:
    return PlanOptions(algorithm=algorithm, **kw)  # type: ignore[arg-type]


# -- eq. 4-5: speeds ----------------------------------------------------------


def test_masses_loaded_and_empty() -> None:
    p = VehicleProfile()
    assert p.mass_kg == 380_000.0
    e = p.empty()
    assert e.mass_kg == 160_000.0
    assert (e.loaded, e.name) == (False, "empty")
    assert (e.laden().mass_kg, e.laden().name) == (380_000.0, "loaded")


def test_level_speed_loaded_is_eq4_below_cap() -> None:
    p = VehicleProfile()
    assert p.v0_mps == pytest.approx(V0_LOADED, rel=1e-12)
    assert p.v0_mps == pytest.approx(13.680991, abs=1e-6)
    assert p.speed_mps(0.0) == pytest.approx(V0_LOADED, rel=1e-12)


def test_level_speed_empty_is_capped() -> None:
    e = VehicleProfile().empty()
    assert V_MAX < 1_530_000 / 47_088  # eq. 4 alone would give 32.49 m/s
    assert e.v0_mps == pytest.approx(V_MAX, rel=1e-12)


@pytest.mark.parametrize(("grade", "divisor"), [
    (0.0, 1.0),
    (0.08, 11 / 3),   # 1 + 0.08 / 0.03
    (-0.08, 11 / 3),  # downhill slowed alike (|i|)
    (0.15, 6.0),      # 1 + 0.15 / 0.03
    (-0.15, 6.0),
])
def test_speed_on_slope_eq5(grade: float, divisor: float) -> None:
    loaded, empty = VehicleProfile(), VehicleProfile().empty()
    assert loaded.speed_mps(grade) == pytest.approx(V0_LOADED / divisor, rel=1e-12)
    assert empty.speed_mps(grade) == pytest.approx(V_MAX / divisor, rel=1e-12)


def test_speed_hand_values() -> None:
    p = VehicleProfile()
    assert p.speed_mps(0.08) == pytest.approx(3.731179, abs=1e-6)
    assert p.speed_mps(0.15) == pytest.approx(2.280165, abs=1e-6)
    assert p.empty().speed_mps(0.08) == pytest.approx(4.545455, abs=1e-6)


def test_cap_inactive_when_power_is_low() -> None:
    # 0.8 * 500 kW / (50 t * 9.81 * 0.04) = 400_000 / 19_620 = 20.387 m/s; cap 25 m/s
    p = VehicleProfile(empty_mass_kg=50_000, payload_kg=0, power_w=500_000, efficiency=0.8,
                       rolling_resistance=0.04, top_speed_mps=25.0)
    assert p.v0_mps == pytest.approx(400_000 / 19_620, rel=1e-12)
    assert p.speed_mps(0.1) == pytest.approx(400_000 / 19_620 / 3.5, rel=1e-12)


# -- eq. 6: cost and ETA of a hand-computed route -----------------------------

# 1 x 3 grid, 5 m cells, z = [0, 0.5, 0.5]:
#   step 1: L = 5, dz = 0.5, i = 0.1: sqrt(25 + 0.25) * (1 + 0.1 / 0.03) = 5.0249378 * 13/3
#   step 2: L = 5, dz = 0:            5 * 1
STEP1_LEN = math.sqrt(25.25)          # 5.024937810560445
STEP1_COST = STEP1_LEN * (13 / 3)     # 21.774730512428594
TWO_STEP_COST = STEP1_COST + 5.0      # 26.774730512428594


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_two_step_cost_by_hand(algorithm: str) -> None:
    t = Terrain(np.array([[0.0, 0.5, 0.5]]), cell_x=5.0, cell_y=5.0)
    r = plan(t, (0, 0), (2, 0), options=opts(algorithm))
    assert r.cells == ((0, 0), (1, 0), (2, 0))
    assert r.cost == pytest.approx(TWO_STEP_COST, rel=1e-12)
    assert r.cost == pytest.approx(26.7747305, abs=1e-7)
    assert r.length_m == pytest.approx(STEP1_LEN + 5.0, rel=1e-12)
    assert r.max_grade_pct == pytest.approx(10.0, rel=1e-12)
    # ETA: step length over eq. 5 speed, summed
    eta = STEP1_LEN / (V0_LOADED / (13 / 3)) + 5.0 / V0_LOADED
    assert r.eta_s == pytest.approx(eta, rel=1e-12)
    assert r.eta_s == pytest.approx(1.9570753, abs=1e-7)
    e = plan(t, (0, 0), (2, 0), VehicleProfile().empty(), opts(algorithm))
    assert e.cost == pytest.approx(TWO_STEP_COST, rel=1e-12)  # same road, same cost
    assert e.eta_s == pytest.approx(STEP1_LEN / (V_MAX / (13 / 3)) + 5.0 / V_MAX, rel=1e-12)
    assert e.profile == "empty"


@pytest.mark.parametrize("algorithm", ["exact", "astar"])
def test_gentle_detour_beats_steep_straight_road(algorithm: str) -> None:
    # 3 x 3, 10 m cells; a 1.4 m hump at (1, 1), (1, 2) blocked.
    # straight (0,1)->(1,1)->(2,1): 2 * sqrt(100 + 1.96) * (1 + 0.14 / 0.03) = 114.4386
    # detour  (0,1)->(1,0)->(2,1): 2 * sqrt(200) = 28.2843, flat diagonals, 8 m longer
    z = np.zeros((3, 3))
    z[1, 1] = 1.4
    blocked = np.zeros((3, 3), bool)
    blocked[2, 1] = True
    t = Terrain(z, blocked=blocked, cell_x=10.0, cell_y=10.0)
    r = plan(t, (0, 1), (2, 1), options=opts(algorithm))
    assert r.cells == ((0, 1), (1, 0), (2, 1))
    assert r.cost == pytest.approx(2 * math.sqrt(200), rel=1e-12)
    straight = 2 * math.sqrt(101.96) * (1 + 0.14 / 0.03)
    assert straight == pytest.approx(114.4386, abs=1e-4)
    assert r.length_m > 2 * math.sqrt(101.96)  # the longer road wins on time


# -- grade limit (eq. 3) ------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_move_steeper_than_limit_is_refused(algorithm: str) -> None:
    # 5 m cell: 0.76 m is 15.2 % > 15 %
    t = Terrain(np.array([[0.0, 0.76]]), cell_x=5.0, cell_y=5.0)
    with pytest.raises(Unreachable):
        plan(t, (0, 0), (1, 0), options=opts(algorithm))
    with pytest.raises(Unreachable):
        plan(t, (1, 0), (0, 0), options=opts(algorithm))  # downhill too


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_move_just_below_limit_passes(algorithm: str) -> None:
    # 0.74 m over 5 m is 14.8 %: sqrt(25 + 0.5476) * (1 + 0.148 / 0.03) = 29.98982
    t = Terrain(np.array([[0.0, 0.74]]), cell_x=5.0, cell_y=5.0)
    r = plan(t, (0, 0), (1, 0), options=opts(algorithm))
    assert r.cells == ((0, 0), (1, 0))
    assert r.cost == pytest.approx(math.sqrt(25.5476) * (1 + 0.148 / 0.03), rel=1e-12)
    assert r.cost == pytest.approx(29.98982, abs=1e-5)
    assert r.max_grade_pct == pytest.approx(14.8, rel=1e-12)


def test_grade_limit_is_a_profile_parameter() -> None:
    t = Terrain(np.array([[0.0, 0.76]]), cell_x=5.0, cell_y=5.0)
    r = plan(t, (0, 0), (1, 0), VehicleProfile(grade_limit=0.16), opts("exact"))
    assert r.cells == ((0, 0), (1, 0))


def test_row_moves_use_cell_y() -> None:
    # 2 rows x 1 col, cell_x 5, cell_y 10: 1.4 m over 10 m is 14 % (over 5 m it would be 28 %)
    t = Terrain(np.array([[0.0], [1.4]]), cell_x=5.0, cell_y=10.0)
    r = plan(t, (0, 0), (0, 1), options=opts("exact"))
    assert r.cost == pytest.approx(math.sqrt(101.96) * (1 + 0.14 / 0.03), rel=1e-12)
    with pytest.raises(Unreachable):
        plan(Terrain(np.array([[0.0, 1.4]]), cell_x=5.0, cell_y=10.0), (0, 0), (1, 0),
             options=opts("exact"))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_diagonal_grade_uses_diagonal_length(algorithm: str) -> None:
    # 3 m x 4 m cells: the diagonal is 5 m. Orthogonal moves climb 9 m (far too steep),
    # so the only road is the diagonal: 0.74 m over 5 m = 14.8 % (over 3 m: 24.7 %).
    t = Terrain(np.array([[0.0, 9.0], [9.0, 0.74]]), cell_x=3.0, cell_y=4.0)
    r = plan(t, (0, 0), (1, 1), options=opts(algorithm))
    assert r.cells == ((0, 0), (1, 1))
    assert r.cost == pytest.approx(math.sqrt(25.5476) * (1 + 0.148 / 0.03), rel=1e-12)
    steep = Terrain(np.array([[0.0, 9.0], [9.0, 0.76]]), cell_x=3.0, cell_y=4.0)
    with pytest.raises(Unreachable):
        plan(steep, (0, 0), (1, 1), options=opts(algorithm))


# -- moves: corner cutting and connectivity -----------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_diagonal_may_not_cut_a_blocked_corner(algorithm: str) -> None:
    flat = np.zeros((2, 2))
    open_ = plan(Terrain(flat), (0, 0), (1, 1), options=opts(algorithm))
    assert open_.cells == ((0, 0), (1, 1))
    assert open_.cost == pytest.approx(math.sqrt(2), rel=1e-12)
    for blocked_cell in ((1, 0), (0, 1)):  # (col, row)
        blocked = np.zeros((2, 2), bool)
        blocked[blocked_cell[1], blocked_cell[0]] = True
        r = plan(Terrain(flat, blocked=blocked), (0, 0), (1, 1), options=opts(algorithm))
        other = (0, 1) if blocked_cell == (1, 0) else (1, 0)
        assert r.cells == ((0, 0), other, (1, 1))
        assert r.cost == pytest.approx(2.0, rel=1e-12)
    both = np.array([[False, True], [True, False]])
    with pytest.raises(Unreachable):
        plan(Terrain(flat, blocked=both), (0, 0), (1, 1), options=opts(algorithm))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_four_connectivity(algorithm: str) -> None:
    t = Terrain(np.zeros((3, 3)), cell_x=2.0, cell_y=3.0)
    r8 = plan(t, (0, 0), (2, 2), options=opts(algorithm))
    assert r8.cost == pytest.approx(2 * math.hypot(2.0, 3.0), rel=1e-12)
    r4 = plan(t, (0, 0), (2, 2), options=opts(algorithm, connectivity=4))
    assert r4.cost == pytest.approx(2 * 2.0 + 2 * 3.0, rel=1e-12)
    for (c0, r0), (c1, r1) in itertools.pairwise(r4.cells):
        assert abs(c1 - c0) + abs(r1 - r0) == 1


# -- eq. 7: the dynamic-alpha mask --------------------------------------------


def chebyshev_to_blocked(blocked: np.ndarray) -> np.ndarray:
    rows, cols = blocked.shape
    br, bc = np.nonzero(blocked)
    rr, cc = np.mgrid[0:rows, 0:cols]
    d = np.maximum(np.abs(rr[..., None] - br), np.abs(cc[..., None] - bc))
    return d.min(axis=-1)


def test_near_obstacle_mask_single_obstacle() -> None:
    rows, cols = 13, 17
    blocked = np.zeros((rows, cols), bool)
    blocked[6, 8] = True  # cell (col 8, row 6)
    g = move_graph(Terrain(np.zeros((rows, cols)), blocked=blocked), 0.15, 8)
    near = lambda c, r: int(g.near_obstacle[g.index(c, r)])  # noqa: E731
    for c, r in [(12, 6), (4, 6), (8, 10), (8, 2), (12, 10), (4, 2), (11, 9)]:  # distance 4
        assert near(c, r) == 1, (c, r)
    for c, r in [(13, 6), (3, 6), (8, 11), (8, 1), (13, 11), (3, 1), (13, 8)]:  # distance 5
        assert near(c, r) == 0, (c, r)
    expected = chebyshev_to_blocked(blocked) <= 4
    got = np.array([[near(c, r) for c in range(cols)] for r in range(rows)], bool)
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("seed", range(5))
def test_near_obstacle_mask_random(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows, cols = (int(v) for v in rng.integers(10, 30, size=2))
    blocked = rng.random((rows, cols)) < 0.01
    blocked[int(rng.integers(rows)), int(rng.integers(cols))] = True
    g = move_graph(Terrain(np.zeros((rows, cols)), blocked=blocked), 0.15, 8)
    got = np.array([[g.near_obstacle[g.index(c, r)] for c in range(cols)]
                    for r in range(rows)], bool)
    np.testing.assert_array_equal(got, chebyshev_to_blocked(blocked) <= 4)


def same_search(a: object, b: object) -> None:
    assert a.cells == b.cells  # type: ignore[attr-defined]
    assert a.cost == b.cost  # type: ignore[attr-defined]
    assert a.nodes_expanded == b.nodes_expanded  # type: ignore[attr-defined]


@pytest.mark.parametrize("algorithm", ["astar", "bidirectional", "improved"])
def test_dynamic_alpha_is_zero_far_from_obstacles(algorithm: str) -> None:
    # no obstacle: the mask is 0 everywhere, so dynamic alpha searches exactly like alpha 0
    z = np.random.default_rng(1).uniform(0, 0.1, size=(20, 25))
    t = Terrain(z)
    dyn = plan(t, (0, 0), (24, 19), options=opts(algorithm, alpha="dynamic"))
    same_search(dyn, plan(t, (0, 0), (24, 19), options=opts(algorithm, alpha=0.0)))


@pytest.mark.parametrize("algorithm", ["astar", "bidirectional", "improved"])
def test_dynamic_alpha_is_one_near_obstacles(algorithm: str) -> None:
    # 9 x 9 with the centre blocked: every cell is within 4 of it, so dynamic == alpha 1
    z = np.random.default_rng(2).uniform(0, 0.1, size=(9, 9))
    blocked = np.zeros((9, 9), bool)
    blocked[4, 4] = True
    t = Terrain(z, blocked=blocked)
    for start, goal in [((0, 0), (8, 8)), ((0, 4), (8, 4)), ((3, 8), (6, 0))]:
        dyn = plan(t, start, goal, options=opts(algorithm, alpha="dynamic"))
        same_search(dyn, plan(t, start, goal, options=opts(algorithm, alpha=1.0)))


def test_improved_defaults_to_dynamic_alpha() -> None:
    r = plan(Terrain(np.zeros((3, 3))), (0, 0), (2, 2))
    assert (r.algorithm, r.alpha, r.heuristic, r.optimal) == ("improved", "dynamic", "eq7",
                                                              False)
    assert plan(Terrain(np.zeros((3, 3))), (0, 0), (2, 2),
                options=opts("exact")).heuristic == "elevation"


# -- profile validation -------------------------------------------------------


@pytest.mark.parametrize(("field", "value"), [
    ("empty_mass_kg", 0.0),
    ("empty_mass_kg", -1.0),
    ("payload_kg", -1.0),
    ("power_w", 0.0),
    ("power_w", -1_000.0),
    ("efficiency", 0.0),
    ("efficiency", 1.01),
    ("rolling_resistance", 0.0),
    ("top_speed_mps", 0.0),
    ("grade_limit", 0.0),
    ("grade_limit", 1.0),
    ("grade_limit", 1.5),
    ("power_w", math.nan),
    ("grade_limit", math.inf),
])
def test_profile_validation(field: str, value: float) -> None:
    with pytest.raises(InvalidOptions) as info:
        VehicleProfile(**{field: value})  # type: ignore[arg-type]
    assert info.value.code == "bad_request"
    assert info.value.field == field
    assert field in str(info.value)


def test_profile_boundaries_accepted() -> None:
    VehicleProfile(efficiency=1.0)
    VehicleProfile(payload_kg=0.0)
    VehicleProfile(grade_limit=0.999)
