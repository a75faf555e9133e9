"""Export the move graph to networkx: a user-facing road-graph export and the tests' oracle."""

from __future__ import annotations

import networkx as nx
import numpy as np

from planner.graph import DIRECTIONS, move_graph
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

__all__ = ["to_networkx"]


def to_networkx(terrain: Terrain, profile: VehicleProfile | None = None,
                connectivity: int = 8) -> nx.DiGraph:
    """The legal moves as a ``networkx.DiGraph`` over ``(col, row)`` nodes.

    Each edge ``u -> v`` carries ``weight`` (eq. 6: 3-D length times
    ``1 + |slope| / f``), ``length_m`` (3-D) and ``grade`` (signed slope, to - from).
    Nodes carry ``x``, ``y``, ``z``. Blocked cells are not nodes.

    Notes
    -----
    Built in Python from the same move mask the searches use: fine for a
    few hundred thousand cells (about 1 s at 500 x 500), too slow and large
    for millions (PERF.md: 30 s and ~6 GB at 2000 x 2000).
    """
    profile = profile or VehicleProfile()
    graph = move_graph(terrain, profile.grade_limit, connectivity)
    rows, cols = terrain.shape
    moves = graph.moves.reshape(rows + 2, cols + 2)[1:-1, 1:-1]
    f = profile.rolling_resistance
    out = nx.DiGraph(terrain_version=terrain.version, grade_limit=profile.grade_limit,
                     rolling_resistance=f, connectivity=connectivity)
    free_r, free_c = np.nonzero(~terrain.blocked)
    out.add_nodes_from(((int(c), int(r)), {"x": x, "y": y, "z": z})
                       for r, c in zip(free_r.tolist(), free_c.tolist(), strict=True)
                       for x, y, z in [terrain.world(c, r)])
    for k, (dr, dc) in enumerate(DIRECTIONS):
        r, c = np.nonzero((moves >> k) & 1)
        if r.size == 0:
            continue
        horiz = float(graph.step_xy[k])
        dz = terrain.z[r + dr, c + dc] - terrain.z[r, c]
        length = np.sqrt(horiz * horiz + dz * dz)
        grade = dz / horiz
        weight = length * (1.0 + np.abs(grade) / f)
        out.add_edges_from(
            ((cc, rr), (cc + dc, rr + dr), {"weight": w, "length_m": ln, "grade": gr})
            for rr, cc, w, ln, gr in zip(r.tolist(), c.tolist(), weight.tolist(),
                                         length.tolist(), grade.tolist(), strict=True))
    return out
