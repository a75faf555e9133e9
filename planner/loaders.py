"""Terrain files in, :class:`~planner.terrain.Terrain` snapshots out.

One entry point, :func:`load_terrain`, picks a reader by file suffix:

=================  ==========================================================
suffix             what
=================  ==========================================================
``.npz``           the native bundle (see :func:`save_npz`)
``.npy``           a bare elevation array; needs ``cell_size``
``.asc``           ESRI ASCII grid
``.tif, .tiff``    GeoTIFF (first page), via tifffile
``.csv, .xyz``     survey points ``x, y, z`` gridded by interpolation
``.map``           MovingAI grid benchmark map (flat, unit cells)
=================  ==========================================================

:func:`read_scenarios` reads the MovingAI ``.scen`` files that go with the maps.

Every failure is a :class:`~planner.errors.TerrainError` whose one-line
message starts with the file's path and says what to fix; foreign exceptions
are chained (``raise ... from exc``).

Conventions shared by all readers (see :mod:`planner.terrain`): a cell is
``(col, row)``, the world centre of cell ``(0, 0)`` is ``origin``, y grows with
row, so north-up rasters (ASC, GeoTIFF) are flipped to put their southernmost
row at row 0. Nodata and non-finite elevations become blocked cells with the
elevation of the nearest valid cell.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.interpolate import griddata
from scipy.spatial import QhullError

from planner.errors import TerrainError
from planner.terrain import Cell, Terrain

__all__ = [
    "SUPPORTED_SUFFIXES",
    "Scenario",
    "load_terrain",
    "read_scenarios",
    "save_npz",
]

logger = logging.getLogger(__name__)

PathLike = str | os.PathLike[str]
_F64 = NDArray[np.float64]
_Bool = NDArray[np.bool_]

_MAX_GRID_CELLS = 100_000_000
"""Refuse to grid survey points into more cells than this (a likely cell-size typo)."""

_MAP_PASSABLE = frozenset(".GS")
_MAP_BLOCKED = frozenset("@OTW")

_TAG_PIXEL_SCALE = 33550
_TAG_TIEPOINT = 33922
_TAG_TRANSFORMATION = 34264
_TAG_GEOKEY_DIRECTORY = 34735
_TAG_GDAL_NODATA = 42113
_GEOKEY_RASTER_TYPE = 1025
_RASTER_PIXEL_IS_POINT = 2


def _err(path: PathLike, problem: str) -> TerrainError:
    """A :class:`TerrainError` whose message starts with the file's path."""
    return TerrainError(f"{os.fspath(path)}: {problem}")


# -- shared steps -------------------------------------------------------------


def _check_file(path: Path) -> None:
    if not path.exists():
        raise _err(path, "no such file; check the path")
    if path.is_dir():
        raise _err(path, "is a directory, not a terrain file")
    try:
        empty = path.stat().st_size == 0
    except OSError as exc:
        raise _err(path, f"cannot be read: {exc.strerror or exc}") from exc
    if empty:
        raise _err(path, "the file is empty")


def _read_text(path: Path) -> str:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise _err(path, f"not a UTF-8 text file (byte {exc.start} cannot be decoded)") from exc
    except OSError as exc:
        raise _err(path, f"cannot be read: {exc.strerror or exc}") from exc
    if not text.strip():
        raise _err(path, "the file is empty")
    return text


