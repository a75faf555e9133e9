"""A grid route turned into a polyline a haul truck can steer.

A route from :func:`planner.search.plan` is a chain of 8-neighbour cells: it
zig-zags, turns on the spot at 45° or 90° and, along a bench crest or the inner
edge of the ramp, cuts the corners of cells whose ground is a bench lower.
:func:`drivable_path` makes of it a polyline a truck can follow; the ground
between cell centres is the bilinear interpolation of ``terrain.z``.

1. **Clean-up of the grid steps.** An axial step between two centres has
   exactly the planner's grade; a diagonal step crosses the two cells beside it,
   and where one of them is a bench lower (the planner's optimal routes hug
   crests: on the demo pit more than half of all diagonal steps do) the
   bilinear ground under the diagonal is far steeper than the limit. Such a
   step is replaced by the two axial steps through the corner cell over which
   both pass the line test below (the one with the smaller height change if
   both do). A step with no such detour is kept as it is (a *forced* step) and
   published as one segment from cell centre to cell centre, its grade the grid
   step's own, listed in :attr:`Drivable.unchecked_segments`. On the demo pit
   this happens once: the hairpin from the rim onto the head of the ramp.
2. **Any-angle shortcuts** (string pulling, the post-smoothing of the Theta*
   literature). From each anchor cell the next anchor is the farthest later
   cell of the route that a straight line reaches, found by doubling the step
   count while the line passes and then bisecting. A line passes when every cell
   within :data:`MARGIN_CELLS` of it (a conservative supercover traversal of
   the line widened by the margin, so it never clips a blocked cell's corner)
   is on the grid and unblocked, and the slope of the bilinear ground *along*
   the line is at most the grade limit at every point. The slope is computed
   exactly, patch by patch (on a bilinear patch it is linear along a line, so
   the two ends of each piece bound it), which is stricter than any sampling:
   every sample-to-sample grade on a passing line is within the limit. This is
   greedy and not optimal: visibility along a route is not monotone, so the
   bisection may miss a farther visible cell, and anchors are cells of the
   route only; the result is not the shortest any-angle polyline near the route.
3. **Curves.** At every interior vertex a circular arc (fillet) tangent to both
   legs replaces the corner. Radii start at ``profile.turning_radius_m`` and are
   shared out (max-min fair, heuristically) where two fillets compete for one
   leg, so neighbouring fillets never overlap; a forced step lends its length to
   no fillet. The arc, as the chords actually published, must pass the line
   test; where it does not, a smaller radius is found by bisection (down to the
   sharp corner, which always passes since both legs do). Where a fillet ends
   tighter than the turning radius, fewer or moved vertices are tried first
   (drop the vertex, merge it with a neighbour into the intersection of their
   outer legs, move it out along its outer bisector so that the arc runs where
   the corner was, or slide it along one of its legs), kept when they widen the
   tightest turns without making the polyline longer than the grid route. Every
   curve that still turns tighter than the turning radius is reported as a
   :class:`TightTurn`, never hidden.
4. **Resampling.** Straights are cut into equal pieces of at most
   ``spacing_m``; arcs into equal chords of at most ``spacing_m`` that turn at
   most :data:`MAX_CHORD_ANGLE_DEG` each (unless that would make chords shorter
   than :data:`MIN_TRIPLE_SPACING_M`). Three consecutive points on an arc of
   radius ``r`` have circumradius ``r`` whatever the chord angle; at a tangent
   point the circumradius is ``|QA| / (2 sin(φ / 2))`` with ``φ`` the chord
   angle and ``|QA|`` at least the chord, so at least ``r``, and where two arcs
   meet it is at least the smaller radius (``sin a + sin b >= sin(a + b)``):
   the polyline turns no tighter than its fillets. The ``z`` of every point is
   the bilinear ground. Every published segment other than a forced step lies
   on a passing line or chord, so its grade ``|dz| / horizontal`` is within the
   grade limit (checked once more at the end against the limit plus
   :data:`GRADE_TOLERANCE`) and every point's nearest cell is unblocked.
5. **Speed caps** per segment: the lowest ``terrain.speed_cap`` of the nearest
   cells of its two ends and its midpoint (``inf`` without caps).

What is optimal and what is not: nothing here is optimal. The polyline is
usually shorter than the grid route (it is any-angle: 1-6 % on the demo pit's
location pairs) but it is neither the shortest nor the fastest drivable curve,
and its cost (:func:`polyline_metrics`) can be below the proven optimum of
``plan(..., algorithm="exact")``, which is optimal over 8-neighbour moves only.
Step 1 can make a stretch longer than the grid route where no shortcut
recovers it (a lone diagonal step becomes two axial ones), so a short route
can come out longer.

>>> import numpy as np
>>> from planner.terrain import Terrain
>>> from planner.vehicle import VehicleProfile
>>> t = Terrain(np.zeros((5, 40)), cell_x=4.0, cell_y=4.0)
>>> cells = np.array([(c, 0 if c < 10 else 1) for c in range(40)])
>>> d = drivable_path(t, cells, VehicleProfile())
>>> d.points[0].tolist(), d.points[-1].tolist(), len(d.tight_turns)
([0.0, 0.0, 0.0], [156.0, 4.0, 0.0], 0)
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from planner.motion import FLAT_EPS_M, steps_of
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

__all__ = [
    "END_ZONE_M",
    "GRADE_TOLERANCE",
    "MARGIN_CELLS",
    "MAX_CHORD_ANGLE_DEG",
    "MIN_TRIPLE_SPACING_M",
    "Drivable",
    "TightTurn",
    "drivable_path",
    "polyline_metrics",
    "turn_radii",
]

GRADE_TOLERANCE = 0.005
"""A published segment's grade may exceed the grade limit by this much (rounding)."""
END_ZONE_M = 30.0
""":attr:`Drivable.min_turn_radius_m` ignores the first and last this many metres."""
MIN_TRIPLE_SPACING_M = 1.0
""":attr:`Drivable.min_turn_radius_m` ignores point triples closer than this."""
MARGIN_CELLS = 0.1
"""Clearance of a line from a blocked cell (or the grid's edge), in cells."""
MAX_CHORD_ANGLE_DEG = 10.0
"""Largest angle an arc turns over one published chord."""

_MAX_CHORD_ANGLE = math.radians(MAX_CHORD_ANGLE_DEG)
_COLLINEAR_SIN = 1e-9  # |sin| of a deflection below this: a straight line
_MERGE_M = 1e-3  # points closer than this are one point
_BISECTIONS = 14
_ROUNDS = 6


@dataclass(frozen=True)
class TightTurn:
    """A place where no curve of the truck's turning radius fits.

    ``x, y`` (world metres) is the middle of the curve actually driven (the
    vertex itself for a sharp corner); ``radius_m`` the smallest circumradius of
    the published points there (the radius of the arc, or the polyline's own
    radius at a sharp corner).
    """

    x: float
    y: float
    radius_m: float


