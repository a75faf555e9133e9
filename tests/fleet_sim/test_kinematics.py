"""Kinematics: hand-computed ramp times, and planner routes' eta_s reproduced."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet_sim.kinematics import leg_times
from planner.search import PlanOptions, plan
from planner.vehicle import G, VehicleProfile


def ramp(steps: int, step_h: float, grade: float) -> list[tuple[float, float, float]]:
    return [(i * step_h, 0.0, i * step_h * grade) for i in range(steps + 1)]


@pytest.mark.parametrize("loaded", [True, False])
def test_straight_ramp_matches_hand_computation(loaded: bool) -> None:
    p = VehicleProfile().laden() if loaded else VehicleProfile().empty()
    # by hand, eq. 4-5: v0 = min(eta P / (m g f), v_max), v = v0 / (1 + |i| / f)
    m = 160_000.0 + (220_000.0 if loaded else 0.0)
    v0 = min(0.85 * 1_800_000.0 / (m * G * 0.03), 60 / 3.6)
    v = v0 / (1 + 0.08 / 0.03)
    step = math.hypot(5.0, 0.4)
    lt = leg_times(ramp(10, 5.0, 0.08), p)
    assert lt.total_s == pytest.approx(10 * step / v, rel=1e-12)
    assert lt.length_m == pytest.approx(10 * step, rel=1e-12)
    np.testing.assert_allclose(lt.grade, 0.08)
    # downhill is slowed alike (eq. 5)
    down = leg_times(ramp(10, 5.0, 0.08)[::-1], p)
    assert down.total_s == pytest.approx(lt.total_s, rel=1e-12)


def test_loaded_slower_than_empty_uphill() -> None:
    pts = ramp(10, 5.0, 0.08)
    assert leg_times(pts, VehicleProfile().laden()).total_s > leg_times(
        pts, VehicleProfile().empty()).total_s


def test_position_interpolation_and_ends() -> None:
    p = VehicleProfile().empty()
    lt = leg_times([(0, 0, 0), (100, 0, 0), (100, 50, 0)], p)
    v = p.v0_mps
    pos, speed, k = lt.at(50 / v)
    assert pos == pytest.approx((50, 0, 0)) and speed == pytest.approx(v) and k == 0
    assert lt.at(125 / v)[0] == pytest.approx((100, 25, 0))
    assert lt.at(1e9) == ((100.0, 50.0, 0.0), 0.0, 1)
    assert lt.distance_at(125 / v) == pytest.approx(125)
    single = leg_times([(1, 2, 3)], p)
    assert single.total_s == 0 and single.at(0)[0] == (1, 2, 3)


def test_bad_waypoints_refused() -> None:
    p = VehicleProfile()
    with pytest.raises(ValueError, match="at least one"):
        leg_times([], p)
    with pytest.raises(ValueError, match="shape"):
        leg_times([(0, 0)], p)
    with pytest.raises(ValueError, match="finite"):
        leg_times([(0, 0, float("nan"))], p)


@pytest.mark.parametrize(("start", "goal", "loaded"), [
    ("park", "shovel-1", False), ("shovel-1", "crusher", True), ("shovel-3", "dump-1", True)])
def test_planner_route_eta_reproduced(demo_site, start: str, goal: str, loaded: bool) -> None:
    profile = demo_site.profile("loaded" if loaded else "empty")
    r = plan(demo_site.terrain, start, goal, profile, PlanOptions(algorithm="improved"))
    assert r.speed_limits_mps is not None  # the demo's roads
    lt = leg_times(r.waypoints, profile, r.speed_limits_mps)
    assert abs(lt.total_s - r.eta_s) <= 0.005 * r.eta_s
    assert lt.length_m == pytest.approx(r.length_m, rel=1e-9)


def test_speed_limits_cap_each_step_and_none_means_no_limit() -> None:
    """Each step at min(slope speed, its limit); the oracle is the step length over that speed."""
    p = VehicleProfile()
    pts = [(0.0, 0.0, 0.0), (100.0, 0.0, 0.0), (200.0, 0.0, 8.0), (300.0, 0.0, 8.0)]
    lt = leg_times(pts, p, [5.0, None, 20.0])
    v_ramp = p.v0_mps / (1 + 0.08 / p.rolling_resistance)
    assert lt.speed_mps.tolist() == pytest.approx([5.0, v_ramp, p.v0_mps])
    assert lt.total_s == pytest.approx(100 / 5.0 + np.hypot(100, 8) / v_ramp + 100 / p.v0_mps)
    assert leg_times(pts, p, [None, None, None]).total_s == pytest.approx(leg_times(pts, p).total_s)
    with pytest.raises(ValueError, match="one positive number per step"):
        leg_times(pts, p, [5.0, 5.0])
    with pytest.raises(ValueError, match="one positive number per step"):
        leg_times(pts, p, [5.0, 0.0, 1.0])
