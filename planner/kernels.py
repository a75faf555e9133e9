"""Compiled search kernels: A* and two-sided A* on a :class:`~planner.graph.MoveGraph`.

These are numba ``njit(cache=True, nogil=True)`` functions over flat arrays
with an indexed binary heap (decrease-key, as in the C reference). With
``NUMBA_DISABLE_JIT=1`` the same code runs as plain Python, which is how to
step through it in a debugger. Nothing here raises: each kernel returns a
status code, and :func:`planner.search.plan` turns it into a result or an
exception.

Cell state per side: ``state[v] == UNSEEN`` (never reached), ``CLOSED``
(expanded), or ``>= 0`` (its position in the open heap). ``g`` and ``parent``
are only read where the state says they were written, so only ``state`` is
initialised per query.

Edge cost (eq. 6): ``sqrt(L² + dz²) * (1 + |dz| / L / f)`` with ``L`` the
horizontal step length. The heuristic is chosen by the types of the ``alpha``
and ``near`` arguments, so that each one compiles to its own loop (a runtime
switch cost a third of the speed):

- ``alpha`` a float, ``near`` None: eq. 7, ``(1 - a) * E + a * M`` with ``E``,
  ``M`` the 3-D Euclidean and Manhattan distances (metres) to the target and
  ``a = alpha``; admissible and consistent only for ``a = 0``;
- ``alpha`` None, ``near`` the obstacle mask: eq. 7 with the paper's dynamic
  weight ``a = near[n]`` (1 within 4 cells of an obstacle, else 0);
- both None: ``max(d_xy, |dz| / i_max) + |dz| / f`` with ``d_xy`` the octile
  (8 moves) or Manhattan (4 moves) horizontal distance: admissible and
  consistent, since every move costs at least its horizontal length plus
  ``|dz| / f`` and climbs at most ``i_max`` per metre.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
from numba import njit, objmode
from numba.core.errors import NumbaWarning

__all__ = [
    "EXHAUSTED",
    "FOUND",
    "OUT_OF_EXPANSIONS",
    "OUT_OF_TIME",
    "astar_kernel",
    "bidirectional_kernel",
]

FOUND = 0
EXHAUSTED = 1
OUT_OF_EXPANSIONS = 2
OUT_OF_TIME = 3

UNSEEN = -1
CLOSED = -2
_DROW = np.array([-1, -1, -1, 0, 0, 1, 1, 1], dtype=np.int64)  # planner.graph.DIRECTIONS
_DCOL = np.array([-1, 0, 1, -1, 1, -1, 0, 1], dtype=np.int64)
TIME_CHECK_MASK = 4095  # read the clock at the first expansion and every 4096 after

# The clock is read in an object-mode block; numba warns that such a block
# holds the GIL, which is the point (it runs once per 4096 expansions).
warnings.filterwarnings("ignore", message="Code running in object mode won't allow parallel",
                        category=NumbaWarning)


@njit(cache=True, nogil=True)
def _now() -> float:  # pragma: no cover - jit
    with objmode(t="float64"):
        t = time.perf_counter()
    return t


@njit(cache=True, nogil=True, inline="always")
def _sift_up(hn, hk, state, i):  # pragma: no cover - jit
    node = hn[i]
    key = hk[i]
    while i > 0:
        par = (i - 1) >> 1
        if hk[par] <= key:
            break
        hn[i] = hn[par]
        hk[i] = hk[par]
        state[hn[i]] = i
        i = par
    hn[i] = node
    hk[i] = key
    state[node] = i


@njit(cache=True, nogil=True, inline="always")
def _pop(hn, hk, state, size):  # pragma: no cover - jit
    """Remove the heap's minimum, mark it CLOSED; return it. ``size`` is before removal."""
    top = hn[0]
    state[top] = CLOSED
    size -= 1
    if size > 0:
        node = hn[size]
        key = hk[size]
        i = 0
        while True:
            left = 2 * i + 1
            if left >= size:
                break
            m = left
            if left + 1 < size and hk[left + 1] < hk[left]:
                m = left + 1
            if hk[m] >= key:
                break
            hn[i] = hn[m]
            hk[i] = hk[m]
            state[hn[i]] = i
            i = m
        hn[i] = node
        hk[i] = key
        state[node] = i
    return top


