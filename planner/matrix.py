"""Travel-time and distance matrices among named locations (like OSRM's ``table`` service).

:func:`travel_matrix` plans every ordered pair of locations with
:func:`planner.plan` and returns a frozen :class:`TravelMatrix`; a pair with no
legal route is ``None`` in it rather than an error, so one blocked loading
point does not void the whole table.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from planner.errors import GoalBlocked, InvalidOptions, StartBlocked, Unreachable
from planner.search import PlanOptions, plan
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

__all__ = ["TravelMatrix", "travel_matrix"]

Row = tuple[float | None, ...]


@dataclass(frozen=True)
class TravelMatrix:
    """Pairwise routes among named locations.

    ``eta_s[i][j]``, ``length_m[i][j]`` and ``cost[i][j]`` describe the route
    from ``names[i]`` to ``names[j]`` (rows are origins, columns destinations);
    ``None`` marks a pair without a legal route. The diagonal is 0.

    Attributes
    ----------
    names
        Location names, the order of rows and columns.
    eta_s, length_m, cost
        Travel time (s), 3-D route length (m) and eq. 6 cost, as in
        :class:`~planner.search.PlanResult`.
    algorithm
        The algorithm that planned the routes.
    optimal
        True when every entry is a proven optimum (see ``PlanResult.optimal``).
    profile
        Name of the vehicle profile.
    terrain_version
        Version of the terrain snapshot the routes were planned on.
    """

    names: tuple[str, ...]
    eta_s: tuple[Row, ...]
    length_m: tuple[Row, ...]
    cost: tuple[Row, ...]
    algorithm: str
    optimal: bool
    profile: str
    terrain_version: str

    def as_dict(self) -> dict[str, object]:
        """Plain lists and scalars, ready for JSON (``None`` for unreachable pairs)."""
        return {"names": list(self.names), "eta_s": [list(r) for r in self.eta_s],
                "length_m": [list(r) for r in self.length_m],
                "cost": [list(r) for r in self.cost], "algorithm": self.algorithm,
                "optimal": self.optimal, "profile": self.profile,
                "terrain_version": self.terrain_version}


def travel_matrix(terrain: Terrain, profile: VehicleProfile | None = None,
                  names: Sequence[str] | None = None,
                  options: PlanOptions | None = None) -> TravelMatrix:
    """Plan a route between every ordered pair of ``names`` on ``terrain``.

    Parameters
    ----------
    terrain
        The terrain snapshot.
    profile
        The truck and its load state; default :class:`VehicleProfile()` (loaded).
    names
        Location names, in the order wanted; default every location of the
        terrain, sorted by name.
    options
        :class:`PlanOptions`; default ``PlanOptions(algorithm="exact")``, so
        every entry is the proven optimum.

    Returns
    -------
    TravelMatrix

    Raises
    ------
    UnknownLocation
        A name the terrain does not define (checked before any planning).
    InvalidOptions
        No names to tabulate (``names`` empty, or a terrain without locations).
    BudgetExceeded
        A pair hit the search budget of ``options``: the table would be
        incomplete, so it is refused rather than padded with ``None``.

    Notes
    -----
    ``n * (n - 1)`` searches, each a call to :func:`planner.plan`; the move
    graph is built once per terrain and grade limit and then reused. Pairs
    that fail with :class:`~planner.errors.Unreachable`,
    :class:`~planner.errors.StartBlocked` or :class:`~planner.errors.GoalBlocked`
    are ``None``. The slope cost depends on ``|grade|`` only, so with an
    optimal algorithm the matrix is symmetric up to rounding; with the
    non-optimal ones (``improved``, ``bidirectional``) it need not be.

    >>> import numpy as np
    >>> t = Terrain(np.zeros((1, 4)), locations={"b": (3, 0), "a": (0, 0)})
    >>> m = travel_matrix(t)
    >>> m.names, m.length_m
    (('a', 'b'), ((0.0, 3.0), (3.0, 0.0)))
    """
    profile = profile or VehicleProfile()
    options = options or PlanOptions(algorithm="exact")
    chosen = tuple(sorted(terrain.locations)) if names is None else tuple(names)
    if not chosen:
        raise InvalidOptions("no locations to tabulate: the terrain defines none"
                             if names is None else "no locations to tabulate", field="names")
    for name in chosen:
        terrain.cell_of_location(name, field="names")
    n = len(chosen)
    eta: list[list[float | None]] = [[0.0] * n for _ in range(n)]
    length: list[list[float | None]] = [[0.0] * n for _ in range(n)]
    cost: list[list[float | None]] = [[0.0] * n for _ in range(n)]
    for i, a in enumerate(chosen):
        for j, b in enumerate(chosen):
            if i == j:
                continue
            try:
                r = plan(terrain, a, b, profile, options)
            except (Unreachable, StartBlocked, GoalBlocked):
                eta[i][j] = length[i][j] = cost[i][j] = None
                continue
            eta[i][j], length[i][j], cost[i][j] = r.eta_s, r.length_m, r.cost
    return TravelMatrix(names=chosen, eta_s=tuple(tuple(r) for r in eta),
                        length_m=tuple(tuple(r) for r in length),
                        cost=tuple(tuple(r) for r in cost), algorithm=options.algorithm,
                        optimal=options.proves_optimum, profile=profile.name,
                        terrain_version=terrain.version)
