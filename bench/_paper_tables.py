"""What the paper reports: its Table I, its Table II (endpoints and results), its headline claims.

Plain data, quoted from the paper (METHOD.md); nothing here is measured. The
reproduction (:mod:`bench.paper`), its report (:mod:`bench._paper_report`),
its figures (:mod:`bench._paper_figs`) and the rebuilt map
(:mod:`bench._paper_map`, conditioned on :data:`PAPER_PAIRS`) read it from
here, so none of them imports another for the paper's numbers.
"""

from __future__ import annotations

__all__ = ["PAPER_CLAIMS", "PAPER_PAIRS", "PAPER_TABLE1", "PAPER_TABLE2"]

PAPER_PAIRS: tuple[tuple[tuple[int, int, float], tuple[int, int, float]], ...] = (
    ((1, 1, 0.0), (48, 48, 0.0)),
    ((31, 1, 15.0), (6, 26, 17.0)),  # the paper's text says (32, 1, 15); its Table II (31, 1, 15)
    ((45, 16, 12.0), (7, 14, 26.0)),
    ((11, 26, 15.0), (44, 48, 20.0)),
)
"""The paper's Table II start/goal pairs, ``(x, y, z)`` = ``(col, row, metres)``."""

PAPER_TABLE1: dict[str, tuple[int, int]] = {
    "0": (94, 328), "0.1": (94, 326), "0.2": (94, 334), "0.3": (94, 328), "0.5": (94, 307),
    "0.7": (94, 277), "0.9": (97, 260), "1": (97, 308)}
"""The paper's Table I, pair 1: alpha (as the report prints it) -> (path length, nodes searched)."""

PAPER_TABLE2: dict[str, list[tuple[int, int, float]]] = {
    "astar": [(98, 938, 21.53), (70, 745, 15.72), (76, 812, 17.63), (65, 675, 14.35)],
    "bidirectional": [(98, 410, 13.44), (70, 326, 10.34), (76, 379, 11.58), (65, 281, 9.45)],
    "improved": [(98, 331, 11.72), (70, 268, 9.37), (76, 277, 9.65), (65, 193, 7.78)],
}
"""The paper's Table II: algorithm -> (path length, nodes searched, MATLAB seconds) per pair
of :data:`PAPER_PAIRS`, in that order."""

PAPER_CLAIMS: dict[str, float] = {"nodes_vs_astar": 66.28, "time_vs_astar": 44.36,
                                  "nodes_vs_bidirectional": 23.42, "time_vs_bidirectional": 14.04}
"""The paper's headline reductions of the improved search, in percent (over Table II's sums)."""
