"""Compiled search kernels: A* and two-sided A* on a :class:`~planner.graph.MoveGraph`.

These are numba ``njit(cache=True, nogil=True)`` functions over flat arrays
with an indexed binary heap (decrease-key, as in the C reference). With
``NUMBA_DISABLE_JIT=1`` the same code runs as plain Python, which is how to
step through it in a debugger. Nothing here raises: each kernel returns a
status code, and :func:`planner.search.plan` turns it into a result or an
exception.

Cell state per side: ``state[v] == UNSEEN`` (never reached), ``CLOSED``
(expanded), or ``>= 0`` (its position in the open heap). ``g`` and ``parent``
are only read where the state says they were written, so only ``state`` needs
initialising.

Search memory (``state``, ``g``, ``parent`` and the heap, 28 bytes a cell and
side) is not allocated per query: :func:`workspace` keeps one set per thread,
allocated by numpy (so on Linux in transparent huge pages) and grown when a
larger grid comes, and each kernel hands it back with ``state`` all ``UNSEEN``
again. It resets only the span of flat indices it can have touched (from the
row above its lowest expanded cell to the row below its highest), so a query's
set-up cost grows with the rows it reaches, not with the grid: allocating and
filling the arrays of a 4 M-cell grid took 13 ms a query for A*, 26 ms for the
two-sided search, before the page faults of first touching them.

Edge cost (eq. 6, with speed limits): ``O * max(1 + |dz| / L / f, v0 * max(inv_cap[u],
inv_cap[v]))`` for a move ``u -> v``, with ``O = sqrt(L² + dz²)`` its 3-D length, ``L`` the
horizontal step length, ``v0`` the truck's level speed and ``inv_cap`` the
:class:`~planner.graph.MoveGraph`'s inverse speed caps (``1 / cap``, 0 where none). That is
``v0`` times the travel time at ``min(v0 / (1 + |i| / f), cap_move)``, ``cap_move`` the
lower cap of the two cells. ``inv_cap`` None (a terrain without caps) drops the second
term: the branch is pruned when numba compiles that signature, so the cost is eq. 6's
``O * (1 + |dz| / L / f)``, bit for bit, at the old speed; ``v0`` is then unused.

Caps only make moves dearer, never cheaper, so every heuristic below keeps its
admissibility and consistency (each was a lower bound on the uncapped cost).
They do not know the caps, so on a capped site they are weaker and a search
may expand more (measured: 5 % more for ``exact`` with half the cells of a
1000 x 1000 pit capped at 8 m/s).

The heuristic is chosen by the types of the ``alpha`` and ``near`` arguments,
so that each one compiles to its own loop (a runtime switch cost a third of
the speed):

- ``alpha`` a float, ``near`` None: eq. 7, ``(1 - a) * E + a * M`` with ``E``,
  ``M`` the 3-D Euclidean and Manhattan distances (metres) to the target and
  ``a = alpha``; admissible and consistent only for ``a = 0``;
- ``alpha`` None, ``near`` the obstacle mask: eq. 7 with the paper's dynamic
  weight ``a = near[n]`` (1 within 4 cells of an obstacle, else 0);
- both None: ``max(d_xy, |dz| / i_max) + |dz| / f`` with ``d_xy`` the octile
  (8 moves) or Manhattan (4 moves) horizontal distance: admissible and
  consistent, since every move costs at least its horizontal length plus
  ``|dz| / f`` and climbs at most ``i_max`` per metre (with or without caps).

Why the two kernels spell out their heap and relaxation steps instead of
calling :func:`_pop` and :func:`_relax`: numba inlines such a helper with an
array argument and a loop inside by binding each array to a new variable, and
keeps an atomic reference-count increment and decrement for every one of them
on every call (27 runtime calls per expansion here); that was about a third of
the time of a search. The helpers stay, with the same behaviour, for
:mod:`planner.field_kernels` and :mod:`planner.landmark_kernels`; the steps in
the kernels must stay identical to them (same comparisons, so the same ties),
which ``tests/planner`` checks through the results.
"""

from __future__ import annotations

import math
import threading
import time
import warnings

import numpy as np
from numba import njit, objmode
from numba.core.errors import NumbaWarning
from numpy.typing import NDArray