def _parse_float(path: Path, token: str, what: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise _err(path, f"{what} must be a number, got {token!r}") from None


def _parse_int(path: Path, token: str, what: str, *, minimum: int = 1) -> int:
    try:
        value = int(token)
    except ValueError:
        raise _err(path, f"{what} must be a whole number, got {token!r}") from None
    if value < minimum:
        raise _err(path, f"{what} must be at least {minimum}, got {value}")
    return value


def _numeric_rows(path: Path, rows: list[list[str]], linenos: list[int], width: int,
                  what: str) -> _F64:
    """Rows of numeric tokens as a float64 array, or an error naming the bad line."""
    for tokens, lineno in zip(rows, linenos, strict=True):
        if len(tokens) != width:
            raise _err(path, f"line {lineno} has {len(tokens)} values, expected {width} ({what})")
    try:
        return np.array(rows, dtype=np.float64).reshape(len(rows), width)
    except ValueError:
        pass
    for tokens, lineno in zip(rows, linenos, strict=True):
        for token in tokens:
            try:
                float(token)
            except ValueError:
                raise _err(path, f"line {lineno}: {token!r} is not a number") from None
    raise _err(path, "non-numeric values in the data")  # pragma: no cover - unreachable


def _fill_nodata(z: _F64, invalid: _Bool, cell_x: float, cell_y: float) -> _F64:
    """Give every invalid cell the elevation of its nearest valid cell (in metres)."""
    if not invalid.any():
        return z
    _, (ri, ci) = ndimage.distance_transform_edt(invalid, sampling=(cell_y, cell_x),
                                                 return_indices=True)
    return z[ri, ci]


def _effective_cell(path: Path, file_cell: tuple[float, float] | None,
                    cell_size: float | None) -> tuple[float, float]:
    """The argument overrides the file; one of them is required."""
    if cell_size is not None:
        if not (math.isfinite(cell_size) and cell_size > 0):
            raise _err(path, f"cell size must be a positive number of metres, got {cell_size!r}")
        if file_cell is not None and file_cell != (cell_size, cell_size):
            logger.warning("%s: cell size %g m given overrides the file's %g x %g m",
                           path, cell_size, *file_cell)
        return float(cell_size), float(cell_size)
    if file_cell is None:
        raise _err(path, "the file has no cell size; pass --cell-size METRES")
    return file_cell


def _build(path: Path, z: _F64, *, blocked: _Bool | None = None, cell: tuple[float, float],
           origin: tuple[float, float] = (0.0, 0.0), locations: Mapping[str, Cell] | None = None,
           name: str | None) -> Terrain:
    """Block non-finite cells, fill them, and construct the terrain (errors name the file)."""
    if z.ndim != 2 or z.size == 0:
        raise _err(path, f"elevation must be a non-empty 2-D grid, got shape {z.shape}")
    invalid = ~np.isfinite(z)
    if invalid.all():
        raise _err(path, "no cell has a valid elevation (all nodata or non-finite)")
    mask = invalid if blocked is None else (invalid | blocked)
    z = _fill_nodata(z, invalid, *cell)
    try:
        return Terrain(z, blocked=mask, cell_x=cell[0], cell_y=cell[1], origin=origin,
                       locations=dict(locations or {}),
                       name=path.stem if name is None else name)
    except TerrainError as exc:
        raise _err(path, exc.message) from exc


# -- .npz / .npy --------------------------------------------------------------


def _load_array_file(path: Path) -> Any:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise _err(path, f"not a readable numpy file ({exc})") from exc


def _as_elevation(path: Path, a: Any, what: str) -> _F64:
    a = np.asarray(a)
    if a.dtype.kind not in "biuf":
        raise _err(path, f"{what} must be numeric, got dtype {a.dtype}")
    if a.ndim != 2 or a.size == 0:
        raise _err(path, f"{what} must be a non-empty 2-D array (rows, cols), got shape {a.shape}")
    return a.astype(np.float64)


def _npz_scalar(path: Path, data: Mapping[str, Any], key: str) -> float | None:
    if key not in data:
        return None
    a = np.asarray(data[key])
    if a.size != 1 or a.dtype.kind not in "iuf":
        raise _err(path, f"{key!r} must be one number, got {a.dtype} array of shape {a.shape}")
    return float(a.reshape(()))


def _npz_cell(path: Path, data: Mapping[str, Any]) -> tuple[float, float] | None:
    size = _npz_scalar(path, data, "cell_size")
    cx, cy = _npz_scalar(path, data, "cell_x"), _npz_scalar(path, data, "cell_y")
    if cx is None and cy is None:
        return None if size is None else (size, size)
    cx, cy = (size if v is None else v for v in (cx, cy))
    if cx is None or cy is None:
        raise _err(path, "has only one of 'cell_x' and 'cell_y'; store both or 'cell_size'")
    if size is not None and (cx, cy) != (size, size):
        raise _err(path, f"'cell_size' {size:g} contradicts 'cell_x' {cx:g} / 'cell_y' {cy:g}")
    return cx, cy


def _npz_origin(path: Path, data: Mapping[str, Any]) -> tuple[float, float]:
    if "origin" not in data:
        return 0.0, 0.0
    a = np.asarray(data["origin"])
    if a.shape != (2,) or a.dtype.kind not in "iuf":
        raise _err(path, f"'origin' must be two numbers (x, y), got {a.dtype} shape {a.shape}")
    return float(a[0]), float(a[1])


def _npz_locations(path: Path, data: Mapping[str, Any]) -> dict[str, Cell]:
    if "locations" not in data:
        return {}
    a = np.asarray(data["locations"])
    if a.dtype.kind != "U" or a.size != 1:
        raise _err(path, "'locations' must be one JSON string")
    try:
        raw = json.loads(str(a.reshape(())))
    except json.JSONDecodeError as exc:
        raise _err(path, f"'locations' is not valid JSON ({exc})") from exc
    if not isinstance(raw, dict):
        raise _err(path, "'locations' must be a JSON object name -> [col, row]")
    locs: dict[str, Cell] = {}
    for key, cell in raw.items():
        if not (isinstance(cell, list) and len(cell) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) for v in cell)):
            raise _err(path, f"location {key!r} must be [col, row] integers, got {cell!r}")
        locs[key] = (cell[0], cell[1])
    return locs


