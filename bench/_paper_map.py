"""The 50 x 50 mine map of the paper's Section IV.A, rebuilt: a recipe, seeded.

The paper's map is not published. Its Section IV.A says how it was made: a
"mountain model", points "uniformly sampled on the surface", meshed by
interpolation (MATLAB ``griddata`` / ``delaunayTriangulation``), some
obstacles. The four start/goal pairs of its Table II come with their
elevations (:data:`bench._paper_tables.PAPER_PAIRS`), so the rebuilt surface
must pass through those 8 points.

Recipe (every random draw from one ``numpy.random.default_rng(seed)``, in
this order):

1. **Mountain.** ``K = 7`` Gaussian hills ``h_k exp(-r² / (2 s_k²))`` with
   ``h_k ~ U(10, 30)`` m, centres ``~ U(0, 49)²`` cells, ``s_k ~ U(5, 11)``
   cells (the usual mountain model of 3-D path-planning papers), summed and
   scaled so the grid's highest cell is 30 m.
2. **Conditioning on the paper's endpoints.** A Gaussian radial-basis
   correction (``scipy.interpolate.RBFInterpolator``, ``kernel="gaussian"``,
   ``epsilon = 1/8`` per cell, i.e. bumps about 8 cells wide) through the
   residuals ``z_paper - surface`` at the 8 endpoints is added, so the smooth
   surface passes through every endpoint's ``(x, y, z)`` and is unchanged far
   from them; then clipped at 0 m.
3. **Sampling.** 600 points uniform on ``[-3, 52]²`` (a margin of 3 cells
   beyond the grid, so the triangulation covers the edge cells with points as
   dense as inside rather than with long slivers between a few hull points),
   plus the 8 endpoints with the paper's z. Their z is the conditioned
   surface's.
4. **Gridding.** ``scipy.interpolate.griddata(..., method="linear")`` at the
   integer cell centres (Delaunay triangulation, as the paper's MATLAB and
   :func:`planner.loaders.load_terrain` for ``.csv`` survey points do);
   ``"nearest"`` for any cell outside the hull (none with seed 0).
5. **Obstacles.** 6 discs, centre ``~ U(0, 49)²``, radius ``~ U(1.5, 3)``
   cells. A disc is drawn again if it comes within 3 cells of an endpoint or
   if, with it, some pair of the 8 endpoints is no longer connected under the
   grade limit with 8 moves or with 4 moves (at most 200 draws in all).

Cells are ``(x, y) = (col, row)``, 0-based on a 50 x 50 grid, so the paper's
coordinates 1..48 are used as they are. The cell size is a parameter
(default :data:`DEFAULT_CELL_M`); see :func:`cell_size_sweep` for why.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import RBFInterpolator, griddata

from bench._paper_tables import PAPER_PAIRS
from planner import Terrain, move_graph

__all__ = ["DEFAULT_CELL_M", "PaperMap", "build_paper_map", "cell_size_sweep"]

N = 50
DEFAULT_CELL_M = 12.0
"""Cell size of the rebuilt map: the smallest of :data:`SWEEP_CELLS_M` at which,
with seed 0, every endpoint pair is connected under 15 % with both 4 and 8 moves."""
SWEEP_CELLS_M: tuple[float, ...] = (1.0, 2.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0)
Z_TOP_M = 30.0
N_HILLS = 7
HILL_H_M = (10.0, 30.0)
HILL_SIGMA_CELLS = (5.0, 11.0)
RBF_WIDTH_CELLS = 8.0
N_SAMPLES = 600
SAMPLE_MARGIN_CELLS = 3.0
N_OBSTACLES = 6
OBSTACLE_R_CELLS = (1.5, 3.0)
OBSTACLE_CLEARANCE_CELLS = 3.0
MAX_OBSTACLE_DRAWS = 200


def _endpoints() -> NDArray[np.float64]:
    return np.array([p for pair in PAPER_PAIRS for p in pair], dtype=np.float64)


@dataclass(frozen=True)
class PaperMap:
    """The rebuilt map and how it was made."""

    terrain: Terrain
    seed: int
    cell_m: float
    surface: NDArray[np.float64]
    """The conditioned smooth surface at the cell centres (before sampling and gridding)."""
    samples: NDArray[np.float64]
    """The scattered ``(x, y, z)`` points that were gridded (cells, cells, metres)."""
    obstacles: tuple[tuple[float, float, float], ...]
    """Obstacle discs ``(x, y, radius)`` in cells."""
    obstacle_draws: int
    pairs: tuple[tuple[tuple[int, int], tuple[int, int]], ...]

    def describe(self) -> dict[str, Any]:
        t = self.terrain
        free = ~t.blocked
        return {"seed": self.seed, "cell_m": self.cell_m, "size": N,
                "z_min_m": float(t.z.min()), "z_max_m": float(t.z.max()),
                "z_free_max_m": float(t.z[free].max()),
                "blocked_cells": int(t.blocked.sum()), "samples": len(self.samples),
                "obstacles": [list(o) for o in self.obstacles],
                "obstacle_draws": self.obstacle_draws,
                "endpoint_z_m": [float(t.z[y, x]) for pair in self.pairs for (x, y) in pair],
                "max_abs_grid_minus_surface_m": float(np.abs(t.z - self.surface).max())}


def _mountain(rng: np.random.Generator) -> Any:
    h = rng.uniform(*HILL_H_M, N_HILLS)
    cx = rng.uniform(0, N - 1, N_HILLS)
    cy = rng.uniform(0, N - 1, N_HILLS)
    s = rng.uniform(*HILL_SIGMA_CELLS, N_HILLS)

    def raw(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        dx = x[..., None] - cx
        dy = y[..., None] - cy
        return np.sum(h * np.exp(-(dx * dx + dy * dy) / (2.0 * s * s)), axis=-1)

    gx, gy = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float))
    scale = Z_TOP_M / float(raw(gx, gy).max())
    ends = _endpoints()
    residual = ends[:, 2] - scale * raw(ends[:, 0], ends[:, 1])
    corr = RBFInterpolator(ends[:, :2], residual, kernel="gaussian",
                           epsilon=1.0 / RBF_WIDTH_CELLS)

    def surface(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        z = scale * raw(x, y) + corr(np.column_stack([x.ravel(), y.ravel()])).reshape(x.shape)
        return np.clip(z, 0.0, None)

    return surface


def _connected(terrain: Terrain, pairs: Sequence[tuple[tuple[int, int], tuple[int, int]]],
               grade_limit: float) -> bool:
    for conn in (8, 4):
        g = move_graph(terrain, grade_limit, conn)
        for a, b in pairs:
            if g.component[g.index(*a)] != g.component[g.index(*b)]:
                return False
    return True


def _gridded(seed: int) -> tuple[np.random.Generator, NDArray[np.float64], NDArray[np.float64],
                                 NDArray[np.float64]]:
    rng = np.random.default_rng(seed)
    surface = _mountain(rng)
    pts = rng.uniform(-SAMPLE_MARGIN_CELLS, N - 1 + SAMPLE_MARGIN_CELLS, (N_SAMPLES, 2))
    ends = _endpoints()
    xy = np.vstack([pts, ends[:, :2]])
    zz = np.concatenate([surface(pts[:, 0], pts[:, 1]), ends[:, 2]])
    gx, gy = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float))
    z = griddata(xy, zz, (gx, gy), method="linear")
    out = np.isnan(z)
    if out.any():
        z[out] = griddata(xy, zz, (gx[out], gy[out]), method="nearest")
    return rng, z, surface(gx, gy), np.column_stack([xy, zz])


def build_paper_map(seed: int = 0, cell_m: float = DEFAULT_CELL_M,
                    grade_limit: float = 0.15) -> PaperMap:
    """Build the rebuilt 50 x 50 map (see the module docstring for the recipe)."""
    rng, z, smooth, samples = _gridded(seed)
    pairs = tuple(((int(a[0]), int(a[1])), (int(b[0]), int(b[1]))) for a, b in PAPER_PAIRS)
    ends = [c for pair in pairs for c in pair]
    pair_all = [(ends[0], e) for e in ends[1:]]
    blocked = np.zeros((N, N), dtype=bool)
    yy, xx = np.mgrid[0:N, 0:N]
    placed: list[tuple[float, float, float]] = []
    draws = 0
    base = Terrain(z, cell_x=cell_m, cell_y=cell_m)
    # obstacles are only placed while the endpoints are connected to begin with
    feasible = _connected(base, pair_all, grade_limit)
    while feasible and len(placed) < N_OBSTACLES and draws < MAX_OBSTACLE_DRAWS:
        draws += 1
        cx, cy = rng.uniform(0.0, N - 1, 2)
        r = float(rng.uniform(*OBSTACLE_R_CELLS))
        if any(math.hypot(cx - ex, cy - ey) < r + OBSTACLE_CLEARANCE_CELLS for ex, ey in ends):
            continue
        trial = blocked | (np.hypot(xx - cx, yy - cy) <= r)
        if not _connected(Terrain(z, trial, cell_x=cell_m, cell_y=cell_m), pair_all,
                          grade_limit):
            continue
        blocked = trial
        placed.append((float(cx), float(cy), r))
    locations = {f"p{i + 1}-{'start' if j == 0 else 'goal'}": c
                 for i, pair in enumerate(pairs) for j, c in enumerate(pair)}
    terrain = Terrain(z, blocked, cell_x=cell_m, cell_y=cell_m, locations=locations,
                      name=f"paper map 50x50 @ {cell_m:g} m, seed {seed}")
    return PaperMap(terrain=terrain, seed=seed, cell_m=cell_m, surface=smooth, samples=samples,
                    obstacles=tuple(placed), obstacle_draws=draws, pairs=pairs)


def cell_size_sweep(seed: int = 0, cells_m: Sequence[float] = SWEEP_CELLS_M,
                    grade_limit: float = 0.15) -> list[dict[str, Any]]:
    """For each cell size: how much of the obstacle-free gridded map is drivable.

    Reports the share of cells in the endpoints' largest component with 8 and
    with 4 moves, whether all 8 endpoints are mutually connected, and the
    steepness of the orthogonal moves (the z grid does not depend on the cell
    size; only the grades do).
    """
    _, z, _, _ = _gridded(seed)
    ends = [(int(p[0]), int(p[1])) for pair in PAPER_PAIRS for p in pair]
    dz = np.concatenate([np.abs(np.diff(z, axis=0)).ravel(), np.abs(np.diff(z, axis=1)).ravel()])
    out = []
    for cell in cells_m:
        t = Terrain(z, cell_x=cell, cell_y=cell)
        row: dict[str, Any] = {"cell_m": cell, "map_m": cell * N,
                               "steep_orth_moves_pct": float(np.mean(dz / cell > grade_limit)
                                                             * 100),
                               "median_orth_grade_pct": float(np.median(dz / cell) * 100)}
        for conn in (8, 4):
            g = move_graph(t, grade_limit, conn)
            comp = np.asarray(g.component).reshape(N + 2, N + 2)[1:-1, 1:-1]
            labels = [int(comp[y, x]) for x, y in ends]
            counts = np.bincount(comp.ravel()[comp.ravel() >= 0])
            biggest = int(np.argmax(counts))
            row[f"largest_component_pct_{conn}"] = float(counts[biggest] / comp.size * 100)
            row[f"endpoints_connected_{conn}"] = len(set(labels)) == 1
            row[f"endpoint_components_{conn}"] = len(set(labels))
        out.append(row)
    return out
