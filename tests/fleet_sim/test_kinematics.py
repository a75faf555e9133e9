"""Kinematics: hand-computed ramp times (cruise model), hand-computed trapezoids and a
time-stepped truck (acceleration and braking), and planner routes' ETAs reproduced."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fleet_sim.kinematics import leg_times
from planner.answer import answer
from planner.search import PlanOptions
from planner.vehicle import G, VehicleProfile

CRUISE = VehicleProfile(accel_mps2=math.inf, brake_mps2=math.inf)
"""No acceleration or braking limit: each step at its cruise speed (the paper's model)."""


def ramp(steps: int, step_h: float, grade: float) -> list[tuple[float, float, float]]:
    return [(i * step_h, 0.0, i * step_h * grade) for i in range(steps + 1)]


@pytest.mark.parametrize("loaded", [True, False])
def test_straight_ramp_matches_hand_computation(loaded: bool) -> None:
    p = CRUISE.laden() if loaded else CRUISE.empty()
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
    p = CRUISE.empty()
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
    """The sim drives a published route in its planned ETA (with acceleration and braking),
    and without the limits in the search's cruise ETA."""
    profile = demo_site.profile("loaded" if loaded else "empty")
    r = answer(demo_site.terrain, start, goal, profile, PlanOptions(algorithm="improved"))
    assert r.speed_limits_mps is not None  # the demo's roads
    lt = leg_times(r.waypoints, profile, r.speed_limits_mps)
    assert r.drive_eta_s is not None and r.drive_eta_s > r.eta_s
    assert lt.total_s == pytest.approx(r.drive_eta_s, rel=1e-9)
    assert lt.length_m == pytest.approx(r.length_m, rel=1e-9)
    cruise = leg_times(r.waypoints, replace(profile, accel_mps2=math.inf, brake_mps2=math.inf),
                       r.speed_limits_mps)
    assert cruise.total_s == pytest.approx(r.eta_s, rel=1e-9)


def test_speed_limits_cap_each_step_and_none_means_no_limit() -> None:
    """Each step at min(slope speed, its limit); the oracle is the step length over that speed."""
    p = CRUISE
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


def _profile(accel: float, brake: float) -> VehicleProfile:
    """A truck whose acceleration empty is ``accel`` (so ``.empty()`` accelerates at it)."""
    return VehicleProfile(accel_mps2=accel, brake_mps2=brake).empty()


def test_trapezoid_and_step_down_by_hand() -> None:
    """Hand computation: 0 -> 10 m/s at 0.5 m/s² is 20 s over 100 m; 10 -> 0 at 1 m/s² is
    10 s over 50 m; 10 -> 5 m/s is 5 s over 37.5 m; 5 -> 0 is 5 s over 12.5 m."""
    p = _profile(0.5, 1.0)
    flat = [(0.0, 0.0, 0.0), (1000.0, 0.0, 0.0)]
    lt = leg_times(flat, p, [10.0])
    assert lt.total_s == pytest.approx(20 + 850 / 10 + 10, rel=1e-12)
    two = [(0.0, 0.0, 0.0), (500.0, 0.0, 0.0), (1000.0, 0.0, 0.0)]
    lt2 = leg_times(two, p, [10.0, 5.0])
    assert lt2.total_s == pytest.approx(20 + 362.5 / 10 + 5 + 487.5 / 5 + 5, rel=1e-12)
    # a short step never reaches its cap: a triangle, v_peak² = 2ab L / (a + b)
    short = leg_times([(0.0, 0.0, 0.0), (60.0, 0.0, 0.0)], p, [10.0])
    peak = math.sqrt(2 * 0.5 * 1.0 * 60 / 1.5)
    assert short.total_s == pytest.approx(peak / 0.5 + peak / 1.0, rel=1e-12)
    # sampled: at rest at both ends, at the cap in the middle, the distance inverted
    assert lt.sample(0.0)[1] == 0.0 and lt.sample(lt.total_s)[1] == 0.0
    assert lt.sample(10.0)[1] == pytest.approx(5.0) and lt.sample(10.0)[2] == pytest.approx(25)
    assert lt.sample(60.0)[1] == pytest.approx(10.0)
    for d in (1.0, 25.0, 100.0, 500.0, 960.0, 999.9):
        assert lt.distance_at(lt.time_at(d)) == pytest.approx(d, abs=1e-6)


def _time_stepped(step_m: list[float], cap: list[float], a: float, b: float,
                  dt: float = 0.002) -> float:
    """An independent oracle: a truck stepped in time, accelerating at ``a`` unless the
    speed it may have where it is (the cap here, and every cap ahead and the stop at the
    end reachable braking at ``b``) says brake. Converges (from below) to the fastest motion
    as dt -> 0."""
    ends = np.cumsum(step_m)
    starts = ends - np.asarray(step_m)
    total = float(ends[-1])
    # the speed allowed at x: min over the caps ahead of sqrt(cap² + 2 b (start_k - x))
    x, v, t = 0.0, 0.0, 0.0
    while x < total - 1e-6 and t < 1e5:
        here = int(np.searchsorted(ends, x, side="right"))
        ahead = np.sqrt(np.square(cap[here:]) + 2 * b * np.maximum(starts[here:] - x, 0.0))
        allowed = min(float(ahead.min()), math.sqrt(2 * b * max(total - x, 0.0)))
        v_next = min(v + a * dt, allowed) if v <= allowed else max(v - b * dt, allowed)
        x += 0.5 * (v + v_next) * dt
        v, t = v_next, t + dt
        if v <= 1e-9 and total - x < 1e-3:
            break
    return t


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_motion_matches_a_time_stepped_truck(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 8
    step = rng.uniform(10.0, 120.0, n).tolist()
    cap = rng.uniform(3.0, 14.0, n).tolist()
    a, b = float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.6, 1.5))
    pts = [(0.0, 0.0, 0.0)]
    for s_ in step:
        pts.append((pts[-1][0] + s_, 0.0, 0.0))
    lt = leg_times(pts, _profile(a, b), cap)
    # the stepped truck overshoots the braking curve by up to a tick: slightly faster
    stepped = _time_stepped(step, cap, a, b)
    assert stepped <= lt.total_s <= stepped * 1.005
    # the sampled motion keeps the caps and the limits
    ts = np.linspace(0.0, lt.total_s, 4001)
    samples = [lt.sample(float(t)) for t in ts]
    dist = np.array([s_[2] for s_ in samples])
    speed = np.array([s_[1] for s_ in samples])
    assert (np.diff(dist) >= -1e-9).all()
    k = np.minimum(np.searchsorted(np.cumsum(step), dist, side="right"), n - 1)
    assert (speed <= np.asarray(cap)[k] + 1e-9).all()
    dv = np.diff(speed) / np.diff(ts)
    assert dv.max() <= a + 1e-6 and dv.min() >= -b - 1e-6