@dataclass(frozen=True, eq=False)
class Drivable:
    """A drivable polyline (see the module notes for how it is made).

    ``points`` is ``(n, 3)`` world ``(x, y, z)``, read-only; the first is the
    start cell's centre and the last the goal cell's. ``speed_cap_mps`` has
    ``n - 1`` entries (``inf``: no cap), read-only. ``min_turn_radius_m`` is the
    smallest circumradius (horizontal) of consecutive point triples whose points
    are at least :data:`MIN_TRIPLE_SPACING_M` apart and lie beyond the first and
    before the last :data:`END_ZONE_M` metres (horizontal, along the polyline);
    None when there is no such triple or all are collinear. ``tight_turns``
    lists every curve tighter than the turning radius. ``unchecked_segments``
    are indices of segments that are a forced grid step (module notes, step 1):
    cell centre to cell centre with the grid step's grade, the ground between
    not checked; usually empty. (A segment whose published grade exceeded
    ``grade_limit +`` :data:`GRADE_TOLERANCE` would be listed too; the
    construction rules that out, and the final check has never found one.)
    """

    points: NDArray[np.float64]
    speed_cap_mps: NDArray[np.float64]
    min_turn_radius_m: float | None
    tight_turns: tuple[TightTurn, ...]
    unchecked_segments: tuple[int, ...] = ()

    @property
    def length_m(self) -> float:
        """Horizontal length in metres."""
        d = np.diff(self.points[:, :2], axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).sum())


# -- compiled checks ------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _cells_ok(blocked: NDArray[np.bool_], u0: float, v0: float, u1: float, v1: float,
              mu: float, mv: float) -> bool:  # pragma: no cover - jit
    """Every cell within ``(mu, mv)`` (cells) of the segment is on the grid and unblocked.

    Grid coordinates: cell ``(c, r)`` is the square ``[c - 0.5, c + 0.5] x [r - 0.5, r + 0.5]``.
    The segment's Minkowski sum with the margin box is walked column by column;
    a cell touched only on its boundary counts (conservative).
    """
    rows, cols = blocked.shape
    umin = min(u0, u1)
    umax = max(u0, u1)
    du = u1 - u0
    dv = v1 - v0
    c_lo = math.floor(umin - mu + 0.5)
    c_hi = math.floor(umax + mu + 0.5)
    if c_lo < 0 or c_hi >= cols:
        return False
    for c in range(c_lo, c_hi + 1):
        if abs(du) < 1e-12:
            va = min(v0, v1)
            vb = max(v0, v1)
        else:
            ua = max(umin, c - 0.5 - mu)
            ub = min(umax, c + 0.5 + mu)
            va = v0 + (ua - u0) / du * dv
            vb = v0 + (ub - u0) / du * dv
            if va > vb:
                va, vb = vb, va
        r_lo = math.floor(va - mv + 0.5)
        r_hi = math.floor(vb + mv + 0.5)
        if r_lo < 0 or r_hi >= rows:
            return False
        for r in range(r_lo, r_hi + 1):
            if blocked[r, c]:
                return False
    return True


@njit(cache=True, nogil=True)
def _slope_at(z: NDArray[np.float64], c0: int, r0: int, u: float, v: float, du: float,
              dv: float) -> float:  # pragma: no cover - jit
    """d z / d t of the bilinear patch ``(c0, r0)`` at ``(u, v)`` along ``(du, dv)`` per unit t."""
    rows, cols = z.shape
    c1 = min(c0 + 1, cols - 1)
    r1 = min(r0 + 1, rows - 1)
    a = u - c0
    b = v - r0
    gu = 1.0
    gv = 1.0
    if a < 0.0:
        a = 0.0
        gu = 0.0
    elif a > 1.0:
        a = 1.0
        gu = 0.0
    if b < 0.0:
        b = 0.0
        gv = 0.0
    elif b > 1.0:
        b = 1.0
        gv = 0.0
    dzdu = (z[r0, c1] - z[r0, c0]) * (1.0 - b) + (z[r1, c1] - z[r1, c0]) * b
    dzdv = (z[r1, c0] - z[r0, c0]) * (1.0 - a) + (z[r1, c1] - z[r0, c1]) * a
    return gu * dzdu * du + gv * dzdv * dv


@njit(cache=True, nogil=True)
def _slope_ok(z: NDArray[np.float64], cx: float, cy: float, limit: float, u0: float, v0: float,
              u1: float, v1: float) -> bool:  # pragma: no cover - jit
    """The bilinear ground's slope along the segment is at most ``limit`` everywhere.

    Exact: on each bilinear patch the slope along a line is linear in the
    position, so it is checked at the two ends of every piece between grid lines.
    """
    rows, cols = z.shape
    du = u1 - u0
    dv = v1 - v0
    hl = math.hypot(du * cx, dv * cy)
    if hl <= 1e-12:
        return True
    bound = limit * hl + 1e-12 * (1.0 + abs(z[0, 0]))
    inf = math.inf
    if du > 0.0:
        ku = math.floor(u0) + 1.0
        tu = (ku - u0) / du
    elif du < 0.0:
        ku = math.ceil(u0) - 1.0
        tu = (ku - u0) / du
    else:
        ku = 0.0
        tu = inf
    if dv > 0.0:
        kv = math.floor(v0) + 1.0
        tv = (kv - v0) / dv
    elif dv < 0.0:
        kv = math.ceil(v0) - 1.0
        tv = (kv - v0) / dv
    else:
        kv = 0.0
        tv = inf
    ta = 0.0
    while ta < 1.0:
        tb = min(tu, tv, 1.0)
        if tb > ta:
            tm = 0.5 * (ta + tb)
            c0 = math.floor(u0 + tm * du)
            r0 = math.floor(v0 + tm * dv)
            c0 = min(max(c0, 0), max(cols - 2, 0))
            r0 = min(max(r0, 0), max(rows - 2, 0))
            sa = _slope_at(z, c0, r0, u0 + ta * du, v0 + ta * dv, du, dv)
            sb = _slope_at(z, c0, r0, u0 + tb * du, v0 + tb * dv, du, dv)
            if abs(sa) > bound or abs(sb) > bound:
                return False
        if tu <= tb:
            ku += 1.0 if du > 0.0 else -1.0
            tu = (ku - u0) / du
        if tv <= tb:
            kv += 1.0 if dv > 0.0 else -1.0
            tv = (kv - v0) / dv
        ta = tb
    return True


