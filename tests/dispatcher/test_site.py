"""Sites: the built-in demo, site files from TOML (good and bad), profiles, trucks, points."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from dispatcher.errors import BadRequest, to_error
from dispatcher.protocol import ErrorCode
from dispatcher.site import (
    PlannerDefaults,
    Site,
    SiteError,
    TruckSpec,
    builtin_site,
    load_site,
)
from planner import PlanOptions, Terrain, VehicleProfile, plan
from planner.errors import InvalidOptions, TerrainError
from planner.loaders import save_npz
from planner.roads import FreeZone, Road, RoadLayer, apply_roads
from planner.synthetic import build_open_pit, builtin_roads, builtin_terrain, pit_roads

DEMO_TOML = Path(__file__).resolve().parents[2] / "deploy" / "sites" / "demo.toml"


@pytest.fixture(scope="module")
def demo() -> Site:
    return builtin_site("demo")


def write(tmp_path: Path, text: str, name: str = "site.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def small_terrain_file(tmp_path: Path) -> Path:
    """A 6 x 8 ramp-free terrain with two locations, saved as the native .npz bundle."""
    z = np.add.outer(np.arange(6) * 0.1, np.arange(8) * 0.05)
    t = Terrain(z, cell_x=2.0, cell_y=2.0, locations={"a": (0, 0), "b": (7, 5)})
    path = tmp_path / "terrain" / "small.npz"
    path.parent.mkdir()
    save_npz(t, path)
    return path


# -- the built-in demo site -------------------------------------------------------------
def test_builtin_demo_site(demo: Site) -> None:
    assert demo.name == "demo"
    assert demo.roads is builtin_roads("demo")
    assert demo.terrain.roads == demo.roads and demo.terrain is builtin_site("demo").terrain
    assert demo.terrain.version != builtin_terrain("demo").version  # off-road ground blocked
    assert [t.truck_id for t in demo.fleet] == [f"truck-{i}" for i in range(1, 13)]
    assert {t.start for t in demo.fleet} == {"park"}
    assert {t.payload_t for t in demo.fleet} == {220.0}
    assert {t.profile for t in demo.fleet} == {"default"}
    assert demo.profiles["loaded"] == VehicleProfile()
    assert demo.profiles["empty"] == VehicleProfile().empty()
    assert demo.planner == PlannerDefaults(drivable=True)  # the demo has roads: drivable
    assert dict(demo.shift) == {}


def test_builtin_site_without_roads_is_the_open_pit() -> None:
    site = builtin_site("demo", roads=False)
    assert site.terrain is builtin_terrain("demo")
    assert site.roads == RoadLayer() and site.roads.empty and site.terrain.roads is None
    assert site.fleet == builtin_site("demo").fleet


def test_demo_toml_equals_builtin(demo: Site) -> None:
    site = load_site(DEMO_TOML)
    assert site.name == demo.name
    assert site.terrain.version == demo.terrain.version
    assert site.roads == demo.roads and not site.roads.empty
    assert site.terrain is demo.terrain  # the built-in site's own terrain object
    assert site.fleet == demo.fleet
    assert dict(site.profiles) == dict(demo.profiles)
    assert site.planner == demo.planner
    assert dict(site.shift) == {}


def test_load_site_by_name_and_unknown_name() -> None:
    assert load_site("demo").terrain.version == builtin_site("demo").terrain.version
    with pytest.raises(SiteError, match=r"unknown site 'moon'.*demo"):
        load_site("moon")
    with pytest.raises(SiteError, match="unknown built-in site 'moon'"):
        builtin_site("moon")


def test_profile_lookup_and_unknown_profile(demo: Site) -> None:
    assert demo.profile("empty").loaded is False
    assert demo.profile("loaded").name == "loaded"
    with pytest.raises(BadRequest) as info:
        demo.profile("hover")
    assert info.value.field == "profile"
    assert "empty" in info.value.message and "loaded" in info.value.message
    err = to_error(info.value)
    assert err.code == ErrorCode.BAD_REQUEST and err.field == "profile"


def test_truck_lookup(demo: Site) -> None:
    assert demo.truck("truck-7") == TruckSpec("truck-7", "park", 220.0)
    assert demo.profile_for("truck-7", loaded=True) is demo.profiles["loaded"]
    assert demo.profile_for("truck-7", loaded=False) is demo.profiles["empty"]
    with pytest.raises(BadRequest) as info:
        demo.truck("truck-99")
    assert info.value.field == "truck_id"
    assert "truck-1" in info.value.message


def test_planner_defaults_options() -> None:
    d = PlannerDefaults(algorithm="astar", alpha=0.5, heuristic="eq7", max_expansions=1000,
                        max_time_s=1.5)
    o = d.options()
    assert (o.algorithm, o.alpha, o.max_expansions, o.max_time_s) == ("astar", 0.5, 1000, 1.5)
    # another algorithm without alpha: that algorithm's own default, not the site's alpha
    assert d.options(algorithm="exact").alpha is None
    assert d.options(alpha="dynamic").effective_alpha == "dynamic"
    assert d.options(max_expansions=7).max_expansions == 7
    with pytest.raises(InvalidOptions):
        PlannerDefaults(algorithm="exact", alpha=0.5)
    with pytest.raises(InvalidOptions):
        PlannerDefaults(max_time_s=0)


def test_site_checks_its_parts() -> None:
    t = Terrain(np.zeros((3, 3)), locations={"p": (0, 0)})
    loaded = VehicleProfile()
    pair = {"loaded": loaded, "empty": loaded.empty()}
    with pytest.raises(SiteError, match="lacks the 'empty'"):
        Site("s", t, {"loaded": loaded})
    with pytest.raises(SiteError, match="listed twice"):
        Site("s", t, pair, fleet=(TruckSpec("a", "p", 1.0), TruckSpec("a", "p", 1.0)))
    with pytest.raises(SiteError, match="unknown location 'q'"):
        Site("s", t, pair, fleet=(TruckSpec("a", "q", 1.0),))
    with pytest.raises(SiteError, match="needs profile 'big'"):
        Site("s", t, pair, fleet=(TruckSpec("a", "p", 1.0, profile="big"),))
    with pytest.raises(SiteError, match="not a valid id"):
        Site("bad/site", t, pair)
    # profiles are stored under their keys' names, read-only
    site = Site("s", t, {"loaded": dataclasses.replace(loaded, name="x"), "empty": loaded.empty()})
    assert site.profiles["loaded"].name == "loaded"
    with pytest.raises(TypeError):
        site.profiles["new"] = loaded  # type: ignore[index]


# -- site files -------------------------------------------------------------------------------
def test_site_file_with_terrain_file_fleet_entries_and_profiles(tmp_path: Path) -> None:
    terrain_path = small_terrain_file(tmp_path)
    path = write(tmp_path, f"""