__all__ = [
    "EXHAUSTED",
    "FOUND",
    "OUT_OF_EXPANSIONS",
    "OUT_OF_TIME",
    "astar_kernel",
    "bidirectional_kernel",
    "workspace",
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


Workspace = tuple[NDArray[np.int32], NDArray[np.float64], NDArray[np.int32], NDArray[np.int32],
                  NDArray[np.float64]]
"""``(state, g, parent, heap_nodes, heap_keys)``, each ``(sides, cells)``: :func:`workspace`."""


class _ThreadWorkspace(threading.local):
    arrays: Workspace | None = None


_LOCAL = _ThreadWorkspace()


def workspace(cells: int, sides: int) -> Workspace:
    """This thread's search arrays for a grid of ``cells`` flat cells searched from ``sides`` ends.

    Row ``i`` of each array serves side ``i`` (the forward search is row 0);
    ``state`` is ``UNSEEN`` everywhere, as every kernel leaves it. The arrays
    are kept for the thread's next queries and replaced by larger ones when a
    query needs more rows or cells, so a thread holds 28 bytes per cell and
    side of the largest grid it searched until it ends (224 MB after a
    two-sided search on 4 M cells). Never share the arrays between threads:
    the kernels run without the GIL.
    """
    arrays = _LOCAL.arrays
    if arrays is not None and arrays[0].shape[0] >= sides and arrays[0].shape[1] >= cells:
        return arrays
    rows, cap = sides, cells
    if arrays is not None:
        rows, cap = max(rows, arrays[0].shape[0]), max(cap, arrays[0].shape[1])
    _LOCAL.arrays = arrays = None  # free the old set before allocating the new one
    shape = (rows, cap)
    arrays = (np.full(shape, UNSEEN, dtype=np.int32), np.empty(shape, dtype=np.float64),
              np.empty(shape, dtype=np.int32), np.empty(shape, dtype=np.int32),
              np.empty(shape, dtype=np.float64))
    _LOCAL.arrays = arrays
    return arrays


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
def _capped(factor, inv_cap_u, inv_cap_v, v0):  # pragma: no cover - jit
    """A move's cost factor ``factor`` (eq. 6's ``1 + |i| / f``) floored at ``v0 / cap_move``,
    given the inverse caps of its two cells (scalars: no array, so no reference counting
    when inlined; module docstring)."""
    floor = v0 * (inv_cap_u if inv_cap_u > inv_cap_v else inv_cap_v)
    return floor if floor > factor else factor


@njit(cache=True, nogil=True, inline="always")
def _pop(hn, hk, state, size):  # pragma: no cover - jit
    """Remove the heap's minimum, mark it CLOSED; return it. ``size`` is before removal.

    For the other kernel modules; the kernels here inline the same steps (module docstring).
    """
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
def _relax(u, reverse, z, moves, offsets, step_xy, inv_step, inv_f, inv_cap, v0, state, g,
           parent, hn, hk, size, target, width, cx, cy, diag, alpha, near, inv_imax,
           conn8):  # pragma: no cover - jit
    """Relax every legal move out of ``u`` (``reverse``: every legal move into ``u``).

    Edge cost as in the module docstring (``inv_cap`` None: no speed caps).
    Returns the new heap size. For the other kernel modules, like :func:`_pop`.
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
        c = 1.0 + abs(dz) * inv_step[k] * inv_f
        if inv_cap is not None:  # pruned at compile time for None
            c = _capped(c, inv_cap[u], inv_cap[v], v0)
        ng = gu + math.sqrt(L * L + dz * dz) * c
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
def _reset(state, lo, hi, width):  # pragma: no cover - jit
    """Mark UNSEEN again every cell a search touched, given the least and greatest
    flat index it expanded: it reached only those cells and their neighbours."""
    state[max(lo - width - 1, 0):min(hi + width + 2, state.size)] = UNSEEN


@njit(cache=True, nogil=True)
def astar_kernel(z, moves, offsets, step_xy, width, cx, cy, start, goal, inv_f, inv_cap, v0,
                 inv_imax, alpha, near, conn8, max_expansions, time_budget, state, g, parent,
                 hn, hk):  # pragma: no cover - jit
    """Unidirectional A* from ``start`` to ``goal`` (padded flat indices).

    The edge cost is the module docstring's: ``inv_cap`` the graph's inverse speed
    caps or None (no caps), ``v0`` the level speed in m/s (read only with caps).

    ``state``, ``g``, ``parent``, ``hn`` (heap nodes) and ``hk`` (heap keys) are
    1-D search arrays of at least ``z.size`` cells, ``state`` all ``UNSEEN``
    (a row of :func:`workspace`); the kernel leaves ``state`` so again.
    Returns ``(status, cost, nodes_expanded, path)``; ``path`` is empty unless
    ``status == FOUND``. Closed nodes are never reopened, so with an
    inconsistent heuristic (``alpha > 0``, dynamic alpha) the cost may exceed
    the optimum. ``time_budget`` is in seconds from the start of the search (so a
    first call's compile time does not count), or <= 0 for none.
    """
    deadline = _now() + time_budget if time_budget > 0 else 0.0
    diag = math.sqrt(cx * cx + cy * cy)
    inv_step = 1.0 / step_xy
    rt = goal // width
    ct = goal - rt * width
    zt = z[goal]
    g[start] = 0.0
    parent[start] = start
    hn[0] = start
    hk[0] = _node_heuristic(start, goal, width, z, cx, cy, alpha, near, inv_f, inv_imax,
                            conn8)
    state[start] = 0
    size = 1
    expanded = 0
    lo = hi = start  # the range of flat indices expanded, for _reset
    status = EXHAUSTED
    while size > 0:
        # pop the minimum (as _pop)
        u = hn[0]
        state[u] = CLOSED
        size -= 1
        if size > 0:
            node = hn[size]
            key = hk[size]
            i = 0
            while True:
                c = 2 * i + 1
                if c >= size:
                    break
                if c + 1 < size and hk[c + 1] < hk[c]:
                    c += 1
                if hk[c] >= key:
                    break
                w = hn[c]
                hn[i] = w
                hk[i] = hk[c]
                state[w] = i
                i = c
            hn[i] = node
            hk[i] = key
            state[node] = i
        lo = min(lo, u)
        hi = max(hi, u)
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
        # relax every legal move out of u (as _relax)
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
            if inv_cap is not None:  # speed caps (as _relax)
                c = _capped(c, inv_cap[u], inv_cap[v], v0)
            ng = gu + math.sqrt(L * L + dz * dz) * c
            if s == UNSEEN or ng < g[v]:
                g[v] = ng
                parent[v] = u
                key = ng + _heuristic(abs(cu + _DCOL[k] - ct), abs(ru + _DROW[k] - rt),
                                      abs(z[v] - zt), v, cx, cy, diag, alpha, near, inv_f,
                                      inv_imax, conn8)
                i = s
                if s == UNSEEN:  # push; else decrease the key in place
                    i = size
                    size += 1
                while i > 0:  # sift up (as _sift_up)
                    p = (i - 1) >> 1
                    if hk[p] <= key:
                        break
                    w = hn[p]
                    hn[i] = w
                    hk[i] = hk[p]
                    state[w] = i
                    i = p
                hn[i] = v
                hk[i] = key
                state[v] = i
    cost = g[goal] if status == FOUND else math.inf
    path = _trace(parent, start, goal) if status == FOUND else np.empty(0, dtype=np.int64)
    _reset(state, lo, hi, width)
    return status, cost, expanded, path


@njit(cache=True, nogil=True)
def bidirectional_kernel(z, moves, offsets, step_xy, width, cx, cy, start, goal, inv_f,
                         inv_cap, v0, inv_imax, alpha, near, conn8, virtual_targets,
                         smaller_open, max_expansions, time_budget, state, g, parent, hn,
                         hk):  # pragma: no cover - jit
    """Two A* searches, forward from ``start`` and backward from ``goal``.

    Edge cost, ``inv_cap`` and ``v0`` as in :func:`astar_kernel` (a capped move
    costs the same both ways, so the backward side needs no reversed caps).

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
    The search arrays are 2-D, row 0 the forward side and row 1 the backward
    side, each as in :func:`astar_kernel` (two rows of :func:`workspace`).
    Returns ``(status, cost, nodes_expanded, path)`` like :func:`astar_kernel`;
    ``nodes_expanded`` counts both sides.

    Why virtual targets cost time per node: keys computed against a target that
    moves every expansion are not monotone, so the open lists grow to about 20x
    those of fixed targets on the 2000² pit (54 k against 3 k nodes) and a push
    sifts up about 5 levels instead of 0.2.
    """
    deadline = _now() + time_budget if time_budget > 0 else 0.0
    diag = math.sqrt(cx * cx + cy * cy)
    inv_step = 1.0 / step_xy
    # row, column and elevation of each side's target (the far end, or its last expansion)
    tr_f = goal // width
    tc_f = goal - tr_f * width
    tz_f = z[goal]
    tr_b = start // width
    tc_b = start - tr_b * width
    tz_b = z[start]
    g[0, start] = 0.0
    parent[0, start] = start
    hn[0, 0] = start
    hk[0, 0] = _node_heuristic(start, goal, width, z, cx, cy, alpha, near, inv_f,
                               inv_imax, conn8)
    state[0, start] = 0
    g[1, goal] = 0.0
    parent[1, goal] = goal
    hn[1, 0] = goal
    hk[1, 0] = _node_heuristic(goal, start, width, z, cx, cy, alpha, near, inv_f,
                               inv_imax, conn8)
    state[1, goal] = 0
    size_f = 1
    size_b = 1
    lo = min(start, goal)  # the range of flat indices expanded (or pushed first), for _reset
    hi = max(start, goal)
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
            side, size, rt, ct, zt = 0, size_f, tr_f, tc_f, tz_f
        else:
            side, size, rt, ct, zt = 1, size_b, tr_b, tc_b, tz_b
        # pop this side's minimum, as in astar_kernel
        u = hn[side, 0]
        state[side, u] = CLOSED
        size -= 1
        if size > 0:
            node = hn[side, size]
            key = hk[side, size]
            i = 0
            while True:
                c = 2 * i + 1
                if c >= size:
                    break
                if c + 1 < size and hk[side, c + 1] < hk[side, c]:
                    c += 1
                if hk[side, c] >= key:
                    break
                w = hn[side, c]
                hn[side, i] = w
                hk[side, i] = hk[side, c]
                state[side, w] = i
                i = c
            hn[side, i] = node
            hk[side, i] = key
            state[side, node] = i
        lo = min(lo, u)
        hi = max(hi, u)
        expanded += 1
        if state[1 - side, u] == CLOSED:
            meet = u
            break
        # relax every legal move out of u (backward: every legal move into u)
        m = moves[u]
        gu = g[side, u]
        zu = z[u]
        ru = u // width
        cu = u - ru * width
        for k in range(8):
            if not (m >> k) & 1:
                continue
            v = u + offsets[k]
            s = state[side, v]
            if s == CLOSED:
                continue
            if side == 1 and not (moves[v] >> (7 - k)) & 1:
                continue
            L = step_xy[k]
            dz = z[v] - zu
            c = 1.0 + abs(dz) * inv_step[k] * inv_f
            if inv_cap is not None:  # speed caps (as _relax)
                c = _capped(c, inv_cap[u], inv_cap[v], v0)
            ng = gu + math.sqrt(L * L + dz * dz) * c
            if s == UNSEEN or ng < g[side, v]:
                g[side, v] = ng
                parent[side, v] = u
                key = ng + _heuristic(abs(cu + _DCOL[k] - ct), abs(ru + _DROW[k] - rt),
                                      abs(z[v] - zt), v, cx, cy, diag, alpha, near, inv_f,
                                      inv_imax, conn8)
                i = s
                if s == UNSEEN:
                    i = size
                    size += 1
                while i > 0:
                    p = (i - 1) >> 1
                    if hk[side, p] <= key:
                        break
                    w = hn[side, p]
                    hn[side, i] = w
                    hk[side, i] = hk[side, p]
                    state[side, w] = i
                    i = p
                hn[side, i] = v
                hk[side, i] = key
                state[side, v] = i
        if forward:
            size_f = size
            if virtual_targets:  # the backward side now aims here
                tr_b, tc_b, tz_b = ru, cu, zu
        else:
            size_b = size
            if virtual_targets:
                tr_f, tc_f, tz_f = ru, cu, zu
        forward = not forward
    cost = g[0, meet] + g[1, meet] if meet >= 0 else math.inf
    path = np.empty(0, dtype=np.int64)
    if meet >= 0:
        head = _trace(parent[0], start, meet)
        tail = _trace(parent[1], goal, meet)  # goal ... meet
        path = np.empty(head.size + tail.size - 1, dtype=np.int64)
        path[:head.size] = head
        for j in range(tail.size - 1):
            path[head.size + j] = tail[tail.size - 2 - j]
    _reset(state[0], lo, hi, width)
    _reset(state[1], lo, hi, width)
    return (FOUND if meet >= 0 else status), cost, expanded, path
