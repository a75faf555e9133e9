"""Seeded synthetic open pits: concentric benches, a spiral haul ramp, an undulating rim.

The generator makes a terrain in the spirit of the benchmark pit of
``shared/PERF.md``: a flat floor, concentric benches whose faces are far
steeper than the trucks' grade limit, one spiral haul ramp from the floor to
the rim at a constant grade (8.5 % by default), a gently undulating rim, a few
obstacle blobs, and named loading, dumping and parking locations. The floor
can be reached from the rim only by the ramp, so every floor-to-rim route must
use it; this is what makes the pit a useful planner benchmark.

Construction (all lengths in metres; ``E`` is the shorter side of the grid)::

    pit axis          grid centre
    rim radius        R = 0.38 E (top edge of the highest face)
    ramp width        W = 25 m, narrower on small grids, never under 3 cells
    ramp centreline   Archimedean spiral r(u) = r_a + r' u, u in [0, U],
                      U = turns * 2 pi (turns in [0.6, 0.92], no self-overlap),
                      r_a >= 0.12 E, r_b = R - W / 2
    ramp elevation    floor_z + ramp_grade * arclength(u), flat across the ramp
    wall              z_wall(r) = the ramp's elevation where the ramp's *outer
                      edge* is at radius r, stepped into benches of
                      bench_height_m with faces at face_angle_deg; a face
                      narrower than two cells is one clean jump instead

Each bench meets the ramp flush where the ramp's outer edge reaches the bench's
level (a small flat pad there guarantees the junction on coarse grids); the
inner edge of the ramp is a drop-off everywhere. The ramp has a short flat foot
on the floor and a flat head (landing) on the rim. The depth is a whole number
of benches: the number of turns is tuned so that ``ramp_grade * ramp length``
is a multiple of ``bench_height_m``. The foot radius ``r_a`` is large enough
that the ramp's inner edge, where the spiral is tightest, stays under 85 % of
the grade limit.

:func:`pit_roads` lays a haul-road layer (:mod:`planner.roads`) on a pit: the
ramp, rim roads, bench access roads and free zones about the locations, every
road along a drivable grid route; :func:`builtin_roads` is the built-in
sites' (their terrains stay road-free).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy import ndimage

from planner.errors import PlannerError, TerrainError
from planner.graph import move_graph
from planner.roads import FreeZone, Road, RoadLayer, apply_roads, cells_under
from planner.search import PlanOptions, plan
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = [
    "SITES",
    "ZONE_FACE",
    "ZONE_RAMP",
    "OpenPit",
    "build_open_pit",
    "builtin_pit",
    "builtin_roads",
    "builtin_terrain",
    "pit_roads",
]

ZONE_RAMP = -2
"""``OpenPit.zone`` code of a haul-ramp cell."""
ZONE_FACE = -1
"""``OpenPit.zone`` code of a cell on a bench face (neither flat bench nor ramp).