def _npz_blocked(path: Path, data: Mapping[str, Any], shape: tuple[int, ...]) -> _Bool | None:
    if "blocked" not in data:
        return None
    a = np.asarray(data["blocked"])
    if a.dtype.kind not in "biu" or a.shape != shape:
        raise _err(path, f"'blocked' must be a boolean array of shape {shape}, "
                         f"got {a.dtype} shape {a.shape}")
    return a.astype(bool)


def _read_npz(path: Path, cell_size: float | None, name: str | None) -> Terrain:
    loaded = _load_array_file(path)
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise _err(path, "holds a single array, not an .npz bundle; rename it to .npy")
    with loaded:
        try:
            data = {k: loaded[k] for k in loaded.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise _err(path, f"an array in the bundle cannot be read ({exc})") from exc
    if "z" not in data:
        found = ", ".join(sorted(data)) or "nothing"
        raise _err(path, f"bundle has no 'z' elevation array (found: {found})")
    z = _as_elevation(path, data["z"], "'z'")
    return _build(path, z, blocked=_npz_blocked(path, data, z.shape),
                  cell=_effective_cell(path, _npz_cell(path, data), cell_size),
                  origin=_npz_origin(path, data), locations=_npz_locations(path, data),
                  name=name)


def _read_npy(path: Path, cell_size: float | None, name: str | None) -> Terrain:
    loaded = _load_array_file(path)
    if not isinstance(loaded, np.ndarray):
        raise _err(path, "is an .npz bundle, not a single array; rename it to .npz")
    z = _as_elevation(path, loaded, "the array")
    return _build(path, z, cell=_effective_cell(path, None, cell_size), name=name)


# -- ESRI ASCII grid ----------------------------------------------------------

_ASC_KEYS = frozenset({"ncols", "nrows", "xllcorner", "xllcenter", "yllcorner", "yllcenter",
                       "cellsize", "dx", "dy", "nodata_value"})
_NUMBER_START = re.compile(r"^[-+.\d]|^(nan|inf)", re.IGNORECASE)


def _asc_header(path: Path, lines: list[str]) -> tuple[dict[str, str], int]:
    """Header ``key -> token`` and the index of the first data line."""
    header: dict[str, str] = {}
    i = 0
    for i, line in enumerate(lines):
        tokens = line.split()
        if not tokens:
            continue
        if _NUMBER_START.match(tokens[0]):
            break
        key = tokens[0].lower()
        if key not in _ASC_KEYS or len(tokens) != 2:
            raise _err(path, f"line {i + 1}: {line.strip()!r} is not an ESRI ASCII grid header "
                             f"line (expected e.g. 'ncols 100')")
        if key in header:
            raise _err(path, f"line {i + 1}: header key {tokens[0]!r} given twice")
        header[key] = tokens[1]
    else:
        raise _err(path, "no grid values after the header")
    for need in ("ncols", "nrows"):
        if need not in header:
            raise _err(path, f"ESRI ASCII grid header lacks {need!r}")
    return header, i


def _asc_geometry(path: Path, header: Mapping[str, str], cell_size: float | None
                  ) -> tuple[tuple[float, float], tuple[float, float]]:
    """Cell sizes and origin (centre of the south-west cell)."""
    file_cell: tuple[float, float] | None = None
    if "cellsize" in header:
        size = _parse_float(path, header["cellsize"], "cellsize")
        file_cell = (size, size)
    elif "dx" in header and "dy" in header:
        file_cell = (_parse_float(path, header["dx"], "dx"),
                     _parse_float(path, header["dy"], "dy"))
    elif "dx" in header or "dy" in header:
        raise _err(path, "ESRI ASCII grid header has only one of 'dx' and 'dy'; give both "
                         "or 'cellsize'")
    cell = _effective_cell(path, file_cell, cell_size)
    origin = []
    for axis, step in (("x", cell[0]), ("y", cell[1])):
        corner, centre = header.get(f"{axis}llcorner"), header.get(f"{axis}llcenter")
        if (corner is None) == (centre is None):
            raise _err(path, f"ESRI ASCII grid header needs exactly one of "
                             f"'{axis}llcorner' and '{axis}llcenter'")
        if corner is not None:
            origin.append(_parse_float(path, corner, f"{axis}llcorner") + step / 2)
        else:
            origin.append(_parse_float(path, centre or "", f"{axis}llcenter"))
    return cell, (origin[0], origin[1])


def _read_asc(path: Path, cell_size: float | None, name: str | None) -> Terrain:
    lines = _read_text(path).splitlines()
    header, first = _asc_header(path, lines)
    ncols = _parse_int(path, header["ncols"], "ncols")
    nrows = _parse_int(path, header["nrows"], "nrows")
    cell, origin = _asc_geometry(path, header, cell_size)
    linenos = [n + 1 for n in range(first, len(lines)) if lines[n].strip()]
    rows = [lines[n - 1].split() for n in linenos]
    if len(rows) != nrows:
        raise _err(path, f"header says nrows {nrows} but the file has {len(rows)} rows of values")
    z = _numeric_rows(path, rows, linenos, ncols, "ncols in the header")
    if "nodata_value" in header:
        nodata = _parse_float(path, header["nodata_value"], "NODATA_value")
        z[z == nodata] = np.nan
    return _build(path, z[::-1], cell=cell, origin=origin, name=name)


# -- GeoTIFF ------------------------------------------------------------------


def _tif_tag(page: Any, code: int) -> Any:
    tag = page.tags.get(code)
    return None if tag is None else tag.value


def _tif_pixel_is_point(page: Any) -> bool:
    keys = _tif_tag(page, _TAG_GEOKEY_DIRECTORY)
    if keys is None or len(keys) < 4:
        return False
    for i in range(4, min(len(keys), 4 + 4 * int(keys[3])), 4):
        if int(keys[i]) == _GEOKEY_RASTER_TYPE and i + 3 < len(keys):
            return int(keys[i + 3]) == _RASTER_PIXEL_IS_POINT
    return False


def _tif_georef(path: Path, page: Any) -> tuple[tuple[float, float] | None,
                                                 tuple[float, ...] | None]:
    """Pixel size ``(sx, sy)`` and the first tiepoint, where the file has them."""
    scale = _tif_tag(page, _TAG_PIXEL_SCALE)
    tie = _tif_tag(page, _TAG_TIEPOINT)
    if scale is None and _tif_tag(page, _TAG_TRANSFORMATION) is not None:
        raise _err(path, "georeferenced by ModelTransformationTag (rotated or sheared grid), "
                         "which is not supported; warp it to a north-up grid first")
    if tie is not None and len(tie) > 6 and scale is None:
        raise _err(path, "georeferenced by ground control points only, which is not "
                         "supported; warp it to a north-up grid first")
    pixel = None
    if scale is not None:
        if len(scale) < 2 or not all(math.isfinite(v) and v != 0 for v in scale[:2]):
            raise _err(path, f"ModelPixelScaleTag must hold two non-zero sizes, got {scale!r}")
        pixel = (abs(float(scale[0])), abs(float(scale[1])))
    if tie is not None and len(tie) < 6:
        raise _err(path, f"ModelTiepointTag must hold 6 numbers, got {tie!r}")
    return pixel, None if tie is None else tuple(float(v) for v in tie[:6])


def _tif_origin(tie: tuple[float, ...] | None, cell: tuple[float, float], rows: int,
                pixel_is_point: bool) -> tuple[float, float]:
    """Centre of the south-west pixel from the tiepoint (raster (I, J) -> world (X, Y))."""
    if tie is None:
        return 0.0, 0.0
    i, j, _, x, y, _ = tie
    half = 0.0 if pixel_is_point else 0.5
    return x + (half - i) * cell[0], y - (rows - 1 + half - j) * cell[1]


def _tif_nodata(path: Path, page: Any) -> float | None:
    raw = _tif_tag(page, _TAG_GDAL_NODATA)
    if raw is None:
        return None
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)
    return _parse_float(path, text.strip().strip("\x00").strip(), "GDAL_NODATA")


