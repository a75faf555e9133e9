"""Tests for planner.loaders: every reader on small known files, and every failure mode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import tifffile
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial import Delaunay

from planner.errors import TerrainError
from planner.loaders import (
    SUPPORTED_SUFFIXES,
    Scenario,
    load_terrain,
    read_scenarios,
    save_npz,
)
from planner.terrain import Terrain

MOVINGAI = Path(__file__).resolve().parents[1] / "data" / "movingai"
ARENA_MAP = MOVINGAI / "arena.map"
ARENA_SCEN = MOVINGAI / "arena.map.scen"


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def assert_error(path: Path, *fragments: str, **kwargs: object) -> TerrainError:
    """load_terrain fails with a one-line TerrainError naming the file and the problem."""
    with pytest.raises(TerrainError) as info:
        load_terrain(path, **kwargs)  # type: ignore[arg-type]
    message = str(info.value)
    assert path.name in message
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message
    assert info.value.code == "bad_terrain"
    return info.value


# -- .npz / .npy --------------------------------------------------------------


def test_npz_round_trip_keeps_version(tmp_path: Path) -> None:
    z = np.arange(12, dtype=float).reshape(3, 4) * 0.5
    blocked = np.zeros((3, 4), bool)
    blocked[1, 2] = True
    t = Terrain(z, blocked=blocked, cell_x=2.5, cell_y=2.5, origin=(100.0, -7.25),
                locations={"shovel": (3, 2), "dump": (0, 0)}, name="pit")
    path = tmp_path / "pit_a.npz"
    save_npz(t, path)
    back = load_terrain(path)
    assert back.version == t.version
    np.testing.assert_array_equal(back.z, z)
    np.testing.assert_array_equal(back.blocked, blocked)
    assert (back.cell_x, back.cell_y, back.origin) == (2.5, 2.5, (100.0, -7.25))
    assert dict(back.locations) == {"shovel": (3, 2), "dump": (0, 0)}
    assert back.name == "pit_a"
    with np.load(path) as d:  # what the reference A* tool reads
        assert float(d["cell_size"]) == 2.5
        assert d["blocked"].dtype == bool


def test_npz_round_trip_non_square_cells_has_no_cell_size(tmp_path: Path) -> None:
    t = Terrain(np.ones((2, 2)), cell_x=1.0, cell_y=3.0)
    save_npz(t, tmp_path / "rect.npz")
    with np.load(tmp_path / "rect.npz") as d:
        assert "cell_size" not in d.files
    back = load_terrain(tmp_path / "rect.npz")
    assert (back.cell_x, back.cell_y) == (1.0, 3.0)
    assert back.version == t.version


@settings(max_examples=25, deadline=None)
@given(z=hnp.arrays(np.float64, hnp.array_shapes(min_dims=2, max_dims=2, max_side=6),
                    elements=st.floats(-1e4, 1e4)),
       cell=st.floats(0.01, 100.0), data=st.data())
def test_npz_round_trip_property(tmp_path_factory: pytest.TempPathFactory, z: np.ndarray,
                                 cell: float, data: st.DataObject) -> None:
    blocked = data.draw(hnp.arrays(bool, z.shape))
    col = data.draw(st.integers(0, z.shape[1] - 1))
    row = data.draw(st.integers(0, z.shape[0] - 1))
    t = Terrain(z, blocked=blocked, cell_x=cell, cell_y=cell, origin=(1.5, 2.5),
                locations={"a": (col, row)})
    path = tmp_path_factory.mktemp("rt") / "t.npz"
    save_npz(t, path)
    assert load_terrain(path).version == t.version


def test_npz_hand_written_bundle(tmp_path: Path) -> None:
    z = np.array([[1.0, np.nan], [3.0, 4.0]])
    path = tmp_path / "hand.npz"
    np.savez(path, z=z, cell_size=2.0, locations=json.dumps({"crusher": [1, 1]}))
    t = load_terrain(path)
    assert (t.cell_x, t.cell_y, t.origin) == (2.0, 2.0, (0.0, 0.0))
    assert dict(t.locations) == {"crusher": (1, 1)}
    # NaN becomes blocked, with the elevation of a nearest valid neighbour
    assert t.blocked.tolist() == [[False, True], [False, False]]
    assert t.z[0, 1] in (1.0, 4.0)


def test_npz_cell_size_argument_overrides_file(tmp_path: Path) -> None:
    path = tmp_path / "c.npz"
    np.savez(path, z=np.zeros((2, 2)), cell_x=2.0, cell_y=3.0)
    t = load_terrain(path, cell_size=5.0)
    assert (t.cell_x, t.cell_y) == (5.0, 5.0)


def test_npz_without_cell_size_needs_argument(tmp_path: Path) -> None:
    path = tmp_path / "nocell.npz"
    np.savez(path, z=np.zeros((2, 2)))
    assert_error(path, "--cell-size")
    assert load_terrain(path, cell_size=4.0).cell_x == 4.0


def test_npz_errors(tmp_path: Path) -> None:
    np.savez(tmp_path / "noz.npz", elevation=np.zeros((2, 2)), cell_size=1.0)
    assert_error(tmp_path / "noz.npz", "'z'", "elevation")
    np.savez(tmp_path / "flat.npz", z=np.zeros(4), cell_size=1.0)
    assert_error(tmp_path / "flat.npz", "2-D", "(4,)")
    np.savez(tmp_path / "mask.npz", z=np.zeros((2, 2)), blocked=np.zeros((3, 2), bool),
             cell_size=1.0)
    assert_error(tmp_path / "mask.npz", "'blocked'")
    np.savez(tmp_path / "locs.npz", z=np.zeros((2, 2)), cell_size=1.0, locations="{not json")
    assert_error(tmp_path / "locs.npz", "JSON")
    np.savez(tmp_path / "far.npz", z=np.zeros((2, 2)), cell_size=1.0,
             locations=json.dumps({"far": [5, 0]}))
    assert_error(tmp_path / "far.npz", "'far'", "outside")
    np.savez(tmp_path / "both.npz", z=np.zeros((2, 2)), cell_size=1.0, cell_x=2.0, cell_y=2.0)
    assert_error(tmp_path / "both.npz", "contradicts")
    write(tmp_path / "text.npz", "this is not a zip file")
    assert_error(tmp_path / "text.npz", "not a readable numpy file")


def test_npy(tmp_path: Path) -> None:
    z = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.int16)
    np.save(tmp_path / "dem.npy", z)
    t = load_terrain(tmp_path / "dem.npy", cell_size=0.5)
    np.testing.assert_array_equal(t.z, z.astype(float))
    assert t.z.dtype == np.float64
    assert (t.cell_x, t.cell_y, t.origin, t.name) == (0.5, 0.5, (0.0, 0.0), "dem")
    assert not t.blocked.any()


def test_npy_without_cell_size(tmp_path: Path) -> None:
    np.save(tmp_path / "dem.npy", np.zeros((2, 2)))
    assert_error(tmp_path / "dem.npy", "--cell-size")


def test_npy_wrong_shape_and_dtype(tmp_path: Path) -> None:
    np.save(tmp_path / "cube.npy", np.zeros((2, 2, 2)))
    assert_error(tmp_path / "cube.npy", "2-D", cell_size=1.0)
    np.save(tmp_path / "words.npy", np.array([["a", "b"]]))
    assert_error(tmp_path / "words.npy", "numeric", cell_size=1.0)


# -- ESRI ASCII grid ----------------------------------------------------------

ASC = """ncols 3
nrows 2
xllcorner 1000
yllcorner 2000
cellsize 10
NODATA_value -9999
1 2 3
4 5 -9999
"""


def test_asc_flips_rows_and_sets_origin(tmp_path: Path) -> None:
    t = load_terrain(write(tmp_path / "bench.asc", ASC))
    # file rows are north first: row 0 of the terrain is the file's last line
    assert t.z[1].tolist() == [1.0, 2.0, 3.0] and t.z[0, :2].tolist() == [4.0, 5.0]
    assert t.z[0, 2] in (5.0, 3.0)  # a nearest valid neighbour (both 10 m away)
    assert t.blocked.tolist() == [[False, False, True], [False, False, False]]
    assert (t.cell_x, t.cell_y) == (10.0, 10.0)
    assert t.origin == (1005.0, 2005.0)  # centre of the south-west cell
    assert t.world(0, 1) == (1005.0, 2015.0, 1.0)  # the north-west cell
    assert t.name == "bench"


def test_asc_nodata_takes_nearest_valid_value(tmp_path: Path) -> None:
    text = ("ncols 4\nnrows 1\nxllcorner 0\nyllcorner 0\ncellsize 1\nNODATA_value -1\n"
            "7 -1 -1 -1\n")
    t = load_terrain(write(tmp_path / "strip.asc", text))
    assert t.z.tolist() == [[7.0, 7.0, 7.0, 7.0]]
    assert t.blocked.tolist() == [[False, True, True, True]]


def test_asc_centre_keys_dx_dy_and_case(tmp_path: Path) -> None:
    text = "NCOLS 2\nNROWS 2\nXLLCENTER 0.5\nYLLCENTER -3\nDX 2\nDY 4\n1 2\n3 4\n"
    t = load_terrain(write(tmp_path / "UPPER.ASC", text), name="site")
    assert t.z.tolist() == [[3.0, 4.0], [1.0, 2.0]]
    assert (t.cell_x, t.cell_y, t.origin, t.name) == (2.0, 4.0, (0.5, -3.0), "site")
    assert not t.blocked.any()


def test_asc_cell_size_argument_overrides_and_keeps_corner(tmp_path: Path) -> None:
    t = load_terrain(write(tmp_path / "bench.asc", ASC), cell_size=2.0)
    assert (t.cell_x, t.cell_y, t.origin) == (2.0, 2.0, (1001.0, 2001.0))


@pytest.mark.parametrize(("text", "fragments"), [
    ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\nwidth 5\n1 2\n3 4\n", ("line 5", "'width 5'")),
    ("nrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2\n3 4\n", ("'ncols'",)),
    ("ncols 2\nnrows 2\nyllcorner 0\ncellsize 1\n1 2\n3 4\n", ("xllcorner",)),
    ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2\n3\n", ("line 7", "1 values",
                                                                          "expected 2")),
    ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2\n3 x\n", ("line 7", "'x'")),
    ("ncols 2\nnrows 3\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2\n3 4\n", ("nrows 3",)),
    ("ncols two\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2\n3 4\n", ("ncols",)),
    ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n", ("no grid values",)),
    ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize -1\n1 2\n3 4\n", ("positive",)),
    ("ncols 1\nnrows 1\nxllcorner 0\nyllcorner 0\ncellsize 1\nNODATA_value 0\n0\n",
     ("no cell has a valid elevation",)),
])
def test_asc_malformed(tmp_path: Path, text: str, fragments: tuple[str, ...]) -> None:
    assert_error(write(tmp_path / "bad.asc", text), *fragments)


def test_asc_without_cell_size(tmp_path: Path) -> None:
    path = write(tmp_path / "nocell.asc", "ncols 1\nnrows 1\nxllcorner 0\nyllcorner 0\n5\n")
    assert_error(path, "--cell-size")
    assert load_terrain(path, cell_size=3.0).origin == (1.5, 1.5)


def test_binary_asc(tmp_path: Path) -> None:
    (tmp_path / "bin.asc").write_bytes(b"\xff\xfe\x00\x01garbage")
    assert_error(tmp_path / "bin.asc", "UTF-8")


# -- GeoTIFF ------------------------------------------------------------------


def geotags(sx: float, sy: float, x: float, y: float, nodata: str | None = None,
            pixel_is_point: bool = False) -> list[tuple]:
    tags: list[tuple] = [(33550, "d", 3, (sx, sy, 0.0), False),
                         (33922, "d", 6, (0.0, 0.0, 0.0, x, y, 0.0), False)]
    if nodata is not None:
        tags.append((42113, "s", 0, nodata, False))
    if pixel_is_point:  # GeoKeyDirectory: version 1.1.0, one key: GTRasterTypeGeoKey = 2
        tags.append((34735, "H", 8, (1, 1, 0, 1, 1025, 0, 1, 2), False))
    return tags


def test_geotiff_georeferenced(tmp_path: Path) -> None:
    raster = np.array([[1, 2, 3], [4, -9999, 6]], dtype=np.float32)  # north row first
    path = tmp_path / "survey.tif"
    tifffile.imwrite(path, raster, extratags=geotags(2.0, 4.0, 500.0, 800.0, "-9999"))
    t = load_terrain(path)
    assert t.z.dtype == np.float64
    assert t.z[1].tolist() == [1.0, 2.0, 3.0]  # the north row is now the last row
    assert t.z[0, 0] == 4.0 and t.z[0, 2] == 6.0
    assert t.blocked.tolist() == [[False, True, False], [False, False, False]]
    assert t.z[0, 1] in (4.0, 6.0)  # nearest valid cells: 2 m west or east (north is 4 m)
    assert (t.cell_x, t.cell_y) == (2.0, 4.0)
    # tiepoint is the top-left corner; SW pixel centre is half a pixel in, two rows down
    assert t.origin == (501.0, 800.0 - 1.5 * 4.0)


def test_geotiff_pixel_is_point_and_nan(tmp_path: Path) -> None:
    raster = np.array([[np.nan, 2.0], [3.0, 4.0]])
    path = tmp_path / "pt.tiff"
    tifffile.imwrite(path, raster, extratags=geotags(1.0, 1.0, 10.0, 20.0, pixel_is_point=True))
    t = load_terrain(path)
    assert t.origin == (10.0, 19.0)  # the tiepoint is the top-left pixel's centre
    assert t.blocked.tolist() == [[False, False], [True, False]]
    assert np.isfinite(t.z).all()


def test_geotiff_without_georeference(tmp_path: Path) -> None:
    path = tmp_path / "plain.tif"
    tifffile.imwrite(path, np.array([[1.0, 2.0], [3.0, 4.0]]))
    assert_error(path, "--cell-size")
    t = load_terrain(path, cell_size=5.0)
    assert (t.cell_x, t.origin) == (5.0, (0.0, 0.0))
    assert t.z.tolist() == [[3.0, 4.0], [1.0, 2.0]]


def test_geotiff_errors(tmp_path: Path) -> None:
    write(tmp_path / "fake.tif", "not a tiff")
    assert_error(tmp_path / "fake.tif", "not a readable TIFF")
    tifffile.imwrite(tmp_path / "rgb.tif", np.zeros((4, 4, 3), np.uint8), photometric="rgb")
    assert_error(tmp_path / "rgb.tif", "one band", cell_size=1.0)
    tifffile.imwrite(tmp_path / "nod.tif", np.zeros((2, 2), np.float32),
                     extratags=geotags(1.0, 1.0, 0.0, 0.0, "none"))
    assert_error(tmp_path / "nod.tif", "GDAL_NODATA")


# -- survey points ------------------------------------------------------------


def plane(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 0.25 * x - 0.1 * y + 30.0


def survey_points() -> np.ndarray:
    rng = np.random.default_rng(7)
    xy = rng.uniform([100.0, 200.0], [140.0, 230.0], size=(60, 2))
    return np.column_stack([xy, plane(xy[:, 0], xy[:, 1])])


def check_plane_grid(t: Terrain, pts: np.ndarray, cell: float) -> None:
    lo = pts[:, :2].min(axis=0)
    assert t.origin == (lo[0], lo[1])
    assert (t.cell_x, t.cell_y) == (cell, cell)
    xs = t.origin[0] + cell * np.arange(t.cols)
    ys = t.origin[1] + cell * np.arange(t.rows)
    assert xs[-1] >= pts[:, 0].max() and ys[-1] >= pts[:, 1].max()  # covers the bounding box
    assert xs[-2] < pts[:, 0].max() and ys[-2] < pts[:, 1].max()
    gx, gy = np.meshgrid(xs, ys)
    inside = Delaunay(pts[:, :2]).find_simplex(np.column_stack([gx.ravel(), gy.ravel()])) >= 0
    inside = inside.reshape(gx.shape)
    assert inside.sum() > 0.5 * inside.size
    np.testing.assert_allclose(t.z[inside], plane(gx, gy)[inside], rtol=0, atol=1e-9)
    # outside the hull: the value of the nearest survey point
    for r, c in zip(*np.nonzero(~inside), strict=True):
        d = np.hypot(pts[:, 0] - gx[r, c], pts[:, 1] - gy[r, c])
        assert t.z[r, c] == pytest.approx(pts[np.argmin(d), 2], abs=1e-12) or \
            np.isclose(d, d.min()).sum() > 1
    assert not t.blocked.any()


def test_csv_with_header_recovers_plane(tmp_path: Path) -> None:
    pts = survey_points()
    lines = ["x,y,z", *(f"{x!r},{y!r},{z!r}" for x, y, z in pts.tolist())]
    t = load_terrain(write(tmp_path / "pts.csv", "\n".join(lines) + "\n"), cell_size=2.0)
    check_plane_grid(t, pts, 2.0)
    assert t.name == "pts"


def test_csv_without_header_and_extra_columns_by_header(tmp_path: Path) -> None:
    pts = survey_points()
    bare = "\n".join(f"{x!r}, {y!r}, {z!r}" for x, y, z in pts.tolist())
    t1 = load_terrain(write(tmp_path / "bare.csv", bare), cell_size=3.0)
    check_plane_grid(t1, pts, 3.0)
    named = "\n".join(["id,Z,X,Y", *(f"p{i},{z!r},{x!r},{y!r}" for i, (x, y, z)
                                     in enumerate(pts.tolist()))])
    t2 = load_terrain(write(tmp_path / "named.csv", named), cell_size=3.0)
    np.testing.assert_array_equal(t2.z, t1.z)


def test_xyz_whitespace_and_comments(tmp_path: Path) -> None:
    pts = survey_points()
    text = "# surveyed 2024\n" + "\n".join(f"{x!r}\t{y!r}  {z!r}" for x, y, z in pts.tolist())
    t = load_terrain(write(tmp_path / "pts.xyz", text), cell_size=2.5)
    check_plane_grid(t, pts, 2.5)
    t2 = load_terrain(write(tmp_path / "comma.xyz", text.replace("\t", ",").replace("  ", ",")),
                      cell_size=2.5)
    np.testing.assert_array_equal(t2.z, t.z)


@pytest.mark.parametrize(("text", "fragments"), [
    ("x,y,z\n0,0,1\n1,1,2\n", ("at least 3", "got 2")),
    ("0,0,1\n1,1,2\n2,2,3\n3,3,4\n", ("one line",)),
    ("x,y,z\n0,0,1\n1,0,2\n0,oops,3\n", ("line 4", "'oops'")),
    ("x,y,z\n0,0,1\n1,0,2\n0,1\n", ("line 4", "2 values")),
    ("a,b,c\n0,0,1\n1,0,2\n0,1,3\n", ("line 1", "x, y, z")),
    ("x,y,z\n", ("no survey points",)),
    ("x,y,z\n0,0,1\n1,0,inf\n0,1,3\n", ("line 3", "finite")),
])
def test_csv_malformed(tmp_path: Path, text: str, fragments: tuple[str, ...]) -> None:
    assert_error(write(tmp_path / "bad.csv", text), *fragments, cell_size=1.0)


def test_csv_needs_cell_size_and_a_sane_grid(tmp_path: Path) -> None:
    path = write(tmp_path / "pts.csv", "0,0,1\n1000,0,2\n0,1000,3\n")
    assert_error(path, "--cell-size")
    assert_error(path, "larger --cell-size", cell_size=1e-3)


# -- MovingAI -----------------------------------------------------------------

TINY_MAP = """type octile
height 3
width 4
map
.@..
GTS.
..OW
"""


def test_map_tiny(tmp_path: Path) -> None:
    t = load_terrain(write(tmp_path / "tiny.map", TINY_MAP))
    assert t.shape == (3, 4)
    assert t.blocked.tolist() == [[False, True, False, False],  # rows in file order
                                  [False, True, False, False],
                                  [False, False, True, True]]
    assert not t.z.any()
    assert (t.cell_x, t.cell_y, t.origin, t.name) == (1.0, 1.0, (0.0, 0.0), "tiny")


def test_arena_map_blocked_count_and_scenarios() -> None:
    t = load_terrain(ARENA_MAP)
    lines = ARENA_MAP.read_text().splitlines()
    body = lines[4:]
    assert t.shape == (49, 49) == (len(body), len(body[0]))
    assert int(t.blocked.sum()) == sum(line.count(c) for line in body for c in "@OTW")
    for r, line in enumerate(body):
        assert [ch in "@OTW" for ch in line] == t.blocked[r].tolist()
    scen = read_scenarios(ARENA_SCEN)
    assert len(scen) == 160
    assert scen[0] == Scenario(0, "maps/dao/arena.map", 49, 49, (1, 11), (1, 12), 1.0)
    assert scen[2].optimal_length == pytest.approx(3.41421)
    for s in scen:  # (x, y) of a scenario indexes the loaded map as (col, row)
        assert (s.width, s.height) == (t.cols, t.rows)
        for c, r in (s.start, s.goal):
            assert not t.blocked[r, c]


@pytest.mark.parametrize(("text", "fragments"), [
    (TINY_MAP.replace("GTS.", "GTX."), ("line 6", "'X'")),
    (TINY_MAP.replace("GTS.", "GTS"), ("line 6", "3 characters", "width 4")),
    (TINY_MAP.replace("height 3", "height 4"), ("height 4", "3 rows")),
    (TINY_MAP.replace("type octile", "type hex"), ("'hex'",)),
    (TINY_MAP.replace("width 4", "wide 4"), ("line 3", "'wide 4'")),
    (TINY_MAP.replace("map\n", "grid\n"), ("line 4", "'map'")),
    (TINY_MAP.replace("height 3", "height three"), ("height", "'three'")),
    ("type octile\nheight 1\n", ("MovingAI",)),
])
def test_map_malformed(tmp_path: Path, text: str, fragments: tuple[str, ...]) -> None:
    assert_error(write(tmp_path / "bad.map", text), *fragments)


@pytest.mark.parametrize(("text", "fragments"), [
    ("version 2\n", ("line 1", "version 1")),
    ("version 1\n0\tm.map\t4\t4\t0\t0\t1\n", ("line 2", "7 fields")),
    ("version 1\n0\tm.map\t4\t4\t0\t0\t1\t1\t1.4\n0\tm.map\t4\t4\ta\t0\t1\t1\t1\n",
     ("line 3", "whole numbers")),
    ("version 1\n0\tm.map\t4\t4\t0\t9\t1\t1\t9\n", ("line 2", "start (0, 9)", "outside")),
    ("version 1\n0\tm.map\t4\t4\t0\t0\t1\t1\tnan\n", ("line 2", "optimal length")),
])
def test_scenarios_malformed(tmp_path: Path, text: str, fragments: tuple[str, ...]) -> None:
    path = write(tmp_path / "bad.map.scen", text)
    with pytest.raises(TerrainError) as info:
        read_scenarios(path)
    for fragment in ("bad.map.scen", *fragments):
        assert fragment in str(info.value)


def test_scenarios_missing_and_empty(tmp_path: Path) -> None:
    for path in (tmp_path / "none.scen", write(tmp_path / "empty.scen", "")):
        with pytest.raises(TerrainError, match=path.name):
            read_scenarios(path)


def test_scenarios_space_separated(tmp_path: Path) -> None:
    path = write(tmp_path / "s.scen", "version 1.0\n\n3 m.map 4 5 0 1 3 4 4.24264\n")
    assert read_scenarios(path) == [Scenario(3, "m.map", 4, 5, (0, 1), (3, 4), 4.24264)]


# -- any format ---------------------------------------------------------------


@pytest.mark.parametrize("suffix", SUPPORTED_SUFFIXES)
def test_missing_file(tmp_path: Path, suffix: str) -> None:
    assert_error(tmp_path / f"absent{suffix}", "no such file", cell_size=1.0)


@pytest.mark.parametrize("suffix", SUPPORTED_SUFFIXES)
def test_empty_file(tmp_path: Path, suffix: str) -> None:
    assert_error(write(tmp_path / f"empty{suffix}", ""), "empty", cell_size=1.0)


def test_unknown_suffix_lists_supported(tmp_path: Path) -> None:
    error = assert_error(write(tmp_path / "dem.las", "x"), "'.las'", ".asc", ".npz", ".map")
    assert error.code == "bad_terrain"
    assert_error(write(tmp_path / "README", "x"), "no suffix")


def test_directory(tmp_path: Path) -> None:
    (tmp_path / "dir.npz").mkdir()
    assert_error(tmp_path / "dir.npz", "directory")
