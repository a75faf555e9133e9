"""Compiled kernels of landmark A* (ALT): A* whose heuristic adds distance-field triangle bounds.

Over the same flat arrays of a :class:`~planner.graph.MoveGraph`, the same
edge cost as :mod:`planner.kernels` (eq. 6, floored by the speed caps where
``inv_cap`` is an array), with an indexed binary heap of its own that breaks
ties of ``f`` towards the larger ``g`` (see :func:`landmark_astar_kernel`).
Nothing here raises.

The heuristic of a node ``v`` towards ``goal`` is the largest of

- the elevation-aware bound of the ``exact`` algorithm,
  ``max(d_xy, |dz| / i_max) + |dz| / f`` (``d_xy`` octile or Manhattan), and
- for each active landmark ``L`` (an exact distance field ``d_L``), the
  triangle bound ``|d_L(goal) - d_L(v)|``: with a symmetric cost,
  ``d_L(goal) <= d_L(v) + d(v, goal)`` and ``d_L(v) <= d_L(goal) + d(v, goal)``.

Each is consistent (the triangle bound because ``d_L`` is an exact shortest-path
distance, so ``|d_L(u) - d_L(v)| <= c(u, v)``), so their maximum is, and A*
returns the optimum. Speed caps keep both valid: they only raise edge costs
(the elevation bound stays below them), and the fields are built with the
very costs searched (same caps and level speed:
:meth:`~planner.fields.DistanceField.serves`); a field of other costs would
void the triangle bound. The landmark distances
``lm`` are a homogeneous tuple of 1-D float64 arrays over the padded flat grid
(one per active landmark; no copy of the fields) or, equally accepted, a 2-D
``(active, cells)`` array; ``lm_goal[j]`` is ``lm[j][goal]``. The tuple is
the faster (measured at 2000 x 2000, 4 active: stacking the fields cost 37 ms a
query and the search ran about 25 % slower on the stack); numba compiles one
loop per tuple length, each cached on disk. A node's
heuristic is computed once, when it is first reached, and kept.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from planner.kernels import (
    CLOSED,
    EXHAUSTED,
    FOUND,
    OUT_OF_EXPANSIONS,
    OUT_OF_TIME,
    TIME_CHECK_MASK,
    UNSEEN,
    _capped,
    _now,
    _trace,
)

__all__ = ["heuristic_kernel", "landmark_astar_kernel"]


@njit(cache=True, nogil=True, inline="always")
def _before(ka, ga, kb, gb):  # pragma: no cover - jit
    """Whether key ``(ka, ga)`` pops before ``(kb, gb)``: smaller bucket, then larger g."""
    return ka < kb or (ka == kb and ga > gb)


@njit(cache=True, nogil=True, inline="always")
def _sift_up2(hn, hk, hg, state, i):  # pragma: no cover - jit
    node = hn[i]
    key = hk[i]
    gk = hg[i]
    while i > 0:
        par = (i - 1) >> 1
        if not _before(key, gk, hk[par], hg[par]):
            break
        hn[i] = hn[par]
        hk[i] = hk[par]
        hg[i] = hg[par]
        state[hn[i]] = i
        i = par
    hn[i] = node
    hk[i] = key
    hg[i] = gk
    state[node] = i


@njit(cache=True, nogil=True, inline="always")
def _pop2(hn, hk, hg, state, size):  # pragma: no cover - jit
    """Remove the heap's first node, mark it CLOSED; return it. ``size`` is before removal."""
    top = hn[0]
    state[top] = CLOSED
    size -= 1
    if size > 0:
        node = hn[size]
        key = hk[size]
        gk = hg[size]
        i = 0
        while True:
            left = 2 * i + 1
            if left >= size:
                break
            m = left
            if left + 1 < size and _before(hk[left + 1], hg[left + 1], hk[left], hg[left]):
                m = left + 1
            if not _before(hk[m], hg[m], key, gk):
                break
            hn[i] = hn[m]
            hk[i] = hk[m]
            hg[i] = hg[m]
            state[hn[i]] = i
            i = m
        hn[i] = node
        hk[i] = key
        hg[i] = gk
        state[node] = i
    return top


@njit(cache=True, nogil=True, inline="always")
def _lm_heuristic(v, rv, cv, rt, ct, zt, z, cx, cy, diag, inv_f, inv_imax, conn8, lm,
                  lm_goal):  # pragma: no cover - jit
    """Heuristic of ``v`` (row ``rv``, column ``cv``) towards the target at ``rt``, ``ct``."""
    nc = abs(cv - ct)
    nr = abs(rv - rt)
    dz = abs(z[v] - zt)
    if conn8:
        m = min(nc, nr)
        d = m * diag + (nc - m) * cx + (nr - m) * cy
    else:
        d = nc * cx + nr * cy
    hz = dz * inv_imax
    if hz > d:
        d = hz
    h = d + dz * inv_f
    for j in range(len(lm_goal)):
        b = abs(lm_goal[j] - lm[j][v])
        if b > h:
            h = b
    return h


