"""Acceleration and braking along a route: the time-optimal speed profile under per-step caps.

A route is driven step by step: step ``k`` has length ``L_k`` and a cruise speed
``V_k`` (the slope speed of eq. 5 capped by the road's limit, see
:meth:`planner.vehicle.VehicleProfile.speed_mps`). A truck speeds up at no more
than ``a`` (m/s²), brakes at no more than ``b``, starts at ``v_start`` and
ends at ``v_end`` (0 and 0: from standstill to standstill, as a leg between a
shovel and a dump is driven). Its fastest motion is the classic two-pass profile:
at each step boundary the speed is the least of the caps on both sides, what
it can reach accelerating from the start, and what lets it brake in time for
everything ahead; inside a step it accelerates to the step's peak, cruises and
brakes (a trapezoid, or a triangle on a short step).

In squared speeds ``s = v²`` both passes are prefix minima, so they run as
:func:`numpy.minimum.accumulate`:

- forward: ``U_j = min_{i <= j} (C_i + 2 a (x_j - x_i))``,
- backward: ``W_j = min_{i >= j} (U_i + 2 b (x_i - x_j))``,

with ``C`` the boundary caps and ``x`` the distance along the route.

Caveats: ``a`` and ``b`` are constant per profile (the real limit falls with
speed and grade: engine power, retarder); the planner's search minimises the
cruise time (eq. 6), and the stop-and-go time is added to the route it found,
not optimised. ``inf`` for ``a`` or ``b`` means no limit: the cruise model,
``sum L_k / V_k``. A start speed the truck cannot brake from in time
(``v_start² > W_0``) is lowered to what it can (:attr:`SpeedProfile.v_in` ``[0]``
says so): a hard stop, which callers count.

>>> p = speed_profile([100.0], [10.0], 0.5, 1.0)
>>> round(float(p.v_peak[0]), 3), round(p.total_s, 3)  # too short for 10 m/s: a triangle
(8.165, 24.495)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from planner.vehicle import VehicleProfile

__all__ = ["FLAT_EPS_M", "SpeedProfile", "route_drive_s", "speed_profile", "steps_of"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SpeedProfile:
    """Per step: entry, peak and exit speed, and the time and distance of its three phases.

    Every array has one entry a step. In step ``k`` the truck accelerates from
    ``v_in[k]`` to ``v_peak[k]`` for ``t_acc[k]`` seconds over ``d_acc[k]``
    metres, cruises ``d_cruise[k]`` metres in ``t_cruise[k]``, and brakes to
    ``v_out[k]`` in ``t_brake[k]`` (``v_out[k] == v_in[k + 1]``); ``step_s`` is
    the sum of the three times.
    """

    accel_mps2: float
    brake_mps2: float
    v_in: F64
    v_peak: F64
    v_out: F64
    t_acc: F64
    t_cruise: F64
    t_brake: F64
    d_acc: F64
    d_cruise: F64
    step_s: F64

    @property
    def total_s(self) -> float:
        return float(self.step_s.sum())


def _prefix_min_forward(caps: F64, x: F64, rate: float) -> F64:
    if math.isinf(rate):
        return caps
    return np.asarray(np.minimum.accumulate(caps - 2.0 * rate * x) + 2.0 * rate * x)


def _prefix_min_backward(caps: F64, x: F64, rate: float) -> F64:
    if math.isinf(rate):
        return caps
    back = np.minimum.accumulate((caps + 2.0 * rate * x)[::-1])[::-1]
    return np.asarray(back - 2.0 * rate * x)


def speed_profile(step_m: ArrayLike, cruise_mps: ArrayLike, accel_mps2: float,
                  brake_mps2: float, v_start: float = 0.0, v_end: float = 0.0) -> SpeedProfile:
    """The fastest motion over steps of ``step_m`` metres capped at ``cruise_mps`` each.

    Parameters
    ----------
    step_m, cruise_mps
        One entry a step: length (>= 0; a zero-length step costs nothing) and
        cruise speed (> 0).
    accel_mps2, brake_mps2
        The largest acceleration and deceleration, > 0 (``inf``: no limit).
    v_start, v_end
        The speed at the first and the last point (each capped by the step beside it).

    Raises
    ------
    ValueError
        For arrays of different lengths, negative lengths, speeds or rates not
        positive.
    """
    length = np.asarray(step_m, dtype=np.float64).reshape(-1)
    cruise = np.asarray(cruise_mps, dtype=np.float64).reshape(-1)
    a, b = float(accel_mps2), float(brake_mps2)
    if length.shape != cruise.shape:
        raise ValueError(f"one cruise speed a step: {len(cruise)} speeds for {len(length)} steps")
    if (length < 0).any() or not (cruise > 0).all() or not (a > 0 and b > 0):
        raise ValueError("step lengths must be >= 0, speeds and rates > 0")
    if not (v_start >= 0 and v_end >= 0):
        raise ValueError("start and end speeds must be >= 0")
    n = len(length)
    x = np.concatenate([[0.0], np.cumsum(length)])
    sq = cruise * cruise
    caps = np.empty(n + 1)
    caps[1:n] = np.minimum(sq[:-1], sq[1:])
    caps[0] = min(v_start * v_start, sq[0]) if n else v_start * v_start
    caps[n] = min(v_end * v_end, sq[-1]) if n else v_end * v_end
    node = _prefix_min_backward(_prefix_min_forward(caps, x, a), x, b)
    node = np.maximum(node, 0.0)
    u2, w2 = node[:-1], node[1:]
    if math.isinf(a) and math.isinf(b):
        peak2 = sq
    elif math.isinf(a):
        peak2 = np.minimum(sq, w2 + 2.0 * b * length)
    elif math.isinf(b):
        peak2 = np.minimum(sq, u2 + 2.0 * a * length)
    else:
        peak2 = np.minimum(sq, (2.0 * a * b * length + b * u2 + a * w2) / (a + b))
    peak2 = np.maximum(peak2, np.maximum(u2, w2))  # rounding only: the passes make it so
    u, w, peak = np.sqrt(u2), np.sqrt(w2), np.sqrt(peak2)
    t_acc = np.zeros(n) if math.isinf(a) else (peak - u) / a
    d_acc = np.zeros(n) if math.isinf(a) else (peak2 - u2) / (2.0 * a)
    t_brake = np.zeros(n) if math.isinf(b) else (peak - w) / b
    d_brake = np.zeros(n) if math.isinf(b) else (peak2 - w2) / (2.0 * b)
    d_cruise = np.maximum(length - d_acc - d_brake, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cruise = np.where(d_cruise > 0, d_cruise / np.where(peak > 0, peak, 1.0), 0.0)
    step_s = t_acc + t_cruise + t_brake
    arrays = (u, peak, w, t_acc, t_cruise, t_brake, d_acc, d_cruise, step_s)
    for arr in arrays:
        arr.setflags(write=False)
    return SpeedProfile(a, b, *arrays)



FLAT_EPS_M = 1e-9
"""A step with less horizontal extent than this (metres) has grade 0."""


def steps_of(points: ArrayLike) -> tuple[F64, F64]:
    """``(step_m, grade)`` of a polyline of ``(x, y, z)`` rows: 3-D step lengths
    ``sqrt(h² + dz²)`` and grades ``dz / h`` (METHOD.md eq. 3; 0 where ``h`` is
    under 1 nm: repeated points, or a vertical jump no grid route has)."""
    pts = np.asarray(points, dtype=np.float64)
    d = np.diff(pts, axis=0)
    horiz = np.hypot(d[:, 0], d[:, 1])
    step = np.sqrt(horiz * horiz + d[:, 2] * d[:, 2])
    flat = horiz < FLAT_EPS_M
    grade = np.where(flat, 0.0, d[:, 2] / np.where(flat, 1.0, horiz))
    return step, grade


def route_drive_s(points: ArrayLike, profile: VehicleProfile,
                  speed_limits_mps: ArrayLike | None = None) -> float:
    """Seconds to drive a polyline from standstill to standstill with ``profile``: its
    slope speeds capped by the limits (``inf`` or None: none), then
    :func:`speed_profile` with the profile's acceleration and braking. The
    simulation's :func:`fleet_sim.kinematics.leg_times` gives the same total."""
    step, grade = steps_of(points)
    cap = None if speed_limits_mps is None else np.asarray(speed_limits_mps, dtype=np.float64)
    cruise = np.asarray(profile.speed_mps(grade, cap), dtype=np.float64).reshape(-1)
    return speed_profile(step, cruise, profile.acceleration_mps2, profile.brake_mps2).total_s
