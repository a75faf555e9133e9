"""Kinematics of a truck on a route: the planner's slope-speed model, step by step.

One physics model for planner and sim: a step from waypoint ``k`` to ``k + 1``
has 3-D length ``O = sqrt(h² + dz²)`` (``h`` the horizontal distance), grade
``i = dz / h`` (METHOD.md eq. 3) and is driven at the constant speed
``v_i = profile.speed_mps(i, cap)`` (eq. 4-5, capped by the step's speed limit
where the route gives one: ``Route.speed_limits_mps``) of the truck's load state. Its duration
is ``O / v_i``; the sum over a planner route is the route's ``eta_s``
(:func:`planner.search.path_metrics` computes the same sum from the cells).

>>> from planner.vehicle import VehicleProfile
>>> lt = leg_times([(0, 0, 0), (5, 0, 0.4)], VehicleProfile())
>>> round(lt.total_s, 3), round(float(lt.speed_mps[0]), 3)
(1.344, 3.731)
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from planner.vehicle import VehicleProfile

__all__ = ["LegTimes", "leg_times"]

_FLAT_EPS_M = 1e-9


@dataclass(frozen=True)
class LegTimes:
    """Per-step timing of a sequence of waypoints for one vehicle profile.

    ``points`` is ``(n, 3)``; ``step_m``, ``grade``, ``speed_mps`` and ``step_s``
    have ``n - 1`` entries; ``cum_s`` and ``cum_m`` have ``n`` (0 first).
    Arrays are read-only.
    """

    points: NDArray[np.float64]
    step_m: NDArray[np.float64]
    grade: NDArray[np.float64]
    speed_mps: NDArray[np.float64]
    step_s: NDArray[np.float64]
    cum_s: NDArray[np.float64]
    cum_m: NDArray[np.float64]
    _cum_s: list[float] = field(init=False, repr=False, compare=False)
    _cum_m: list[float] = field(init=False, repr=False, compare=False)
    _pts: list[list[float]] = field(init=False, repr=False, compare=False)
    _speed: list[float] = field(init=False, repr=False, compare=False)
    _step_s: list[float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # plain-Python copies for :meth:`sample`, the per-state hot path (no numpy scalars)
        object.__setattr__(self, "_cum_s", self.cum_s.tolist())
        object.__setattr__(self, "_cum_m", self.cum_m.tolist())
        object.__setattr__(self, "_pts", self.points.tolist())
        object.__setattr__(self, "_speed", self.speed_mps.tolist())
        object.__setattr__(self, "_step_s", self.step_s.tolist())

    @property
    def total_s(self) -> float:
        return self._cum_s[-1]

    def sample(self, t: float) -> tuple[tuple[float, float, float], float, float]:
        """Position, speed and metres driven ``t`` seconds after the first waypoint.

        The same values as :meth:`at` and :meth:`distance_at` (to rounding),
        computed in one pass on Python floats: a truck's periodic state calls it.
        """
        cum, pts = self._cum_s, self._pts
        n = len(pts)
        if n == 1 or t >= cum[-1]:
            p = pts[-1]
            return (p[0], p[1], p[2]), 0.0, self._cum_m[-1]
        if t <= 0:
            p = pts[0]
            return (p[0], p[1], p[2]), self._speed[0], 0.0
        k = min(max(bisect_right(cum, t) - 1, 0), n - 2)
        dt = self._step_s[k]
        frac = (t - cum[k]) / dt if dt > 0 else 1.0
        a, b = pts[k], pts[k + 1]
        speed = self._speed[k]
        pos = (a[0] + frac * (b[0] - a[0]), a[1] + frac * (b[1] - a[1]),
               a[2] + frac * (b[2] - a[2]))
        return pos, speed, self._cum_m[k] + speed * (t - cum[k])

    @property
    def length_m(self) -> float:
        return self._cum_m[-1]

    def at(self, t: float) -> tuple[tuple[float, float, float], float, int]:
        """Position, speed and step index ``t`` seconds after the first waypoint.

        The position is interpolated linearly inside the step; before 0 it is the
        first waypoint, at or after :attr:`total_s` the last one (speed 0).
        """
        n = len(self.points)
        if n == 1 or t >= self.total_s:
            p = self.points[-1]
            return (float(p[0]), float(p[1]), float(p[2])), 0.0, max(n - 2, 0)
        if t <= 0:
            k = 0
            frac = 0.0
        else:
            k = int(np.searchsorted(self.cum_s, t, side="right")) - 1
            k = min(max(k, 0), n - 2)
            dt = self.step_s[k]
            frac = (t - self.cum_s[k]) / dt if dt > 0 else 1.0
        p = self.points[k] + frac * (self.points[k + 1] - self.points[k])
        return (float(p[0]), float(p[1]), float(p[2])), float(self.speed_mps[k]), k

    def time_at(self, d: float) -> float:
        """Seconds after the first waypoint at which ``d`` metres are driven (the inverse of
        :meth:`distance_at`, clamped to the leg)."""
        cum_m = self._cum_m
        if d <= 0 or len(cum_m) == 1:
            return 0.0
        if d >= cum_m[-1]:
            return self._cum_s[-1]
        k = min(max(bisect_right(cum_m, d) - 1, 0), len(cum_m) - 2)
        speed = self._speed[k]
        return self._cum_s[k] + ((d - cum_m[k]) / speed if speed > 0 else 0.0)

    def distance_at(self, t: float) -> float:
        """Metres driven ``t`` seconds after the first waypoint (3-D, clamped to the leg)."""
        if len(self.points) == 1 or t >= self.total_s:
            return self.length_m
        if t <= 0:
            return 0.0
        _, speed, k = self.at(t)
        return float(self.cum_m[k] + speed * (t - self.cum_s[k]))


def leg_times(waypoints: Sequence[Sequence[float]] | NDArray[np.float64],
              profile: VehicleProfile,
              speed_limits_mps: Sequence[float | None] | None = None) -> LegTimes:
    """Step lengths, grades, speeds and durations of driving ``waypoints`` with ``profile``.

    Parameters
    ----------
    waypoints
        World ``(x, y, z)`` points in metres, at least one.
    profile
        The truck in its load state (``VehicleProfile().laden()`` / ``.empty()``).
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
    pts.setflags(write=False)
    d = np.diff(pts, axis=0)
    horiz = np.hypot(d[:, 0], d[:, 1])
    step = np.sqrt(horiz * horiz + d[:, 2] * d[:, 2])
    flat = horiz < _FLAT_EPS_M
    grade = np.where(flat, 0.0, d[:, 2] / np.where(flat, 1.0, horiz))
    cap = None
    if speed_limits_mps is not None:
        cap = np.array([np.inf if v is None else v for v in speed_limits_mps], dtype=np.float64)
        if cap.shape != grade.shape or not (cap > 0).all():
            raise ValueError(f"speed limits are one positive number per step ({len(grade)}), "
                             f"got {len(cap)}")
    speed = np.asarray(profile.speed_mps(grade, cap), dtype=np.float64).reshape(-1)
    step_s = step / speed
    cum_s = np.concatenate([[0.0], np.cumsum(step_s)])
    cum_m = np.concatenate([[0.0], np.cumsum(step)])
    for a in (step, grade, speed, step_s, cum_s, cum_m):
        a.setflags(write=False)
    return LegTimes(points=pts, step_m=step, grade=grade, speed_mps=speed, step_s=step_s,
                    cum_s=cum_s, cum_m=cum_m)
