"""Hillshade of an elevation grid: Horn's gradient and a Lambertian light, in numpy alone.

For drawing (``dispatcher.plot``) and for reports; nothing in a search uses it.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner.errors import InvalidOptions

__all__ = ["hillshade"]


def hillshade(z: ArrayLike, cell_x: float, cell_y: float, azimuth_deg: float = 315.0,
              altitude_deg: float = 45.0) -> NDArray[np.float64]:
    """Illumination in ``[0, 1]`` of each cell of ``z`` under a distant light.

    Parameters
    ----------
    z
        Elevation in metres, shape ``(rows, cols)``, with the planner's
        convention: ``x`` grows with the column, ``y`` (north) with the row.
    cell_x, cell_y
        Cell sizes in metres along columns and rows.
    azimuth_deg
        Direction the light comes from, degrees clockwise from north (``+y``);
        the cartographic default 315 is the north-west.
    altitude_deg
        Height of the light above the horizon, degrees in ``[0, 90]``.

    Returns
    -------
    numpy.ndarray
        float64, same shape as ``z``: the cosine of the angle between the
        surface normal and the light, clipped at 0 (cells facing away are 0).
        A flat cell gets ``sin(altitude)``.

    Raises
    ------
    InvalidOptions
        If ``z`` is not a non-empty 2-D grid of finite numbers, a cell size is
        not positive, or an angle is out of range.

    Notes
    -----
    The gradient is Horn's (1981) 3 x 3 weighted difference, as in GDAL's
    ``gdaldem hillshade`` and ESRI's Hillshade tool; the grid is padded by
    repeating its edge, so border cells use a one-sided, halved difference.
    No vertical exaggeration is applied: scale ``z`` first to get one.

    >>> import numpy as np
    >>> hs = hillshade(np.zeros((3, 3)), 1.0, 1.0)
    >>> bool(np.allclose(hs, np.sin(np.radians(45))))
    True
    >>> ramp = np.tile(np.arange(4.0), (3, 1))   # rises to the east
    >>> west_lit = hillshade(ramp, 1.0, 1.0, azimuth_deg=270)[1, 1]
    >>> east_lit = hillshade(ramp, 1.0, 1.0, azimuth_deg=90)[1, 1]
    >>> bool(west_lit > east_lit)  # a slope rising east faces west
    True
    """
    a = np.asarray(z, dtype=np.float64)
    if a.ndim != 2 or a.size == 0:
        raise InvalidOptions(f"hillshade needs a non-empty 2-D grid, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InvalidOptions("hillshade needs finite elevations")
    for label, v in (("cell_x", cell_x), ("cell_y", cell_y)):
        if not (math.isfinite(v) and v > 0):
            raise InvalidOptions(f"{label} must be a positive number of metres, got {v!r}",
                                 field=label)
    if not (math.isfinite(azimuth_deg) and 0.0 <= altitude_deg <= 90.0):
        raise InvalidOptions(f"azimuth must be finite and altitude in [0, 90] degrees, got "
                             f"{azimuth_deg!r}, {altitude_deg!r}")
    p = np.pad(a, 1, mode="edge")
    # Horn: rows of p are y (south to north), columns x (west to east)
    west = p[:-2, :-2] + 2.0 * p[1:-1, :-2] + p[2:, :-2]
    east = p[:-2, 2:] + 2.0 * p[1:-1, 2:] + p[2:, 2:]
    south = p[:-2, :-2] + 2.0 * p[:-2, 1:-1] + p[:-2, 2:]
    north = p[2:, :-2] + 2.0 * p[2:, 1:-1] + p[2:, 2:]
    dzdx = (east - west) / (8.0 * cell_x)
    dzdy = (north - south) / (8.0 * cell_y)
    az, alt = math.radians(azimuth_deg), math.radians(altitude_deg)
    # unit vector towards the light (x east, y north, z up) against the normal (-dzdx, -dzdy, 1)
    lx, ly, lz = math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), math.sin(alt)
    shade = (lz - lx * dzdx - ly * dzdy) / np.sqrt(1.0 + dzdx * dzdx + dzdy * dzdy)
    return np.clip(shade, 0.0, 1.0)