@njit(cache=True, nogil=True, inline="always")
def _heuristic(nc, nr, dz, v, cx, cy, diag, alpha, near, inv_f, inv_imax,
               conn8):  # pragma: no cover - jit
    """Heuristic of node ``v``, ``nc`` columns, ``nr`` rows and ``dz`` metres from its target.

    The mode is chosen by argument types, so each mode compiles to its own
    loop: ``alpha`` None and ``near`` None: the elevation-aware heuristic;
    ``alpha`` a float: eq. 7 with that weight; ``near`` an array: eq. 7 with
    the dynamic weight ``near[v]``.
    """
    dx = nc * cx
    dy = nr * cy
    if alpha is None and near is None:
        if conn8:
            m = min(nc, nr)
            d = m * diag + (nc - m) * cx + (nr - m) * cy
        else:
            d = dx + dy
        hz = dz * inv_imax
        if hz > d:
            d = hz
        return d + dz * inv_f
    a = float(near[v]) if near is not None else alpha
    return (1.0 - a) * math.sqrt(dx * dx + dy * dy + dz * dz) + a * (dx + dy + dz)


@njit(cache=True, nogil=True)
def _node_heuristic(i, t, width, z, cx, cy, alpha, near, inv_f, inv_imax,
                    conn8):  # pragma: no cover - jit
    """Heuristic of flat index ``i`` towards flat index ``t`` (used outside the hot loop)."""
    ri = i // width
    rt = t // width
    return _heuristic(abs((i - ri * width) - (t - rt * width)), abs(ri - rt), abs(z[i] - z[t]),
                      i, cx, cy, math.sqrt(cx * cx + cy * cy), alpha, near, inv_f, inv_imax,
                      conn8)


@njit(cache=True, nogil=True, inline="always")
def _relax(u, reverse, z, moves, offsets, step_xy, inv_step, inv_f, state, g, parent, hn, hk,
           size, target, width, cx, cy, diag, alpha, near, inv_imax,
           conn8):  # pragma: no cover - jit
    """Relax every legal move out of ``u`` (``reverse``: every legal move into ``u``).

    Returns the new heap size.
    """
    m = moves[u]
    gu = g[u]
    zu = z[u]
    ru = u // width
    cu = u - ru * width
    rt = target // width
    ct = target - rt * width
    zt = z[target]
    for k in range(8):
        if not (m >> k) & 1:
            continue
        v = u + offsets[k]
        s = state[v]
        if s == CLOSED:
            continue
        if reverse and not (moves[v] >> (7 - k)) & 1:
            continue
        L = step_xy[k]
        dz = z[v] - zu
        ng = gu + math.sqrt(L * L + dz * dz) * (1.0 + abs(dz) * inv_step[k] * inv_f)
        if s == UNSEEN or ng < g[v]:
            g[v] = ng
            parent[v] = u
            rv = ru + _DROW[k]
            cv = cu + _DCOL[k]
            key = ng + _heuristic(abs(cv - ct), abs(rv - rt), abs(z[v] - zt), v, cx, cy, diag,
                                  alpha, near, inv_f, inv_imax, conn8)
            if s < 0:  # push; else decrease the key in place
                s = size
                size += 1
            hn[s] = v
            hk[s] = key
            _sift_up(hn, hk, state, s)
    return size


@njit(cache=True, nogil=True)
def _trace(parent, start, end):  # pragma: no cover - jit
    """Cells from ``start`` to ``end`` following ``parent`` back from ``end``."""
    n = 1
    v = end
    while v != start:
        v = parent[v]
        n += 1
    out = np.empty(n, dtype=np.int64)
    v = end
    for j in range(n - 1, -1, -1):
        out[j] = v
        if j > 0:
            v = parent[v]
    return out


@njit(cache=True, nogil=True)
def astar_kernel(z, moves, offsets, step_xy, width, cx, cy, start, goal, inv_f, inv_imax,
                 alpha, near, conn8, max_expansions, time_budget):  # pragma: no cover
    """Unidirectional A* from ``start`` to ``goal`` (padded flat indices).

    Returns ``(status, cost, nodes_expanded, path)``; ``path`` is empty unless
    ``status == FOUND``. Closed nodes are never reopened, so with an
    inconsistent heuristic (``alpha > 0``, dynamic alpha) the cost may exceed
    the optimum. ``time_budget`` is in seconds from the start of the search (so a
    first call's compile time does not count), or <= 0 for none.
    """
    deadline = _now() + time_budget if time_budget > 0 else 0.0
    n = z.size
    state = np.full(n, UNSEEN, dtype=np.int32)
    g = np.empty(n, dtype=np.float64)
    parent = np.empty(n, dtype=np.int32)
    hn = np.empty(n, dtype=np.int32)
    hk = np.empty(n, dtype=np.float64)
    diag = math.sqrt(cx * cx + cy * cy)
    inv_step = 1.0 / step_xy
    g[start] = 0.0
    parent[start] = start
    hn[0] = start
    hk[0] = _node_heuristic(start, goal, width, z, cx, cy, alpha, near, inv_f, inv_imax,
                            conn8)
    state[start] = 0
    size = 1
    expanded = 0
    status = EXHAUSTED
    while size > 0:
        u = _pop(hn, hk, state, size)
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
        size = _relax(u, False, z, moves, offsets, step_xy, inv_step, inv_f, state, g,
                      parent, hn, hk, size, goal, width, cx, cy, diag, alpha,
                      near, inv_imax, conn8)
    if status != FOUND:
        return status, math.inf, expanded, np.empty(0, dtype=np.int64)
    return status, g[goal], expanded, _trace(parent, start, goal)


