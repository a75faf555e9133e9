"""Compiled kernels of distance fields: one full single-source search, and a route read out of it.

Over the same flat arrays of a :class:`~planner.graph.MoveGraph` and the
same edge cost as :mod:`planner.kernels` (whose heap and relaxation they
reuse): eq. 6, floored by the speed caps where the graph has them (``inv_cap``
an array, ``v0`` the level speed the field is for; ``inv_cap`` None: eq. 6
alone, compiled without the floor). Nothing here raises.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.kernels import UNSEEN, _capped, _pop, _relax

__all__ = ["field_kernel", "field_path_kernel"]


@njit(cache=True, nogil=True)
def field_kernel(z, moves, offsets, step_xy, width, cx, cy, source, inv_f, inv_cap, v0,
                 conn8):  # pragma: no cover - jit
    """The exact cost (module docstring) from ``source`` to every cell (padded flat indices;
    inf where unreachable), and the number of cells expanded.

    A* towards ``source`` itself with the straight-line 3-D distance as heuristic
    (``alpha = 0``), run until the open list is empty: that heuristic is
    consistent (an edge costs at least its 3-D length, caps or not), so every
    cell is closed at its optimum. The cost of a move is symmetric (its ``|dz|``,
    the lower cap of its two cells) and the move graph is symmetric, so the
    field is also the cost *to* ``source``.
    """
    n = z.size
    state = np.full(n, UNSEEN, dtype=np.int32)
    g = np.full(n, math.inf, dtype=np.float64)
    parent = np.empty(n, dtype=np.int32)
    hn = np.empty(n, dtype=np.int32)
    hk = np.empty(n, dtype=np.float64)
    diag = math.sqrt(cx * cx + cy * cy)
    inv_step = 1.0 / step_xy
    g[source] = 0.0
    parent[source] = source
    hn[0] = source
    hk[0] = 0.0
    state[source] = 0
    size = 1
    expanded = 0
    while size > 0:
        u = _pop(hn, hk, state, size)
        size -= 1
        expanded += 1
        size = _relax(u, False, z, moves, offsets, step_xy, inv_step, inv_f, inv_cap, v0,
                      state, g, parent, hn, hk, size, source, width, cx, cy, diag, 0.0, None,
                      0.0, conn8)
    return g, expanded


@njit(cache=True, nogil=True)
def field_path_kernel(z, moves, offsets, step_xy, inv_f, inv_cap, v0, field, start,
                      source):  # pragma: no cover - jit
    """The route from ``start`` down ``field`` to its ``source`` (padded flat indices).

    Each step takes the legal move whose cost (with the caps ``inv_cap`` and
    level speed ``v0`` the field was built with) plus the field beyond it is
    least: on an exact field that is an optimal route. Empty if ``start`` is
    unreachable, or if ``field`` is not a field of these costs.
    """
    if not math.isfinite(field[start]):
        return np.empty(0, dtype=np.int64)
    out = np.empty(z.size, dtype=np.int64)
    n = 0
    u = start
    out[n] = u
    n += 1
    inv_step = 1.0 / step_xy
    while u != source and n < z.size:
        m = moves[u]
        best, best_v = math.inf, -1
        for k in range(8):
            if not (m >> k) & 1:
                continue
            v = u + offsets[k]
            L = step_xy[k]
            dz = z[v] - z[u]
            factor = 1.0 + abs(dz) * inv_step[k] * inv_f
            if inv_cap is not None:  # pruned at compile time for None
                factor = _capped(factor, inv_cap[u], inv_cap[v], v0)
            c = field[v] + math.sqrt(L * L + dz * dz) * factor
            if c < best:
                best, best_v = c, v
        if best_v < 0 or not field[best_v] < field[u]:
            return np.empty(0, dtype=np.int64)  # not a field of this graph
        u = best_v
        out[n] = u
        n += 1
    return out[:n].copy()
