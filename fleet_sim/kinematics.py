"""Kinematics of a truck on a route: the planner's slope-speed model with acceleration and braking.

One physics model for planner and sim: a step from waypoint ``k`` to ``k + 1``
has 3-D length ``O = sqrt(h² + dz²)`` (``h`` the horizontal distance), grade
``i = dz / h`` (METHOD.md eq. 3) and a cruise speed
``V_k = profile.speed_mps(i, cap)`` (eq. 4-5, capped by the step's speed limit
where the route gives one: ``Route.speed_limits_mps``) of the truck's load
state. The truck drives the fastest motion under those caps with the profile's
acceleration and braking limits (:func:`planner.motion.speed_profile`): from
standstill to standstill over a leg, so a leg's total is the route's planned
``eta_s`` (:func:`planner.motion.route_drive_s`). With no limits (``inf``) it is the
cruise model: the sum of ``O / V_k``. :meth:`LegTimes.part` is the motion over a
stretch of the leg from a given speed to a stop (a truck driving to the end of
its clearance).

>>> from planner.vehicle import VehicleProfile
>>> lt = leg_times([(0, 0, 0), (5, 0, 0.4)], VehicleProfile(accel_mps2=math.inf,
...                                                          brake_mps2=math.inf))
>>> round(lt.total_s, 3), round(float(lt.speed_mps[0]), 3)
(1.344, 3.731)
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from planner.motion import SpeedProfile, speed_profile, steps_of
from planner.vehicle import VehicleProfile

__all__ = ["LegTimes", "leg_times"]


@dataclass(frozen=True)
class LegTimes:
    """Per-step timing of a sequence of waypoints for one vehicle profile.

    ``points`` is ``(n, 3)``; ``step_m``, ``grade``, ``speed_mps`` (the cruise
    speed, the cap of the step) and ``step_s`` have ``n - 1`` entries; ``cum_s`` and
    ``cum_m`` have ``n`` (0 first); ``motion`` is the speed profile inside each
    step (:class:`planner.motion.SpeedProfile`). Arrays are read-only.
    """

    points: NDArray[np.float64]
    step_m: NDArray[np.float64]
    grade: NDArray[np.float64]
    speed_mps: NDArray[np.float64]
    motion: SpeedProfile
    cum_s: NDArray[np.float64] = field(init=False)
    cum_m: NDArray[np.float64] = field(init=False)
    _cum_s: list[float] = field(init=False, repr=False, compare=False)
    _cum_m: list[float] = field(init=False, repr=False, compare=False)
    _pts: list[list[float]] = field(init=False, repr=False, compare=False)
    _phases: list[tuple[float, ...]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        m = self.motion
        cum_s = np.concatenate([[0.0], np.cumsum(m.step_s)])
        cum_m = np.concatenate([[0.0], np.cumsum(self.step_m)])
        for a in (cum_s, cum_m):
            a.setflags(write=False)
        set_ = object.__setattr__
        set_(self, "cum_s", cum_s)
        set_(self, "cum_m", cum_m)
        # plain-Python copies for the per-state hot path (no numpy scalars)
        set_(self, "_cum_s", cum_s.tolist())
        set_(self, "_cum_m", cum_m.tolist())
        set_(self, "_pts", self.points.tolist())
        set_(self, "_phases", list(zip(m.v_in.tolist(), m.v_peak.tolist(), m.v_out.tolist(),
                                       m.t_acc.tolist(), m.t_cruise.tolist(),
                                       m.t_brake.tolist(), m.d_acc.tolist(),
                                       m.d_cruise.tolist(), self.step_m.tolist(),
                                       strict=True)))

    @property
    def step_s(self) -> NDArray[np.float64]:
        return self.motion.step_s

    @property
    def total_s(self) -> float:
        return self._cum_s[-1]

    @property
    def length_m(self) -> float:
        return self._cum_m[-1]

    def _in_step(self, k: int, dt: float) -> tuple[float, float]:
        """Metres into step ``k`` and speed, ``dt`` seconds after entering it."""
        u, peak, w, ta, tc, tb, da, dc, length = self._phases[k]
        a, b = self.motion.accel_mps2, self.motion.brake_mps2
        if dt < ta:
            return u * dt + 0.5 * a * dt * dt, u + a * dt
        dt -= ta
        if dt < tc:
            return da + peak * dt, peak
        dt -= tc
        if dt < tb:
            return min(length, da + dc + peak * dt - 0.5 * b * dt * dt), peak - b * dt
        return length, w

    def _time_in_step(self, k: int, x: float) -> float:
        """Seconds after entering step ``k`` at which ``x`` metres of it are driven."""
        u, peak, _, ta, tc, tb, da, dc, _ = self._phases[k]
        a, b = self.motion.accel_mps2, self.motion.brake_mps2
        if x < da:
            return (math.sqrt(u * u + 2.0 * a * x) - u) / a
        if x < da + dc or tb <= 0:
            return ta + ((x - da) / peak if peak > 0 else 0.0)
        x -= da + dc
        return ta + tc + min(tb, (peak - math.sqrt(max(peak * peak - 2.0 * b * x, 0.0))) / b)

    def sample(self, t: float) -> tuple[tuple[float, float, float], float, float]:
        """Position, speed and metres driven ``t`` seconds after the first waypoint.

        Before 0: the first waypoint; at or after :attr:`total_s`: the last one, at
        rest (or at the leg's end speed in the step's last instant).
        """
        cum, pts = self._cum_s, self._pts
        n = len(pts)
        if n == 1 or t >= cum[-1]:
            p = pts[-1]
            return (p[0], p[1], p[2]), 0.0, self._cum_m[-1]
        if t <= 0:
            p = pts[0]
            return (p[0], p[1], p[2]), self._phases[0][0], 0.0
        k = min(max(bisect_right(cum, t) - 1, 0), n - 2)
        x, speed = self._in_step(k, t - cum[k])
        length = self._phases[k][8]
        frac = x / length if length > 0 else 1.0
        a, b = pts[k], pts[k + 1]
        pos = (a[0] + frac * (b[0] - a[0]), a[1] + frac * (b[1] - a[1]),
               a[2] + frac * (b[2] - a[2]))
        return pos, speed, self._cum_m[k] + x

    def at(self, t: float) -> tuple[tuple[float, float, float], float, int]:
        """Position, speed and step index ``t`` seconds after the first waypoint."""
        pos, speed, _ = self.sample(t)
        n = len(self._pts)
        if n == 1 or t >= self.total_s:
            return pos, 0.0, max(n - 2, 0)
        k = min(max(bisect_right(self._cum_s, t) - 1, 0), n - 2) if t > 0 else 0
        return pos, speed, k

    def time_at(self, d: float) -> float:
        """Seconds after the first waypoint at which ``d`` metres are driven (the inverse of
        :meth:`distance_at`, clamped to the leg)."""
        cum_m = self._cum_m
        if d <= 0 or len(cum_m) == 1:
            return 0.0
        if d >= cum_m[-1]:
            return self._cum_s[-1]
        k = min(max(bisect_right(cum_m, d) - 1, 0), len(cum_m) - 2)
        return self._cum_s[k] + self._time_in_step(k, d - cum_m[k])

    def distance_at(self, t: float) -> float:
        """Metres driven ``t`` seconds after the first waypoint (3-D, clamped to the leg)."""
        return self.sample(t)[2]

    def point_at(self, d: float) -> tuple[float, float, float]:
        """The point ``d`` metres along (clamped to the leg)."""
        cum_m, pts = self._cum_m, self._pts
        if d <= 0 or len(pts) == 1:
            p = pts[0]
        elif d >= cum_m[-1]:
            p = pts[-1]
        else:
            k = min(max(bisect_right(cum_m, d) - 1, 0), len(pts) - 2)
            length = cum_m[k + 1] - cum_m[k]
            f = (d - cum_m[k]) / length if length > 0 else 1.0
            a, b = pts[k], pts[k + 1]
            return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]))
        return (p[0], p[1], p[2])

    def part(self, start_m: float, v_start: float, stop_m: float) -> LegTimes:
        """The motion from ``start_m`` metres along, at ``v_start``, to a stop at ``stop_m``
        (both clamped to the leg, ``stop_m`` to at least ``start_m``): the same caps and
        limits on the stretch between. ``v_start`` the truck cannot brake from in time
        is lowered (``part(...).motion.v_in[0]`` says to what: a hard stop)."""
        length = self.length_m
        start = min(max(start_m, 0.0), length)
        stop = min(max(stop_m, start), length)
        m = self.motion
        if stop - start <= 1e-9 or len(self._pts) == 1:
            pts = np.array([self.point_at(start)])
            return _timed(pts, np.zeros(0), np.zeros(0), np.ones(0), m.accel_mps2,
                          m.brake_mps2, 0.0)
        cum_m = self._cum_m
        k0 = min(max(bisect_right(cum_m, start) - 1, 0), len(cum_m) - 2)
        k1 = max(min(bisect_left(cum_m, stop) - 1, len(cum_m) - 2), k0)
        pts = np.vstack([self.point_at(start), self.points[k0 + 1:k1 + 1], self.point_at(stop)])
        step, _ = steps_of(pts)
        return _timed(pts, step, self.grade[k0:k1 + 1], self.speed_mps[k0:k1 + 1],
                      m.accel_mps2, m.brake_mps2, v_start)


def _timed(pts: NDArray[np.float64], step: NDArray[np.float64], grade: NDArray[np.float64],
           cruise: NDArray[np.float64], accel: float, brake: float,
           v_start: float) -> LegTimes:
    for a in (pts, step, grade, cruise):
        a.setflags(write=False)
    return LegTimes(points=pts, step_m=step, grade=grade, speed_mps=cruise,
                    motion=speed_profile(step, cruise, accel, brake, v_start, 0.0))


def leg_times(waypoints: Sequence[Sequence[float]] | NDArray[np.float64],
              profile: VehicleProfile,
              speed_limits_mps: Sequence[float | None] | None = None, *,
              v_start: float = 0.0) -> LegTimes:
    """Step lengths, grades, cruise speeds and the motion of driving ``waypoints`` with
    ``profile`` from ``v_start`` (m/s) to a stop at the last one.

    Parameters
    ----------
    waypoints
        World ``(x, y, z)`` points in metres, at least one.
    profile
        The truck in its load state (``VehicleProfile().laden()`` / ``.empty()``): its
        slope speeds, :attr:`~planner.vehicle.VehicleProfile.acceleration_mps2` and
        ``brake_mps2``.
    speed_limits_mps
        The speed limit of each step (``n - 1`` values, None or ``inf``: none), as a
        route carries them; None: no limits.

    Raises
    ------
    ValueError
        For no waypoints, a shape other than ``(n, 3)``, non-finite values, or
        speed limits that are not one positive number (or None) per step.

    Notes
    -----
    A step with no horizontal extent (``h`` below 1 nm: two equal points, or a
    purely vertical jump, which a grid route never has) is given grade 0, so it
    costs its 3-D length at level speed; repeated points cost nothing. The
    grade limit is not checked: the planner has done that, and the sim drives
    whatever route it is given.
    """
    pts = np.array(waypoints, dtype=np.float64)
    if pts.size == 0:
        raise ValueError("a leg needs at least one waypoint")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"waypoints are (x, y, z) rows, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("waypoints must be finite")
    step, grade = steps_of(pts)
    cap = None
    if speed_limits_mps is not None:
        cap = np.array([np.inf if v is None else v for v in speed_limits_mps], dtype=np.float64)
        if cap.shape != grade.shape or not (cap > 0).all():
            raise ValueError(f"speed limits are one positive number per step ({len(grade)}), "
                             f"got {len(cap)}")
    speed = np.asarray(profile.speed_mps(grade, cap), dtype=np.float64).reshape(-1)
    return _timed(pts, step, grade, speed, profile.acceleration_mps2, profile.brake_mps2,
                  v_start)