name = "quarry-7"

[terrain]
file = "{terrain_path.relative_to(tmp_path).as_posix()}"
cell_size = 3.0

[locations]
c = [4, 2]
b = [6, 5]          # overrides the terrain's own b

[truck]
payload_kg = 100000.0
grade_limit = 0.12

[profiles.small]
payload_kg = 50000.0
power_w = 900000.0

[[fleet]]
truck_id = "t1"
start = "a"

[[fleet]]
truck_id = "t2"
start = "c"
payload_t = 40.5
profile = "small"

[planner]
algorithm = "exact"
max_expansions = 5000
max_time_s = 0.5
field_memory_mb = 64
landmarks = 2

[shift]
hours = 8
shovels = ["a", "c"]
""")
    site = load_site(path)
    assert site.name == "quarry-7"
    t = site.terrain
    assert t.shape == (6, 8) and t.cell_x == t.cell_y == 3.0
    assert dict(t.locations) == {"a": (0, 0), "b": (6, 5), "c": (4, 2)}
    loaded, empty = site.profiles["loaded"], site.profiles["empty"]
    assert loaded == VehicleProfile(payload_kg=100000.0, grade_limit=0.12)
    assert empty == loaded.empty()
    small = site.profiles["small"]
    assert (small.payload_kg, small.power_w, small.grade_limit, small.loaded) == (
        50000.0, 900000.0, 0.12, True)  # unset fields come from [truck]
    assert site.profiles["small-empty"] == dataclasses.replace(small, loaded=False,
                                                               name="small-empty")
    assert site.fleet == (TruckSpec("t1", "a", 100.0), TruckSpec("t2", "c", 40.5, "small"))
    assert site.profile_for("t2", loaded=False).name == "small-empty"
    assert site.planner == PlannerDefaults(algorithm="exact", max_expansions=5000,
                                           max_time_s=0.5, field_memory_mb=64.0, landmarks=2,
                                           drivable=False)  # no roads: grid paths
    assert dict(site.shift) == {"hours": 8, "shovels": ["a", "c"]}
    # the site plans
    r = plan(t, "a", "c", site.profile("loaded"), site.planner.options())
    assert r.cells[0] == (0, 0) and r.cells[-1] == (4, 2) and r.optimal


def test_site_file_numbered_fleet_and_name_from_stem(tmp_path: Path) -> None:
    path = write(tmp_path, """
