"""pitdispatch's route planner: slope-aware searches on a 2.5-D terrain grid.

Pure: numpy and numba kernels, no messaging, no settings, no I/O beyond the
terrain loaders. ``plan(terrain, start, goal, profile, options)`` is the entry
point; failures raise :class:`~planner.errors.PlannerError` subclasses.
"""

from planner.errors import (
    BudgetExceeded,
    GoalBlocked,
    InvalidOptions,
    OutOfBounds,
    PlannerError,
    StartBlocked,
    TerrainError,
    UnknownLocation,
    Unreachable,
)
from planner.graph import MoveGraph, move_graph
from planner.search import ALGORITHMS, PlanOptions, PlanResult, path_metrics, plan
from planner.terrain import Cell, Terrain
from planner.vehicle import VehicleProfile

__all__ = [
    "ALGORITHMS",
    "BudgetExceeded",
    "Cell",
    "GoalBlocked",
    "InvalidOptions",
    "MoveGraph",
    "OutOfBounds",
    "PlanOptions",
    "PlanResult",
    "PlannerError",
    "StartBlocked",
    "Terrain",
    "TerrainError",
    "UnknownLocation",
    "Unreachable",
    "VehicleProfile",
    "move_graph",
    "path_metrics",
    "plan",
]