def _read_tif(path: Path, cell_size: float | None, name: str | None) -> Terrain:
    import tifffile  # a heavy import, only for GeoTIFFs

    try:
        with tifffile.TiffFile(path) as tif:
            if not tif.pages:
                raise _err(path, "the TIFF has no image pages")
            page = tif.pages[0]
            raster = np.asarray(page.asarray())
            pixel, tie = _tif_georef(path, page)
            pixel_is_point = _tif_pixel_is_point(page)
            nodata = _tif_nodata(path, page)
    except (OSError, ValueError, KeyError, IndexError, EOFError) as exc:
        raise _err(path, f"not a readable TIFF ({exc})") from exc
    raster = raster.squeeze() if raster.ndim > 2 else raster
    z = _as_elevation(path, raster, "the first TIFF page (one band expected)")
    if nodata is not None and not math.isnan(nodata):
        z[z == nodata] = np.nan
    cell = _effective_cell(path, pixel, cell_size)
    origin = _tif_origin(tie, cell, z.shape[0], pixel_is_point)
    return _build(path, z[::-1], cell=cell, origin=origin, name=name)


# -- survey points ------------------------------------------------------------


def _split_point_line(line: str, suffix: str) -> list[str]:
    if suffix == ".csv" or "," in line:
        return [t.strip().strip('"').strip("'") for t in line.split(",")]
    return line.split()