@njit(cache=True, nogil=True)
def bidirectional_kernel(z, moves, offsets, step_xy, width, cx, cy, start, goal, inv_f,
                         inv_imax, alpha, near, conn8, virtual_targets, smaller_open,
                         max_expansions, time_budget):  # pragma: no cover
    """Two A* searches, forward from ``start`` and backward from ``goal``.

    The sides take turns, one expansion each (the paper's synchronous
    expansion), or with ``smaller_open`` the side with the smaller open list
    expands next (a balancing rule, not the paper's). The search stops at the
    first node closed by both sides; the route is the forward half to it plus
    the backward half from it. With ``virtual_targets`` each side's heuristic
    aims at the node the other side expanded last (the paper's virtual target
    point), else at the far endpoint (traditional bidirectional A*).

    Not optimal: the first meeting node need not lie on a shortest route, and
    a heuristic key is computed when a node is pushed, against the virtual
    target of that moment (open nodes are not re-keyed when the target moves).
    Returns ``(status, cost, nodes_expanded, path)`` like :func:`astar_kernel`;
    ``nodes_expanded`` counts both sides.
    """
    deadline = _now() + time_budget if time_budget > 0 else 0.0
    n = z.size
    diag = math.sqrt(cx * cx + cy * cy)
    inv_step = 1.0 / step_xy
    st_f = np.full(n, UNSEEN, dtype=np.int32)
    st_b = np.full(n, UNSEEN, dtype=np.int32)
    g_f = np.empty(n, dtype=np.float64)
    g_b = np.empty(n, dtype=np.float64)
    par_f = np.empty(n, dtype=np.int32)
    par_b = np.empty(n, dtype=np.int32)
    hn_f = np.empty(n, dtype=np.int32)
    hn_b = np.empty(n, dtype=np.int32)
    hk_f = np.empty(n, dtype=np.float64)
    hk_b = np.empty(n, dtype=np.float64)
    g_f[start] = 0.0
    par_f[start] = start
    hn_f[0] = start
    hk_f[0] = _node_heuristic(start, goal, width, z, cx, cy, alpha, near, inv_f,
                              inv_imax, conn8)
    st_f[start] = 0
    g_b[goal] = 0.0
    par_b[goal] = goal
    hn_b[0] = goal
    hk_b[0] = _node_heuristic(goal, start, width, z, cx, cy, alpha, near, inv_f,
                              inv_imax, conn8)
    st_b[goal] = 0
    size_f = 1
    size_b = 1
    last_f = start
    last_b = goal
    expanded = 0
    meet = -1
    status = EXHAUSTED
    forward = True
    while size_f > 0 and size_b > 0:
        if expanded >= max_expansions:
            status = OUT_OF_EXPANSIONS
            break
        if deadline > 0 and (expanded & TIME_CHECK_MASK) == 0 and _now() > deadline:
            status = OUT_OF_TIME
            break
        if smaller_open:
            forward = size_f <= size_b
        if forward:
            u = _pop(hn_f, hk_f, st_f, size_f)
            size_f -= 1
            expanded += 1
            if st_b[u] == CLOSED:
                meet = u
                break
            target = last_b if virtual_targets else goal
            size_f = _relax(u, False, z, moves, offsets, step_xy, inv_step, inv_f, st_f, g_f,
                            par_f, hn_f, hk_f, size_f, target, width, cx, cy, diag, alpha,
                            near, inv_imax, conn8)
            last_f = u
        else:  # backward side, over reversed moves
            w = _pop(hn_b, hk_b, st_b, size_b)
            size_b -= 1
            expanded += 1
            if st_f[w] == CLOSED:
                meet = w
                break
            target = last_f if virtual_targets else start
            size_b = _relax(w, True, z, moves, offsets, step_xy, inv_step, inv_f, st_b, g_b,
                            par_b, hn_b, hk_b, size_b, target, width, cx, cy, diag, alpha,
                            near, inv_imax, conn8)
            last_b = w
        forward = not forward
    if meet < 0:
        return status, math.inf, expanded, np.empty(0, dtype=np.int64)
    head = _trace(par_f, start, meet)
    tail = _trace(par_b, goal, meet)  # goal ... meet
    path = np.empty(head.size + tail.size - 1, dtype=np.int64)
    path[:head.size] = head
    for j in range(tail.size - 1):
        path[head.size + j] = tail[tail.size - 2 - j]
    return FOUND, g_f[meet] + g_b[meet], expanded, path