@njit(cache=True, nogil=True)
def _segment_ok(blocked: NDArray[np.bool_], z: NDArray[np.float64], cx: float, cy: float,
                limit: float, mu: float, mv: float, u0: float, v0: float, u1: float,
                v1: float) -> bool:  # pragma: no cover - jit
    return (_cells_ok(blocked, u0, v0, u1, v1, mu, mv)
            and _slope_ok(z, cx, cy, limit, u0, v0, u1, v1))


@njit(cache=True, nogil=True)
def _repair(pc: NDArray[np.int64], pr: NDArray[np.int64], blocked: NDArray[np.bool_],
            z: NDArray[np.float64], cx: float, cy: float, limit: float, mu: float,
            mv: float) -> tuple[NDArray[np.int64], NDArray[np.int64],
                                NDArray[np.bool_]]:  # pragma: no cover - jit
    """Grid steps that fail the line test: a diagonal becomes two axial steps if that passes.

    Of the two corner cells, the one whose two steps pass with the smaller
    height change is taken. Returns the new cells and, per step, whether it is
    kept although it fails (a forced step).
    """
    n = pc.size
    oc = np.empty(2 * n, dtype=np.int64)
    orow = np.empty(2 * n, dtype=np.int64)
    forced = np.zeros(2 * n, dtype=np.bool_)
    m = 0
    oc[0] = pc[0]
    orow[0] = pr[0]
    for i in range(n - 1):
        a_c, a_r, b_c, b_r = pc[i], pr[i], pc[i + 1], pr[i + 1]
        diagonal = a_c != b_c and a_r != b_r
        # try 0: the step itself; 1, 2: the first and second leg via corner (b_c, a_r);
        # 3, 4: via corner (a_c, b_r)
        best = -1
        best_dz = math.inf
        corner_ok = True
        for k in range(5 if diagonal else 1):
            if k == 0:
                u0, v0, u1, v1 = float(a_c), float(a_r), float(b_c), float(b_r)
            elif k in (1, 3):
                corner_ok = True
                kc = b_c if k == 1 else a_c
                kr = a_r if k == 1 else b_r
                u0, v0, u1, v1 = float(a_c), float(a_r), float(kc), float(kr)
            else:
                kc = b_c if k == 2 else a_c
                kr = a_r if k == 2 else b_r
                u0, v0, u1, v1 = float(kc), float(kr), float(b_c), float(b_r)
                if not corner_ok:
                    continue
            ok = _segment_ok(blocked, z, cx, cy, limit, mu, mv, u0, v0, u1, v1)
            if k == 0:
                if ok:
                    break
                continue
            if not ok:
                corner_ok = False
            elif k in (2, 4):
                dz = max(abs(z[kr, kc] - z[a_r, a_c]), abs(z[b_r, b_c] - z[kr, kc]))
                if dz < best_dz:
                    best_dz = dz
                    best = 0 if k == 2 else 1
        else:
            if best >= 0:
                m += 1
                oc[m] = b_c if best == 0 else a_c
                orow[m] = a_r if best == 0 else b_r
            else:
                forced[m] = True
        m += 1
        oc[m] = b_c
        orow[m] = b_r
    return oc[:m + 1].copy(), orow[:m + 1].copy(), forced[:m].copy()


@njit(cache=True, nogil=True)
def _pull(pc: NDArray[np.int64], pr: NDArray[np.int64], forced: NDArray[np.bool_],
          blocked: NDArray[np.bool_], z: NDArray[np.float64], cx: float, cy: float,
          limit: float, mu: float, mv: float) -> NDArray[np.int64]:  # pragma: no cover - jit
    """Greedy string pulling: indices of the anchor cells (first and last included).

    From each anchor, the step count to the next is doubled while the line
    passes, then bisected between the last pass and the first failure (greedy,
    not optimal). One step always counts as passing (it passed in :func:`_repair`
    or is a forced step).
    """
    n = pc.size
    out = np.empty(n, dtype=np.int64)
    out[0] = 0
    m = 1
    i = 0
    while i < n - 1:
        last = n - 1 - i
        lo = 1
        hi = last + 1
        k = min(2, last)
        growing = True
        while k > lo:
            if _segment_ok(blocked, z, cx, cy, limit, mu, mv, float(pc[i]), float(pr[i]),
                           float(pc[i + k]), float(pr[i + k])):
                lo = k
            else:
                hi = k
                growing = False
            if growing:
                if lo == last:
                    break
                k = min(2 * lo, last)
            else:
                k = (lo + hi) // 2
        i += lo
        out[m] = i
        m += 1
    return out[:m].copy()


# -- geometry -------------------------------------------------------------------------------


def turn_radii(points: ArrayLike) -> NDArray[np.float64]:
    """Circumradius (horizontal ``x, y``) of each consecutive point triple; ``inf`` if collinear.

    ``points`` is ``(n, 2)`` or ``(n, 3)``; the result has ``max(n - 2, 0)``
    entries. A triple counts as collinear when the sine of its deflection is
    below 1e-9 (or two of its points coincide).

    >>> turn_radii([(0, 0), (1, 1), (2, 0), (3, 0), (4, 0)]).round(6).tolist()
    [1.0, 1.581139, inf]
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"points are (x, y) or (x, y, z) rows, got shape {p.shape}")
    if len(p) < 3:
        return np.zeros(0)
    a, b, c = p[:-2, :2], p[1:-1, :2], p[2:, :2]
    ab = b - a
    bc = c - b
    ca = a - c
    lab = np.hypot(ab[:, 0], ab[:, 1])
    lbc = np.hypot(bc[:, 0], bc[:, 1])
    lca = np.hypot(ca[:, 0], ca[:, 1])
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    den = 2.0 * np.abs(cross)
    straight = den <= 2.0 * _COLLINEAR_SIN * lab * lbc
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(straight, np.inf, lab * lbc * lca / np.where(straight, 1.0, den))
    return np.asarray(r, dtype=np.float64)


def polyline_metrics(points: ArrayLike, speed_cap_mps: ArrayLike | None,
                     profile: VehicleProfile) -> tuple[float, float, float, float]:
    """``(length_m, cost, eta_s, max_grade_pct)`` of driving a polyline with ``profile``.

    The step physics of :func:`fleet_sim.kinematics.leg_times`: 3-D step length
    ``sqrt(h² + dz²)``, grade ``dz / h`` (0 when ``h`` is under 1 nm), speed
    ``profile.speed_mps(grade, cap)`` with the segment's cap; ``eta_s`` sums
    step / speed, ``cost = v0_mps * eta_s`` (eq. 6 where no cap binds),
    ``max_grade_pct`` is the steepest ``|grade|`` in per cent. ``speed_cap_mps``
    has one entry a segment (``inf``: none) or is None for no caps.

    >>> p = VehicleProfile()
    >>> length, cost, eta, grade = polyline_metrics([(0, 0, 0), (5, 0, 0.4)], None, p)
    >>> round(length, 3), round(eta, 3), round(grade, 1), round(cost / p.v0_mps, 3)
    (5.016, 1.344, 8.0, 1.344)
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points are (x, y, z) rows, at least one, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("points must be finite")
    if len(pts) < 2:
        return 0.0, 0.0, 0.0, 0.0
    cap = None
    if speed_cap_mps is not None:
        cap = np.asarray(speed_cap_mps, dtype=np.float64).reshape(-1)
        if cap.shape != (len(pts) - 1,):
            raise ValueError(f"speed_cap_mps needs {len(pts) - 1} entries (one a segment), "
                             f"got shape {np.shape(speed_cap_mps)}")
        if np.isnan(cap).any() or (cap <= 0).any():
            raise ValueError("speed caps must be positive m/s (inf where none)")
    step, grade = steps_of(pts)
    speed = np.asarray(profile.speed_mps(grade, cap), dtype=np.float64).reshape(-1)
    eta = float(np.sum(step / speed))
    return (float(step.sum()), profile.v0_mps * eta, eta, float(np.abs(grade).max() * 100.0))