Only fine grids have face cells: a face narrower than two cells is drawn as a
jump between two benches.
"""

_TWO_PI = 2.0 * math.pi
_RIM_FRACTION = 0.38
_FLOOR_FRACTION = 0.12
_TURNS_NOMINAL = 0.85
_TURNS_RANGE = (0.6, 0.92)
_INNER_EDGE_SAFETY = 0.85  # the ramp's steepest move is kept under this share of the limit
_RIM_SLOPE_SHARE = 0.25  # rim undulations stay under this share of the grade limit
_RIM_AMPLITUDE_M = 3.0
_CHUNK_CELLS = 1 << 20
_MIN_FACE_CELLS = 2.0 * math.sqrt(2.0)  # benches higher than two diagonal steps at the limit

XY = tuple[float, float]


@dataclass(frozen=True, eq=False)
class OpenPit:
    """A synthetic open pit: the terrain plus what the generator knows about it.

    Parameters
    ----------
    terrain
        The terrain, with locations ``shovel-1`` (pit floor), ``shovel-2``,
        ``shovel-3`` (benches at two different levels), ``crusher``, ``dump-1``
        and ``park`` (rim); and, if asked for, ``shovel-4`` on (benches) and
        ``dump-2`` on (rim).
    ramp
        Read-only boolean mask of the haul-ramp cells, shape ``terrain.shape``.
    floor_z, rim_z
        Elevation of the flat pit floor and the nominal rim elevation (the rim
        undulates around it, but meets the ramp's top exactly at ``rim_z``).
    ramp_grade
        Grade of the ramp along its centreline (rise over horizontal arclength).
    bench_levels
        Elevations of the floor, each bench and the rim, ascending:
        ``bench_levels[0] == floor_z``, ``bench_levels[-1] == rim_z``.
    bench_height_m
        Height of every face (``bench_height_m`` asked for, unless the grid is
        too small for a whole number of such benches; see Notes of
        :func:`build_open_pit`).
    ramp_width_m
        Width of the ramp across its centreline.
    centre
        World ``(x, y)`` of the pit axis.
    floor_radius_m
        Radius of the flat floor (to the foot of the first face).
    rim_radius_m
        Radius of the top edge of the highest face.
    ramp_radii_m
        Radius of the ramp centreline at its foot and at its head.
    ramp_theta0
        World angle (radians, from +x towards +y) of the ramp's foot.
    ramp_turns
        Number of turns of the spiral (below 1, so it never overlaps itself).
    ramp_direction
        ``+1`` if the ramp climbs anticlockwise (towards +y from +x), ``-1`` if
        clockwise.
    ramp_length_m
        Horizontal length of the ramp centreline; ``rim_z - floor_z ==
        ramp_grade * ramp_length_m``.
    zone
        Read-only int16 array: ``0`` floor, ``k`` flat bench at
        ``bench_levels[k]``, ``len(bench_levels) - 1`` rim, :data:`ZONE_FACE`
        a face cell, :data:`ZONE_RAMP` a ramp cell. Obstacles keep the zone of
        the ground under them (see ``terrain.blocked``).

    Notes
    -----
    Equality is identity, as for :class:`~planner.terrain.Terrain`.

    Not every cell of a zone is reachable: where the ramp's edge meets a face,
    the digitisation leaves a few single flat cells pinched between the two,
    pockets no truck can enter. The named locations are never in one.
    """

    terrain: Terrain
    ramp: NDArray[np.bool_]
    floor_z: float
    rim_z: float
    ramp_grade: float
    bench_levels: tuple[float, ...]
    bench_height_m: float
    ramp_width_m: float
    centre: tuple[float, float]
    floor_radius_m: float
    rim_radius_m: float
    ramp_radii_m: tuple[float, float]
    ramp_theta0: float
    ramp_turns: float
    ramp_direction: int
    ramp_length_m: float
    zone: NDArray[np.int16] = field(repr=False)

    @property
    def depth_m(self) -> float:
        """``rim_z - floor_z``."""
        return self.rim_z - self.floor_z

    @property
    def n_benches(self) -> int:
        """Number of faces between floor and rim (benches above the floor, rim included)."""
        return len(self.bench_levels) - 1

    def ramp_centreline(self, step_m: float | None = None) -> NDArray[np.float64]:
        """World ``(x, y, z)`` samples of the ramp centreline, foot to head.

        Parameters
        ----------
        step_m
            Horizontal spacing of the samples along the centreline; default a
            quarter of a cell.

        Returns
        -------
        numpy.ndarray
            Shape ``(m, 3)``, float64. ``z`` is the design elevation; the
            terrain samples it at cell centres.
        """
        t = self.terrain
        step = float(step_m) if step_m is not None else 0.25 * min(t.cell_x, t.cell_y)
        if not (math.isfinite(step) and step > 0):
            raise TerrainError(f"step_m must be a positive number of metres, got {step_m!r}")
        r_a, r_b = self.ramp_radii_m
        u_end = self.ramp_turns * _TWO_PI
        rp = (r_b - r_a) / u_end
        m = max(2, math.ceil(self.ramp_length_m / step) + 1)
        s_target = np.linspace(0.0, self.ramp_length_m, m)
        rho = _invert_arclength(s_target, r_a, r_b, rp)
        u = (rho - r_a) / rp
        ang = self.ramp_theta0 + self.ramp_direction * u
        x = self.centre[0] + rho * np.cos(ang)
        y = self.centre[1] + rho * np.sin(ang)
        z = self.floor_z + self.ramp_grade * s_target
        return np.stack([x, y, z], axis=1)


# -- spiral arithmetic --------------------------------------------------------------------


def _antiderivative(rho: NDArray[np.float64] | float, rp: float) -> NDArray[np.float64]:
    """``F`` with ``F'(rho) = sqrt(rho**2 + rp**2)``."""
    rho = np.asarray(rho, dtype=np.float64)
    return 0.5 * (rho * np.sqrt(rho * rho + rp * rp) + rp * rp * np.arcsinh(rho / rp))


def _arclength(rho: NDArray[np.float64] | float, r_a: float, r_b: float,
               rp: float) -> NDArray[np.float64]:
    """Centreline arclength from the foot (radius ``r_a``) to radius ``rho`` (clipped)."""
    rho = np.clip(np.asarray(rho, dtype=np.float64), r_a, r_b)
    return (_antiderivative(rho, rp) - _antiderivative(r_a, rp)) / rp


def _invert_arclength(s: NDArray[np.float64], r_a: float, r_b: float,
                      rp: float) -> NDArray[np.float64]:
    """Radius at which the centreline has arclength ``s`` (bisection, vectorised)."""
    lo = np.full(np.shape(s), r_a, dtype=np.float64)
    hi = np.full(np.shape(s), r_b, dtype=np.float64)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = _arclength(mid, r_a, r_b, rp) < s
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _ramp_length(r_a: float, r_b: float, turns: float) -> float:
    rp = (r_b - r_a) / (turns * _TWO_PI)
    return float(_arclength(r_b, r_a, r_b, rp))


# -- design -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Design:
    rows: int
    cols: int
    cell: float
    ci: float  # pit axis, fractional row
    cj: float  # pit axis, fractional col
    extent: float
    width: float
    r_a: float
    r_b: float
    turns: float
    theta0: float
    direction: int
    landing: float  # radians of flat ramp head beyond the spiral's end
    foot: float  # radians of flat ramp foot before the spiral's start
    grade: float
    limit: float
    tan_face: float
    levels: NDArray[np.float64]  # floor .. rim
    level_radii: NDArray[np.float64]  # radius where the ramp's outer edge reaches each level
    pad_depth: float
    pad_tol: float
    und_kx: NDArray[np.float64]
    und_ky: NDArray[np.float64]
    und_phase: NDArray[np.float64]
    und_amp: NDArray[np.float64]
    taper: float

    @property
    def u_end(self) -> float:
        return self.turns * _TWO_PI

    @property
    def rp(self) -> float:
        return (self.r_b - self.r_a) / self.u_end

    @property
    def n(self) -> int:
        return len(self.levels) - 1

    @property
    def rim_radius(self) -> float:
        return float(self.level_radii[-1])

    @property
    def face_width(self) -> float:
        return float(self.levels[1] - self.levels[0]) / self.tan_face

    @property
    def snap_faces(self) -> bool:
        return self.face_width < 2.0 * self.cell

    def centre_z(self, rho: NDArray[np.float64]) -> NDArray[np.float64]:
        """Ramp elevation where its centreline is at radius ``rho``."""
        s = _arclength(rho, self.r_a, self.r_b, self.rp)
        return np.minimum(self.levels[0] + self.grade * s, self.levels[-1])

    def fields(self, r0: int, r1: int) -> tuple[NDArray[np.float64], NDArray[np.int16],
                                                 NDArray[np.bool_]]:
        """Elevation, zone and ramp mask of grid rows ``r0:r1``."""
        yv = (np.arange(r0, r1, dtype=np.float64) - self.ci) * self.cell
        xv = (np.arange(self.cols, dtype=np.float64) - self.cj) * self.cell
        return self.evaluate(xv[None, :], yv[:, None])

    def evaluate(self, x: NDArray[np.float64], y: NDArray[np.float64], *,
                 with_ramp: bool = True) -> tuple[NDArray[np.float64], NDArray[np.int16],
                                                  NDArray[np.bool_]]:
        """Elevation, zone and ramp mask at points ``(x, y)`` (metres from the pit axis).

        ``x`` and ``y`` broadcast together; ``with_ramp=False`` gives the ground
        that would be there without the ramp.
        """
        lv, rl, n = self.levels, self.level_radii, self.n
        half = 0.5 * self.width
        r = np.hypot(x, y)
        u = np.mod(self.direction * (np.arctan2(y, x) - self.theta0), _TWO_PI)

        # benches: the ramp's outer-edge elevation at this radius, stepped
        zw = self.centre_z(r - half)
        k = np.clip(np.searchsorted(lv, zw, side="right") - 1, 0, n - 1)
        if self.snap_faces:  # a face narrower than two cells: one clean jump
            up = r >= rl[k + 1] - 0.5 * self.face_width
            z = np.where(up, lv[k + 1], lv[k])
            zone = np.where(up, k + 1, k).astype(np.int16)
        else:
            z = np.maximum(lv[k], lv[k + 1] - (rl[k + 1] - r) * self.tan_face)
            zone = np.where(z == lv[k], k, ZONE_FACE).astype(np.int16)

        # rim: gentle undulation, faded in from the pit edge (cos(a + b) keeps it separable)
        rim = r >= rl[-1]
        s = np.clip((r - rl[-1]) / self.taper, 0.0, 1.0)
        und = np.zeros_like(r)
        for kx, ky, ph, a in zip(self.und_kx, self.und_ky, self.und_phase, self.und_amp,
                                 strict=True):
            ax, ay = kx * x, ky * y + ph
            und += a * (np.cos(ax) * np.cos(ay) - np.sin(ax) * np.sin(ay))
        z = np.where(rim, lv[-1] + s * s * (3.0 - 2.0 * s) * und, z)
        zone[rim] = n

        # the ramp band, with a flat foot on the floor and a flat head (landing) at the rim
        foot = u >= _TWO_PI - self.foot
        uc = np.where(foot, 0.0, np.minimum(u, self.u_end))
        rc = self.r_a + self.rp * uc
        zr = np.where(u > self.u_end, lv[-1], self.centre_z(rc))
        zr = np.where(foot, lv[0], zr)
        off = r - rc
        band = ((u <= self.u_end + self.landing) | foot) & (np.abs(off) <= half)
        if not with_ramp:
            band = np.zeros_like(band)

        # junction pads: flat at a bench level just outside the ramp's outer edge, where
        # the ramp passes that level
        if n >= 2:
            kk = np.clip(np.rint((zr - lv[0]) / (lv[1] - lv[0])).astype(np.int64), 1, n - 1)
            pad = ((u <= self.u_end) & ~band & ~rim & (off > half)
                   & (off <= half + self.pad_depth) & (np.abs(zr - lv[kk]) <= self.pad_tol))
            z = np.where(pad, lv[kk], z)
            zone = np.where(pad, kk, zone).astype(np.int16)

        z = np.where(band, zr, z)
        zone[band] = ZONE_RAMP
        return z, zone, band


def _widths(cell: float, extent: float, ramp_width_m: float | None) -> list[float]:
    """Ramp widths to try, widest first: the one asked for, or the default narrowing."""
    if ramp_width_m is not None:
        w = float(ramp_width_m)
        if not (math.isfinite(w) and w >= 2.0 * cell):
            raise TerrainError(f"ramp_width_m must be at least two cells ({2 * cell:g} m), "
                               f"got {ramp_width_m!r}")
        return [w]
    narrowest = 3.0 * cell
    w = max(narrowest, min(25.0, 0.12 * extent))
    out = [w]
    while out[-1] > narrowest:
        out.append(max(narrowest, 0.9 * out[-1]))
    return out


def _min_start_radius(width: float, grade: float, target: float, rp: float) -> float:
    """Smallest foot radius at which the ramp's inner edge stays under ``target``.

    Along the inner edge (radius ``r - W/2``) the ramp climbs
    ``grade * sqrt(rp**2 + r**2) / (r - W/2)``; the worst place is the foot.
    """
    half = 0.5 * width
    lo, hi = half, half + 1e6
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if grade * math.hypot(rp, mid) <= target * (mid - half):
            hi = mid
        else:
            lo = mid
    return hi


def _design(rows: int, cols: int, cell: float, rng: np.random.Generator, *,
            bench_height: float, grade: float, ramp_width_m: float | None,
            face_angle_deg: float, limit: float) -> _Design:
    extent = min(rows, cols) * cell
    rim_radius = _RIM_FRACTION * extent
    target = _INNER_EDGE_SAFETY * limit
    if not grade < target:
        raise TerrainError(f"ramp_grade {grade:g} leaves no margin under the grade limit "
                           f"{limit:g}; use at most {target:.3g}")
    tan_face = math.tan(math.radians(face_angle_deg))

    for width in _widths(cell, extent, ramp_width_m):
        r_b = rim_radius - 0.5 * width
        # the foot radius, for the flattest spiral we may use (its inner edge is steepest)
        r_a = max(_FLOOR_FRACTION * extent, 0.5 * width + cell)
        for _ in range(20):
            rp = (r_b - r_a) / (_TURNS_RANGE[0] * _TWO_PI)
            if rp <= 0:
                break
            r_new = max(_FLOOR_FRACTION * extent, _min_start_radius(width, grade, target, rp))
            if abs(r_new - r_a) < 1e-9:
                break
            r_a = r_new
        if r_b - r_a >= width:
            break
    else:
        raise TerrainError(
            f"a {rows} x {cols} grid of {cell:g} m cells is too small for a pit with a "
            f"{width:g} m ramp at {grade:.1%} (rim radius {rim_radius:.0f} m, ramp foot at "
            f"{r_a:.0f} m); use more cells, a narrower ramp or a gentler grade")

    # a whole number of benches: tune the turns
    depth0 = grade * _ramp_length(r_a, r_b, _TURNS_NOMINAL)
    n0 = max(1, round(depth0 / bench_height))
    turns, h = _TURNS_NOMINAL, depth0 / n0
    lo_d = grade * _ramp_length(r_a, r_b, _TURNS_RANGE[0])
    hi_d = grade * _ramp_length(r_a, r_b, _TURNS_RANGE[1])
    for n_try in sorted({n0, max(1, n0 - 1), n0 + 1}, key=lambda m: abs(m - depth0 / bench_height)):
        want = n_try * bench_height
        if lo_d <= want <= hi_d:
            lo_t, hi_t = _TURNS_RANGE
            for _ in range(80):
                mid = 0.5 * (lo_t + hi_t)
                if grade * _ramp_length(r_a, r_b, mid) < want:
                    lo_t = mid
                else:
                    hi_t = mid
            turns, h, n0 = 0.5 * (lo_t + hi_t), bench_height, n_try
            break
    if h <= _MIN_FACE_CELLS * limit * cell:
        raise TerrainError(
            f"{h:.3g} m benches are too low for {cell:g} m cells: one diagonal step may "
            f"climb {math.sqrt(2.0) * limit * cell:.3g} m, and benches must be more than two "
            f"such steps high ({_MIN_FACE_CELLS * limit * cell:.3g} m); use higher benches "
            f"or smaller cells")
    floor_z = 0.0
    rim_z = floor_z + n0 * h  # == floor_z + grade * ramp length (to ~1e-12 m)
    rp = (r_b - r_a) / (turns * _TWO_PI)
    levels = np.array([floor_z + k * h for k in range(n0)] + [rim_z])
    s_levels = (levels - floor_z) / grade
    level_radii = _invert_arclength(s_levels, r_a, r_b, rp) + 0.5 * width
    level_radii[0], level_radii[-1] = r_a + 0.5 * width, rim_radius

    theta0 = float(rng.uniform(0.0, _TWO_PI))
    direction = 1 if rng.random() < 0.5 else -1
    foot = min(2.0 * cell / r_a, 0.1)
    landing = min(max(width, 3.0 * cell) / r_b, _TWO_PI * (1.0 - turns) - foot - 0.05)

    # rim undulation: a few long waves, scaled so that the rim's slope stays gentle
    m = 4
    lam = extent * rng.uniform(0.6, 1.5, m)
    beta = rng.uniform(0.0, _TWO_PI, m)
    kx, ky = _TWO_PI / lam * np.cos(beta), _TWO_PI / lam * np.sin(beta)
    phase = rng.uniform(0.0, _TWO_PI, m)
    amp = rng.uniform(0.5, 1.0, m)
    taper = max(0.25 * extent, 4.0 * cell)
    slope_bound = float(np.sum(amp * _TWO_PI / lam) + 1.5 / taper * np.sum(amp))
    scale = min(_RIM_AMPLITUDE_M / float(np.sum(amp)), _RIM_SLOPE_SHARE * limit / slope_bound)

    return _Design(rows=rows, cols=cols, cell=cell, ci=0.5 * (rows - 1), cj=0.5 * (cols - 1),
                   extent=extent, width=width, r_a=r_a, r_b=r_b, turns=turns, theta0=theta0,
                   direction=direction, landing=landing, foot=foot, grade=grade, limit=limit,
                   tan_face=tan_face, levels=levels, level_radii=level_radii,
                   pad_depth=2.0 * cell, pad_tol=0.5 * limit * cell, und_kx=kx, und_ky=ky,
                   und_phase=phase, und_amp=amp * scale, taper=taper)


def _drop_ramp_fragments(d: _Design, z: NDArray[np.float64], zone: NDArray[np.int16],
                         ramp: NDArray[np.bool_]) -> None:
    """Give stray ramp cells (not 4-connected to the ramp proper) back to the ground.

    They occur at the ramp's square-cut ends, where a cell can touch the ramp
    only diagonally. Modifies the arrays in place.
    """
    lab, count = ndimage.label(ramp)
    if count <= 1:
        return
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    stray = (lab != int(np.argmax(sizes))) & ramp
    ii, jj = np.nonzero(stray)
    x = (jj.astype(np.float64) - d.cj) * d.cell
    y = (ii.astype(np.float64) - d.ci) * d.cell
    gz, gzone, _ = d.evaluate(x, y, with_ramp=False)
    z[ii, jj], zone[ii, jj], ramp[ii, jj] = gz, gzone, False


# -- placing locations and obstacles ------------------------------------------------------


def _snap(ok: NDArray[np.bool_], target: tuple[float, float], clearance: float,
          taken: set[Cell], what: str) -> Cell:
    """The cell of ``ok`` nearest to ``target`` (fractional row, col) among the clearest.

    Clearance is the distance in cells to the nearest cell outside ``ok`` or
    the grid's edge, capped at ``clearance`` before choosing; the search
    window grows until it finds a cell that clear (or covers the grid).
    """
    rows, cols = ok.shape
    tr = min(max(target[0], 0.0), rows - 1.0)
    tc = min(max(target[1], 0.0), cols - 1.0)
    for half in (12, 40, 120, 400, max(rows, cols)):
        whole = half >= max(rows, cols)
        r0, r1 = max(0, int(tr) - half), min(rows, int(tr) + half + 1)
        c0, c1 = max(0, int(tc) - half), min(cols, int(tc) + half + 1)
        win = ok[r0:r1, c0:c1].copy()
        for rr, cc in taken:
            if r0 <= rr < r1 and c0 <= cc < c1:
                win[rr - r0, cc - c0] = False
        if not win.any():
            continue
        dist = ndimage.distance_transform_edt(np.pad(win, 1))[1:-1, 1:-1]
        # near a window edge that is not the grid's edge the distance is not known
        ii, jj = np.mgrid[r0:r1, c0:c1]
        inner = np.full(win.shape, np.inf)
        if r0 > 0:
            inner = np.minimum(inner, ii - r0)
        if r1 < rows:
            inner = np.minimum(inner, r1 - 1 - ii)
        if c0 > 0:
            inner = np.minimum(inner, jj - c0)
        if c1 < cols:
            inner = np.minimum(inner, c1 - 1 - jj)
        capped = np.where(win & (inner >= clearance), np.minimum(dist, clearance), 0.0)
        best = float(capped.max())
        if best < clearance and not whole:
            continue
        if best <= 0.0:
            break
        ii, jj = np.nonzero(capped >= best - 1e-9)
        i = int(np.argmin((ii + r0 - tr) ** 2 + (jj + c0 - tc) ** 2))
        return int(jj[i] + c0), int(ii[i] + r0)
    raise TerrainError(f"no room for {what} on this grid; use more cells")


def _polar_target(d: _Design, radius: float, u: float) -> tuple[float, float]:
    """Fractional (row, col) of the point at ``radius`` and spiral angle ``u``."""
    ang = d.theta0 + d.direction * u
    return d.ci + radius * math.sin(ang) / d.cell, d.cj + radius * math.cos(ang) / d.cell


def _room(d: _Design, u: float) -> float:
    """Distance from the pit axis to the grid's edge along spiral angle ``u``, metres."""
    ang = d.theta0 + d.direction * u
    hx, hy = d.cj * d.cell, d.ci * d.cell
    c, s = abs(math.cos(ang)), abs(math.sin(ang))
    return min(hx / c if c > 1e-12 else math.inf, hy / s if s > 1e-12 else math.inf)


def _place_locations(d: _Design, good: Callable[[int], NDArray[np.bool_]],
                     rng: np.random.Generator, shovels: int = 3,
                     dumps: int = 1) -> dict[str, Cell]:
    """Named cells, each on ground of its zone (``good(zone)``) connected to the ramp.

    The three shovels, the crusher, ``dump-1`` and the park are drawn first, in
    that order; ``shovel-4`` on and ``dump-2`` on after them, so asking for more
    leaves the first six where they were.
    """
    n, half = d.n, 0.5 * d.width
    taken: set[Cell] = set()
    locs: dict[str, Cell] = {}
    benches: set[int] = set()  # the benches with a shovel

    def put(name: str, code: int, radius: float, u: float, clearance: float) -> None:
        c, r = _snap(good(code), _polar_target(d, radius, u), clearance, taken, name)
        locs[name] = (c, r)
        taken.add((r, c))

    def usable(k: int) -> int:
        """Bench ``k``, or the nearest one connected to the ramp (coarse grids), or the floor."""
        if k and not good(k).any():
            near = [m for m in sorted(levels, key=lambda m: abs(m - k)) if good(m).any()]
            return near[0] if near else 0
        return k

    def bench_spot(k: int, share: float, turn: float = 0.0) -> tuple[float, float]:
        """Radius and spiral angle ``share`` of the way along bench ``k``'s free arc."""
        rl = d.level_radii
        radius = 0.5 * (rl[k] + rl[k + 1] - d.face_width)
        # the ramp covers this bench's radii from u_k (where it meets the bench) on; the
        # free arc is the rest of the ring
        u_k = (rl[k] - half - d.r_a) / d.rp
        u_free = min(u_k + (rl[k + 1] - rl[k] + d.width) / d.rp, d.u_end) + d.landing
        arc = u_k + _TWO_PI - u_free
        u = (u_free + arc * share) % _TWO_PI
        if turn:
            u = (u + turn * arc) % _TWO_PI
        return radius, u

    def put_on_bench(name: str, k: int, share: float, turn: float = 0.0) -> None:
        benches.add(k)
        put(name, k, *bench_spot(k, share, turn), 2.0)

    inner = max(d.r_a - half, d.cell)
    put("shovel-1", 0, rng.uniform(0.0, 0.4) * inner, rng.uniform(0.0, _TWO_PI), 3.0)

    levels = list(range(1, n))
    if len(levels) >= 2:
        mid = len(levels) // 2
        picks = [levels[int(rng.integers(0, mid))],
                 levels[mid + int(rng.integers(0, len(levels) - mid))]]
    elif levels:
        picks = [levels[0], levels[0]]
    else:
        picks = [0, 0]
    picks = [usable(k) for k in picks]
    for name, k in zip(("shovel-2", "shovel-3"), picks, strict=True):
        if k == 0:
            put(name, 0, rng.uniform(0.2, 0.5) * inner, rng.uniform(0.0, _TWO_PI), 2.0)
            continue
        put_on_bench(name, k, rng.uniform(0.35, 0.65),
                     0.3 if name == "shovel-3" and picks[0] == picks[1] else 0.0)

    rim_r = d.rim_radius
    u_head = d.u_end + d.landing
    rim_u: dict[str, float] = {}
    for name, du, frac in (("crusher", 0.15, 0.3),
                           ("dump-1", _TWO_PI / 3 + rng.uniform(-0.4, 0.4), 0.55),
                           ("park", 2 * _TWO_PI / 3 + rng.uniform(-0.4, 0.4), 0.55)):
        rim_u[name] = u_head + du
        u = (u_head + du) % _TWO_PI
        radius = rim_r + frac * max(_room(d, u) - rim_r, 0.0)
        put(name, n, radius, u, 3.0)

    # more shovels: one in each of as many bands of benches, on a bench of its band
    # without a shovel if there is one; with fewer benches than shovels, shared. Along the
    # bench, as far from the shovels placed so far as its free arc allows
    extra = shovels - 3
    shares = np.linspace(0.1, 0.9, 33)
    bands = np.array_split(np.asarray(levels, dtype=np.int64), extra) if extra > 0 else []
    for i in range(max(extra, 0)):
        name = f"shovel-{4 + i}"
        if len(levels) >= extra:
            band = [int(k) for k in bands[i]]
            free = [k for k in band if k not in benches] or band
            k = usable(free[int(rng.integers(0, len(free)))])
        else:
            k = usable(levels[i % len(levels)]) if levels else 0
        if k == 0:
            put(name, 0, rng.uniform(0.2, 0.6) * inner, rng.uniform(0.0, _TWO_PI), 2.0)
            continue
        placed = np.array([(r, c) for other, (c, r) in locs.items()
                           if other.startswith("shovel-")], dtype=np.float64)
        spots = np.array([_polar_target(d, *bench_spot(k, float(f))) for f in shares])
        gap = np.min(np.hypot(spots[:, None, 0] - placed[None, :, 0],
                              spots[:, None, 1] - placed[None, :, 1]), axis=1)
        put_on_bench(name, k, float(shares[int(np.argmax(gap))]))

    # more dumps: spread between dump-1 and the park, a little jitter each
    span = rim_u["park"] - rim_u["dump-1"]
    for j in range(1, dumps):
        du = span * (j + rng.uniform(-0.15, 0.15)) / dumps
        u = (rim_u["dump-1"] + du) % _TWO_PI
        radius = rim_r + 0.55 * max(_room(d, u) - rim_r, 0.0)
        put(f"dump-{j + 1}", n, radius, u, 3.0)
    return locs


def _place_obstacles(d: _Design, zone: NDArray[np.int16], locs: Mapping[str, Cell],
                     count: int, rng: np.random.Generator) -> NDArray[np.bool_]:
    """Blocked blobs on the floor and the rim, each ringed by free ground of its own zone."""
    rows, cols = zone.shape
    blocked = np.zeros((rows, cols), dtype=bool)
    if count <= 0:
        return blocked
    cell, n = d.cell, d.n
    margin = 2.5 * cell
    rho_lo, rho_hi = max(cell, 0.01 * d.extent), max(2.5 * cell, 0.025 * d.extent)
    floor_r = d.level_radii[1] - d.face_width
    loc_xy = np.array([((c - d.cj) * cell, (r - d.ci) * cell) for c, r in locs.values()])
    placed: list[tuple[float, float, float]] = []
    for i in range(60 * count):
        if len(placed) >= count:
            break
        rho = float(rng.uniform(rho_lo, rho_hi))
        if i % 3 == 0:  # about a third on the floor
            rad = floor_r * math.sqrt(float(rng.random()))
            ang = float(rng.uniform(0.0, _TWO_PI))
            x, y, code = rad * math.cos(ang), rad * math.sin(ang), 0
        else:
            x = float(rng.uniform(-d.cj, d.cj)) * cell
            y = float(rng.uniform(-d.ci, d.ci)) * cell
            code = n
        reach = rho + margin
        if math.hypot(x, y) < (d.rim_radius + reach if code == n else 0.0):
            continue
        if loc_xy.size and np.min(np.hypot(loc_xy[:, 0] - x, loc_xy[:, 1] - y)) < reach + cell:
            continue
        if any(math.hypot(x - px, y - py) < rho + pr + 2 * margin for px, py, pr in placed):
            continue
        ic, jc = d.ci + y / cell, d.cj + x / cell
        hw = math.ceil(reach / cell) + 1
        r0, r1, c0, c1 = round(ic) - hw, round(ic) + hw + 1, round(jc) - hw, round(jc) + hw + 1
        if r0 < 0 or c0 < 0 or r1 > rows or c1 > cols:
            continue
        ii, jj = np.mgrid[r0:r1, c0:c1]
        dd = np.hypot((ii - ic) * cell, (jj - jc) * cell)
        if np.any(zone[r0:r1, c0:c1][dd <= reach] != code):
            continue
        # a blob: one to three overlapping discs inside the disc of radius rho
        blob = np.zeros(dd.shape, dtype=bool)
        for _ in range(int(rng.integers(1, 4))):
            sub = rho * float(rng.uniform(0.5, 1.0))
            off = (rho - sub) * float(rng.random())
            a = float(rng.uniform(0.0, _TWO_PI))
            oy, ox = ic + off * math.sin(a) / cell, jc + off * math.cos(a) / cell
            blob |= np.hypot((ii - oy) * cell, (jj - ox) * cell) <= sub
        blob[hw, hw] = True
        blocked[r0:r1, c0:c1] |= blob
        placed.append((x, y, rho))
    return blocked


# -- the reachability proof -----------------------------------------------------------------


def _pairs(shape: tuple[int, int], dr: int, dc: int) -> tuple[tuple[slice, slice],
                                                              tuple[slice, slice]]:
    rows, cols = shape
    a = (slice(max(0, -dr), rows - max(0, dr)), slice(max(0, -dc), cols - max(0, dc)))
    b = (slice(max(0, dr), rows - max(0, -dr)), slice(max(0, dc), cols - max(0, -dc)))
    return a, b


def _junctions(d: _Design, z: NDArray[np.float64], ramp: NDArray[np.bool_],
               blocked: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Free ground cells with a legal orthogonal move onto the ramp."""
    junction = np.zeros(z.shape, dtype=bool)
    for dr, dc in ((0, 1), (1, 0)):
        a, b = _pairs(z.shape, dr, dc)
        legal = np.abs(z[b] - z[a]) <= d.limit * d.cell
        junction[a] |= ~blocked[a] & ~ramp[a] & ramp[b] & legal
        junction[b] |= ~blocked[b] & ~ramp[b] & ramp[a] & legal
    return junction


def _connected_ground(zone: NDArray[np.int16], blocked: NDArray[np.bool_],
                      junction: NDArray[np.bool_], code: int) -> tuple[NDArray[np.bool_], int]:
    """Cells of ``zone == code`` 4-connected (on that zone) to a junction; and piece count."""
    lab, count = ndimage.label((zone == code) & ~blocked)
    keep = np.zeros(count + 1, dtype=bool)
    keep[np.unique(lab[junction])] = True
    keep[0] = False
    return keep[lab], count


def _check_ramp_and_rim(d: _Design, z: NDArray[np.float64], zone: NDArray[np.int16],
                        ramp: NDArray[np.bool_]) -> None:
    """The ramp is one 4-connected piece with every move under the limit; the rim is gentle."""
    parts = ndimage.label(ramp)[1] if ramp.any() else 0
    if parts != 1:
        raise TerrainError(f"internal: the ramp is in {parts} pieces")
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a, b = _pairs(z.shape, dr, dc)
        steep = np.abs(z[b] - z[a]) > d.limit * d.cell * math.hypot(dr, dc)
        if np.any(ramp[a] & ramp[b] & steep):
            raise TerrainError("internal: a move along the ramp exceeds the grade limit; "
                               "use a narrower ramp or a gentler ramp_grade")
        if not (dr and dc) and np.any((zone[a] == d.n) & (zone[b] == d.n) & steep):
            raise TerrainError("internal: the rim is steeper than the grade limit")


def _check_locations(d: _Design, z: NDArray[np.float64], zone: NDArray[np.int16],
                     ramp: NDArray[np.bool_], blocked: NDArray[np.bool_],
                     locs: Mapping[str, Cell], pieces: Mapping[int, int]) -> None:
    """Prove every named location reachable, or raise :class:`TerrainError`.

    The proof holds by construction and costs a few labellings: the ramp is
    one 4-connected set whose every move is legal (:func:`_check_ramp_and_rim`);
    each location lies in a 4-connected piece of its own flat bench, floor or
    rim (orthogonal moves there are legal) with a legal orthogonal move onto
    the ramp. Obstacles must not have split the floor or the rim into more
    pieces than they had (``pieces``).
    """
    junction = _junctions(d, z, ramp, blocked)
    for code in sorted({int(zone[r, c]) for c, r in locs.values()} | set(pieces)):
        good, count = _connected_ground(zone, blocked, junction, code)
        if code in pieces and count > pieces[code]:
            raise TerrainError("internal: obstacles split the floor or the rim")
        for name, (c, r) in locs.items():
            if int(zone[r, c]) == code and not good[r, c]:
                raise TerrainError(f"internal: {name!r} is not connected to the ramp")


# -- public API -----------------------------------------------------------------------------


def _shape(size: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(size, int | np.integer):
        rows = cols = int(size)
    else:
        try:
            rows, cols = (int(v) for v in size)
        except (TypeError, ValueError) as exc:
            raise TerrainError(f"size is an int or (rows, cols), got {size!r}") from exc
    if rows < 1 or cols < 1:
        raise TerrainError(f"size must be positive, got {size!r}")
    return rows, cols


def build_open_pit(size: int | tuple[int, int] = 200, cell_size: float = 4.0, *,
                   seed: int | np.random.Generator = 0, bench_height_m: float = 10.0,
                   ramp_grade: float = 0.085, ramp_width_m: float | None = None,
                   face_angle_deg: float = 70.0, obstacles: int | None = None,
                   grade_limit: float = 0.15, shovels: int = 3, dumps: int = 1,
                   name: str | None = None) -> OpenPit:
    """Generate a seeded synthetic open pit.

    Parameters
    ----------
    size
        Grid size: ``n`` for ``n x n`` cells, or ``(rows, cols)``.
    cell_size
        Cell size in metres (square cells).
    seed
        Seed of ``numpy.random.default_rng`` (or a Generator to draw from). It
        sets the ramp's start angle and sense, the rim undulation, where the
        locations sit and the obstacles.
    bench_height_m
        Height of each bench face; it must exceed two diagonal steps at the
        grade limit, ``2 * sqrt(2) * grade_limit * cell_size``, so that the
        places where a truck may step from the ramp onto two neighbouring
        benches never overlap.
    ramp_grade
        Grade of the ramp along its centreline; the issue asks for 0.08-0.10.
        Must leave a margin under ``grade_limit`` (at most 0.85 of it), because
        the ramp's inner edge, near the floor, is steeper than its centreline.
    ramp_width_m
        Ramp width; default 25 m, or less on small grids (12 % of the grid's
        shorter side, then narrower until the ramp fits), never under 3 cells.
        An explicit width is used as given.
    face_angle_deg
        Angle of the bench faces; its tangent must exceed ``grade_limit``.
    obstacles
        Number of obstacle blobs, on the floor and the rim; default about one
        per 2500 cells, 3 to 40. Fewer are placed if they do not fit.
    grade_limit
        The trucks' grade limit the pit is designed for (and checked against).
    shovels
        Number of shovels, at least 3: ``shovel-1`` on the floor, the others on
        benches (see Notes).
    dumps
        Number of waste dumps on the rim, at least 1: ``dump-1`` and, spread
        between it and the park, ``dump-2`` on.
    name
        Terrain name; default describes the arguments.

    Returns
    -------
    OpenPit

    Raises
    ------
    TerrainError
        For arguments out of range, or a grid too small for a pit (or for as
        many locations as asked for).

    Notes
    -----
    - The pit floor can be reached from the rim only by the ramp: benches
      meet the ramp flush at one place each (where the ramp passes their
      level), bench faces are steeper than ``grade_limit`` and the ramp's inner
      edge is a drop of at least a few metres. Off the ramp every cell is on a
      flat bench, the floor or the gentle rim, or (fine grids only) on a face;
      so a truck can leave the ramp only where it is within one step's climb of
      a bench level. On fine grids a slanting path can still gain some height
      along a face where the face runs parallel to the grid, about
      ``R * grade_limit**2 / (2 * tan(face))`` for rim radius ``R`` (3 m at
      R = 760 m, the 2000 x 2000 pit at 1 m); the faces stay unclimbable while
      that is well under ``bench_height_m / 2``, i.e. for rim radii up to
      about 1.5 km at the defaults.
    - Reachability of all named locations is proven at build time (see
      ``_check_locations``), and every move between two ramp cells is checked
      against ``grade_limit``; a grid where either fails raises
      :class:`TerrainError`.
    - The depth is ``ramp_grade * ramp length`` and a whole number of benches
      when a spiral of 0.6-0.92 turns allows it; otherwise (tiny grids) the
      benches are made equal and ``bench_height_m`` of the result differs from
      the argument.
    - With fewer than three benches, ``shovel-2`` and ``shovel-3`` share the one
      intermediate bench, or the floor if there is none.
    - ``shovel-2`` sits in the lower half of the benches, ``shovel-3`` in the
      upper half; ``shovel-4`` to ``shovel-N`` each on a bench of their own
      band of benches (the benches split into ``N - 3`` bands, bottom up),
      one without a shovel if the band has one. With fewer benches than bench
      shovels they share the benches, spread along each bench's free arc (the
      part of the ring the ramp does not cover). The extra shovels and dumps
      are drawn from the seed after the default six locations, so
      ``shovels=3, dumps=1`` gives the same pit as before they existed, and
      more of them leave the first six in place (the obstacles, drawn last,
      move).
    - The same arguments give bit-identical arrays on the same platform, so
      the same :attr:`Terrain.version`; transcendental functions may differ in
      the last bit across numpy builds.
    - Memory: the result holds 12 bytes per cell (elevation, obstacles, ramp,
      zone); the build peaks at about 40 bytes per cell (0.6 GB for
      4000 x 4000), evaluating the surface in blocks of about a million cells.
      2000 x 2000 cells build in 1-2 s, 4000 x 4000 in 5-7 s on a 2-core
      machine.

    >>> pit = build_open_pit(60, 5.0, seed=1)
    >>> pit.terrain.shape, sorted(pit.terrain.locations)[:2], pit.n_benches
    ((60, 60), ['crusher', 'dump-1'], 3)
    """
    rows, cols = _shape(size)
    cell = float(cell_size)
    if not (math.isfinite(cell) and cell > 0):
        raise TerrainError(f"cell_size must be a positive number of metres, got {cell_size!r}")
    checks = (("bench_height_m", bench_height_m, 0.0, math.inf),
              ("ramp_grade", ramp_grade, 0.0, 1.0),
              ("face_angle_deg", face_angle_deg, 0.0, 90.0),
              ("grade_limit", grade_limit, 0.0, math.inf))
    for label, v, lo, hi in checks:
        if not (isinstance(v, int | float) and lo < v < hi):
            raise TerrainError(f"{label} must be in ({lo:g}, {hi:g}), got {v!r}")
    if obstacles is not None and not (isinstance(obstacles, int | np.integer)
                                      and obstacles >= 0):
        raise TerrainError(f"obstacles must be a count >= 0, got {obstacles!r}")
    for label, v, least in (("shovels", shovels, 3), ("dumps", dumps, 1)):
        if not (isinstance(v, int | np.integer) and not isinstance(v, bool) and v >= least):
            raise TerrainError(f"{label} must be a count >= {least}, got {v!r}")
    if math.tan(math.radians(face_angle_deg)) <= grade_limit:
        raise TerrainError(f"bench faces at {face_angle_deg:g} deg are not steeper than the "
                           f"grade limit {grade_limit:g}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    d = _design(rows, cols, cell, rng, bench_height=float(bench_height_m),
                grade=float(ramp_grade), ramp_width_m=ramp_width_m,
                face_angle_deg=float(face_angle_deg), limit=float(grade_limit))

    z = np.empty((rows, cols), dtype=np.float64)
    zone = np.empty((rows, cols), dtype=np.int16)
    ramp = np.empty((rows, cols), dtype=bool)
    step = max(1, _CHUNK_CELLS // cols)
    for r0 in range(0, rows, step):
        r1 = min(rows, r0 + step)
        z[r0:r1], zone[r0:r1], ramp[r0:r1] = d.fields(r0, r1)

    _drop_ramp_fragments(d, z, zone, ramp)
    _check_ramp_and_rim(d, z, zone, ramp)

    no_block = np.zeros((rows, cols), dtype=bool)
    junction = _junctions(d, z, ramp, no_block)
    pieces: dict[int, int] = {}

    @functools.cache
    def good(code: int) -> NDArray[np.bool_]:
        mask, pieces[code] = _connected_ground(zone, no_block, junction, code)
        return mask

    locs = _place_locations(d, good, rng, int(shovels), int(dumps))
    for code in (0, d.n):  # piece counts before obstacles
        good(code)
    good.cache_clear()
    count = max(3, min(40, round(rows * cols / 2500))) if obstacles is None else obstacles
    blocked = _place_obstacles(d, zone, locs, count, rng)
    _check_locations(d, z, zone, ramp, blocked, locs, {0: pieces[0], d.n: pieces[d.n]})

    label = name if name is not None else (
        f"open-pit {rows}x{cols} @ {cell:g} m, seed {seed if isinstance(seed, int) else 'rng'}")
    for a in (z, blocked, ramp, zone):
        a.setflags(write=False)  # Terrain then keeps z and blocked without a copy
    terrain = Terrain(z, blocked, cell_x=cell, cell_y=cell, origin=(0.0, 0.0),
                      locations=locs, name=label)
    h = float(d.levels[1] - d.levels[0])
    return OpenPit(
        terrain=terrain, ramp=ramp, floor_z=float(d.levels[0]), rim_z=float(d.levels[-1]),
        ramp_grade=d.grade, bench_levels=tuple(float(v) for v in d.levels), bench_height_m=h,
        ramp_width_m=d.width, centre=(d.cj * cell, d.ci * cell),
        floor_radius_m=float(d.level_radii[1] - d.face_width), rim_radius_m=d.rim_radius,
        ramp_radii_m=(d.r_a, d.r_b), ramp_theta0=d.theta0, ramp_turns=d.turns,
        ramp_direction=d.direction, ramp_length_m=_ramp_length(d.r_a, d.r_b, d.turns),
        zone=zone)


SITES: Mapping[str, Mapping[str, Any]] = MappingProxyType({
    "demo": MappingProxyType({"size": 200, "cell_size": 4.0, "seed": 7}),
    "pit": MappingProxyType({"size": 500, "cell_size": 4.0, "seed": 6, "shovels": 6,
                             "dumps": 2}),
})
"""Built-in sites: name -> keyword arguments of :func:`build_open_pit`.

``demo`` is 200 x 200 cells of 4 m (an 800 m square, a pit about 90 m deep),
small enough to plan across in milliseconds; it has the default three
shovels and one dump.

``pit`` is 500 x 500 cells of 4 m (a 2 km square, a pit 230 m deep in 23
benches, rim radius 760 m), for fleet-scale runs: six shovels, ``shovel-1``
on the floor and ``shovel-2`` to ``shovel-6`` on benches 6, 18, 2, 12 and 16,
the crusher, ``dump-1``, ``dump-2`` and the park on the rim. Its terrain
builds in about 0.1 s and its road layer (:func:`builtin_roads`) in about
0.5 s on a 2-core machine.
"""


@functools.cache
def _builtin(name: str) -> OpenPit:
    return build_open_pit(**SITES[name], name=name)


def builtin_pit(name: str) -> OpenPit:
    """The built-in site ``name`` as an :class:`OpenPit` (built once, then cached).

    Raises
    ------
    TerrainError
        If ``name`` is not in :data:`SITES`.
    """
    if name not in SITES:
        known = ", ".join(sorted(SITES))
        raise TerrainError(f"unknown site {name!r}; built-in sites: {known}")
    return _builtin(name)


def builtin_terrain(name: str) -> Terrain:
    """The terrain of built-in site ``name`` (the same object on every call).

    >>> builtin_terrain("demo") is builtin_terrain("demo")
    True
    """
    return builtin_pit(name).terrain


# -- the pit's road layer ---------------------------------------------------------------------

_RAMP_SPEED_KPH = 30.0
_RIM_SPEED_KPH = 45.0
_BENCH_SPEED_KPH = 30.0
_ZONE_SPEED_KPH = 20.0
_RIM_ROAD_WIDTH_M = 22.0
_ACCESS_ROAD_WIDTH_M = 20.0
_LOADING_RADIUS_M = 50.0
_CRUSHER_PAD_RADIUS_M = 40.0
_DUMP_TIP_RADIUS_M = 60.0
_PARK_YARD_RADIUS_M = 50.0


def _numbered(names: Iterable[str], prefix: str) -> list[str]:
    """``prefix1``, ``prefix2``, ... of ``names``, in number order (``shovel-10`` after ``-9``)."""
    found = [n for n in names if n.startswith(prefix) and n[len(prefix):].isdigit()]
    return sorted(found, key=lambda n: int(n[len(prefix):]))


def _road_plan(pit: OpenPit) -> tuple[list[str], list[str], list[tuple[str, str, float]]]:
    """The rim locations, the pit's shovels and the free zones, in the order they are laid.

    Rim: ``crusher``, ``dump-1``, ``dump-2``, ..., ``park``; pit: the bench
    shovels in number order, then the floor's; zones ``(location, zone name,
    radius)``, radius 0 for the whole floor about ``shovel-1``.
    """
    locs = pit.terrain.locations
    shovels, dumps = _numbered(locs, "shovel-"), _numbered(locs, "dump-")
    crusher, park = ([n] if n in locs else [] for n in ("crusher", "park"))
    rim = crusher + dumps + park

    def on_floor(name: str) -> bool:
        c, r = locs[name]
        return int(pit.zone[r, c]) == 0

    in_pit = [n for n in shovels if not on_floor(n)] + [n for n in shovels if on_floor(n)]
    zones = [(n, f"{n}-floor", 0.0) if n == "shovel-1" else (n, f"{n}-loading",
                                                              _LOADING_RADIUS_M)
             for n in shovels]
    zones += [(n, "crusher-pad", _CRUSHER_PAD_RADIUS_M) for n in crusher]
    zones += [(n, f"{n}-tip", _DUMP_TIP_RADIUS_M) for n in dumps]
    zones += [(n, "park-yard", _PARK_YARD_RADIUS_M) for n in park]
    return rim, in_pit, zones


def _drivable_segment(terrain: Terrain, grade_limit: float, p0: NDArray[np.float64],
                      p1: NDArray[np.float64]) -> bool:
    """Whether the cells under a segment are free and each step between them is legal."""
    cells = cells_under(terrain, p0, p1)
    c, r = cells[:, 0], cells[:, 1]
    if c.min() < 0 or r.min() < 0 or c.max() >= terrain.cols or r.max() >= terrain.rows:
        return False
    if terrain.blocked[r, c].any():
        return False
    if len(cells) < 2:
        return True
    z = terrain.z[r, c]
    run = np.hypot(np.diff(c) * terrain.cell_x, np.diff(r) * terrain.cell_y)
    return bool(np.all(np.abs(np.diff(z)) <= grade_limit * run + 1e-9))


def _simplify(terrain: Terrain, grade_limit: float, xy: NDArray[np.float64],
              tolerance: float) -> NDArray[np.float64]:
    """``xy`` simplified with shapely, then refined until every segment is drivable.

    A segment whose cells (see :func:`planner.roads.cells_under`) include a blocked one or a step
    steeper than ``grade_limit`` is split at the original point farthest from
    it (Douglas-Peucker), down to the original points; so a polyline through
    legal moves stays one.
    """
    simple = np.asarray(shapely.LineString(xy).simplify(tolerance).coords)
    keep: list[int] = []
    j = 0
    for q in simple:
        while not (xy[j, 0] == q[0] and xy[j, 1] == q[1]):
            j += 1
        keep.append(j)
    out: list[int] = [keep[0]]
    for a, b in itertools.pairwise(keep):
        stack = [(a, b)]
        while stack:
            i, k = stack.pop()
            if k - i <= 1 or _drivable_segment(terrain, grade_limit, xy[i], xy[k]):
                out.append(k)
                continue
            seg = shapely.LineString([xy[i], xy[k]])
            far = i + 1 + int(np.argmax(shapely.distance(seg, shapely.points(xy[i + 1:k]))))
            stack.append((far, k))
            stack.append((i, far))
    return xy[out]


def _ramp_polyline(pit: OpenPit) -> NDArray[np.float64]:
    """World ``(x, y)`` along the ramp's middle: its flat foot, the spiral, its flat head.

    The foot and the head (landing) lie on the arcs where the spiral starts and
    ends; how far they reach is read off the ramp mask.
    """
    t = pit.terrain
    step = 0.25 * min(t.cell_x, t.cell_y)
    spiral = pit.ramp_centreline(step)[:, :2]
    rr, cc = np.nonzero(pit.ramp)
    x = t.origin[0] + cc * t.cell_x - pit.centre[0]
    y = t.origin[1] + rr * t.cell_y - pit.centre[1]
    u_end = pit.ramp_turns * _TWO_PI
    u = np.mod(pit.ramp_direction * (np.arctan2(y, x) - pit.ramp_theta0), _TWO_PI)
    beyond = np.sort(u[u > u_end])
    head, foot = 0.0, 0.0
    if beyond.size:
        # the landing runs on from u_end, the foot back from 2 pi; the largest gap parts them
        gaps = np.diff(np.concatenate([[u_end], beyond, [_TWO_PI]]))
        g = int(np.argmax(gaps))
        head = float(beyond[g - 1] - u_end) if g > 0 else 0.0
        foot = float(_TWO_PI - beyond[g]) if g < beyond.size else 0.0

    def arc(radius: float, u0: float, u1: float) -> NDArray[np.float64]:
        m = max(2, math.ceil(abs(u1 - u0) * radius / step) + 1)
        a = pit.ramp_theta0 + pit.ramp_direction * np.linspace(u0, u1, m)
        return np.stack([pit.centre[0] + radius * np.cos(a),
                         pit.centre[1] + radius * np.sin(a)], axis=1)

    r_a, r_b = pit.ramp_radii_m
    # stop a cell short of the last ramp cell: beyond the head lies the pit
    foot -= min(t.cell_x, t.cell_y) / r_a
    head -= min(t.cell_x, t.cell_y) / r_b
    parts = [spiral]
    if foot > 0:
        parts.insert(0, arc(r_a, -foot, 0.0)[:-1])
    if head > 0:
        parts.append(arc(r_b, u_end, u_end + head)[1:])
    return np.concatenate(parts)


def _star_zone(pit: OpenPit, cell: Cell, radius: float, corners: int) -> tuple[XY, ...]:
    """A polygon about a location: ``corners`` rays, each cut where the location's zone ends."""
    t = pit.terrain
    c, r = cell
    code = int(pit.zone[r, c])
    x0, y0, _ = t.world(c, r)
    step = 0.5 * min(t.cell_x, t.cell_y)
    reach = np.arange(step, radius + 1e-9, step)
    out: list[XY] = []
    for k in range(corners):
        a = _TWO_PI * k / corners
        xs = x0 + reach * math.cos(a)
        ys = y0 + reach * math.sin(a)
        cc = np.floor((xs - t.origin[0]) / t.cell_x + 0.5).astype(np.int64)
        rr = np.floor((ys - t.origin[1]) / t.cell_y + 0.5).astype(np.int64)
        inside = (cc >= 0) & (rr >= 0) & (cc < t.cols) & (rr < t.rows)
        ok = inside.copy()
        ok[inside] = pit.zone[rr[inside], cc[inside]] == code
        bad = np.flatnonzero(~ok)
        last = (bad[0] if bad.size else reach.size) - 1
        d = max(float(reach[last]) if last >= 0 else 0.0, step)
        out.append((x0 + d * math.cos(a), y0 + d * math.sin(a)))
    return tuple(out)