def _is_header(tokens: list[str]) -> bool:
    try:
        for t in tokens:
            float(t)
    except ValueError:
        return True
    return False


def _points_columns(path: Path, numbered: list[tuple[int, list[str]]]) -> tuple[list[int], int]:
    """Pop a header line if there is one; the x, y, z column indices and the row width."""
    if not (numbered and _is_header(numbered[0][1])):
        return [0, 1, 2], 3
    lineno, names = numbered.pop(0)
    lower = [t.lower() for t in names]
    missing = [c for c in "xyz" if c not in lower]
    if missing:
        raise _err(path, f"line {lineno}: header {','.join(names)!r} lacks column(s) "
                         f"{', '.join(missing)}; expected 'x,y,z'")
    return [lower.index(c) for c in "xyz"], len(names)


def _read_points(path: Path) -> _F64:
    """Survey points as an ``(n, 3)`` array of x, y, z."""
    lines = _read_text(path).splitlines()
    suffix = path.suffix.lower()
    numbered = [(n + 1, _split_point_line(s, suffix)) for n, s in enumerate(lines)
                if s.strip() and not s.lstrip().startswith("#")]
    columns, width = _points_columns(path, numbered)
    if not numbered:
        raise _err(path, "no survey points (expected lines of x, y, z)")
    for lineno, tokens in numbered:
        if len(tokens) != width:
            expected = "x, y, z" if width == 3 else "one per header column"
            raise _err(path, f"line {lineno} has {len(tokens)} values, expected {width} "
                             f"({expected})")
    linenos = [n for n, _ in numbered]
    points = _numeric_rows(path, [[t[k] for k in columns] for _, t in numbered], linenos, 3,
                           "x, y, z")
    if not np.isfinite(points).all():
        bad = linenos[int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])]
        raise _err(path, f"line {bad}: coordinates must be finite numbers")
    return points


def _check_spread(path: Path, xy: _F64) -> None:
    if len(xy) < 3:
        raise _err(path, f"needs at least 3 survey points to interpolate a surface, "
                         f"got {len(xy)}")
    centred = xy - xy.mean(axis=0)
    extent = float(np.abs(centred).max())
    if extent == 0 or np.linalg.matrix_rank(centred, tol=1e-9 * extent * len(xy)) < 2:
        raise _err(path, "the survey points are all on one line (or one point); "
                         "a surface needs points spread in x and y")