def _bilinear(terrain: Terrain, u: NDArray[np.float64], v: NDArray[np.float64]
              ) -> NDArray[np.float64]:
    """Bilinear ``z`` at grid coordinates ``(u, v)`` (clamped to the grid)."""
    z = terrain.z
    rows, cols = z.shape
    u = np.clip(u, 0.0, cols - 1.0)
    v = np.clip(v, 0.0, rows - 1.0)
    c0 = np.clip(np.floor(u).astype(np.int64), 0, max(cols - 2, 0))
    r0 = np.clip(np.floor(v).astype(np.int64), 0, max(rows - 2, 0))
    c1 = np.minimum(c0 + 1, cols - 1)
    r1 = np.minimum(r0 + 1, rows - 1)
    a = u - c0
    b = v - r0
    return (z[r0, c0] * (1 - a) * (1 - b) + z[r0, c1] * a * (1 - b)
            + z[r1, c0] * (1 - a) * b + z[r1, c1] * a * b)


@njit(cache=True, nogil=True)
def _arc_count(sweep: float, r: float, spacing: float) -> int:  # pragma: no cover - jit
    """Chords of a fillet of radius ``r`` turning ``sweep`` radians (0: a sharp corner)."""
    if r <= 0.0 or sweep == 0.0:
        return 0
    length = r * sweep
    by_angle = min(math.ceil(sweep / _MAX_CHORD_ANGLE - 1e-9),
                   math.floor(length / MIN_TRIPLE_SPACING_M))  # no chords under 1 m for it
    return max(1, by_angle, math.ceil(length / spacing - 1e-9))


@njit(cache=True, nogil=True)
def _arc_fill(vx: float, vy: float, ix: float, iy: float, ux: float, uy: float, theta: float,
              tan_half: float, r: float, n: int, out: NDArray[np.float64],
              start: int) -> None:  # pragma: no cover - jit
    """Write the fillet's ``n + 1`` points (tangent point in, chord points, tangent point out).

    ``(vx, vy)`` is the vertex, ``(ix, iy)`` and ``(ux, uy)`` the unit directions of
    the legs in and out, ``theta`` the signed deflection (positive: left turn).
    With ``n == 0`` the one point is the vertex (a sharp corner).
    """
    if n == 0:
        out[start, 0] = vx
        out[start, 1] = vy
        return
    T = r * tan_half
    p1x = vx - T * ix
    p1y = vy - T * iy
    sgn = 1.0 if theta > 0.0 else -1.0
    ccx = p1x - sgn * r * iy
    ccy = p1y + sgn * r * ix
    a0 = math.atan2(p1y - ccy, p1x - ccx)
    sweep = abs(theta)
    out[start, 0] = p1x
    out[start, 1] = p1y
    for i in range(1, n):
        ang = a0 + sgn * sweep * i / n
        out[start + i, 0] = ccx + r * math.cos(ang)
        out[start + i, 1] = ccy + r * math.sin(ang)
    out[start + n, 0] = vx + T * ux
    out[start + n, 1] = vy + T * uy


@njit(cache=True, nogil=True)
def _corners(xy: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                               NDArray[np.float64],
                                               NDArray[np.float64]]:  # pragma: no cover - jit
    """Unit leg directions ``(m - 1, 2)``, leg lengths, signed deflection and ``tan(|θ| / 2)``.

    ``tan_half`` is 0 at a straight-through vertex, ``inf`` at a reversal, and 0
    at the two ends.
    """
    m = xy.shape[0]
    dirs = np.empty((m - 1, 2))
    lengths = np.empty(m - 1)
    for s in range(m - 1):
        dx = xy[s + 1, 0] - xy[s, 0]
        dy = xy[s + 1, 1] - xy[s, 1]
        h = math.hypot(dx, dy)
        lengths[s] = h
        dirs[s, 0] = dx / h if h > 0.0 else 1.0
        dirs[s, 1] = dy / h if h > 0.0 else 0.0
    theta = np.zeros(m)
    tan_half = np.zeros(m)
    for k in range(1, m - 1):
        ix, iy, ux, uy = dirs[k - 1, 0], dirs[k - 1, 1], dirs[k, 0], dirs[k, 1]
        th = math.atan2(ix * uy - iy * ux, ix * ux + iy * uy)
        theta[k] = th
        if abs(math.sin(th)) <= _COLLINEAR_SIN and math.cos(th) > 0.0:
            tan_half[k] = 0.0
        elif abs(th) >= math.pi - 1e-9:
            tan_half[k] = math.inf
        else:
            tan_half[k] = math.tan(0.5 * abs(th))
    return dirs, lengths, theta, tan_half


@njit(cache=True, nogil=True)
def _allocate(tan_half: NDArray[np.float64], avail: NDArray[np.float64],
              caps: NDArray[np.float64]) -> NDArray[np.float64]:  # pragma: no cover - jit
    """Radii per vertex such that neighbouring fillets never overlap on a leg.

    Max-min fair (heuristically): every vertex first gets the equal-radius share
    of both its legs, then the most constrained grow first into what their
    neighbours left. ``caps`` bounds each radius; ``avail`` is the usable length
    of each leg (0 on a forced grid step). A vertex with ``tan_half`` 0 has no
    arc, one with ``inf`` (a reversal) only the sharp corner.
    """
    m = tan_half.size
    t = np.zeros(m)  # tangent length per unit radius, 0 where no arc
    r = np.zeros(m)
    for k in range(1, m - 1):
        if math.isfinite(tan_half[k]) and caps[k] > 0.0:
            t[k] = tan_half[k]
            r[k] = caps[k]
    for k in range(1, m - 1):
        if t[k] > 0.0:
            r[k] = min(r[k], avail[k - 1] / (t[k] + t[k - 1]), avail[k] / (t[k] + t[k + 1]))
    order = np.arange(1, m - 1)
    for i in range(1, order.size):  # insertion sort by radius: few vertices, no sort kernel
        j = i
        while j > 0 and r[order[j - 1]] > r[order[j]]:
            order[j - 1], order[j] = order[j], order[j - 1]
            j -= 1
    for q in order:
        if t[q] > 0.0:
            room_in = (avail[q - 1] - r[q - 1] * t[q - 1]) / t[q]
            room_out = (avail[q] - r[q + 1] * t[q + 1]) / t[q]
            r[q] = max(r[q], min(caps[q], room_in, room_out), 0.0)
    return r