[terrain]
builtin = "demo"

[fleet]
count = 3
prefix = "haul-"
first = 10
start = "crusher"
""", name="north-pit.toml")
    site = load_site(str(path))
    assert site.name == "north-pit"
    assert [t.truck_id for t in site.fleet] == ["haul-10", "haul-11", "haul-12"]
    assert {(t.start, t.payload_t) for t in site.fleet} == {("crusher", 220.0)}
    # no [roads]: no road layer, today's terrain itself
    assert site.terrain is builtin_terrain("demo") and site.roads.empty


def test_site_file_synthetic_terrain(tmp_path: Path) -> None:
    path = write(tmp_path, """
[terrain.synthetic]
size = 80
cell_size = 4.0
seed = 3
""")
    site = load_site(path)
    assert site.terrain.shape == (80, 80)
    assert "crusher" in site.terrain.locations
    assert site.fleet == ()


def test_site_file_explicit_loaded_and_empty_profiles(tmp_path: Path) -> None:
    path = write(tmp_path, """
[terrain]
builtin = "demo"

[profiles.loaded]
payload_kg = 150000.0

[profiles.empty]
top_speed_mps = 12.0
""")
    site = load_site(path)
    assert site.profiles["loaded"].payload_kg == 150000.0 and site.profiles["loaded"].loaded
    assert site.profiles["empty"].top_speed_mps == 12.0 and not site.profiles["empty"].loaded


ROADS = '[terrain]\nbuiltin = "demo"\n[roads]\n'
ROAD_A = '[[roads.road]]\nname = "a"\npoints = [[0.0, 0.0], [10.0, 0.0]]\n'
ZONE_Z = '[[roads.zone]]\nname = "z"\npolygon = [[0.0, 0.0], [9.0, 0.0], [9.0, 9.0]]\n'

BAD_FILES = [
    ("terrain = [", "not valid TOML"),
    ('[terrain]\nbuiltin = "demo"\n[trucks]\n',
     "unknown key 'trucks'; allowed: name, terrain, locations"),
    ("name = 'x'\n", "terrain: required but missing"),
    ('[terrain]\nbuiltin = "demo"\nfile = "a.npy"\n',
     "terrain: give exactly one of 'builtin', 'file' or a [terrain.synthetic] table "
     "(found builtin, file)"),
    ('[terrain]\nbuiltin = "moon"\n', "terrain.builtin: unknown built-in terrain 'moon'"),
    ('[terrain]\nbuiltin = "demo"\ncell_size = 2.0\n', "terrain: cell_size goes with file"),
    ('[terrain]\nfile = "missing.npy"\ncell_size = 2.0\n', "terrain.file: "),
    ('[terrain]\nbuiltin = "demo"\n[locations]\nfar = [500, 3]\n',
     "locations.far: cell (500, 3) is outside the grid"),
    ('[terrain]\nbuiltin = "demo"\n[locations]\nodd = [1, 2, 3]\n',
     "locations.odd: should have 2 items, got [1, 2, 3]"),
    ('[terrain]\nbuiltin = "demo"\n[locations]\nhalf = [1.5, 2]\n',
     "locations.half[0]: should be a valid integer, got 1.5"),
    ('[terrain]\nbuiltin = "demo"\n[truck]\npower_w = -1.0\n',
     "truck.power_w: should be greater than 0, got -1.0"),
    ('[terrain]\nbuiltin = "demo"\n[truck]\nhorsepower = 2000\n',
     "truck: unknown key 'horsepower'"),
    ('[terrain]\nbuiltin = "demo"\n[truck]\npayload_kg = "lots"\n',
     "truck.payload_kg: should be a valid number, got 'lots'"),
    ('[terrain]\nbuiltin = "demo"\n[profiles.empty]\nloaded = true\n',
     "profiles: profile 'empty' must have loaded = false"),
    ('[terrain]\nbuiltin = "demo"\n[profiles.default]\npayload_kg = 1.0\n',
     "profiles.default: 'default' names the loaded/empty pair"),
    ('[terrain]\nbuiltin = "demo"\n[[fleet]]\nstart = "park"\n',
     "fleet[0].truck_id: required but missing"),
    ('[terrain]\nbuiltin = "demo"\n[[fleet]]\ntruck_id = "t1"\nstart = "mars"\n',
     "truck 't1' starts at unknown location 'mars'"),
    ('[terrain]\nbuiltin = "demo"\n[[fleet]]\ntruck_id = "t1"\nstart = "park"\n'
     '[[fleet]]\ntruck_id = "t1"\nstart = "park"\n', "truck 't1' is listed twice"),
    ('[terrain]\nbuiltin = "demo"\n[[fleet]]\ntruck_id = "t1"\nstart = "park"\nprofile = "big"\n',
     "fleet[0].profile: unknown profile 'big'"),
    ('[terrain]\nbuiltin = "demo"\n[[fleet]]\ntruck_id = "t/1"\nstart = "park"\n',
     "fleet[0].truck_id: truck_id 't/1' is not a valid id"),
    ('[terrain]\nbuiltin = "demo"\n[fleet]\ncount = 2\n', "fleet.start: required but missing"),
    ('[terrain]\nbuiltin = "demo"\n[fleet]\ncount = 2\nstart = "park"\nprofile = "big"\n',
     "fleet.profile: unknown profile 'big'; the site has: default, empty, loaded"),
    ('[terrain]\nbuiltin = "demo"\n[fleet]\ncount = -2\nstart = "park"\n',
     "fleet.count: should be greater than or equal to 0, got -2"),
    ('[terrain]\nbuiltin = "demo"\n[planner]\nalgorithm = "dijkstra"\n',
     "planner.algorithm: should be 'astar', 'bidirectional', 'improved' or 'exact', "
     "got 'dijkstra'"),
    ('[terrain]\nbuiltin = "demo"\n[planner]\nalgorithm = "exact"\nalpha = 0.5\n',
     "planner.alpha: the exact algorithm"),
    ('[terrain]\nbuiltin = "demo"\n[planner]\nalpha = "fast"\n',
     "planner.alpha: should be a number in [0, 1] or 'dynamic', got 'fast'"),
    ('[terrain]\nbuiltin = "demo"\n[planner]\nbudget = 5\n', "planner: unknown key 'budget'"),
    ('name = "a b"\n[terrain]\nbuiltin = "demo"\n', "name: site name 'a b' is not a valid id"),
    ('[terrain]\nbuiltin = "demo"\nshift = 3\n', "terrain: unknown key 'shift'"),
    ('shift = 3\n[terrain]\nbuiltin = "demo"\n', "shift: should be a table, got 3"),
    ('[terrain.synthetic]\nsize = "big"\n',
     "terrain.synthetic.size: should be n or [rows, cols], got 'big'"),
    (ROADS + "builtin = true\ncolour = 1\n",
     "roads: unknown key 'colour'; allowed: off_road, off_road_speed_kph, builtin, road, zone"),
    (ROADS + 'off_road = "ban"\n', "roads.off_road: should be 'forbid' or 'slow', got 'ban'"),
    (ROADS + "off_road_speed_kph = 0\n",
     "roads.off_road_speed_kph: should be greater than 0, got 0"),
    (ROADS + 'builtin = "yes"\n', "roads.builtin: should be a valid boolean, got 'yes'"),
    (ROADS + ROAD_A + "width_m = -1.0\n",
     "roads.road[0].width_m: should be greater than 0, got -1.0"),
    (ROADS + ROAD_A + '[[roads.road]]\nname = "b"\npoints = [[0.0, 5.0], [10.0, 5.0]]\n'
     '[[roads.road]]\nname = "c"\npoints = [[0.0, 9.0], [10.0, 9.0]]\nlanes = 3\n',
     "roads.road[2].lanes: should be 1 or 2, got 3"),
    (ROADS + '[[roads.road]]\nname = "a"\npoints = [[0.0, 0.0]]\n',
     "roads.road[0].points: should have 2 items, got [[0.0, 0.0]]"),
    (ROADS + '[[roads.road]]\nname = "a"\npoints = [[0.0, 0.0], [1.0, 2.0, 3.0]]\n',
     "roads.road[0].points[1]: should have 2 items, got [1.0, 2.0, 3.0]"),
    (ROADS + "[[roads.road]]\npoints = [[0.0, 0.0], [1.0, 2.0]]\n",
     "roads.road[0].name: required but missing"),
    (ROADS + '[[roads.road]]\nname = "a b"\npoints = [[0.0, 0.0], [1.0, 2.0]]\n',
     "roads.road[0].name: road name 'a b' is not a valid id"),
    (ROADS + ROAD_A + "speed_kph = 30.0\n", "roads.road[0]: unknown key 'speed_kph'"),
    (ROADS + ROAD_A + ZONE_Z.replace('"z"', '"a"'),
     "roads.zone[0].name: name 'a' is taken by roads.road[0]"),
    (ROADS + '[[roads.zone]]\nname = "z"\npolygon = [[0.0, 0.0], [9.0, 9.0], [9.0, 0.0], '
     "[0.0, 9.0]]\n", "roads.zone[0].polygon: the polygon crosses itself"),
    (ROADS + '[[roads.zone]]\nname = "z"\npolygon = [[0.0, 0.0], [9.0, 9.0]]\n',
     "roads.zone[0].polygon: should have 3 items"),
    (ROADS + ZONE_Z + "speed_limit_kph = -5.0\n",
     "roads.zone[0].speed_limit_kph: should be greater than 0, got -5.0"),
    (ROADS + 'builtin = true\n[[roads.road]]\nname = "ramp"\npoints = [[0.0, 0.0], [1.0, 0.0]]\n',
     "roads.road[0].name: name 'ramp' is taken by the built-in road layer"),
    ('[terrain]\nbuiltin = "demo"\n[locations]\nfar = [0, 0]\n[roads]\nbuiltin = true\n',
     "roads: location(s) far lie off every road and free zone"),
    (ROADS + ZONE_Z,
     "roads: location(s) crusher, dump-1, park, shovel-1, shovel-2, shovel-3 lie off"),
    ('[terrain]\nbuiltin = "demo"\n[truck]\nturning_radius_m = 0.0\n',
     "truck.turning_radius_m: should be greater than 0, got 0.0"),
    ('[terrain]\nbuiltin = "demo"\n[profiles.small]\nturning_radius_m = "tight"\n',
     "profiles.small.turning_radius_m: should be a valid number, got 'tight'"),
]


@pytest.mark.parametrize(("text", "message"), BAD_FILES, ids=[m for _, m in BAD_FILES])
def test_bad_site_files_name_the_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(SiteError) as info:
        load_site(path)
    assert str(info.value).startswith(f"site file {path}: "), str(info.value)
    assert message in str(info.value)
    assert isinstance(info.value, ValueError)


def test_an_unknown_key_names_the_allowed_keys(tmp_path: Path) -> None:
    path = write(tmp_path, '[terrain]\nbuiltin = "demo"\n[[fleet]]\ntruck_id = "t1"\n'
                           'start = "park"\ncolour = "red"\n')
    with pytest.raises(SiteError) as info:
        load_site(path)
    assert str(info.value) == (f"site file {path}: fleet[0]: unknown key 'colour'; allowed: "
                               f"start, payload_t, profile, truck_id")


@pytest.mark.parametrize(("text", "message"), [
    ("[planner]\nmax_expansions = 1.5",
     "planner.max_expansions: should be a valid integer, got 1.5"),
    ('[planner]\nmax_time_s = "2"', "planner.max_time_s: should be a valid number, got '2'"),
    ("[planner]\nlandmarks = 2.5", "planner.landmarks: should be a valid integer, got 2.5"),
    ("[[fleet]]\ntruck_id = 7\nstart = 'park'",
     "fleet[0].truck_id: should be a valid string, got 7"),
    ("[profiles.small]\nloaded = 1", "profiles.small.loaded: should be a valid boolean, got 1"),
    ("truck = [1, 2]", "truck: should be a table, got [1, 2]"),
    ("fleet = 3", "fleet: should be [[fleet]] entries or a [fleet] table, got 3"),
])
def test_a_wrong_type_names_the_key_and_the_type_expected(tmp_path: Path, text: str,
                                                          message: str) -> None:
    # text: tables after [terrain], or top-level keys (which come before any table)
    terrain = '[terrain]\nbuiltin = "demo"\n'
    path = write(tmp_path, terrain + text if text.startswith("[") else text + "\n" + terrain)
    with pytest.raises(SiteError) as info:
        load_site(path)
    assert str(info.value) == f"site file {path}: {message}"


def test_the_message_names_the_file_and_counts_the_other_problems(tmp_path: Path) -> None:
    path = write(tmp_path, '[terrain]\nbuiltin = "demo"\n[planner]\nmax_time_s = -1\n'
                           'heuristic = "manhattan"\n', name="north.toml")
    with pytest.raises(SiteError) as info:
        load_site(str(path))
    message = str(info.value)
    assert message.startswith(f"site file {path}: planner.")
    assert message.endswith(" (and 1 more problem)")
    assert isinstance(info.value.__cause__, ValidationError)
    assert len(info.value.__cause__.errors()) == 2


def test_missing_terrain_file_chains_the_terrain_error(tmp_path: Path) -> None:
    path = write(tmp_path, '[terrain]\nfile = "nope.npy"\ncell_size = 2.0\n')
    with pytest.raises(SiteError) as info:
        load_site(path)
    assert isinstance(info.value.__cause__, TerrainError)
    assert "nope.npy" in str(info.value)


def test_missing_and_unreadable_site_files(tmp_path: Path) -> None:
    with pytest.raises(SiteError, match="no such file"):
        load_site(tmp_path / "absent.toml")
    with pytest.raises(SiteError, match="is a directory"):
        load_site(tmp_path)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(SiteError, match="not UTF-8"):
        load_site(bad)


def test_the_demo_site_plans_with_its_defaults(demo: Site) -> None:
    options = demo.planner.options(
        max_expansions=demo.planner.expansion_budget(demo.terrain.shape))
    assert isinstance(options, PlanOptions)
    r = plan(demo.terrain, demo.fleet[0].start, "shovel-1", demo.profile("empty"), options)
    assert r.cells[0] == demo.terrain.locations["park"]
    assert r.profile == "empty"


# -- roads ------------------------------------------------------------------------------------
def test_site_file_roads_table_merges_the_builtin_layer_and_its_own(tmp_path: Path) -> None:
    park = builtin_terrain("demo").world(*builtin_terrain("demo").locations["park"])
    px, py = park[0], park[1]
    path = write(tmp_path, f"""