def _cell_of(t: Terrain, xy: NDArray[np.float64]) -> Cell:
    c = int(np.clip(math.floor((xy[0] - t.origin[0]) / t.cell_x + 0.5), 0, t.cols - 1))
    r = int(np.clip(math.floor((xy[1] - t.origin[1]) / t.cell_y + 0.5), 0, t.rows - 1))
    return c, r


def pit_roads(pit: OpenPit, profile: VehicleProfile | None = None) -> RoadLayer:
    """A haul-road layer for a synthetic pit: ramp, rim roads, bench access, free zones.

    Parameters
    ----------
    pit
        The pit (:func:`build_open_pit`); its terrain is not changed.
    profile
        The truck whose grade limit the roads respect; default
        :class:`~planner.vehicle.VehicleProfile()`.

    Returns
    -------
    RoadLayer
        Off-road ground forbidden; roads and zones named as below.

    Raises
    ------
    TerrainError
        If, with the layer applied (:func:`planner.roads.apply_roads`), two
        locations have no route between them for ``profile`` or its
        ``empty()``; the message names the pair.

    Notes
    -----
    - ``ramp``: the spiral ramp from its flat foot to its flat head (its
      centreline simplified to a metre or a quarter cell, whichever is less),
      the ramp's width, two lanes if at least 20 m wide, 30 km/h.
    - The locations come from the pit's terrain: ``crusher``, the dumps
      ``dump-1``, ``dump-2``, ... and ``park`` on the rim, the shovels
      ``shovel-1``, ``shovel-2``, ... in the pit (numbers in number order);
      other names get no road. Roads are laid in this order, each joining
      the ones before it, so the demo's layer is ``ramp``, ``crusher-road``,
      ``dump-1-road``, ``park-road``, ``shovel-2-access``,
      ``shovel-3-access``, ``shovel-1-access``.
    - ``crusher-road``, ``dump-N-road``, ``park-road``: rim roads, 22 m, two
      lanes, 45 km/h, from the ramp head (or where the way there joins an
      earlier road) to the location, kept half a road's width back from the
      pit's crest where the rim allows.
    - ``shovel-N-access``, the bench shovels' first, then the floor's:
      30 km/h, 20 m wide (or the ramp's width if less; two lanes from 20 m),
      from where the way from the nearest ramp point (the ramp foot for the
      floor) leaves the ramp (or an earlier road) to the shovel. A shovel the
      way reaches on an earlier road (one by the ramp where it meets its
      bench, or crowded by others on a small pit) gets none.
    - Every road but the ramp follows the exact grid route
      (:func:`planner.search.plan`, ``algorithm="exact"``) on the road-free
      terrain, simplified with shapely to about a cell; a simplified segment
      whose cells (sampled every eighth of a cell) would hold a step steeper
      than the grade limit is split until none does, so no road crosses a
      bench face. Each road's first point is a junction, on the centreline of
      the ramp or of an earlier road: where the route last comes within that
      road's width less a cell of it with a drivable step across from a cell
      that road drives over (so not where a road on the next bench merely
      runs close, nor where that road's centreline cuts the corner of a cell
      of the next bench). Its last point is the location.
    - Free zones, 20 km/h: a 16-corner star about each location, each ray cut
      where the location's own ground (floor, bench or rim) ends: loading
      areas ``shovel-N-loading`` about every shovel but ``shovel-1`` (50 m),
      the ``crusher-pad`` (40 m), ``dump-N-tip`` about every dump (60 m), the
      ``park-yard`` (50 m), and about ``shovel-1`` the pit floor as far as it
      reaches, ``shovel-1-floor`` (24 corners).
    """
    t0 = pit.terrain
    profile = profile or VehicleProfile()
    limit = profile.grade_limit
    cell = min(t0.cell_x, t0.cell_y)
    exact = PlanOptions(algorithm="exact")
    n = pit.n_benches

    ramp_xy = _ramp_polyline(pit)
    ramp_w = pit.ramp_width_m
    roads: list[Road] = [Road("ramp", tuple(map(tuple, _simplify(
        t0, limit, ramp_xy, min(1.0, 0.25 * cell)).tolist())), width_m=ramp_w,
        lanes=2 if ramp_w >= 20.0 else 1, speed_limit_kph=_RAMP_SPEED_KPH)]

    # rim roads keep off the crest: rim cells within half a road of the pit are blocked
    inner = (pit.zone != n) & (pit.zone != ZONE_RAMP)
    crest = ndimage.distance_transform_edt(~inner, sampling=(t0.cell_y, t0.cell_x))
    guard = (pit.zone == n) & (crest <= 0.5 * _RIM_ROAD_WIDTH_M - 0.5 * cell)
    keep_free = np.zeros(t0.shape, dtype=bool)
    for c, r in t0.locations.values():
        keep_free[r, c] = True
    guarded = t0.replace(blocked=t0.blocked | (guard & ~keep_free))

    def route(start: Cell, goal: str, guarded_first: bool) -> NDArray[np.float64]:
        for terrain in ((guarded, t0) if guarded_first else (t0,)):
            try:
                return plan(terrain, start, goal, profile, exact).points[:, :2]
            except PlannerError:
                continue
        raise TerrainError(f"no route for the {goal!r} road from cell {start}")

    def add_road(name: str, goal: str, start_xy: NDArray[np.float64], width: float,
                 speed: float, guarded_first: bool) -> None:
        xy = route(start_cell(start_xy), goal, guarded_first)
        pts = shapely.points(xy)
        lines = [shapely.LineString(other.points) for other in roads]
        # how far each route point lies inside each earlier road's core (its edge less a cell)
        depth = np.stack([max(0.5 * other.width_m - cell, 0.5 * cell)
                          - shapely.distance(line, pts) for other, line in zip(roads, lines,
                                                                               strict=True)])
        # the junction: the last route point with a drivable step from an earlier road's
        # centreline (near is not enough: the road may run on the bench above)
        joint: NDArray[np.float64] | None = None
        first = 0
        for i in np.flatnonzero(depth.max(axis=0) >= 0.0)[::-1]:
            for k in np.flatnonzero(depth[:, i] >= 0.0):
                line = lines[int(k)]
                p = np.asarray(line.interpolate(line.project(pts[i])).coords[0][:2])
                # p's cell must be one that road drives over: a centreline through a cell
                # corner touches two more cells, and one may lie on the next bench
                if _cell_of(t0, p) in road_cells(int(k)) and _drivable_segment(
                        t0, limit, p, xy[i]):
                    joint, first = p, int(i)
                    break
            if joint is not None:
                break
        xy = xy[first:]
        if len(xy) < 2:
            return  # the location is on the network already
        if joint is not None and float(np.hypot(*(joint - xy[0]))) > 0.25 * cell:
            xy = np.concatenate([joint[None, :], xy])
        roads.append(Road(name, tuple(map(tuple, _simplify(t0, limit, xy, cell).tolist())),
                          width_m=width, lanes=2 if width >= 20.0 else 1,
                          speed_limit_kph=speed))

    @functools.cache
    def road_cells(k: int) -> frozenset[Cell]:
        """The cells under road ``k``'s centreline (:func:`planner.roads.cells_under`)."""
        pts = np.asarray(roads[k].points)
        return frozenset((int(c), int(r)) for a, b in itertools.pairwise(pts)
                         for c, r in cells_under(t0, a, b))

    def start_cell(xy: NDArray[np.float64]) -> Cell:
        """The ramp cell at ``xy``, or the free ramp cell nearest to it."""
        c, r = _cell_of(t0, xy)
        if pit.ramp[r, c] and not t0.blocked[r, c]:
            return c, r
        rr, cc = np.nonzero(pit.ramp & ~t0.blocked)
        x = t0.origin[0] + cc * t0.cell_x
        y = t0.origin[1] + rr * t0.cell_y
        i = int(np.argmin(np.hypot(x - xy[0], y - xy[1])))
        return int(cc[i]), int(rr[i])

    head, foot = ramp_xy[-1], ramp_xy[0]
    rim_locations, pit_locations, zone_plan = _road_plan(pit)
    for loc in rim_locations:
        add_road(f"{loc}-road", loc, head, _RIM_ROAD_WIDTH_M, _RIM_SPEED_KPH, True)
    access_w = max(min(_ACCESS_ROAD_WIDTH_M, ramp_w), 2.0 * cell)
    for loc in pit_locations:
        c, r = t0.locations[loc]
        x, y, _ = t0.world(c, r)
        if int(pit.zone[r, c]) == 0:
            start = foot
        else:
            start = ramp_xy[int(np.argmin(np.hypot(ramp_xy[:, 0] - x, ramp_xy[:, 1] - y)))]
        add_road(f"{loc}-access", loc, start, access_w, _BENCH_SPEED_KPH, False)

    zones = []
    for loc, zname, radius in zone_plan:
        if radius > 0:
            poly = _star_zone(pit, t0.locations[loc], radius, 16)
        else:
            poly = _star_zone(pit, t0.locations[loc], 2.0 * pit.floor_radius_m, 24)
        zones.append(FreeZone(zname, poly, speed_limit_kph=_ZONE_SPEED_KPH))
    layer = RoadLayer(roads=tuple(roads), zones=tuple(zones), off_road="forbid")
    _check_connected(apply_roads(t0, layer), (profile, profile.empty()))
    return layer


def _check_connected(terrain: Terrain, profiles: tuple[VehicleProfile, ...]) -> None:
    """Raise :class:`TerrainError` naming the first pair of locations with no route between."""
    names = sorted(terrain.locations)
    for prof in profiles:
        graph = move_graph(terrain, prof.grade_limit)
        label = {k: int(graph.component[graph.index(*terrain.locations[k])]) for k in names}
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                if label[a] < 0 or label[a] != label[b]:
                    raise TerrainError(f"the pit's road layer leaves no route from {a!r} to "
                                       f"{b!r} for the {prof.name} truck")


@functools.cache
def _builtin_roads(name: str) -> RoadLayer:
    return pit_roads(builtin_pit(name))


def builtin_roads(name: str) -> RoadLayer:
    """The road layer of built-in site ``name`` (:func:`pit_roads`; built once, then cached).

    >>> layer = builtin_roads("demo")
    >>> [r.name for r in layer.roads][:3], layer.off_road, layer is builtin_roads("demo")
    (['ramp', 'crusher-road', 'dump-1-road'], 'forbid', True)

    Raises
    ------
    TerrainError
        If ``name`` is not in :data:`SITES`.
    """
    builtin_pit(name)  # TerrainError for an unknown name
    return _builtin_roads(name)