@njit(cache=True, nogil=True)
def _arc_ok(xy: NDArray[np.float64], dirs: NDArray[np.float64], theta: NDArray[np.float64],
            tan_half: NDArray[np.float64], k: int, r: float, spacing: float,
            blocked: NDArray[np.bool_], z: NDArray[np.float64], ox: float, oy: float,
            cx: float, cy: float, limit: float, mu: float,
            mv: float) -> bool:  # pragma: no cover - jit
    """The published chords of the fillet of radius ``r`` at vertex ``k`` pass the line test."""
    n = _arc_count(abs(theta[k]), r, spacing)
    if n == 0:
        return True
    buf = np.empty((n + 1, 2))
    _arc_fill(xy[k, 0], xy[k, 1], dirs[k - 1, 0], dirs[k - 1, 1], dirs[k, 0], dirs[k, 1],
              theta[k], tan_half[k], r, n, buf, 0)
    for i in range(n):
        if not _segment_ok(blocked, z, cx, cy, limit, mu, mv, (buf[i, 0] - ox) / cx,
                           (buf[i, 1] - oy) / cy, (buf[i + 1, 0] - ox) / cx,
                           (buf[i + 1, 1] - oy) / cy):
            return False
    return True


@njit(cache=True, nogil=True)
def _fillet_radii(xy: NDArray[np.float64], forced: NDArray[np.bool_], used_first: float,
                  used_last: float, radius: float, spacing: float, blocked: NDArray[np.bool_],
                  z: NDArray[np.float64], ox: float, oy: float, cx: float, cy: float,
                  limit: float, mu: float, mv: float) -> NDArray[np.float64]:
    # pragma: no cover - jit
    """Radius per vertex (0: sharp corner) whose published arc passes the line test.

    Allocate (:func:`_allocate`), check every arc, bisect a failing one down to
    the largest radius found to pass (bisection: not necessarily the largest
    that passes) and cap it there, allocate again so that its neighbours may use
    what it freed, and repeat; the last round only shrinks failing arcs, so
    every returned radius has passed. ``used_first`` and ``used_last`` are taken
    off the first and last leg: for a piece of a longer chain, what the fillets
    at its two ends (kept as they are) use of them.
    """
    m = xy.shape[0]
    dirs, lengths, theta, tan_half = _corners(xy)
    avail = lengths.copy()
    avail[0] = max(avail[0] - used_first, 0.0)
    avail[m - 2] = max(avail[m - 2] - used_last, 0.0)
    for s in range(m - 1):
        if forced[s]:
            avail[s] = 0.0
    caps = np.full(m, radius)
    checked = np.full(m, -1.0)
    r = _allocate(tan_half, avail, caps)
    for round_ in range(_ROUNDS + 1):
        changed = False
        for k in range(1, m - 1):
            if tan_half[k] == 0.0 or r[k] <= 0.0 or r[k] == checked[k]:
                continue
            lo = 0.0
            hi = r[k]
            trial = hi
            for it in range(_BISECTIONS + 1):  # the radius itself, then bisection
                if _arc_ok(xy, dirs, theta, tan_half, k, trial, spacing, blocked, z, ox, oy,
                           cx, cy, limit, mu, mv):
                    lo = trial
                    if it == 0:
                        break
                else:
                    hi = trial
                trial = 0.5 * (lo + hi)
            if lo < r[k]:
                caps[k] = lo
                r[k] = lo
                changed = True
            checked[k] = lo
        if not changed or round_ == _ROUNDS:
            break
        r = _allocate(tan_half, avail, caps)
    return r


@njit(cache=True, nogil=True)
def _publish(xy: NDArray[np.float64], forced: NDArray[np.bool_], r: NDArray[np.float64],
             spacing: float) -> tuple[NDArray[np.float64], NDArray[np.int64],
                                      NDArray[np.int64],
                                      NDArray[np.bool_]]:  # pragma: no cover - jit
    """The resampled polyline: points, per vertex its first and last point, forced segments.

    Straights are cut into equal pieces of at most ``spacing`` (a forced leg is
    one piece); a leftover straight shorter than 1 mm is dropped.
    """
    m = xy.shape[0]
    dirs, lengths, theta, tan_half = _corners(xy)
    narc = np.zeros(m, dtype=np.int64)
    for k in range(1, m - 1):
        narc[k] = _arc_count(abs(theta[k]), r[k], spacing) if tan_half[k] != 0.0 else 0
    total = 1
    for s in range(m - 1):
        total += max(1, math.ceil(lengths[s] / spacing)) + 1
    for k in range(1, m - 1):
        total += narc[k] + 1
    out = np.empty((total, 2))
    seg_forced = np.zeros(total, dtype=np.bool_)
    first = np.zeros(m, dtype=np.int64)
    last = np.zeros(m, dtype=np.int64)
    out[0, 0] = xy[0, 0]
    out[0, 1] = xy[0, 1]
    cnt = 1
    buf = np.empty((1, 2))
    for k in range(1, m):
        if k < m - 1:
            nk = narc[k]
            buf = np.empty((nk + 1, 2))
            _arc_fill(xy[k, 0], xy[k, 1], dirs[k - 1, 0], dirs[k - 1, 1], dirs[k, 0],
                      dirs[k, 1], theta[k], tan_half[k], r[k], nk, buf, 0)
        else:
            nk = 0
            buf = np.empty((1, 2))
            buf[0, 0] = xy[k, 0]
            buf[0, 1] = xy[k, 1]
        ax = out[cnt - 1, 0]
        ay = out[cnt - 1, 1]
        bx = buf[0, 0]
        by = buf[0, 1]
        dist = math.hypot(bx - ax, by - ay)
        if dist >= _MERGE_M:
            n = 1 if forced[k - 1] else max(1, math.ceil(dist / spacing - 1e-9))
            for i in range(1, n):
                out[cnt, 0] = ax + (bx - ax) * i / n
                out[cnt, 1] = ay + (by - ay) * i / n
                cnt += 1
            out[cnt, 0] = bx
            out[cnt, 1] = by
            if forced[k - 1]:
                seg_forced[cnt - 1] = True
            cnt += 1
        elif k == m - 1:  # end exactly on the goal
            out[cnt - 1, 0] = bx
            out[cnt - 1, 1] = by
        first[k] = cnt - 1
        for i in range(1, nk + 1):
            out[cnt, 0] = buf[i, 0]
            out[cnt, 1] = buf[i, 1]
            cnt += 1
        last[k] = cnt - 1
    return out[:cnt].copy(), first, last, seg_forced[:cnt - 1].copy()