[terrain]
builtin = "demo"

[locations]
stockpile = [175, 182]      # 64 m east of park, on the rim

[roads]
builtin = true
off_road = "forbid"
off_road_speed_kph = 10.0

[[roads.road]]
name = "haul-1"
points = [[{px}, {py}], [{px + 64.0}, {py}]]
width_m = 16.0
lanes = 1
speed_limit_kph = 25.0
one_way = true

[[roads.zone]]
name = "stockpile-pad"
polygon = [[{px + 50}, {py - 20}], [{px + 90}, {py - 20}], [{px + 90}, {py + 20}],
           [{px + 50}, {py + 20}]]
speed_limit_kph = 15.0
""")
    site = load_site(path)
    builtin = builtin_roads("demo")
    assert site.roads.roads[:-1] == builtin.roads and site.roads.zones[:-1] == builtin.zones
    assert site.roads.roads[-1] == Road("haul-1", ((px, py), (px + 64.0, py)), width_m=16.0,
                                        lanes=1, speed_limit_kph=25.0, one_way=True)
    assert site.roads.zones[-1].name == "stockpile-pad"
    assert site.roads.zones[-1].speed_limit_kph == 15.0
    t = site.terrain
    assert t.roads == site.roads and t.locations["stockpile"] == (175, 182)
    assert not t.blocked[182, 175] and t.blocked[0, 0]  # off the roads: blocked
    assert t.speed_cap is not None and t.speed_cap[182, 175] == pytest.approx(15.0 / 3.6)
    r = plan(t, "park", "stockpile", site.profile("empty"), PlanOptions(algorithm="exact"))
    assert r.cells[-1] == (175, 182)


def test_site_file_own_roads_on_a_terrain_file_and_off_road_slow(tmp_path: Path) -> None:
    terrain_path = small_terrain_file(tmp_path)  # 8 x 6 cells of 2 m; a at (0, 0), b at (7, 5)
    path = write(tmp_path, f"""
