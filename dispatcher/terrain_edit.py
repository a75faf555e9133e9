"""Terrain updates: a :class:`~dispatcher.protocol.TerrainUpdate` in, a new terrain and a mask out.

``apply_update(terrain, update)`` applies the update's ops in order to copies
of the elevation and obstacle arrays and returns a :class:`TerrainEdit`: the
new :class:`~planner.terrain.Terrain` (a new version) and the mask of cells
whose elevation or blocked flag differs from before. The old terrain is not
touched (terrains are immutable).

Ops: ``block`` and ``unblock`` set the obstacle flag (``unblock`` never opens
the terrain's ``off_limits`` cells: off-road ground where the site forbids it); ``set_z`` sets the
elevation to ``z_m``; ``add_z`` adds ``z_m`` to it. Named locations are
always kept, also on cells that get blocked (a route to one is then refused
with ``goal_blocked``), and cell sizes and origin never change.

Regions, in cell units:

- ``rect`` ``[c0, r0, c1, r1]``: columns ``c0..c1`` and rows ``r0..r1``,
  both inclusive;
- ``polygon``: vertices ``(col, row)``; cell ``(c, r)`` belongs to it when its
  centre, the point ``(c, r)``, lies inside the polygon **or on its boundary**
  (matplotlib's ``Path.contains_points``, run with the outline widened by
  1e-9 cell, so that the answer on the boundary does not depend on the
  vertex order). Self-intersecting polygons get matplotlib's fill rule.

A region that sticks out of the grid is clipped to it. Errors (raised before
anything is returned; the terrain is unchanged)::

    OutOfBounds (planner.errors)   a region lies entirely off the grid
    BadRequest (dispatcher.errors)       a polygon on the grid contains no cell centre;
                                   an elevation would not be finite, or would lie
                                   beyond ±MAX_ELEVATION_M (100 km)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path
from numpy.typing import NDArray

from dispatcher.errors import BadRequest
from dispatcher.protocol import Region, TerrainOp, TerrainUpdate
from dispatcher.protocol.messages import MAX_ELEVATION_M
from planner.errors import OutOfBounds
from planner.terrain import Terrain

__all__ = ["TerrainEdit", "apply_update", "region_mask"]

_BOUNDARY_EPS = 1e-9
"""Width, in cells, by which a polygon's outline is widened to include centres on it."""


@dataclass(frozen=True, eq=False)
class TerrainEdit:
    """The result of a terrain update.

    ``terrain`` is the new snapshot (the input itself when nothing changed);
    ``changed`` a read-only boolean mask, shape ``terrain.shape``, of the cells
    whose ``z`` or ``blocked`` differs from the input terrain.
    """

    terrain: Terrain
    changed: NDArray[np.bool_]

    @property
    def n_changed(self) -> int:
        """Number of changed cells."""
        return int(np.count_nonzero(self.changed))


def apply_update(terrain: Terrain, update: TerrainUpdate) -> TerrainEdit:
    """Apply ``update``'s ops in order; a new terrain version unless nothing changed.

    Parameters
    ----------
    terrain
        The current snapshot.
    update
        The operator's update (already validated as a message).

    Returns
    -------
    TerrainEdit
        The new terrain and the exact changed-cell mask. An update that
        changes no cell (blocking blocked cells, adding 0 m, ...) returns
        ``terrain`` itself and an all-False mask.

    Raises
    ------
    planner.errors.OutOfBounds
        A region lies entirely off the grid; ``field`` is ``ops.<i>.region``.
    dispatcher.errors.BadRequest
        A polygon contains no cell centre, or an op makes an elevation
        non-finite or puts it beyond ``±MAX_ELEVATION_M``; ``field`` names the op.

    >>> from dispatcher.protocol import TerrainUpdate
    >>> t = Terrain(np.zeros((3, 4)))
    >>> u = TerrainUpdate.model_validate({"update_id": "u1", "ops": [
    ...     {"op": "block", "region": {"rect": [1, 0, 2, 1]}},
    ...     {"op": "add_z", "region": {"rect": [3, 2, 9, 9]}, "z_m": 1.5}]})
    >>> e = apply_update(t, u)
    >>> e.terrain.blocked.astype(int).tolist(), e.terrain.z[2].tolist(), e.n_changed
    ([[0, 1, 1, 0], [0, 1, 1, 0], [0, 0, 0, 0]], [0.0, 0.0, 0.0, 1.5], 5)
    """
    z = np.array(terrain.z, dtype=np.float64)  # writable copies
    blocked = np.array(terrain.blocked, dtype=bool)
    for i, op in enumerate(update.ops):
        mask = region_mask(terrain.shape, op.region, op_index=i)
        _apply(op, i, z, blocked, mask)
    if terrain.off_limits is not None:  # off-road ground a site forbids stays blocked
        blocked |= terrain.off_limits
    changed = (z != terrain.z) | (blocked != terrain.blocked)
    changed.setflags(write=False)
    if not changed.any():
        return TerrainEdit(terrain, changed)
    return TerrainEdit(terrain.replace(z=z, blocked=blocked), changed)