def _read_survey(path: Path, cell_size: float | None, name: str | None) -> Terrain:
    if cell_size is None:
        raise _err(path, "survey points need a grid spacing; pass --cell-size METRES")
    cell = _effective_cell(path, None, cell_size)
    points = _read_points(path)
    xy, values = points[:, :2], points[:, 2]
    _check_spread(path, xy)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    cols, rows = (math.ceil((hi[k] - lo[k]) / cell[k] - 1e-9) + 1 for k in (0, 1))
    if rows * cols > _MAX_GRID_CELLS:
        raise _err(path, f"a {cell[0]:g} m grid over these points would have {cols} x {rows} "
                         f"cells; pass a larger --cell-size")
    gx, gy = np.meshgrid(lo[0] + cell[0] * np.arange(cols), lo[1] + cell[1] * np.arange(rows))
    try:
        z = griddata(xy, values, (gx, gy), method="linear")
        outside = np.isnan(z)
        if outside.any():
            z[outside] = griddata(xy, values, (gx[outside], gy[outside]), method="nearest")
    except (QhullError, ValueError) as exc:
        raise _err(path, f"the survey points cannot be triangulated ({exc})") from exc
    return _build(path, z, cell=cell, origin=(float(lo[0]), float(lo[1])), name=name)


# -- MovingAI -----------------------------------------------------------------


def _map_header(path: Path, lines: list[str]) -> tuple[int, int]:
    """``(height, width)`` from the four header lines."""
    if len(lines) < 4:
        raise _err(path, "a MovingAI map starts with 'type octile', 'height H', 'width W', 'map'")
    fields: dict[str, str] = {}
    for n, line in enumerate(lines[:3], start=1):
        tokens = line.split()
        if len(tokens) != 2 or tokens[0] not in ("type", "height", "width") or tokens[0] in fields:
            raise _err(path, f"line {n}: {line.strip()!r} is not a MovingAI header line "
                             f"(expected 'type octile', 'height H', 'width W')")
        fields[tokens[0]] = tokens[1]
    if lines[3].strip() != "map":
        raise _err(path, f"line 4: expected 'map', got {lines[3].strip()!r}")
    if fields["type"] != "octile":
        raise _err(path, f"line 1: map type {fields['type']!r} is not supported (only 'octile')")
    return (_parse_int(path, fields["height"], "height"),
            _parse_int(path, fields["width"], "width"))


def _map_row(path: Path, line: str, lineno: int, width: int) -> list[bool]:
    if len(line) != width:
        raise _err(path, f"line {lineno} has {len(line)} characters, expected width {width}")
    row = []
    for ch in line:
        if ch in _MAP_BLOCKED:
            row.append(True)
        elif ch in _MAP_PASSABLE:
            row.append(False)
        else:
            raise _err(path, f"line {lineno}: unknown map character {ch!r} "
                             f"(passable: . G S; blocked: @ O T W)")
    return row


def _read_map(path: Path, cell_size: float | None, name: str | None) -> Terrain:
    lines = _read_text(path).splitlines()
    height, width = _map_header(path, lines)
    body = lines[4:]
    while body and not body[-1].strip():
        body.pop()
    if len(body) != height:
        raise _err(path, f"header says height {height} but the map has {len(body)} rows")
    blocked = np.array([_map_row(path, line, n, width) for n, line in enumerate(body, start=5)],
                       dtype=bool)
    cell = (1.0, 1.0) if cell_size is None else _effective_cell(path, None, cell_size)
    return _build(path, np.zeros((height, width)), blocked=blocked, cell=cell, name=name)


@dataclass(frozen=True)
class Scenario:
    """One start/goal pair of a MovingAI ``.scen`` file.

    Parameters
    ----------
    bucket
        The file's difficulty bucket.
    map_name
        The map file the scenario was made for, as written (e.g. ``maps/dao/arena.map``).
    width, height
        The map's size in cells.
    start, goal
        Cells as ``(col, row)``, i.e. the file's ``(x, y)``, from the top-left;
        they index a terrain from :func:`load_terrain` on the ``.map`` directly.
    optimal_length
        The octile optimal length (straight 1, diagonal √2, no corner cutting),
        rounded in the file to a few decimals.
    """

    bucket: int
    map_name: str
    width: int
    height: int
    start: Cell
    goal: Cell
    optimal_length: float