[terrain]
file = "{terrain_path.relative_to(tmp_path).as_posix()}"

[roads]
off_road = "slow"
off_road_speed_kph = 12.0

[[roads.road]]
name = "diagonal"
points = [[0.0, 0.0], [14.0, 10.0]]
width_m = 3.0
""")
    site = load_site(path)
    assert site.roads == RoadLayer(roads=(Road("diagonal", ((0.0, 0.0), (14.0, 10.0)),
                                               width_m=3.0),), off_road="slow",
                                   off_road_speed_kph=12.0)
    t = site.terrain
    assert not t.blocked.any() and t.off_limits is None  # slow: nothing blocked
    assert t.speed_cap is not None
    assert t.speed_cap[0, 0] == pytest.approx(45.0 / 3.6)
    assert t.speed_cap[5, 0] == pytest.approx(12.0 / 3.6)


def test_builtin_roads_need_a_synthetic_terrain(tmp_path: Path) -> None:
    terrain_path = small_terrain_file(tmp_path)
    path = write(tmp_path, f"""
[terrain]
file = "{terrain_path.relative_to(tmp_path).as_posix()}"

[roads]
builtin = true
""")
    with pytest.raises(SiteError) as info:
        load_site(path)
    assert str(info.value).startswith(f"site file {path}: roads.builtin: the built-in road "
                                      f"layer is the synthetic pit's")


def test_builtin_roads_on_a_synthetic_terrain(tmp_path: Path) -> None:
    path = write(tmp_path, """