@njit(cache=True, nogil=True)
def heuristic_kernel(z, width, cx, cy, goal, inv_f, inv_imax, conn8, lm,
                     lm_goal):  # pragma: no cover - jit
    """The search's heuristic at every padded flat index towards ``goal`` (for tests and
    diagnostics; ``inf`` where a landmark cannot reach the cell)."""
    n = z.size
    out = np.empty(n, dtype=np.float64)
    diag = math.sqrt(cx * cx + cy * cy)
    rt = goal // width
    ct = goal - rt * width
    zt = z[goal]
    for v in range(n):
        rv = v // width
        out[v] = _lm_heuristic(v, rv, v - rv * width, rt, ct, zt, z, cx, cy, diag, inv_f,
                               inv_imax, conn8, lm, lm_goal)
    return out


@njit(cache=True, nogil=True)
def landmark_astar_kernel(z, moves, offsets, step_xy, width, cx, cy, start, goal, inv_f,
                          inv_cap, v0, inv_imax, conn8, lm, lm_goal, tie_rel, max_expansions,
                          time_budget):  # pragma: no cover - jit
    """A* from ``start`` to ``goal`` (padded flat indices) with the landmark heuristic.

    ``inv_cap`` (the graph's inverse speed caps, or None) and ``v0`` (level speed)
    set the edge cost as in :func:`planner.kernels.astar_kernel`; the fields in
    ``lm`` must hold costs of the same caps and ``v0``.

    Returns ``(status, cost, nodes_expanded, path)`` like
    :func:`planner.kernels.astar_kernel`, with the same budget rules:
    ``max_expansions``, and ``time_budget`` in seconds from the start of the
    search (<= 0: none), the clock read every 4096 expansions.

    Order of the open list: by ``f = g + h``, ties to the larger ``g`` (the
    deeper cell: near the goal a landmark bound is often exact along whole
    optimal routes, so many cells share ``f = C*``). With ``tie_rel > 0``, ``f``
    is first cut into buckets ``q = tie_rel * h(start)`` wide
    (``floor(f / q)``), so that ties up to rounding count too; closed cells
    are never reopened, so then the cost may exceed the optimum by a few
    ``q`` (measured: up to 10 ``q`` on the 2000 x 2000 pit). ``tie_rel = 0``:
    exact order, the optimum (the heuristic is consistent).
        """
    deadline = _now() + time_budget if time_budget > 0 else 0.0
    n = z.size
    state = np.full(n, UNSEEN, dtype=np.int32)
    g = np.empty(n, dtype=np.float64)
    hv = np.empty(n, dtype=np.float64)
    parent = np.empty(n, dtype=np.int32)
    hn = np.empty(n, dtype=np.int32)
    hk = np.empty(n, dtype=np.float64)
    hg = np.empty(n, dtype=np.float64)
    diag = math.sqrt(cx * cx + cy * cy)
    inv_step = 1.0 / step_xy
    rt = goal // width
    ct = goal - rt * width
    zt = z[goal]
    drow = np.empty(8, dtype=np.int64)
    dcol = np.empty(8, dtype=np.int64)
    for k in range(8):  # offsets are d_row * width + d_col with |d_row|, |d_col| <= 1
        dr = (offsets[k] + width + 1) // width - 1
        drow[k] = dr
        dcol[k] = offsets[k] - dr * width
    rs = start // width
    g[start] = 0.0
    parent[start] = start
    hv[start] = _lm_heuristic(start, rs, start - rs * width, rt, ct, zt, z, cx, cy, diag,
                              inv_f, inv_imax, conn8, lm, lm_goal)
    q = tie_rel * hv[start]
    inv_q = 1.0 / q if q > 0 else 0.0
    hn[0] = start
    hk[0] = math.floor(hv[start] * inv_q) if inv_q > 0 else hv[start]
    hg[0] = 0.0
    state[start] = 0
    size = 1
    expanded = 0
    status = EXHAUSTED
    while size > 0:
        u = _pop2(hn, hk, hg, state, size)
        size -= 1
        expanded += 1
        if u == goal:
            status = FOUND
            break
        if expanded >= max_expansions:
            status = OUT_OF_EXPANSIONS
            break
        if deadline > 0 and (expanded & TIME_CHECK_MASK) == 1 and _now() > deadline:
            status = OUT_OF_TIME
            break
        m = moves[u]
        gu = g[u]
        zu = z[u]
        ru = u // width
        cu = u - ru * width
        for k in range(8):
            if not (m >> k) & 1:
                continue
            v = u + offsets[k]
            s = state[v]
            if s == CLOSED:
                continue
            L = step_xy[k]
            dz = z[v] - zu
            c = 1.0 + abs(dz) * inv_step[k] * inv_f
            if inv_cap is not None:  # pruned at compile time for None
                c = _capped(c, inv_cap[u], inv_cap[v], v0)
            ng = gu + math.sqrt(L * L + dz * dz) * c
            if s == UNSEEN:
                h = _lm_heuristic(v, ru + drow[k], cu + dcol[k], rt, ct, zt, z, cx, cy, diag,
                                  inv_f, inv_imax, conn8, lm, lm_goal)
                hv[v] = h
                s = size
                size += 1
            elif ng < g[v]:
                h = hv[v]
            else:
                continue
            g[v] = ng
            parent[v] = u
            hn[s] = v
            hk[s] = math.floor((ng + h) * inv_q) if inv_q > 0 else ng + h
            hg[s] = ng
            _sift_up2(hn, hk, hg, state, s)
    if status != FOUND:
        return status, math.inf, expanded, np.empty(0, dtype=np.int64)
    return status, g[goal], expanded, _trace(parent, start, goal)
