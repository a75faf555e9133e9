"""The move graph of a terrain for one grade limit and connectivity, precomputed once.

Everything a search needs and that does not change per query lives here, on
flat read-only arrays over the terrain padded by one blocked cell all round
(so a neighbour is ``u + offsets[k]`` with no bounds check):

- ``z``: elevation (edge-padded);
- ``moves``: a bitmask per cell, bit ``k`` set iff the move in direction
  ``DIRECTIONS[k]`` is legal: it stays on the grid, enters an unblocked cell,
  does not cut the corner of a blocked cell (diagonals, the MovingAI rule), and
  its slope ``|dz| / L`` is at most the grade limit;
- ``component``: connected-component label per cell (-1 where blocked), so an
  unreachable goal is refused without searching;
- ``near_obstacle``: 1 where a blocked cell lies within 4 cells (Chebyshev
  distance), the dynamic-alpha mask of the paper's eq. 7;
- ``inv_cap``: ``1 / speed_cap`` in s/m (0 where a cell has no cap, and in the
  padding), or None when the terrain has no speed caps at all; the kernels
  floor a move's cost factor at ``v0 * max(inv_cap[u], inv_cap[v])``
  (:mod:`planner.kernels`). It depends on the terrain only, so every graph of
  one terrain holds equal arrays (8 bytes a cell each).

Notes
-----
Under this cost model a move is legal in one direction iff it is legal in the
other (the grade test uses |slope|), so the graph is symmetric and components
are found with an undirected flood fill. The searches still read reversed
moves on their backward side, so they stay correct if that ever changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy import ndimage

from planner.errors import InvalidOptions
from planner.terrain import Terrain

__all__ = ["DIRECTIONS", "OBSTACLE_RADIUS", "MoveGraph", "adopt_move_graph", "move_graph",
           "padded_inv_cap"]

DIRECTIONS: tuple[tuple[int, int], ...] = (
    (-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
"""Moves as ``(d_row, d_col)``; index ``7 - k`` is the reverse of ``k``."""

ORTHOGONAL_MASK = sum(1 << k for k, (dr, dc) in enumerate(DIRECTIONS) if dr == 0 or dc == 0)
OBSTACLE_RADIUS = 4
"""Cells within this Chebyshev distance of a blocked cell count as near an obstacle."""


def _ro(a: NDArray[Any]) -> NDArray[Any]:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class MoveGraph:
    """Precomputed search arrays for one terrain version, grade limit and connectivity."""

    terrain_version: str
    rows: int
    cols: int
    cell_x: float
    cell_y: float
    grade_limit: float
    connectivity: int
    z: NDArray[np.float64]
    moves: NDArray[np.uint8]
    component: NDArray[np.int32]
    near_obstacle: NDArray[np.uint8]
    offsets: NDArray[np.int64]
    step_xy: NDArray[np.float64]
    inv_cap: NDArray[np.float64] | None = None

    @property
    def width(self) -> int:
        """Padded row length."""
        return self.cols + 2

    def index(self, col: int, row: int) -> int:
        """Padded flat index of an unpadded cell."""
        return (row + 1) * (self.cols + 2) + col + 1

    def cell(self, index: int) -> tuple[int, int]:
        """Unpadded ``(col, row)`` of a padded flat index."""
        r, c = divmod(int(index), self.cols + 2)
        return c - 1, r - 1

    def cells(self, indices: NDArray[np.int64]) -> NDArray[np.int64]:
        """Unpadded ``(col, row)`` rows for an array of padded indices."""
        r, c = np.divmod(np.asarray(indices, dtype=np.int64), self.cols + 2)
        return np.stack([c - 1, r - 1], axis=1)

    @property
    def nbytes(self) -> int:
        arrays = (self.z, self.moves, self.component, self.near_obstacle, self.inv_cap)
        return sum(a.nbytes for a in arrays if a is not None)

    @classmethod
    def build(cls, terrain: Terrain, grade_limit: float, connectivity: int = 8) -> MoveGraph:
        """Compute the arrays (vectorised; about a second at 4000 x 4000 cells)."""
        if connectivity not in (4, 8):
            raise InvalidOptions(f"connectivity must be 4 or 8, got {connectivity!r}",
                                 field="connectivity")
        if not (math.isfinite(grade_limit) and 0 < grade_limit < 1):
            raise InvalidOptions(f"grade limit must be a fraction in (0, 1), got {grade_limit!r}",
                                 field="grade_limit")
        rows, cols = terrain.shape
        W = cols + 2
        zp = np.pad(terrain.z, 1, mode="edge")
        bp = np.pad(terrain.blocked, 1, constant_values=True)
        free = ~bp
        moves = np.zeros(zp.shape, dtype=np.uint8)
        inner = (slice(1, -1), slice(1, -1))
        step_xy = np.empty(8)
        offsets = np.empty(8, dtype=np.int64)
        for k, (dr, dc) in enumerate(DIRECTIONS):
            offsets[k] = dr * W + dc
            step_xy[k] = math.hypot(dr * terrain.cell_y, dc * terrain.cell_x)
            if connectivity == 4 and dr and dc:
                continue
            tgt = (slice(1 + dr, zp.shape[0] - 1 + dr), slice(1 + dc, zp.shape[1] - 1 + dc))
            ok = free[inner] & free[tgt]
            if dr and dc:  # no corner cutting: both cells passed beside must be free
                ok &= (free[1 + dr:zp.shape[0] - 1 + dr, 1:-1]
                       & free[1:-1, 1 + dc:zp.shape[1] - 1 + dc])
            ok &= np.abs(zp[tgt] - zp[inner]) / step_xy[k] <= grade_limit
            moves[inner] |= ok.astype(np.uint8) << k
        moves_flat = moves.ravel()
        component = _label_components(moves_flat, offsets, bp.ravel().view(np.uint8))
        near = ndimage.binary_dilation(
            terrain.blocked, structure=np.ones((2 * OBSTACLE_RADIUS + 1,) * 2, dtype=bool))
        near_p = np.pad(near, 1, constant_values=True).astype(np.uint8)
        return cls(terrain_version=terrain.version, rows=rows, cols=cols,
                   cell_x=terrain.cell_x, cell_y=terrain.cell_y, grade_limit=float(grade_limit),
                   connectivity=connectivity, z=_ro(zp.ravel()), moves=_ro(moves_flat),
                   component=_ro(component), near_obstacle=_ro(near_p.ravel()),
                   offsets=_ro(offsets), step_xy=_ro(step_xy),
                   inv_cap=padded_inv_cap(terrain))


def padded_inv_cap(terrain: Terrain) -> NDArray[np.float64] | None:
    """``1 / terrain.speed_cap`` (s/m, float64, 0 where no cap) on the padded flat grid of a
    :class:`MoveGraph` (padding 0), read-only; None for a terrain without speed caps."""
    if terrain.speed_cap is None:
        return None
    inv = 1.0 / terrain.speed_cap.astype(np.float64)  # inf -> 0: no cap
    return _ro(np.pad(inv, 1, constant_values=0.0).ravel())


@njit(cache=True, nogil=True)
def _label_components(moves: NDArray[np.uint8], offsets: NDArray[np.int64],
                      blocked: NDArray[np.uint8]) -> NDArray[np.int32]:  # pragma: no cover - jit
    n = moves.size
    label = np.full(n, -1, dtype=np.int32)
    stack = np.empty(n, dtype=np.int64)
    nxt = 0
    for s in range(n):
        if blocked[s] or label[s] >= 0:
            continue
        label[s] = nxt
        top = 0
        stack[0] = s
        top = 1
        while top > 0:
            top -= 1
            u = stack[top]
            m = moves[u]
            for k in range(8):
                if (m >> k) & 1:
                    v = u + offsets[k]
                    if label[v] < 0:
                        label[v] = nxt
                        stack[top] = v
                        top += 1
        nxt += 1
    return label


def move_graph(terrain: Terrain, grade_limit: float, connectivity: int = 8) -> MoveGraph:
    """The terrain's :class:`MoveGraph`, built on first use and kept with the terrain."""
    key = ("move_graph", float(grade_limit), int(connectivity))
    graph = terrain._derived.get(key)
    if graph is None:
        graph = MoveGraph.build(terrain, grade_limit, connectivity)
        terrain._derived[key] = graph
    return graph


def adopt_move_graph(terrain: Terrain, graph: MoveGraph) -> None:
    """Keep ``graph`` (built elsewhere, e.g. mapped from shared memory) with ``terrain``.

    Later :func:`move_graph` calls for its grade limit and connectivity return
    it instead of building one. Raises ``ValueError`` if it belongs to another
    terrain version or shape, or has speed caps (``inv_cap``) where the terrain
    has none or the other way round (e.g. a shared-memory copy that left them out).
    """
    if graph.terrain_version != terrain.version or (graph.rows, graph.cols) != terrain.shape:
        raise ValueError(f"move graph of terrain {graph.terrain_version} "
                         f"({graph.rows}x{graph.cols}) does not belong to terrain "
                         f"{terrain.version} ({terrain.rows}x{terrain.cols})")
    if (graph.inv_cap is None) != (terrain.speed_cap is None):
        have = "has no" if graph.inv_cap is None else "has"
        raise ValueError(f"move graph of terrain {terrain.version} {have} speed caps, "
                         f"the terrain {'has' if terrain.speed_cap is not None else 'has no'}")
    terrain._derived[("move_graph", graph.grade_limit, graph.connectivity)] = graph