[terrain.synthetic]
size = 80
cell_size = 4.0
seed = 3

[roads]
builtin = true
""")
    site = load_site(path)
    assert site.roads == pit_roads(build_open_pit(80, 4.0, seed=3))
    assert site.terrain.roads == site.roads and site.terrain.blocked.sum() > 0


def test_a_site_without_roads_keeps_its_terrain(tmp_path: Path) -> None:
    path = write(tmp_path, '[terrain]\nbuiltin = "demo"\n')
    site = load_site(path)
    assert site.terrain is builtin_terrain("demo") and site.roads == RoadLayer()
    # an empty [roads] table lays no roads either
    site = load_site(write(tmp_path, '[terrain]\nbuiltin = "demo"\n[roads]\n', "empty.toml"))
    assert site.terrain is builtin_terrain("demo") and site.roads.empty


def test_turning_radius_in_truck_and_profiles(tmp_path: Path) -> None:
    path = write(tmp_path, """
[terrain]
builtin = "demo"

[truck]
turning_radius_m = 12.0

[profiles.small]
turning_radius_m = 9.0

[profiles.mid]
payload_kg = 100000.0
""")
    site = load_site(path)
    assert site.profiles["loaded"].turning_radius_m == 12.0
    assert site.profiles["empty"].turning_radius_m == 12.0
    assert site.profiles["small"].turning_radius_m == 9.0
    assert site.profiles["small-empty"].turning_radius_m == 9.0
    assert site.profiles["mid"].turning_radius_m == 12.0  # from [truck]


def test_acceleration_and_braking_in_truck_and_profiles(tmp_path: Path) -> None:
    path = write(tmp_path, """
