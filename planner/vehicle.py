"""Vehicle profile and the paper's slope-speed model (METHOD.md, eq. 3-6).

- slope of a move: ``i = dz / L`` (eq. 3), ``L`` the horizontal distance;
- level speed: ``v0 = min(eta * P / (m * g * f), v_max)`` (eq. 4 at i = 0, capped);
- speed on a slope: ``v_i = v0 / (1 + |i| / f)`` (eq. 5, slowed alike uphill and
  downhill);
- cost of a step: ``(1 + |i| / f) * O`` with ``O`` the 3-D step length (eq. 6),
  so ``cost = v0 * travel time``: the planner minimises travel time, and
  ``eta_s = cost / v0`` agrees with the sum of ``O / v_i`` over the steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner.errors import InvalidOptions

__all__ = ["G", "VehicleProfile", "step_factor"]

G = 9.81
"""Gravitational acceleration, m/s² (the paper's value)."""


@dataclass(frozen=True)
class VehicleProfile:
    """A haul truck in one load state.

    Parameters
    ----------
    name
        Label (``"loaded"``, ``"empty"`` or a site's own).
    empty_mass_kg, payload_kg
        Empty operating mass and rated payload.
    power_w
        Net engine output power P (W) in eq. 4.
    efficiency
        Total transmission efficiency eta in eq. 4.
    rolling_resistance
        Rolling-resistance coefficient f.
    top_speed_mps
        Speed cap v_max on level ground.
    grade_limit
        Largest drivable |slope| as a fraction (0.15 = 15 %, the paper's ref. [21]);
        steeper moves are impassable.
    loaded
        Whether the payload is aboard (mass ``empty + payload``) or not.
    turning_radius_m
        The tightest turn the truck can steer (centre of the path), metres; a
        drivable route (:mod:`planner.drivable`) turns no tighter, or says where.
    accel_mps2
        The largest acceleration of the truck empty (m/s², ``inf``: none); laden it
        is smaller by the mass ratio (the same tractive force moves more mass):
        :attr:`acceleration_mps2`.
    brake_mps2
        The deceleration the truck plans with (service brake and retarder, m/s²,
        ``inf``: none), laden or not.

    Notes
    -----
    The defaults describe a ~220 t class rigid-frame haul truck, rounded from
    public spec sheets (Caterpillar 793F: 227 t nominal payload, ~390 t gross
    machine mass, ~1.8 MW net power, 60 km/h top speed; the Komatsu 830E is
    similar). ``accel_mps2 = 0.5`` gives a laden truck 0.21 m/s² (0 to 30 km/h in
    about 40 s); ``brake_mps2 = 1.0`` is a comfortable service stop (haul-road
    stopping-distance rules assume 1.5 to 2.5 m/s² for emergencies).
    ``efficiency = 0.85`` is a typical diesel-electric drive train;
    ``f = 0.03`` a well-kept haul road (the Caterpillar Performance Handbook
    gives 2 to 4 %). With these values a loaded truck reaches ~13.7 m/s on the
    level (below the cap) and ~3.7 m/s on an 8 % ramp; an empty one is capped
    at 16.7 m/s on the level.

    >>> p = VehicleProfile()
    >>> round(p.v0_mps, 2), round(p.speed_mps(0.08), 2), round(p.empty().v0_mps, 2)
    (13.68, 3.73, 16.67)
    """

    name: str = "loaded"
    empty_mass_kg: float = 160_000.0
    payload_kg: float = 220_000.0
    power_w: float = 1_800_000.0
    efficiency: float = 0.85
    rolling_resistance: float = 0.03
    top_speed_mps: float = 60.0 / 3.6
    grade_limit: float = 0.15
    loaded: bool = True
    turning_radius_m: float = 15.0
    accel_mps2: float = 0.5
    brake_mps2: float = 1.0

    def __post_init__(self) -> None:
        positive = ("empty_mass_kg", "power_w", "efficiency", "rolling_resistance",
                    "top_speed_mps", "grade_limit", "turning_radius_m")
        for k in positive:
            v = getattr(self, k)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InvalidOptions(f"vehicle profile {k} must be a positive number, got {v!r}",
                                     field=k)
        for k in ("accel_mps2", "brake_mps2"):  # inf: no limit (the cruise model)
            v = getattr(self, k)
            if not (isinstance(v, int | float) and v > 0 and not math.isnan(v)):
                raise InvalidOptions(f"vehicle profile {k} must be a positive number or inf, "
                                     f"got {v!r}", field=k)
        if not (math.isfinite(self.payload_kg) and self.payload_kg >= 0):
            raise InvalidOptions(f"payload_kg must be >= 0, got {self.payload_kg!r}",
                                 field="payload_kg")
        if self.efficiency > 1:
            raise InvalidOptions(f"efficiency must be in (0, 1], got {self.efficiency}",
                                 field="efficiency")
        if self.grade_limit >= 1:
            raise InvalidOptions(f"grade_limit is a fraction (0.15 = 15 %), got "
                                 f"{self.grade_limit}", field="grade_limit")

    @property
    def mass_kg(self) -> float:
        return self.empty_mass_kg + (self.payload_kg if self.loaded else 0.0)

    @property
    def acceleration_mps2(self) -> float:
        """The largest acceleration in this load state: ``accel_mps2`` scaled by
        empty mass over mass."""
        return self.accel_mps2 * self.empty_mass_kg / self.mass_kg

    @property
    def v0_mps(self) -> float:
        """Level-ground speed, eq. 4 at i = 0, capped at ``top_speed_mps``."""
        v = self.efficiency * self.power_w / (self.mass_kg * G * self.rolling_resistance)
        return min(v, self.top_speed_mps)

    def speed_mps(self, grade: ArrayLike,
                  cap_mps: ArrayLike | None = None) -> NDArray[np.float64] | float:
        """Speed on a slope ``grade`` (fraction, signed), eq. 5, capped by ``cap_mps``.

        ``cap_mps`` is a road's speed limit in m/s (``inf``: none), a number or an
        array broadcast with ``grade``: the one speed rule of planner ETAs and
        the simulation. No grade-limit check.

        >>> p = VehicleProfile()
        >>> round(p.speed_mps(0.0), 2), round(p.speed_mps(0.0, 12.5), 2)
        (13.68, 12.5)
        """
        g = np.abs(np.asarray(grade, dtype=np.float64))
        v = self.v0_mps / (1.0 + g / self.rolling_resistance)
        if cap_mps is not None:
            v = np.minimum(v, np.asarray(cap_mps, dtype=np.float64))
        return float(v) if v.ndim == 0 else v

    def empty(self) -> VehicleProfile:
        """The same truck without payload, named ``empty``."""
        return replace(self, loaded=False, name="empty")

    def laden(self) -> VehicleProfile:
        """The same truck with its payload, named ``loaded``."""
        return replace(self, loaded=True, name="loaded")

    def as_dict(self) -> dict[str, float | str | bool]:
        """Every parameter, plus the derived mass and level speed (for reports)."""
        return {"name": self.name, "empty_mass_kg": self.empty_mass_kg,
                "payload_kg": self.payload_kg, "power_w": self.power_w,
                "efficiency": self.efficiency, "rolling_resistance": self.rolling_resistance,
                "top_speed_mps": self.top_speed_mps, "grade_limit": self.grade_limit,
                "loaded": self.loaded, "turning_radius_m": self.turning_radius_m,
                "accel_mps2": self.accel_mps2, "brake_mps2": self.brake_mps2,
                "mass_kg": self.mass_kg, "v0_mps": self.v0_mps,
                "acceleration_mps2": self.acceleration_mps2}


def step_factor(grade: ArrayLike, rolling_resistance: float) -> NDArray[np.float64]:
    """The slope factor ``1 + |i| / f`` of eq. 6 (cost per metre of 3-D length)."""
    return 1.0 + np.abs(np.asarray(grade, dtype=np.float64)) / rolling_resistance
