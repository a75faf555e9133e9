"""Where a wire :class:`~dispatcher.protocol.Point` is on a terrain."""

from __future__ import annotations

from dispatcher.protocol import Point
from planner.terrain import Cell, Terrain

__all__ = ["cell_of_point"]


def cell_of_point(terrain: Terrain, point: Point, *, field: str) -> Cell:
    """The cell of ``point`` on ``terrain``: a location, world ``x, y`` (nearest centre) or a cell.

    Raises
    ------
    planner.errors.UnknownLocation, planner.errors.OutOfBounds
        With ``field`` set, for the wire error.
    """
    if point.location is not None:
        return terrain.cell_of_location(point.location, field=field)
    if point.cell is not None:
        return terrain.check_cell(point.cell, field=field)
    assert point.x is not None and point.y is not None  # Point's validator
    return terrain.cell_of_world(point.x, point.y, field=field)