[terrain]
builtin = "demo"

[truck]
accel_mps2 = 0.4
brake_mps2 = inf

[profiles.small]
accel_mps2 = 0.8
""")
    site = load_site(path)
    loaded, empty = site.profiles["loaded"], site.profiles["empty"]
    assert (empty.accel_mps2, empty.brake_mps2) == (0.4, float("inf"))
    # the same force moves the payload too: by hand, 0.4 * 160 t / 380 t
    assert loaded.acceleration_mps2 == pytest.approx(0.4 * 160 / 380)
    assert empty.acceleration_mps2 == 0.4
    assert site.profiles["small-empty"].accel_mps2 == 0.8
    with pytest.raises(SiteError, match="accel_mps2"):
        load_site(write(tmp_path, '[terrain]\nbuiltin = "demo"\n[truck]\naccel_mps2 = 0\n'))


def test_site_applies_its_roads_to_a_bare_terrain() -> None:
    t = Terrain(np.zeros((5, 5)), locations={"p": (0, 0), "q": (4, 0)})
    loaded = VehicleProfile()
    pair = {"loaded": loaded, "empty": loaded.empty()}
    layer = RoadLayer(roads=(Road("r", ((0.0, 0.0), (4.0, 0.0)), width_m=1.0),))
    site = Site("s", t, pair, roads=layer)
    assert site.terrain.roads == layer and site.terrain.blocked[2:, :].all()
    assert not site.terrain.blocked[0, :].any()
    # a terrain that carries its roads: the site adopts them, or must name the same
    carried = apply_roads(t, layer)
    assert Site("s", carried, pair).roads == layer
    assert Site("s", carried, pair, roads=layer).terrain is carried
    other = RoadLayer(zones=(FreeZone("z", ((-1.0, -1.0), (5.0, -1.0), (5.0, 5.0))),))
    with pytest.raises(SiteError, match="another road layer"):
        Site("s", carried, pair, roads=other)
    with pytest.raises(SiteError, match="lie off every road"):
        Site("s", t, pair, roads=RoadLayer(roads=(Road("r", ((0.0, 0.0), (1.0, 0.0)),
                                                       width_m=1.0),)))


def test_planner_mode_and_drivable_defaults(tmp_path: Path) -> None:
    assert (PlannerDefaults().options().mode, PlannerDefaults().options().drivable) == (
        "grid", False)
    path = write(tmp_path, '[terrain]\nbuiltin = "demo"\n[planner]\nmode = "roads"\n'
                           'drivable = true\n')
    o = load_site(path).planner.options()
    assert (o.mode, o.drivable) == ("roads", True)
    o = load_site(path).planner.options(mode="grid", drivable=False)
    assert (o.mode, o.drivable) == ("grid", False)


# -- the built-in 2 km pit --------------------------------------------------------------
def test_builtin_pit_site_has_50_trucks_and_feeds_on_its_own_locations() -> None:
    from fleet_sim.config import ShiftPlan

    site = builtin_site("pit")
    assert load_site("pit").terrain is site.terrain
    assert site.roads is builtin_roads("pit") and site.terrain.roads == site.roads
    assert [t.truck_id for t in site.fleet] == [f"truck-{i}" for i in range(1, 51)]
    assert {t.start for t in site.fleet} == {"park"}
    assert set(site.profiles) == set(builtin_site("demo").profiles)
    plan_ = ShiftPlan.from_mapping(site.shift, list(site.terrain.locations))
    shovels = {f.shovel for f in plan_.feeds}
    assert shovels == {f"shovel-{i}" for i in range(1, 7)}
    assert {f.destination for f in plan_.feeds} == {"crusher", "dump-1", "dump-2"}
    assert {f.shovel for f in plan_.feeds if f.destination == "crusher"} == {
        "shovel-1", "shovel-2", "shovel-3"}
    assert len(builtin_site("demo").fleet) == 12 and not builtin_site("demo").shift