@dataclass
class _Ctx:
    terrain: Terrain
    limit: float
    mu: float
    mv: float
    spacing: float
    radius: float
    budget_m: float  # changes that make the polyline longer than this are refused

    def grid(self) -> tuple[NDArray[np.bool_], NDArray[np.float64], float, float, float, float,
                            float, float, float]:
        t = self.terrain
        return (t.blocked, t.z, t.origin[0], t.origin[1], t.cell_x, t.cell_y, self.limit,
                self.mu, self.mv)

    def line_ok(self, a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
        t = self.terrain
        ox, oy = t.origin
        return bool(_segment_ok(t.blocked, t.z, t.cell_x, t.cell_y, self.limit, self.mu,
                                self.mv, (a[0] - ox) / t.cell_x, (a[1] - oy) / t.cell_y,
                                (b[0] - ox) / t.cell_x, (b[1] - oy) / t.cell_y))

    def radii(self, xy: NDArray[np.float64], forced: NDArray[np.bool_], used_first: float = 0.0,
              used_last: float = 0.0) -> NDArray[np.float64]:
        return np.asarray(_fillet_radii(xy, forced, used_first, used_last, self.radius,
                                        self.spacing, *self.grid()))


def _length(xy: NDArray[np.float64], r: NDArray[np.float64]) -> float:
    """Horizontal length of the filleted polyline (arcs as arcs)."""
    _, lengths, theta, tan_half = _corners(xy)
    arc = (r > 0.0) & (tan_half > 0.0) & np.isfinite(tan_half)
    saved = np.where(arc, 2.0 * r * np.where(arc, tan_half, 0.0) - r * np.abs(theta), 0.0)
    return float(lengths.sum() - saved.sum())


def _score(r: NDArray[np.float64], tan_half: NDArray[np.float64], radius: float,
           size: int) -> NDArray[np.float64]:
    """Fillet radii (capped at the turning radius) ascending, padded to ``size``: compare these."""
    vals = np.where(tan_half[1:-1] != 0.0, np.minimum(r[1:-1], radius), radius)
    return np.concatenate([np.sort(vals), np.full(size - len(vals), radius)])


def _better(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """``a`` lexicographically above ``b``, ignoring differences under 1 µm."""
    diff = np.flatnonzero(np.abs(a - b) > 1e-6)
    return bool(diff.size) and bool(a[diff[0]] > b[diff[0]])


_WINDOW = 6  # vertices on each side of a change whose fillets are recomputed


def _used(r: NDArray[np.float64], tan_half: NDArray[np.float64], k: int) -> float:
    """Length of each leg the fillet at vertex ``k`` takes."""
    t = tan_half[k]
    return float(r[k] * t) if r[k] > 0.0 and 0.0 < t < math.inf else 0.0


def _fewer_vertices(ctx: _Ctx, xy: NDArray[np.float64], forced: NDArray[np.bool_]
                    ) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]:
    """Where a fillet is tight, try fewer vertices; keep a change that makes the turns wider.

    Candidates per tight vertex ``k``, in this order: drop it (the line between
    its neighbours must pass); merge it with a neighbour turning the same way
    into the intersection of their outer legs (both extended legs must pass);
    move it out along its outer bisector by about the distance between a vertex
    and the middle of its fillet of the turning radius (1, 2 or 0.5 times), so
    that the arc runs where the corner was (both new legs must pass); slide it
    back along its leg in or on along its leg out by a half, a quarter or three
    quarters of that leg (the new leg across the corner must pass). The first
    candidate that makes the ascending list of fillet radii (capped at the
    turning radius) lexicographically larger, without making the polyline longer
    than the grid route (``ctx.budget_m``) or than it was, is kept; then the
    search repeats (a vertex whose neighbourhood is unchanged since its
    candidates failed is not tried again). Greedy: not the best set of changes.

    A candidate's fillets are recomputed only for the :data:`_WINDOW` vertices on
    each side of the change, the fillets beyond kept as they are (so the result
    stays feasible and checked); at the end the fillets of the whole chain are
    computed once more and taken if they are not worse.
    """
    radius = ctx.radius
    r = ctx.radii(xy, forced)
    current = _length(xy, r)
    failed: set[bytes] = set()
    for _ in range(len(xy)):
        m = len(xy)
        _, _, theta, tan_half = _corners(xy)
        tight = np.flatnonzero((tan_half[1:-1] != 0.0) & (r[1:-1] < radius * (1.0 - 1e-9))) + 1
        done = False
        for k in tight[np.argsort(r[tight], kind="stable")].tolist():
            key = xy[max(k - 2, 0):k + 3].tobytes() + forced[max(k - 2, 0):k + 2].tobytes()
            if key in failed:
                continue
            for a, b, new in _candidates(ctx, xy, forced, theta, k):
                c_xy = np.concatenate([xy[:a], new, xy[b + 1:]])
                c_forced = np.concatenate([forced[:a], np.zeros(len(new), dtype=bool),
                                           forced[b + 1:]])[:len(c_xy) - 1]
                lo = max(a - _WINDOW, 0)
                hi_old = min(b + _WINDOW, m - 1)
                hi_new = min(a + len(new) - 1 + _WINDOW, len(c_xy) - 1)
                used = (_used(r, tan_half, lo), _used(r, tan_half, hi_old))
                w_r = ctx.radii(c_xy[lo:hi_new + 1], c_forced[lo:hi_new], *used)
                w_r[0], w_r[-1] = r[lo], r[hi_old]
                old_r = r[lo:hi_old + 1]
                _, _, _, w_tan = _corners(c_xy[lo:hi_new + 1])
                _, _, _, o_tan = _corners(xy[lo:hi_old + 1])
                size = max(len(old_r), len(w_r)) - 2
                delta = (_length(c_xy[lo:hi_new + 1], w_r) - _length(xy[lo:hi_old + 1], old_r))
                if (_better(_score(w_r, w_tan, radius, size), _score(old_r, o_tan, radius, size))
                        and (current + delta <= ctx.budget_m or delta <= 0.0)):
                    r = np.concatenate([r[:lo], w_r, r[hi_old + 1:]])
                    xy, forced, current = c_xy, c_forced, current + delta
                    done = True
                    break
            if done:
                break
            failed.add(key)
        if not done:
            break
    again = ctx.radii(xy, forced)
    _, _, _, tan_half = _corners(xy)
    if not _better(_score(r, tan_half, radius, len(r) - 2),
                   _score(again, tan_half, radius, len(r) - 2)) and (
            _length(xy, again) <= max(current, ctx.budget_m)):
        r = again
    return xy, forced, r


def _candidates(ctx: _Ctx, xy: NDArray[np.float64], forced: NDArray[np.bool_],
                theta: NDArray[np.float64], k: int
                ) -> Iterator[tuple[int, int, NDArray[np.float64]]]:
    """Changes around the tight vertex ``k``: vertices ``a..b`` become the points ``new``."""
    m = len(xy)
    if forced[k - 1] or forced[k]:
        return
    none = np.zeros((0, 2))
    if ctx.line_ok(xy[k - 1], xy[k + 1]):
        yield k, k, none
    for j in (k - 1, k):  # merge vertices j and j + 1
        if j < 1 or j + 1 > m - 2 or forced[j - 1:j + 2].any():
            continue
        if theta[j] * theta[j + 1] <= 0 or abs(theta[j]) + abs(theta[j + 1]) >= math.pi - 1e-6:
            continue
        p, q = xy[j - 1], xy[j + 2]
        d1 = xy[j] - p
        d2 = xy[j + 2] - xy[j + 1]
        den = d1[0] * d2[1] - d1[1] * d2[0]
        if den == 0.0:
            continue
        w = q - p
        s = (w[0] * d2[1] - w[1] * d2[0]) / den
        x = p + s * d1
        if s <= 1.0 or not (ctx.line_ok(p, x) and ctx.line_ok(x, q)):
            continue
        yield j, j + 1, x[None, :]
    # move the vertex out along its outer bisector, so that the arc passes where it was
    th = abs(theta[k])
    if th < math.pi - 1e-6:
        d_in = xy[k] - xy[k - 1]
        d_out = xy[k + 1] - xy[k]
        b = d_in / math.hypot(*d_in) - d_out / math.hypot(*d_out)
        b /= math.hypot(*b)
        t = ctx.terrain
        need = ctx.radius * (1.0 / math.cos(0.5 * th) - 1.0) + MARGIN_CELLS * min(t.cell_x,
                                                                                t.cell_y)
        for scale in (1.0, 2.0, 0.5):
            x = xy[k] + scale * need * b
            if ctx.line_ok(xy[k - 1], x) and ctx.line_ok(x, xy[k + 1]):
                yield k, k, x[None, :]
    # slide the vertex back along the leg in or on along the leg out (cuts the corner)
    for frac in (0.5, 0.25, 0.75):
        for side in (-1, 1):
            leg = xy[k] - xy[k - 1] if side < 0 else xy[k + 1] - xy[k]
            x = xy[k] + side * frac * leg
            if ctx.line_ok(x, xy[k + 1]) if side < 0 else ctx.line_ok(xy[k - 1], x):
                yield k, k, x[None, :]


def _validate(terrain: Terrain, cells: ArrayLike) -> NDArray[np.int64]:
    try:
        a = np.asarray(cells, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cells must be (col, row) rows of integers: {exc}") from None
    if a.ndim != 2 or a.shape[1] != 2 or len(a) == 0:
        raise ValueError(f"cells are (col, row) rows, at least one, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("cells must be finite integers")
    if (a != np.round(a)).any():
        raise ValueError("cells must be integers (col, row)")
    p = a.astype(np.int64)
    bad = (p[:, 0] < 0) | (p[:, 0] >= terrain.cols) | (p[:, 1] < 0) | (p[:, 1] >= terrain.rows)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"cell {tuple(p[i].tolist())} at index {i} is outside the grid: "
                         f"columns 0..{terrain.cols - 1}, rows 0..{terrain.rows - 1}")
    blocked = terrain.blocked[p[:, 1], p[:, 0]]
    if blocked.any():
        i = int(np.argmax(blocked))
        raise ValueError(f"cell {tuple(p[i].tolist())} at index {i} is blocked")
    keep = np.ones(len(p), dtype=bool)
    keep[1:] = (np.diff(p, axis=0) != 0).any(axis=1)  # repeated cells: one
    p = p[keep]
    jump = np.abs(np.diff(p, axis=0)).max(axis=1) > 1 if len(p) > 1 else np.zeros(0, bool)
    if jump.any():
        i = int(np.argmax(jump))
        raise ValueError(f"cells {tuple(p[i].tolist())} and {tuple(p[i + 1].tolist())} are not "
                         f"neighbours: a route is a chain of 8-neighbour cells")
    return np.ascontiguousarray(p)


def _drop_loops(pc: NDArray[np.int64], pr: NDArray[np.int64], forced: NDArray[np.bool_],
                cols: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """The route without loops (a cell visited twice: what lies between goes)."""
    flat = pr * cols + pc
    if len(np.unique(flat)) == len(flat):
        return pc, pr, forced
    seen: dict[int, int] = {}
    keep: list[int] = []
    keep_f: list[bool] = []
    for i, f in enumerate(flat.tolist()):
        if f in seen:
            j = seen[f]
            for g in keep[j + 1:]:
                del seen[g]
            del keep[j + 1:], keep_f[j:]
        else:
            if i > 0:
                keep_f.append(bool(forced[i - 1]))
            seen[f] = len(keep)
            keep.append(f)
    a = np.array(keep, dtype=np.int64)
    return a % cols, a // cols, np.array(keep_f, dtype=bool)


def _readonly(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def drivable_path(terrain: Terrain, cells: ArrayLike, profile: VehicleProfile, *,
                  spacing_m: float = 5.0) -> Drivable:
    """The drivable polyline of a grid route (module notes: how, and what is not optimal).

    Parameters
    ----------
    terrain
        The terrain the route was planned on.
    cells
        The route as ``(col, row)`` rows, start to goal, consecutive cells
        8-neighbours (``PlanResult.path``); repeated consecutive cells are merged.
    profile
        The truck: its ``grade_limit`` and ``turning_radius_m`` are used.
    spacing_m
        Largest distance between published points along straights and arcs.

    Raises
    ------
    ValueError
        For cells that are not ``(n, 2)`` finite integers, lie off the grid or on
        a blocked cell, or are not 8-neighbours, and for a bad ``spacing_m``.

    Notes
    -----
    Not optimal (module notes): a greedy any-angle shortening of the route,
    usually shorter than it and possibly cheaper than the grid optimum, with
    fillets of the turning radius wherever they fit and a :class:`TightTurn`
    wherever they do not. Steps 1-2 take about 0.3 ms for a 1000-cell route
    (compiled kernels); the whole call 1-2 ms on the demo pit's routes and
    3-5 ms for a 1000-cell one, most of it spent reworking tight corners.
    """
    if not (isinstance(spacing_m, int | float) and math.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"spacing_m must be a positive number of metres, got {spacing_m!r}")
    path = _validate(terrain, cells)
    t = terrain
    ox, oy = t.origin
    if len(path) == 1:
        c, r = path[0]
        pts = np.array([[ox + c * t.cell_x, oy + r * t.cell_y, t.z[r, c]]])
        return Drivable(points=_readonly(pts), speed_cap_mps=_readonly(np.zeros(0)),
                        min_turn_radius_m=None, tight_turns=())
    ctx = _Ctx(terrain=t, limit=float(profile.grade_limit), mu=MARGIN_CELLS, mv=MARGIN_CELLS,
               spacing=float(spacing_m), radius=float(profile.turning_radius_m),
               budget_m=float(np.hypot(np.diff(path[:, 0]) * t.cell_x,
                                       np.diff(path[:, 1]) * t.cell_y).sum()))
    args = (t.blocked, t.z, t.cell_x, t.cell_y, ctx.limit, ctx.mu, ctx.mv)
    pc, pr, forced = _repair(np.ascontiguousarray(path[:, 0]), np.ascontiguousarray(path[:, 1]),
                             *args)
    pc, pr, forced = _drop_loops(pc, pr, forced, t.cols)
    if len(pc) == 1:  # the route loops back to its start
        return drivable_path(terrain, path[:1], profile, spacing_m=spacing_m)
    anchors = _pull(pc, pr, forced, *args)
    xy = np.column_stack([ox + pc[anchors] * t.cell_x, oy + pr[anchors] * t.cell_y])
    seg_forced = (np.diff(anchors) == 1) & forced[anchors[:-1]]
    return _build(ctx, xy, np.ascontiguousarray(seg_forced))


def _build(ctx: _Ctx, xy: NDArray[np.float64], forced: NDArray[np.bool_]) -> Drivable:
    """Fillets, resampling, heights, caps and the turn report for vertices ``xy``."""
    # straight-through vertices go (their legs are one line, which passes wherever both do)
    _, _, _, tan_half = _corners(xy)
    keep = np.ones(len(xy), dtype=bool)
    keep[1:-1] = ~((tan_half[1:-1] == 0.0) & ~forced[:-1] & ~forced[1:])
    if not keep.all():
        idx = np.flatnonzero(keep)
        forced = np.array([forced[idx[i]:idx[i + 1]].any() for i in range(len(idx) - 1)],
                          dtype=bool)
        xy = xy[idx]
    xy, forced, radii = _fewer_vertices(ctx, xy, forced)
    out_xy, first, last, seg_forced = _publish(xy, forced, radii, ctx.spacing)
    t = ctx.terrain
    u = (out_xy[:, 0] - t.origin[0]) / t.cell_x
    v = (out_xy[:, 1] - t.origin[1]) / t.cell_y
    pts = np.column_stack([out_xy, _bilinear(t, u, v)])
    for i in (0, -1):  # the end cells' own heights, free of the rounding of u, v
        pts[i, 2] = t.z[int(np.rint(v[i])), int(np.rint(u[i]))]
    cap = _segment_caps(t, u, v)
    # the final check (a safety net: passing lines and chords cannot fail it)
    d = np.diff(pts, axis=0)
    h = np.hypot(d[:, 0], d[:, 1])
    steep = (h > FLAT_EPS_M) & (np.abs(d[:, 2]) > (ctx.limit + GRADE_TOLERANCE) * h)
    seg_forced = seg_forced | steep

    # the turn report: every fillet under the turning radius
    _, _, _, tan_half = _corners(xy)
    rad = turn_radii(pts)
    tight: list[TightTurn] = []
    low = np.concatenate([[False], rad < ctx.radius * (1.0 - 1e-9), [False]])  # per point
    for k in range(1, len(xy) - 1):
        if tan_half[k] == 0.0 or radii[k] >= ctx.radius * (1.0 - 1e-9):
            continue
        lo, hi = first[k], last[k]
        driven = rad[max(lo - 1, 0):min(hi, len(rad))]  # triples centred on the fillet
        rk = float(driven.min()) if driven.size else math.inf
        if rk >= ctx.radius * (1.0 - 1e-9):  # a slight bend: the published points turn wide
            continue
        mid = 0.5 * (out_xy[(lo + hi) // 2] + out_xy[(lo + hi + 1) // 2])
        tight.append(TightTurn(x=float(mid[0]), y=float(mid[1]), radius_m=rk))
        low[lo:hi + 1] = False
    # a safety net: any other run of points turning tighter is reported too (none expected)
    edges = np.flatnonzero(np.diff(low.astype(np.int8)))
    for a, b in zip(edges[::2] + 1, edges[1::2], strict=True):
        i = int(a + np.argmin(rad[a - 1:b]))
        tight.append(TightTurn(x=float(out_xy[i, 0]), y=float(out_xy[i, 1]),
                               radius_m=float(rad[i - 1])))
    return Drivable(points=_readonly(pts), speed_cap_mps=_readonly(cap),
                    min_turn_radius_m=_min_radius(pts, rad), tight_turns=tuple(tight),
                    unchecked_segments=tuple(int(i) for i in np.flatnonzero(seg_forced)))


def _segment_caps(t: Terrain, u: NDArray[np.float64], v: NDArray[np.float64]
                  ) -> NDArray[np.float64]:
    """Per segment the lowest speed cap of the nearest cells of its ends and midpoint."""
    if t.speed_cap is None:
        return np.full(len(u) - 1, np.inf)
    cap = t.speed_cap.astype(np.float64)

    def at(uu: NDArray[np.float64], vv: NDArray[np.float64]) -> NDArray[np.float64]:
        c = np.clip(np.rint(uu).astype(np.int64), 0, t.cols - 1)
        r = np.clip(np.rint(vv).astype(np.int64), 0, t.rows - 1)
        return np.asarray(cap[r, c])

    ends = at(u, v)
    mid = at(0.5 * (u[:-1] + u[1:]), 0.5 * (v[:-1] + v[1:]))
    return np.minimum(np.minimum(ends[:-1], ends[1:]), mid)


def _min_radius(pts: NDArray[np.float64], rad: NDArray[np.float64]) -> float | None:
    if len(pts) < 3:
        return None
    d = np.diff(pts[:, :2], axis=0)
    h = np.hypot(d[:, 0], d[:, 1])
    s = np.concatenate([[0.0], np.cumsum(h)])
    total = s[-1]
    ac = np.hypot(*(pts[2:, :2] - pts[:-2, :2]).T)
    ok = ((s[:-2] >= END_ZONE_M) & (s[2:] <= total - END_ZONE_M)
          & (h[:-1] >= MIN_TRIPLE_SPACING_M) & (h[1:] >= MIN_TRIPLE_SPACING_M)
          & (ac >= MIN_TRIPLE_SPACING_M) & np.isfinite(rad))
    if not ok.any():
        return None
    return float(rad[ok].min())
