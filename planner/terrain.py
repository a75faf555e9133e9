"""The terrain snapshot: an immutable, versioned 2.5-D grid.

Conventions used everywhere in the planner:

- a cell is ``(col, row)``; its flat index is ``row * cols + col``;
- the world position of a cell's centre is
  ``x = origin_x + col * cell_x``, ``y = origin_y + row * cell_y`` (metres);
  loaders of north-up rasters (ASC, GeoTIFF) flip rows so that y grows with row;
- ``z`` is the elevation in metres (float64, read-only), ``blocked`` marks cells
  no truck may enter (rock, equipment, no-go zones, nodata);
- ``speed_cap`` (optional) is a speed limit per cell in m/s (``inf``: none), from a
  road layer (:mod:`planner.roads`); a move is capped by the lower of its two cells.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner.errors import OutOfBounds, TerrainError, UnknownLocation

if TYPE_CHECKING:
    from planner.roads import RoadLayer

__all__ = ["Cell", "Terrain"]

Cell = tuple[int, int]
"""A grid cell as ``(col, row)``."""


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a = np.ascontiguousarray(a)
    if a.flags.writeable:
        a = a.copy()
        a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Terrain:
    """An immutable elevation grid with obstacles and named locations.

    Parameters
    ----------
    z
        Elevation in metres, shape ``(rows, cols)``; must be finite everywhere
        (loaders replace nodata by a finite value and block the cell).
    blocked
        Boolean mask of impassable cells, same shape; default none.
    cell_x, cell_y
        Cell sizes in metres along columns (x) and rows (y); they may differ.
    origin
        World ``(x, y)`` of the centre of cell ``(0, 0)``.
    locations
        Named cells, ``name -> (col, row)``.
    name
        A label for people (file name, site name); not part of the version.
    speed_cap
        Speed limit per cell in m/s, same shape, positive (``inf`` where none), or
        None for no limits at all (a site without roads). Part of the version.
    off_limits
        Cells that stay blocked whatever an edit says (off-road ground where a site
        forbids it, :func:`planner.roads.apply_roads`); they must be blocked. None:
        none. Part of the version.
    roads
        The road layer these caps and off-limits cells come from (None: no
        roads), for the road graph and for drawing. Part of the version.
    known_version
        Trusted precomputed :attr:`version`, for a process that attaches the
        arrays of a terrain another process already hashed (shared memory).
        Nothing checks it: pass only the owner's ``version``.

    Notes
    -----
    Arrays are copied into read-only storage, so a terrain never changes after
    construction; an update makes a new terrain with a new :attr:`version`.
    Equality is identity; compare versions to compare contents.

    >>> t = Terrain(np.zeros((2, 3)), cell_x=2.0, cell_y=2.0, locations={"a": (2, 1)})
    >>> t.shape, t.cell_of_location("a"), t.world(2, 1)
    ((2, 3), (2, 1), (4.0, 2.0, 0.0))
    """

    z: NDArray[np.float64]
    blocked: NDArray[np.bool_] = None  # type: ignore[assignment]
    cell_x: float = 1.0
    cell_y: float = 1.0
    origin: tuple[float, float] = (0.0, 0.0)
    locations: Mapping[str, Cell] = field(default_factory=dict)
    name: str = ""
    speed_cap: NDArray[np.float32] | None = None
    off_limits: NDArray[np.bool_] | None = None
    roads: RoadLayer | None = None
    known_version: str | None = field(default=None, repr=False, compare=False)
    _derived: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        z = np.asarray(self.z, dtype=np.float64)
        if z.ndim != 2 or z.shape[0] < 1 or z.shape[1] < 1:
            raise TerrainError(f"elevation must be a non-empty 2-D grid, got shape {z.shape}")
        if not np.isfinite(z).all():
            raise TerrainError("elevation has NaN or infinite values; block those cells and "
                               "give them a finite elevation")
        blocked = (np.zeros(z.shape, dtype=bool) if self.blocked is None
                   else np.asarray(self.blocked, dtype=bool))
        if blocked.shape != z.shape:
            raise TerrainError(f"blocked mask shape {blocked.shape} differs from elevation "
                               f"shape {z.shape}")
        for label, v in (("cell_x", self.cell_x), ("cell_y", self.cell_y)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise TerrainError(f"{label} must be a positive number of metres, got {v!r}")
        ox, oy = (float(v) for v in self.origin)
        locs: dict[str, Cell] = {}
        rows, cols = z.shape
        for k, cell in dict(self.locations).items():
            c, r = (int(v) for v in cell)
            if not (0 <= c < cols and 0 <= r < rows):
                raise TerrainError(f"location {k!r} at cell {(c, r)} lies outside the "
                                   f"{cols} x {rows} grid")
            locs[str(k)] = (c, r)
        if self.speed_cap is not None:
            cap = np.asarray(self.speed_cap, dtype=np.float32)
            if cap.shape != z.shape:
                raise TerrainError(f"speed cap shape {cap.shape} differs from elevation "
                                   f"shape {z.shape}")
            if np.isnan(cap).any() or (cap <= 0).any():
                raise TerrainError("speed caps must be positive m/s (inf where none)")
            object.__setattr__(self, "speed_cap", _readonly(cap))
        if self.off_limits is not None:
            off = np.asarray(self.off_limits, dtype=bool)
            if off.shape != z.shape:
                raise TerrainError(f"off-limits mask shape {off.shape} differs from elevation "
                                   f"shape {z.shape}")
            if (off & ~blocked).any():
                raise TerrainError("off-limits cells must be blocked")
            object.__setattr__(self, "off_limits", _readonly(off))
        object.__setattr__(self, "z", _readonly(z))
        object.__setattr__(self, "blocked", _readonly(blocked))
        object.__setattr__(self, "cell_x", float(self.cell_x))
        object.__setattr__(self, "cell_y", float(self.cell_y))
        object.__setattr__(self, "origin", (ox, oy))
        object.__setattr__(self, "locations", MappingProxyType(locs))

    # -- shape and identity -------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``."""
        return (self.rows, self.cols)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the cell edges in world metres (for drawing).

        >>> Terrain(np.zeros((2, 3)), cell_x=2.0, cell_y=1.0).extent
        (-1.0, 5.0, -0.5, 1.5)
        """
        x0, y0 = self.origin
        return (x0 - self.cell_x / 2, x0 + (self.cols - 0.5) * self.cell_x,
                y0 - self.cell_y / 2, y0 + (self.rows - 0.5) * self.cell_y)

    @property
    def rows(self) -> int:
        return int(self.z.shape[0])

    @property
    def cols(self) -> int:
        return int(self.z.shape[1])

    @cached_property
    def version(self) -> str:
        """Content hash (hex, 16 chars) of elevation, obstacles, cell sizes, origin, locations."""
        if self.known_version is not None:
            return self.known_version
        h = hashlib.blake2b(digest_size=8)
        h.update(np.asarray(self.z.shape, dtype=np.int64).tobytes())
        h.update(self.z.tobytes())
        h.update(np.packbits(self.blocked).tobytes())
        h.update(np.asarray([self.cell_x, self.cell_y, *self.origin]).tobytes())
        h.update(json.dumps(sorted(self.locations.items())).encode())
        if self.speed_cap is not None:
            h.update(b"speed_cap")
            h.update(self.speed_cap.tobytes())
        if self.off_limits is not None:
            h.update(b"off_limits")
            h.update(np.packbits(self.off_limits).tobytes())
        if self.roads is not None:
            h.update(b"roads")
            h.update(self.roads.fingerprint())
        return h.hexdigest()

    # -- coordinates --------------------------------------------------------
    def in_bounds(self, col: int, row: int) -> bool:
        return 0 <= col < self.cols and 0 <= row < self.rows

    def check_cell(self, cell: ArrayLike, *, field: str | None = None) -> Cell:
        """Return ``cell`` as ``(col, row)`` ints, or raise :class:`OutOfBounds`."""
        try:
            c, r = (v for v in np.asarray(cell).ravel().tolist())
        except ValueError as exc:
            raise OutOfBounds(f"a cell is two integers (col, row), got {cell!r}",
                              field=field) from exc
        if float(c) != int(c) or float(r) != int(r):
            raise OutOfBounds(f"cell indices must be integers, got {cell!r}", field=field)
        c, r = int(c), int(r)
        if not self.in_bounds(c, r):
            raise OutOfBounds(f"cell ({c}, {r}) is outside the grid: columns 0..{self.cols - 1},"
                              f" rows 0..{self.rows - 1}", field=field)
        return c, r

    def cell_of_location(self, name: str, *, field: str | None = None) -> Cell:
        """The cell of a named location, or :class:`UnknownLocation`."""
        try:
            return self.locations[name]
        except KeyError:
            known = ", ".join(sorted(self.locations)) or "none"
            raise UnknownLocation(f"unknown location {name!r}; this terrain defines: {known}",
                                  field=field) from None

    def cell_of_world(self, x: float, y: float, *, field: str | None = None) -> Cell:
        """The cell whose centre is nearest to world ``(x, y)``, or :class:`OutOfBounds`."""
        if not (math.isfinite(x) and math.isfinite(y)):
            raise OutOfBounds(f"world point ({x}, {y}) is not finite", field=field)
        c = round((x - self.origin[0]) / self.cell_x)
        r = round((y - self.origin[1]) / self.cell_y)
        if not self.in_bounds(c, r):
            x1 = self.origin[0] + (self.cols - 1) * self.cell_x
            y1 = self.origin[1] + (self.rows - 1) * self.cell_y
            raise OutOfBounds(
                f"world point ({x:g}, {y:g}) m is off the map: x {self.origin[0]:g}..{x1:g}, "
                f"y {self.origin[1]:g}..{y1:g}", field=field)
        return int(c), int(r)

    def world(self, col: int, row: int) -> tuple[float, float, float]:
        """World ``(x, y, z)`` in metres of a cell's centre."""
        return (self.origin[0] + col * self.cell_x, self.origin[1] + row * self.cell_y,
                float(self.z[row, col]))

    def flat(self, cell: Cell) -> int:
        return cell[1] * self.cols + cell[0]

    def cell(self, index: int) -> Cell:
        r, c = divmod(int(index), self.cols)
        return c, r

    # -- new versions -------------------------------------------------------
    def replace(self, **changes: Any) -> Terrain:
        """A new terrain with some fields changed (a new version; derived caches not shared)."""
        fields: dict[str, Any] = {"z": self.z, "blocked": self.blocked, "cell_x": self.cell_x,
                                  "cell_y": self.cell_y, "origin": self.origin,
                                  "locations": dict(self.locations), "name": self.name,
                                  "speed_cap": self.speed_cap, "off_limits": self.off_limits,
                                  "roads": self.roads}
        fields.update(changes)
        return Terrain(**fields)