def test_part_from_speed_to_a_stop_continues_the_motion() -> None:
    """A part from 0 at rest to the end is the leg; a part started where and as fast as the
    truck is (able to brake in time) reaches the stop; one that cannot is a hard stop."""
    p = _profile(0.5, 1.0)
    pts = [(0.0, 0.0, 0.0), (300.0, 0.0, 0.0), (300.0, 400.0, 0.0), (600.0, 400.0, 0.0)]
    lt = leg_times(pts, p, [10.0, 6.0, 12.0])
    whole = lt.part(0.0, 0.0, lt.length_m)
    assert whole.total_s == pytest.approx(lt.total_s, rel=1e-12)
    assert whole.length_m == pytest.approx(lt.length_m)
    _, v, d = lt.sample(40.0)  # under way, then cleared to 650 m only
    rest = lt.part(d, v, 650.0)
    assert rest.motion.v_in[0] == pytest.approx(v)
    assert rest.points[0] == pytest.approx(lt.point_at(d))
    assert rest.points[-1] == pytest.approx((300.0, 350.0, 0.0))
    assert rest.length_m == pytest.approx(650.0 - d)
    assert rest.sample(rest.total_s)[1] == 0.0
    hard = lt.part(d, v, d + 1.0)  # 1 m to stop from ~v: not possible at 1 m/s²
    assert hard.motion.v_in[0] < v
    standing = lt.part(200.0, 0.0, 200.0)
    assert standing.total_s == 0.0 and standing.points[0] == pytest.approx((200.0, 0.0, 0.0))