def _scenario(path: Path, line: str, lineno: int) -> Scenario:
    fields = line.split("\t")
    if len(fields) != 9:
        fields = line.split()
    if len(fields) != 9:
        raise _err(path, f"line {lineno} has {len(fields)} fields, expected 9 (bucket, map, "
                         f"width, height, start x, start y, goal x, goal y, optimal length)")
    try:
        bucket, width, height, sx, sy, gx, gy = (int(fields[k]) for k in (0, 2, 3, 4, 5, 6, 7))
        length = float(fields[8])
    except ValueError:
        raise _err(path, f"line {lineno}: expected whole numbers and a length, "
                         f"got {line.strip()!r}") from None
    for label, (x, y) in (("start", (sx, sy)), ("goal", (gx, gy))):
        if not (0 <= x < width and 0 <= y < height):
            raise _err(path, f"line {lineno}: {label} ({x}, {y}) is outside the "
                             f"{width} x {height} map")
    if not (math.isfinite(length) and length >= 0):
        raise _err(path, f"line {lineno}: optimal length must be >= 0, got {fields[8]!r}")
    return Scenario(bucket, fields[1], width, height, (sx, sy), (gx, gy), length)


def read_scenarios(path: PathLike) -> list[Scenario]:
    """Read a MovingAI scenario file (``.scen``).

    Parameters
    ----------
    path
        The file: ``version 1`` on the first line, then one tab-separated
        scenario per line.

    Returns
    -------
    list of Scenario
        In file order.

    Raises
    ------
    TerrainError
        Missing or unreadable file, wrong version line, or a malformed line
        (the message names the file and the line number).

    Notes
    -----
    Blank lines are skipped. Lines that do not split into 9 fields on tabs are
    split on whitespace instead, so map names must not contain spaces then.
    Start and goal are checked against the width and height in the line, not
    against the map file; the optimal lengths are rounded, so compare with a
    relative tolerance (about 1e-4).
    """
    p = Path(path)
    _check_file(p)
    lines = _read_text(p).splitlines()
    head = lines[0].split()
    if len(head) != 2 or head[0] != "version" or head[1] not in ("1", "1.0"):
        raise _err(p, f"line 1: expected 'version 1', got {lines[0].strip()!r}")
    return [_scenario(p, line, n) for n, line in enumerate(lines[1:], start=2) if line.strip()]


# -- entry points -------------------------------------------------------------

_Reader = Callable[[Path, float | None, str | None], Terrain]
_READERS: dict[str, _Reader] = {
    ".npz": _read_npz,
    ".npy": _read_npy,
    ".asc": _read_asc,
    ".tif": _read_tif,
    ".tiff": _read_tif,
    ".csv": _read_survey,
    ".xyz": _read_survey,
    ".map": _read_map,
}
SUPPORTED_SUFFIXES: tuple[str, ...] = tuple(_READERS)
"""File suffixes :func:`load_terrain` reads (matched case-insensitively)."""


