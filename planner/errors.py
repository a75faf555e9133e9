"""The planner's one exception tree; every failure has a stable ``code``.

::

    PlannerError                    code
    ├── TerrainError                bad_terrain       (a terrain file or array is unusable)
    ├── InvalidOptions              bad_request       (options or profile out of range)
    ├── UnknownLocation             unknown_location  (a name the terrain does not define)
    ├── OutOfBounds                 out_of_bounds     (a point off the grid)
    ├── StartBlocked                start_blocked
    ├── GoalBlocked                 goal_blocked
    ├── Unreachable                 unreachable       (no legal route; refused before searching)
    └── BudgetExceeded              budget_exceeded   (max expansions or max time reached)

The dispatcher maps these codes to its wire errors in one place.
"""

from __future__ import annotations

__all__ = [
    "BudgetExceeded",
    "GoalBlocked",
    "InvalidOptions",
    "OutOfBounds",
    "PlannerError",
    "StartBlocked",
    "TerrainError",
    "UnknownLocation",
    "Unreachable",
]


class PlannerError(Exception):
    """Base of every planner failure. ``code`` is stable; ``message`` is for people."""

    code = "planner_error"

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class TerrainError(PlannerError):
    code = "bad_terrain"


class InvalidOptions(PlannerError, ValueError):
    code = "bad_request"


class UnknownLocation(PlannerError, KeyError):
    code = "unknown_location"

    def __str__(self) -> str:  # KeyError would quote the message
        return self.message


class OutOfBounds(PlannerError):
    code = "out_of_bounds"


class StartBlocked(PlannerError):
    code = "start_blocked"


class GoalBlocked(PlannerError):
    code = "goal_blocked"


class Unreachable(PlannerError):
    code = "unreachable"


class BudgetExceeded(PlannerError):
    """The search stopped at its budget. ``reason`` is ``"expansions"`` or ``"time"``."""

    code = "budget_exceeded"

    def __init__(self, message: str, *, reason: str, nodes_expanded: int) -> None:
        super().__init__(message)
        self.reason = reason
        self.nodes_expanded = nodes_expanded