def _apply(op: TerrainOp, i: int, z: NDArray[np.float64], blocked: NDArray[np.bool_],
           mask: NDArray[np.bool_]) -> None:
    if op.op == "block":
        blocked[mask] = True
    elif op.op == "unblock":
        blocked[mask] = False
    else:
        dz = op.z_m
        if dz is None or not math.isfinite(dz):  # pragma: no cover - TerrainOp forbids it
            raise BadRequest(f"ops[{i}] ({op.op}) needs a finite z_m", field=f"ops.{i}.z_m")
        with np.errstate(over="ignore", invalid="ignore"):
            new = np.full(int(mask.sum()), dz) if op.op == "set_z" else z[mask] + dz
        if not np.isfinite(new).all():
            raise BadRequest(f"ops[{i}] ({op.op} {dz:g} m) would make elevations non-finite",
                             field=f"ops.{i}.z_m")
        if new.size and float(np.abs(new).max()) > MAX_ELEVATION_M:
            # finite but absurd: height differences between such cells overflow in the search
            raise BadRequest(f"ops[{i}] ({op.op} {dz:g} m) would put elevations beyond "
                             f"±{MAX_ELEVATION_M:g} m", field=f"ops.{i}.z_m")
        z[mask] = new


def region_mask(shape: tuple[int, int], region: Region, *, op_index: int = 0) -> NDArray[np.bool_]:
    """Boolean mask, shape ``(rows, cols)``, of the grid cells in ``region`` (clipped).

    Raises :class:`~planner.errors.OutOfBounds` if the region lies entirely
    off the grid and :class:`~dispatcher.errors.BadRequest` if a polygon
    holds no cell centre; ``op_index`` names the op in their messages.

    >>> region_mask((3, 3), Region(polygon=((0, 0), (2, 0), (0, 2)))).astype(int).tolist()
    [[1, 1, 1], [1, 1, 0], [1, 0, 0]]
    """
    rows, cols = shape
    mask = np.zeros(shape, dtype=bool)
    grid = f"columns 0..{cols - 1}, rows 0..{rows - 1}"
    where = f"ops.{op_index}.region"
    if region.rect is not None:
        c0, r0, c1, r1 = region.rect
        cc0, rr0, cc1, rr1 = max(c0, 0), max(r0, 0), min(c1, cols - 1), min(r1, rows - 1)
        if cc0 > cc1 or rr0 > rr1:
            raise OutOfBounds(f"ops[{op_index}]: rect {list(region.rect)} lies entirely off "
                              f"the grid ({grid})", field=where)
        mask[rr0:rr1 + 1, cc0:cc1 + 1] = True
        return mask
    assert region.polygon is not None  # Region guarantees exactly one shape
    verts = np.asarray(region.polygon, dtype=np.float64)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    cc0, rr0 = max(math.ceil(lo[0] - _BOUNDARY_EPS), 0), max(math.ceil(lo[1] - _BOUNDARY_EPS), 0)
    cc1 = min(math.floor(hi[0] + _BOUNDARY_EPS), cols - 1)
    rr1 = min(math.floor(hi[1] + _BOUNDARY_EPS), rows - 1)
    if cc0 > cc1 or rr0 > rr1:
        if hi[0] < 0 or hi[1] < 0 or lo[0] > cols - 1 or lo[1] > rows - 1:
            raise OutOfBounds(f"ops[{op_index}]: polygon with bounds ({lo[0]:g}, {lo[1]:g}).."
                              f"({hi[0]:g}, {hi[1]:g}) lies entirely off the grid ({grid})",
                              field=where)
        raise BadRequest(f"ops[{op_index}]: polygon contains no cell centre (centres are at "
                         f"whole (col, row) coordinates)", field=where)
    cs, rs = np.meshgrid(np.arange(cc0, cc1 + 1), np.arange(rr0, rr1 + 1))
    pts = np.column_stack([cs.ravel(), rs.ravel()]).astype(np.float64)
    path = Path(verts, closed=False)
    inside = (path.contains_points(pts, radius=_BOUNDARY_EPS)
              | path.contains_points(pts, radius=-_BOUNDARY_EPS))
    if not inside.any():
        raise BadRequest(f"ops[{op_index}]: polygon contains no cell centre of the grid "
                         f"({grid}; centres are at whole (col, row) coordinates)", field=where)
    mask[rr0:rr1 + 1, cc0:cc1 + 1] = inside.reshape(cs.shape)
    return mask