def load_terrain(path: PathLike, *, cell_size: float | None = None,
                 name: str | None = None) -> Terrain:
    """Read a terrain file into a :class:`Terrain`, choosing the reader by suffix.

    Parameters
    ----------
    path
        The file; its suffix (case-insensitive) picks the format, one of
        :data:`SUPPORTED_SUFFIXES`.
    cell_size
        Cell size in metres, used for both axes. When given it **overrides**
        any cell size in the file (a warning is logged if they differ). Required
        for ``.npy``, ``.csv`` and ``.xyz``, and for ``.npz``/``.tif`` files that
        store none; ``.map`` files default to 1.
    name
        Label for the terrain; default the file's stem.

    Returns
    -------
    Terrain
        Rows run south to north (y grows with row), except ``.map``, whose rows
        are in file order.

    Raises
    ------
    TerrainError
        For any unusable file: missing, empty, unreadable, unknown suffix,
        bad header, ragged rows, non-numeric values, wrong shape, missing
        cell size. The message starts with the path and says what to fix.

    Notes
    -----
    Formats:

    - ``.npz``: arrays ``z`` (required), ``blocked``; scalars ``cell_size`` or
      ``cell_x``/``cell_y``; ``origin`` (x, y); ``locations`` as a JSON object
      ``name -> [col, row]``. Written by :func:`save_npz`.
    - ``.npy``: the elevation alone; origin (0, 0).
    - ``.asc`` (ESRI ASCII grid): header ``ncols``, ``nrows``, ``xllcorner`` or
      ``xllcenter``, ``yllcorner`` or ``yllcenter``, ``cellsize`` (or ``dx`` and
      ``dy``), optional ``NODATA_value``. Each data line must hold exactly one
      row of ``ncols`` values (rows wrapped over several lines are refused).
      The file's rows are north first and are flipped; ``origin`` is the
      centre of the south-west cell. With a ``cell_size`` override the file's
      lower-left corner (or centre) is kept and the origin derived from it.
    - ``.tif``/``.tiff`` (GeoTIFF): the first page, one band. Pixel size from
      ModelPixelScaleTag (signs ignored), position from the first
      ModelTiepointTag (the raster corner, or the pixel centre when the
      GeoKey raster type is PixelIsPoint); without a tiepoint the origin is
      (0, 0). Rows are flipped like ASC. Nodata from the GDAL_NODATA tag.
      Rotated grids (ModelTransformationTag) and GCP-only files are refused;
      compressed files other than deflate may need the ``imagecodecs`` package.
      The CRS is not read: coordinates are taken as metres.
    - ``.csv``/``.xyz``: survey points x, y, z, one a line, comma separated
      (``.xyz`` may also use whitespace); an optional header line naming
      ``x``, ``y`` and ``z`` (other columns then ignored); ``#`` comment lines
      skipped. Gridded with :func:`scipy.interpolate.griddata`: linear
      (Delaunay) inside the convex hull, nearest point outside it, over the
      points' bounding box with ``origin = (min x, min y)``. Cells beyond the
      hull are extrapolated and are not blocked; linear interpolation
      reproduces planes exactly but flattens peaks between samples.
    - ``.map`` (MovingAI): ``.``, ``G``, ``S`` passable; ``@``, ``O``, ``T``,
      ``W`` blocked (water too). z = 0, cell size 1, origin (0, 0), rows in
      file order, so the ``(x, y)`` of a ``.scen`` line is ``(col, row)``.

    Nodata cells and non-finite elevations (any format) become blocked and
    take the elevation of the nearest valid cell (Euclidean distance in
    metres, :func:`scipy.ndimage.distance_transform_edt`; ties are broken by
    scipy), which adds no artificial cliffs at the edge of a nodata hole.

    >>> import tempfile, pathlib
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = pathlib.Path(d, "pit.asc")
    ...     _ = p.write_text("ncols 2\\nnrows 2\\nxllcorner 0\\nyllcorner 0\\n"
    ...                      "dx 10\\ndy 5\\nNODATA_value -9999\\n1 2\\n3 -9999\\n")
    ...     t = load_terrain(p)
    >>> t.z.tolist(), t.blocked.tolist(), t.origin
    ([[3.0, 2.0], [1.0, 2.0]], [[False, True], [False, False]], (5.0, 2.5))
    """
    p = Path(path)
    reader = _READERS.get(p.suffix.lower())
    if reader is None:
        raise _err(p, f"unknown terrain file type {p.suffix or '(no suffix)'!r}; "
                      f"supported: {', '.join(SUPPORTED_SUFFIXES)}")
    _check_file(p)
    terrain = reader(p, cell_size, name)
    logger.info("loaded terrain %s from %s: %d x %d cells, version %s",
                terrain.name, p, terrain.cols, terrain.rows, terrain.version)
    return terrain


def save_npz(terrain: Terrain, path: PathLike) -> None:
    """Write ``terrain`` as the native ``.npz`` bundle, exactly as :func:`load_terrain` reads it.

    Parameters
    ----------
    terrain
        The snapshot to write.
    path
        Destination, written as given (no ``.npz`` is appended); an existing
        file is overwritten in place (not atomically: a reader may see a
        partial file while it is written).

    Raises
    ------
    OSError
        If the file cannot be written.

    Notes
    -----
    Stores ``z``, ``blocked``, ``cell_x``, ``cell_y``, ``origin``,
    ``locations`` (JSON) and, for square cells, ``cell_size`` too, so loading
    gives the same :attr:`Terrain.version`. :attr:`Terrain.name` is not stored
    (the loader uses the file stem). The reference A* tool
    (``astar_ref.py``) reads ``z``, ``blocked`` and ``cell_size`` only, and
    assumes 1 m cells without ``cell_size``: it cannot use non-square cells.
    """
    p = Path(path)
    arrays: dict[str, Any] = {
        "z": np.asarray(terrain.z),
        "blocked": np.asarray(terrain.blocked),
        "cell_x": np.float64(terrain.cell_x),
        "cell_y": np.float64(terrain.cell_y),
        "origin": np.asarray(terrain.origin, dtype=np.float64),
        "locations": np.str_(json.dumps({k: list(v) for k, v in terrain.locations.items()})),
    }
    if terrain.cell_x == terrain.cell_y:
        arrays["cell_size"] = np.float64(terrain.cell_x)
    with p.open("wb") as f:
        np.savez(f, **arrays)
