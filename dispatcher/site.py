"""A mine site: terrain, vehicle profiles, fleet and planner defaults, from TOML or built in.

``builtin_site("demo")`` (and ``"pit"``) needs no file; :func:`load_site` reads a site file
(``deploy/sites/demo.toml`` is the demo written out). Errors::

    SiteError (ValueError)     a site file or a Site is unusable; the message starts
                               with "site file <path>:" and names the key (fleet[2].profile)
    BadRequest (dispatcher.errors)   Site.profile / Site.truck with an unknown name

The site file
-------------
Every table but ``[terrain]`` is optional. Unknown tables and keys are
errors, so a typo never passes silently; each table is a pydantic model below
(``_SiteFile`` and the models of its keys), whose fields say what a key takes::

    name = "demo"                  # the site id in key expressions; default the file's stem

    [terrain]                      # exactly one of builtin, file, synthetic
    builtin = "demo"               # a built-in synthetic pit (planner.synthetic.SITES)
    # file = "pit.asc"             # a terrain file, relative to this file (planner.loaders)
    # cell_size = 2.0              #   its cell size in metres (overrides the file's)
    # [terrain.synthetic]          # a seeded pit: planner.synthetic.build_open_pit keywords
    # size = 300                   #   (size, cell_size, seed, bench_height_m, ramp_grade,
    # seed = 11                    #    ramp_width_m, face_angle_deg, obstacles, grade_limit)

    [locations]                    # name = [col, row], merged over the terrain's own
    stockpile = [120, 40]

    [roads]                        # haul roads and free zones (planner.roads); none: open ground
    off_road = "forbid"            # forbid | slow: ground off the roads and zones
    off_road_speed_kph = 10.0      #   its speed limit under "slow"
    builtin = true                 # the synthetic pit's own layer (planner.synthetic.pit_roads;
                                   #   only with [terrain] builtin or [terrain.synthetic])
    [[roads.road]]                 # more roads: a centre polyline in world metres
    name = "haul-1"                #   names unique across roads and zones, the built-in's too
    points = [[400.0, 60.0], [520.0, 60.0]]
    width_m = 20.0                 #   defaults: 20 m, 2 lanes, 45 km/h, both ways
    lanes = 2
    speed_limit_kph = 45.0
    one_way = false
    [[roads.zone]]                 # more free zones: a simple polygon in world metres
    name = "stockpile-pad"
    polygon = [[380.0, 20.0], [440.0, 20.0], [440.0, 70.0], [380.0, 70.0]]
    speed_limit_kph = 20.0         #   unset: no cap beyond the slope's

    [truck]                        # the site's default truck: VehicleProfile fields
    payload_kg = 220000.0          # (empty_mass_kg, payload_kg, power_w, efficiency,
    grade_limit = 0.15             #  rolling_resistance, top_speed_mps, grade_limit,
    turning_radius_m = 15.0        #  turning_radius_m, accel_mps2, brake_mps2; inf: no
    accel_mps2 = 0.5               #  limit)

    [profiles.small]               # more profiles: VehicleProfile fields over [truck],
    payload_kg = 90000.0           # plus `loaded` (default true)

    [[fleet]]                      # one entry per truck ...
    truck_id = "truck-1"
    start = "park"                 # a location name
    payload_t = 220.0              # default: the truck's payload_kg / 1000
    profile = "default"            # "default" or a profile name

    # [fleet]                      # ... or a numbered fleet
    # count = 12                   # ids prefix + first .. prefix + (first + count - 1)
    # prefix = "truck-"
    # first = 1
    # start = "park"
    # payload_t = 220.0
    # profile = "default"

    [planner]                      # defaults for requests that leave them out
    algorithm = "improved"         # astar | bidirectional | improved | exact
    # alpha = 0.5                  # a number in [0, 1] or "dynamic"; unset = the algorithm's
    heuristic = "eq7"              # eq7 | elevation
    # max_expansions = 2000000     # unset: max(2,000,000, 2 x the terrain's cells)
    max_time_s = 2.0
    field_memory_mb = 512.0        # distance fields of the named places (0: none; 8 B a cell)
    landmarks = 4                  # more fields, as landmarks for exact routes between any cells
    mode = "grid"                  # grid | roads: search the cells, or the road graph
    # drivable = true              # answer with the polyline a truck steers (planner.drivable);
                                   #   default: true where the site has [roads], else false

    [traffic]                      # clearances on the roads (dispatcher.traffic; needs [roads])
    enabled = true                 # the table alone turns it on
    following_m = 50.0             # kept on every lane
    truck_length_m = 15.0
    horizon_m = 200.0              # how far ahead a clearance reaches when nothing is in the way
    loaded_priority_s = 60.0       # a loaded truck waits as if it had come this much earlier
    junction_margin_m = 5.0        # a junction's area: widest road's half width plus this

    [shift]                        # kept raw for the shift simulation (fleet_sim)

Roads: the site's terrain is the terrain with the road layer applied
(:func:`planner.roads.apply_roads`: off-road ground blocked under ``forbid``,
speed caps set), and a ``[locations]`` entry off every road and zone is an
error there. A site without ``[roads]`` has no road layer: the terrain as
loaded, open everywhere.

Profiles: ``loaded`` is ``[profiles.loaded]`` if given, else ``[truck]``
laden; ``empty`` is ``[profiles.empty]`` if given, else ``loaded`` without its
payload. A truck with ``profile = "default"`` drives ``empty`` to the loading
point and hauls ``loaded``; one with ``profile = "P"`` drives ``P-empty`` and
``P`` (``P-empty`` is derived from ``P`` unless the file defines it). Fields
a ``[profiles.*]`` table leaves out come from ``[truck]``, whose own defaults
are :class:`~planner.vehicle.VehicleProfile`'s.
"""

from __future__ import annotations

import functools
import math
import os
import reprlib
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Any, Literal, Self

import shapely
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from dispatcher.errors import BadRequest
from dispatcher.protocol import check_id
from dispatcher.traffic import TrafficRules
from planner.errors import InvalidOptions, PlannerError
from planner.loaders import load_terrain
from planner.roads import FreeZone, Road, RoadLayer, apply_roads
from planner.search import Algorithm, PlanOptions
from planner.synthetic import (
    SITES,
    OpenPit,
    build_open_pit,
    builtin_roads,
    builtin_terrain,
    pit_roads,
)
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

__all__ = [
    "DEFAULT_PROFILE",
    "MIN_EXPANSION_BUDGET",
    "PlannerDefaults",
    "Site",
    "SiteError",
    "TruckSpec",
    "builtin_site",
    "load_site",
]

DEFAULT_PROFILE = "default"
"""``TruckSpec.profile`` of a truck that uses the site's ``loaded`` / ``empty`` profiles."""
MIN_EXPANSION_BUDGET = 2_000_000
"""The least default search budget, in expansions (see :meth:`PlannerDefaults.expansion_budget`)."""

_DEMO_FLEET = 12
_DEMO_START = "park"
_DEMO_PAYLOAD_T = 220.0
_FLEETS: Mapping[str, int] = MappingProxyType({"demo": _DEMO_FLEET, "pit": 50})
"""Trucks of each built-in site (all start at the park)."""
_FEEDS: Mapping[str, tuple[tuple[str, str], ...]] = MappingProxyType({
    # demo: none, so fleet_sim's DEMO_FEED; pit: ore to the crusher, waste to the dumps
    "pit": (("shovel-1", "crusher"), ("shovel-2", "crusher"), ("shovel-3", "crusher"),
            ("shovel-4", "dump-1"), ("shovel-5", "dump-2"), ("shovel-6", "dump-1")),
})
"""``(shovel, destination)`` feeds of the ``[shift]`` table of each built-in site with one."""


class SiteError(ValueError):
    """A site file or a :class:`Site` that cannot be used; the message says what to fix."""


# -- the parts of a site ----------------------------------------------------------------
@dataclass(frozen=True)
class TruckSpec:
    """One truck of the fleet.

    ``start`` is the name of the location where the truck starts the shift;
    ``payload_t`` what it carries per load (for tonnage; the planner's mass
    comes from the profile); ``profile`` is :data:`DEFAULT_PROFILE` or the
    name of a site profile (see :meth:`Site.profile_for`).
    """

    truck_id: str
    start: str
    payload_t: float
    profile: str = DEFAULT_PROFILE


@dataclass(frozen=True)
class PlannerDefaults:
    """Planner options for requests that leave them out.

    ``alpha=None`` means the algorithm's own default (``improved``: dynamic).
    ``max_expansions=None`` means :meth:`expansion_budget` of the terrain:
    enough for a two-sided search to expand every cell once from each side,
    and at least :data:`MIN_EXPANSION_BUDGET` (a fixed 2 M left the default
    ``improved`` search short of floor-to-rim routes on a 2000 x 2000 pit).
    """

    algorithm: str = "improved"
    alpha: float | Literal["dynamic"] | None = None
    heuristic: str = "eq7"
    max_expansions: int | None = None
    max_time_s: float = 2.0
    field_memory_mb: float = 512.0
    """The memory the distance fields of the named locations may take (0: no fields)."""
    landmarks: int = 4
    """Distance fields kept beside the named places' as landmarks for exact routes between
    other cells (per distinct grade limit and rolling resistance), within the memory cap."""
    mode: str = "grid"
    """``grid`` or ``roads`` (:attr:`planner.search.PlanOptions.mode`)."""
    drivable: bool | None = None
    """Answer with the polyline a truck steers (:attr:`planner.search.PlanOptions.drivable`);
    None: a :class:`Site` makes it True where it has roads, False where it has none (so a
    site without roads answers grid routes, as before roads existed)."""

    def expansion_budget(self, shape: tuple[int, int]) -> int:
        """The expansion budget of a request that names none, on a terrain of ``shape``.

        >>> PlannerDefaults().expansion_budget((2000, 2000))
        8000000
        >>> PlannerDefaults(max_expansions=5000).expansion_budget((2000, 2000))
        5000
        """
        if self.max_expansions is not None:
            return self.max_expansions
        return max(MIN_EXPANSION_BUDGET, 2 * shape[0] * shape[1])

    def __post_init__(self) -> None:
        self.options()  # InvalidOptions for anything PlanOptions refuses

    def options(self, *, algorithm: str | None = None,
                alpha: float | Literal["dynamic"] | None = None,
                heuristic: str | None = None, max_expansions: int | None = None,
                max_time_s: float | None = None, mode: str | None = None,
                drivable: bool | None = None) -> PlanOptions:
        """:class:`PlanOptions` from these defaults, with any argument that is not None.

        The default ``alpha`` belongs to the default algorithm: a request that
        names another algorithm and no alpha gets that algorithm's own default.
        No server limits are applied here.

        Raises
        ------
        planner.errors.InvalidOptions
            For options the planner refuses (e.g. alpha 0.5 with ``exact``).
        """
        algo = algorithm if algorithm is not None else self.algorithm
        if alpha is None and algo == self.algorithm:
            alpha = self.alpha
        return PlanOptions(
            algorithm=algo,  # type: ignore[arg-type]
            alpha=alpha,
            heuristic=(heuristic if heuristic is not None else self.heuristic),  # type: ignore[arg-type]
            max_expansions=max_expansions if max_expansions is not None else self.max_expansions,
            max_time_s=max_time_s if max_time_s is not None else self.max_time_s,
            mode=(mode if mode is not None else self.mode),  # type: ignore[arg-type]
            drivable=bool(drivable if drivable is not None else self.drivable))


@dataclass(frozen=True, eq=False)
class Site:
    """A mine site: its terrain, vehicle profiles, fleet and planner defaults.

    Parameters
    ----------
    name
        Site id (the ``{site}`` chunk of key expressions).
    terrain
        The initial terrain snapshot, with the road layer applied; updates make
        new ones (the service holds the current one). A terrain that carries no
        road layer gets ``roads`` applied here.
    profiles
        ``name -> VehicleProfile``; must hold ``loaded`` and ``empty``. Each
        profile is stored renamed to its key.
    fleet
        The trucks, ids unique, each starting at a location of the terrain.
    planner
        Defaults for requests that leave options out.
    shift
        Raw ``[shift]`` table for the shift simulation; read-only.
    roads
        The haul roads and free zones (:class:`~planner.roads.RoadLayer`);
        empty (the default): no road network, the terrain open as loaded. A
        terrain that already carries a layer must carry this one; with the
        default, ``roads`` becomes the terrain's.
    traffic
        The traffic rules (:class:`~dispatcher.traffic.TrafficRules`, ``[traffic]``):
        clearances are granted on the roads; None (the default): trucks drive their
        routes without them. Needs roads.

    Raises
    ------
    SiteError
        For a missing ``loaded``/``empty`` profile, a bad id, a duplicate
        truck, a truck starting at an unknown location or using an unknown
        profile, a road layer that differs from the terrain's or leaves a
        location off the roads where off-road ground is forbidden.

    Notes
    -----
    Equality is identity, as for :class:`~planner.terrain.Terrain`.

    >>> site = builtin_site("demo")
    >>> site.name, len(site.fleet), site.fleet[0].truck_id, site.profile("empty").loaded
    ('demo', 12, 'truck-1', False)
    """

    name: str
    terrain: Terrain
    profiles: Mapping[str, VehicleProfile]
    fleet: tuple[TruckSpec, ...] = ()
    planner: PlannerDefaults = field(default_factory=PlannerDefaults)
    shift: Mapping[str, Any] = field(default_factory=dict)
    roads: RoadLayer = field(default_factory=RoadLayer)
    traffic: TrafficRules | None = None

    def __post_init__(self) -> None:
        _check_id(self.name, "site name")
        if not isinstance(self.roads, RoadLayer):
            raise SiteError(f"roads must be a planner.roads.RoadLayer, got {self.roads!r}")
        if self.traffic is not None and self.roads.empty and self.terrain.roads is None:
            raise SiteError("[traffic] needs [roads]: clearances are granted on the roads")
        carried = self.terrain.roads
        if carried is None and not self.roads.empty:
            try:
                object.__setattr__(self, "terrain", apply_roads(self.terrain, self.roads))
            except PlannerError as exc:
                raise SiteError(f"site {self.name!r}: {exc.message}") from exc
        elif carried is not None and self.roads.empty:
            object.__setattr__(self, "roads", carried)
        elif carried is not None and carried != self.roads:
            raise SiteError(f"site {self.name!r}: the terrain carries another road layer than "
                            f"the site's roads")
        if self.planner.drivable is None:
            object.__setattr__(self, "planner",
                               replace(self.planner, drivable=not self.roads.empty))
        profiles: dict[str, VehicleProfile] = {}
        for key, prof in dict(self.profiles).items():
            _check_id(key, "profile name")
            if not isinstance(prof, VehicleProfile):
                raise SiteError(f"profile {key!r} is not a VehicleProfile: {prof!r}")
            profiles[key] = prof if prof.name == key else replace(prof, name=key)
        missing = [p for p in ("loaded", "empty") if p not in profiles]
        if missing:
            raise SiteError(f"site {self.name!r} lacks the {' and '.join(map(repr, missing))} "
                            f"profile(s); it has: {', '.join(sorted(profiles)) or 'none'}")
        seen: set[str] = set()
        for t in self.fleet:
            _check_id(t.truck_id, "truck_id")
            if t.truck_id in seen:
                raise SiteError(f"truck {t.truck_id!r} is listed twice in the fleet")
            seen.add(t.truck_id)
            if t.start not in self.terrain.locations:
                known = ", ".join(sorted(self.terrain.locations)) or "none"
                raise SiteError(f"truck {t.truck_id!r} starts at unknown location {t.start!r}; "
                                f"the terrain defines: {known}")
            if not (isinstance(t.payload_t, int | float) and math.isfinite(t.payload_t)
                    and t.payload_t >= 0):
                raise SiteError(f"truck {t.truck_id!r}: payload_t must be a number >= 0, "
                                f"got {t.payload_t!r}")
            lacking = [p for p in reversed(_truck_profiles(t.profile)) if p not in profiles]
            if lacking:
                raise SiteError(f"truck {t.truck_id!r} uses profile {t.profile!r}, which "
                                f"needs profile {' and '.join(map(repr, lacking))}; the site "
                                f"has: {', '.join(sorted(profiles))}")
        object.__setattr__(self, "profiles", MappingProxyType(profiles))
        object.__setattr__(self, "fleet", tuple(self.fleet))
        object.__setattr__(self, "shift", MappingProxyType(dict(self.shift)))

    def profile(self, name: str) -> VehicleProfile:
        """The profile ``name``, or :class:`~dispatcher.errors.BadRequest` listing them."""
        try:
            return self.profiles[name]
        except KeyError:
            raise BadRequest(f"unknown vehicle profile {name!r}; site {self.name!r} has: "
                             f"{', '.join(sorted(self.profiles))}", field="profile") from None

    def truck(self, truck_id: str) -> TruckSpec:
        """The fleet entry of ``truck_id``, or :class:`~dispatcher.errors.BadRequest`."""
        for t in self.fleet:
            if t.truck_id == truck_id:
                return t
        raise BadRequest(f"unknown truck {truck_id!r}; site {self.name!r} has "
                         f"{len(self.fleet)} trucks: {_ids(self.fleet)}", field="truck_id")

    def profile_for(self, truck_id: str, *, loaded: bool) -> VehicleProfile:
        """The profile ``truck_id`` drives with, laden or not (see the module docstring)."""
        spec = self.truck(truck_id)
        empty_name, loaded_name = _truck_profiles(spec.profile)
        return self.profiles[loaded_name if loaded else empty_name]


def _truck_profiles(profile: str) -> tuple[str, str]:
    """``(empty, loaded)`` profile names of a truck class."""
    if profile == DEFAULT_PROFILE:
        return "empty", "loaded"
    return f"{profile}-empty", profile


def _ids(fleet: tuple[TruckSpec, ...]) -> str:
    ids = [t.truck_id for t in fleet]
    return ", ".join(ids[:8]) + (", ..." if len(ids) > 8 else "") if ids else "none"


def _check_id(value: object, what: str) -> None:
    try:
        check_id(value, what)  # type: ignore[arg-type]
    except ValueError as exc:
        raise SiteError(str(exc)) from None


# -- the built-in site -------------------------------------------------------------------
def builtin_site(name: str = "demo", *, roads: bool = True) -> Site:
    """The built-in site ``name`` (:data:`planner.synthetic.SITES`).

    ``demo`` is the 800 m synthetic pit with trucks truck-1..truck-12 and no
    ``shift`` table (the shift simulation's default feeds,
    :data:`fleet_sim.config.DEMO_FEED`). ``pit`` is the 2 km pit with six
    shovels and two dumps, trucks truck-1..truck-50, and a ``shift`` table
    whose feeds send ore from ``shovel-1`` to ``shovel-3`` to the crusher and
    waste from ``shovel-4`` and ``shovel-6`` to ``dump-1``, ``shovel-5`` to
    ``dump-2``.

    Their profiles are :class:`VehicleProfile` defaults (``loaded``) and their
    ``empty()``; every truck starts at ``park`` with 220 t. Their roads are the
    pit's own layer (:func:`planner.synthetic.builtin_roads`: the ramp, rim and
    bench roads, free zones about the locations, off-road ground forbidden),
    applied to the terrain; the terrain is the same object on every call.

    Parameters
    ----------
    roads
        False: the site as it was before roads, the whole pit open ground
        (:func:`planner.synthetic.builtin_terrain` itself), for tests and for
        comparisons with the road network.

    Raises
    ------
    SiteError
        If ``name`` is not a built-in site.
    """
    if name not in SITES:
        raise SiteError(f"unknown built-in site {name!r}; built-in sites: "
                        f"{', '.join(sorted(SITES))}")
    loaded = VehicleProfile().laden()
    fleet = tuple(TruckSpec(f"truck-{i}", _DEMO_START, _DEMO_PAYLOAD_T)
                  for i in range(1, _FLEETS.get(name, _DEMO_FLEET) + 1))
    terrain = _builtin_terrain_with_roads(name) if roads else builtin_terrain(name)
    return Site(name=name, terrain=terrain,
                profiles={"loaded": loaded, "empty": loaded.empty()}, fleet=fleet,
                shift={"feed": [{"shovel": a, "destination": b} for a, b in _FEEDS[name]]}
                if name in _FEEDS else {},
                roads=builtin_roads(name) if roads else RoadLayer())


STRESS_SITE = "demo-single-ramp"
"""The traffic stress site's name (:func:`stress_site`; ``--site demo-single-ramp``)."""


def stress_site(trucks: int = _DEMO_FLEET) -> Site:
    """The traffic issue's stress site: the demo pit with its spiral ramp a single lane,
    used both ways (loaded trucks up, empty ones down), ``[traffic]`` on with the default
    :class:`~dispatcher.traffic.TrafficRules`, ``trucks`` trucks at the park."""
    demo = builtin_site("demo")
    terrain = _stress_terrain()
    assert terrain.roads is not None
    fleet = tuple(TruckSpec(f"truck-{i}", _DEMO_START, _DEMO_PAYLOAD_T)
                  for i in range(1, trucks + 1))
    return Site(name=STRESS_SITE, terrain=terrain, profiles=demo.profiles, fleet=fleet,
                planner=replace(demo.planner, drivable=None), roads=terrain.roads,
                traffic=TrafficRules())


@functools.cache
def _stress_terrain() -> Terrain:
    """The demo terrain with the stress site's roads: the ramp one lane (built once)."""
    demo = builtin_roads("demo")
    return apply_roads(builtin_terrain("demo"), replace(demo, roads=tuple(
        replace(r, lanes=1) if r.name == "ramp" else r for r in demo.roads)))


@functools.cache
def _builtin_terrain_with_roads(name: str) -> Terrain:
    """The built-in terrain ``name`` with its road layer applied (built once)."""
    return apply_roads(builtin_terrain(name), builtin_roads(name))


# -- site files: one model per table --------------------------------------------------------
def _form(value: object) -> str | None:
    """The tag of a TOML value's form, for the unions of a key that takes two forms."""
    return {dict: "table", list: "array", int: "number", float: "number"}.get(type(value))


def _either(expected: str, tag: Callable[[Any], str | None] = _form) -> Discriminator:
    """Pick a union's member by the value's form; a value of no member's form is ``expected``."""
    return Discriminator(tag, custom_error_type="form",
                         custom_error_message=f"should be {expected}")


def _valid_id(what: str) -> AfterValidator:
    return AfterValidator(lambda v: check_id(v, what))


def _builtin(name: str) -> str:
    if name not in SITES:
        raise ValueError(f"unknown built-in terrain {name!r}; built-in: {', '.join(sorted(SITES))}")
    return name


def _profile_name(name: str) -> str:
    if name == DEFAULT_PROFILE:
        raise ValueError(f"{DEFAULT_PROFILE!r} names the loaded/empty pair; define "
                         f"[profiles.loaded] or [truck] instead")
    return check_id(name, "profile name")


_Positive = Annotated[float, Field(gt=0)]
_PositiveOrInf = Annotated[float, Field(gt=0, allow_inf_nan=True)]  # nan fails gt=0
_NonNegative = Annotated[float, Field(ge=0)]
_PositiveInt = Annotated[int, Field(gt=0)]
_Count = Annotated[int, Field(ge=0)]
_Text = Annotated[str, Field(min_length=1)]


class _Table(BaseModel):
    """A table of a site file: TOML's own types (no "1" for 1), finite numbers, known keys."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        # extra="forbid" would say "extra inputs are not permitted"; this names the allowed keys
        unknown = [k for k in data if k not in cls.model_fields] if isinstance(data, dict) else []
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r}; allowed: {', '.join(cls.model_fields)}")
        return data


class _Truck(_Table):
    """``[truck]``: :class:`VehicleProfile` fields and ranges; unset ones keep its defaults."""

    empty_mass_kg: _Positive | None = None
    payload_kg: _NonNegative | None = None
    power_w: _Positive | None = None
    efficiency: Annotated[float, Field(gt=0, le=1)] | None = None
    rolling_resistance: _Positive | None = None
    top_speed_mps: _Positive | None = None
    grade_limit: Annotated[float, Field(gt=0, lt=1)] | None = None
    turning_radius_m: _Positive | None = None
    accel_mps2: _PositiveOrInf | None = None  # inf: no limit
    brake_mps2: _PositiveOrInf | None = None


class _Profile(_Truck):
    """``[profiles.NAME]``: over ``[truck]``; ``loaded`` is by default ``NAME != "empty"``."""

    loaded: bool | None = None


class _Synthetic(_Table):
    """``[terrain.synthetic]``: keywords of :func:`~planner.synthetic.build_open_pit`."""

    size: Annotated[Annotated[_PositiveInt, Tag("number")]
                    | Annotated[list[_PositiveInt], Field(min_length=2, max_length=2),
                                Tag("array")], _either("n or [rows, cols]")] | None = None
    cell_size: _Positive | None = None
    seed: _Count | None = None
    bench_height_m: _Positive | None = None
    ramp_grade: Annotated[float, Field(gt=0, lt=1)] | None = None
    ramp_width_m: _Positive | None = None
    face_angle_deg: Annotated[float, Field(gt=0, lt=90)] | None = None
    obstacles: _Count | None = None
    grade_limit: _Positive | None = None


class _TerrainSource(_Table):
    """``[terrain]``: exactly one of a built-in terrain, a terrain file or a synthetic pit."""

    builtin: Annotated[str, AfterValidator(_builtin)] | None = None
    file: _Text | None = None
    cell_size: _Positive | None = None
    synthetic: _Synthetic | None = None

    @model_validator(mode="after")
    def _one_source(self) -> Self:
        forms = [k for k in ("builtin", "file", "synthetic") if getattr(self, k) is not None]
        if len(forms) != 1:
            raise ValueError("give exactly one of 'builtin', 'file' or a [terrain.synthetic] "
                             "table" + (f" (found {', '.join(forms)})" if forms else ""))
        if self.cell_size is not None and self.file is None:
            raise ValueError(f"cell_size goes with file, not with {forms[0]}")
        return self


class _Trucks(_Table):
    """What a ``[[fleet]]`` entry and a numbered ``[fleet]`` share."""

    start: _Text
    payload_t: _NonNegative | None = None
    profile: _Text = DEFAULT_PROFILE


class _FleetEntry(_Trucks):
    """One ``[[fleet]]`` entry."""

    truck_id: Annotated[str, _valid_id("truck_id")]


class _NumberedFleet(_Trucks):
    """A ``[fleet]`` table: ``count`` trucks ``prefix + first`` onwards."""

    count: _Count
    prefix: _Text = "truck-"
    first: _Count = 1


class _Planner(_Table):
    """``[planner]``: :class:`PlannerDefaults` fields; unset ones keep its defaults."""

    algorithm: Algorithm | None = None
    alpha: Annotated[Annotated[float, Field(ge=0, le=1), Tag("number")]
                     | Annotated[Literal["dynamic"], Tag("dynamic")],
                     _either("a number in [0, 1] or 'dynamic'",
                             lambda v: "dynamic" if v == "dynamic" else _form(v))] | None = None
    heuristic: Literal["eq7", "elevation"] | None = None
    max_expansions: _PositiveInt | None = None
    max_time_s: _Positive | None = None
    field_memory_mb: Annotated[float, Field(ge=0, le=1_000_000, allow_inf_nan=False)] | None = None
    landmarks: Annotated[int, Field(ge=0, le=64)] | None = None
    mode: Literal["grid", "roads"] | None = None
    drivable: bool | None = None

    @model_validator(mode="after")
    def _plannable(self) -> Self:
        PlannerDefaults(**self.model_dump(exclude_unset=True))  # InvalidOptions is a ValueError
        return self


_XY = Annotated[list[float], Field(min_length=2, max_length=2)]
"""A world point ``[x, y]`` in metres."""


class _RoadEntry(_Table):
    """A ``[[roads.road]]`` entry: :class:`~planner.roads.Road` fields; defaults are its own."""

    name: Annotated[str, _valid_id("road name")]
    points: Annotated[list[_XY], Field(min_length=2)]
    width_m: _Positive = 20.0
    lanes: Literal[1, 2] = 2
    speed_limit_kph: _Positive = 45.0
    one_way: bool = False

    def road(self) -> Road:
        return Road(self.name, tuple((x, y) for x, y in self.points), width_m=self.width_m,
                    lanes=self.lanes, speed_limit_kph=self.speed_limit_kph,
                    one_way=self.one_way)


class _ZoneEntry(_Table):
    """A ``[[roads.zone]]`` entry: a :class:`~planner.roads.FreeZone`, a simple polygon."""

    name: Annotated[str, _valid_id("zone name")]
    polygon: Annotated[list[_XY], Field(min_length=3)]
    speed_limit_kph: _Positive | None = None

    @model_validator(mode="after")
    def _simple(self) -> Self:
        if not shapely.Polygon(self.polygon).is_valid:
            raise InvalidOptions("the polygon crosses itself or has no area; list its corners "
                                 "in order around it", field="polygon")
        return self

    def zone(self) -> FreeZone:
        return FreeZone(self.name, tuple((x, y) for x, y in self.polygon),
                        speed_limit_kph=self.speed_limit_kph)


class _Roads(_Table):
    """``[roads]``: the off-road rule, the built-in layer or not, and more roads and zones."""

    off_road: Literal["forbid", "slow"] = "forbid"
    off_road_speed_kph: _Positive = 10.0
    builtin: bool = False
    road: list[_RoadEntry] = []
    zone: list[_ZoneEntry] = []

    @model_validator(mode="after")
    def _unique_names(self) -> Self:
        seen: dict[str, str] = {}
        groups: tuple[tuple[str, Sequence[_RoadEntry | _ZoneEntry]], ...] = (
            ("road", self.road), ("zone", self.zone))
        for key, items in groups:
            for i, item in enumerate(items):
                where = f"{key}[{i}]"
                if item.name in seen:
                    raise InvalidOptions(f"name {item.name!r} is taken by roads.{seen[item.name]}",
                                         field=f"{where}.name")
                seen[item.name] = where
        return self


class _Traffic(_Table):
    """``[traffic]``: :class:`~dispatcher.traffic.TrafficRules` fields, and ``enabled``."""

    enabled: bool = True
    following_m: _Positive = 50.0
    truck_length_m: _Positive = 15.0
    horizon_m: _Positive = 200.0
    loaded_priority_s: Annotated[float, Field(ge=0, le=3600, allow_inf_nan=False)] = 60.0
    junction_margin_m: _Positive = 5.0

    def rules(self) -> TrafficRules | None:
        return TrafficRules(**self.model_dump(exclude={"enabled"})) if self.enabled else None


class _SiteFile(_Table):
    """A site file; what needs the terrain (bounds, locations, profiles in use) is checked later."""

    name: Annotated[str, _valid_id("site name")] | None = None
    terrain: _TerrainSource
    locations: dict[Annotated[str, _valid_id("location name")],
                    Annotated[list[int], Field(min_length=2, max_length=2)]] = {}
    truck: _Truck = _Truck()
    profiles: dict[Annotated[str, AfterValidator(_profile_name)], _Profile] = {}
    fleet: Annotated[Annotated[list[_FleetEntry], Tag("array")]
                     | Annotated[_NumberedFleet, Tag("table")],
                     _either("[[fleet]] entries or a [fleet] table")] = []
    planner: _Planner = _Planner()
    shift: dict[str, Any] = {}
    roads: _Roads | None = None
    traffic: _Traffic | None = None

    @field_validator("profiles")
    @classmethod
    def _load_states(cls, profiles: dict[str, _Profile]) -> dict[str, _Profile]:
        for name in ("loaded", "empty"):
            if name in profiles and profiles[name].loaded not in (None, name == "loaded"):
                raise ValueError(f"profile {name!r} must have loaded = "
                                 f"{str(name == 'loaded').lower()}")
        return profiles


# -- reading a site file -------------------------------------------------------------------
def load_site(path_or_name: str | os.PathLike[str]) -> Site:
    """A site from a TOML file, or the built-in site of that name.

    Parameters
    ----------
    path_or_name
        A path to a ``.toml`` site file (see the module docstring), or the name
        of a built-in site (``demo``, ``pit``). A string is a path if it ends in
        ``.toml``, contains a path separator or names an existing file.

    Raises
    ------
    SiteError
        For anything unusable: a missing or malformed file, an unknown table or
        key, a value of the wrong type or out of range, a terrain file that
        cannot be loaded (the :class:`~planner.errors.TerrainError` is
        chained), an unknown location or profile. The message starts with
        ``site file <path>:``, names the key as a dotted path
        (``fleet[2].profile``, ``planner.alpha``) and says what it takes.

    Notes
    -----
    Only the first problem is described, followed by ``(and N more problems)``
    when the file has several; the chained ``pydantic.ValidationError`` lists
    them all. ``fleet[i]`` counts from 0.
    """
    text = os.fspath(path_or_name)
    p = Path(text)
    is_path = (isinstance(path_or_name, os.PathLike) or p.suffix.lower() == ".toml"
               or os.sep in text or "/" in text or p.is_file())
    if not is_path:
        if text in SITES:
            return builtin_site(text)
        if text == STRESS_SITE:
            return stress_site()
        raise SiteError(f"unknown site {text!r}: not a built-in site "
                        f"({', '.join(sorted([*SITES, STRESS_SITE]))}) and not a .toml "
                        f"site file")
    data = _read_toml(p)
    try:
        spec = _SiteFile.model_validate(data)
    except ValidationError as exc:
        raise _invalid(p, exc, data) from exc
    return _site(p, spec)


def _error(path: Path, where: str, problem: str) -> SiteError:
    return SiteError(f"site file {path}: {where + ': ' if where else ''}{problem}")


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise _error(path, "", "no such file; check the path") from None
    except IsADirectoryError:
        raise _error(path, "", "is a directory, not a site file") from None
    except OSError as exc:
        raise _error(path, "", f"cannot be read: {exc.strerror or exc}") from exc
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise _error(path, "", f"not UTF-8 text (byte {exc.start})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise _error(path, "", f"not valid TOML: {exc}") from exc


_PROBLEMS = {"missing": "required but missing", "model_type": "should be a table",
             "dict_type": "should be a table", "string_too_short": "should not be empty",
             "too_short": "should have {min_length} items",
             "too_long": "should have {max_length} items"}
"""Problems worded for a site file, by pydantic error type (the rest keep pydantic's words)."""


def _invalid(path: Path, exc: ValidationError, data: dict[str, Any]) -> SiteError:
    """``exc``'s first problem, at its dotted key in ``data``, and how many more there are."""
    errors = exc.errors(include_url=False)
    e, ctx = errors[0], errors[0].get("ctx", {})
    where, node = "", data
    for part in e["loc"]:  # keys and indices of the file; not union tags or "[key]"
        if (isinstance(node, dict) and part in node) or (isinstance(node, list)
                                                         and isinstance(part, int)):
            where, node = where + (f"[{part}]" if isinstance(part, int) else f".{part}"), node[part]
    cause = ctx.get("error")
    if e["type"] == "missing":
        where += f".{e['loc'][-1]}"
    elif isinstance(cause, PlannerError) and cause.field:
        where += f".{cause.field}"
    problem = _PROBLEMS[e["type"]].format(**ctx) if e["type"] in _PROBLEMS else e["msg"]
    problem = problem.removeprefix("Value error, ").removeprefix("Input ")
    if e["type"] not in ("missing", "value_error"):
        problem += f", got {reprlib.repr(e['input'])}"
    more = len(errors) - 1
    return _error(path, where.lstrip("."), problem + (
        f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""))


def _site(path: Path, spec: _SiteFile) -> Site:
    """The site of a validated file: its terrain loaded, locations and profiles checked on it."""
    name, src = spec.name or path.stem, spec.terrain
    form = "builtin" if src.builtin else "file" if src.file else "synthetic"
    pit = None
    try:
        if src.builtin:
            terrain = builtin_terrain(src.builtin)
        elif src.file:
            terrain = load_terrain(path.parent / src.file, cell_size=src.cell_size)
        else:
            kwargs = src.synthetic.model_dump(exclude_unset=True) if src.synthetic else {}
            pit = build_open_pit(**kwargs, name=name)
            terrain = pit.terrain
    except PlannerError as exc:
        raise _error(path, f"terrain.{form}", exc.message) from exc
    base = terrain
    cells = {k: (c, r) for k, (c, r) in spec.locations.items()}
    for k, (c, r) in cells.items():
        if not terrain.in_bounds(c, r):
            raise _error(path, f"locations.{k}", f"cell ({c}, {r}) is outside the grid: columns"
                         f" 0..{terrain.cols - 1}, rows 0..{terrain.rows - 1}")
    if any(terrain.locations.get(k) != cell for k, cell in cells.items()):
        terrain = terrain.replace(locations={**terrain.locations, **cells})
    layer = _road_layer(path, spec.roads, src, pit)
    if layer.empty:
        pass  # no road network: the terrain as loaded
    elif src.builtin and terrain is base and layer == builtin_roads(src.builtin):
        terrain = _builtin_terrain_with_roads(src.builtin)  # the built-in site's own object
    else:
        try:
            terrain = apply_roads(terrain, layer)
        except PlannerError as exc:
            raise _error(path, "roads", exc.message) from exc

    truck = spec.truck.model_dump(exclude_unset=True)
    profiles = {n: VehicleProfile(**{"loaded": n != "empty", **truck,
                                     **p.model_dump(exclude_unset=True)}, name=n)
                for n, p in spec.profiles.items()}
    profiles.setdefault("loaded", VehicleProfile(**truck))
    profiles.setdefault("empty", profiles["loaded"].empty())
    for n in [n for n in profiles if n not in ("loaded", "empty") and not n.endswith("-empty")]:
        profiles.setdefault(f"{n}-empty", replace(profiles[n], loaded=False, name=f"{n}-empty"))

    def payload_t(trucks: _Trucks, where: str) -> float:
        loaded = _truck_profiles(trucks.profile)[1]
        if loaded not in profiles:
            raise _error(path, f"{where}.profile", f"unknown profile {trucks.profile!r}; the site "
                                                   f"has: {DEFAULT_PROFILE}, "
                                                   f"{', '.join(sorted(profiles))}")
        return (trucks.payload_t if trucks.payload_t is not None
                else profiles[loaded].payload_kg / 1000.0)

    if isinstance(spec.fleet, list):
        fleet = tuple(TruckSpec(t.truck_id, t.start, payload_t(t, f"fleet[{i}]"), t.profile)
                      for i, t in enumerate(spec.fleet))
    else:
        f, payload = spec.fleet, payload_t(spec.fleet, "fleet")
        fleet = tuple(TruckSpec(f"{f.prefix}{i}", f.start, payload, f.profile)
                      for i in range(f.first, f.first + f.count))
    try:
        return Site(name=name, terrain=terrain, profiles=profiles, fleet=fleet,
                    planner=PlannerDefaults(**spec.planner.model_dump(exclude_unset=True)),
                    shift=spec.shift, roads=layer,
                    traffic=spec.traffic.rules() if spec.traffic is not None else None)
    except SiteError as exc:
        raise _error(path, "", str(exc)) from None


def _road_layer(path: Path, spec: _Roads | None, src: _TerrainSource,
                pit: OpenPit | None) -> RoadLayer:
    """The road layer of a ``[roads]`` table: the built-in one if asked, plus those listed."""
    if spec is None:
        return RoadLayer()
    roads: tuple[Road, ...] = ()
    zones: tuple[FreeZone, ...] = ()
    if spec.builtin:
        try:
            if src.builtin:
                own = builtin_roads(src.builtin)
            elif pit is not None:
                own = pit_roads(pit)
            else:
                raise _error(path, "roads.builtin", "the built-in road layer is the synthetic "
                             "pit's; it needs [terrain] builtin or [terrain.synthetic], not a "
                             "terrain file")
        except PlannerError as exc:
            raise _error(path, "roads.builtin", exc.message) from exc
        roads, zones = own.roads, own.zones
        groups: tuple[tuple[str, Sequence[_RoadEntry | _ZoneEntry]], ...] = (
            ("road", spec.road), ("zone", spec.zone))
        for key, items in groups:
            for i, item in enumerate(items):
                if item.name in own.names:
                    raise _error(path, f"roads.{key}[{i}].name", f"name {item.name!r} is taken "
                                 f"by the built-in road layer")
    try:
        return RoadLayer(roads=roads + tuple(r.road() for r in spec.road),
                         zones=zones + tuple(z.zone() for z in spec.zone),
                         off_road=spec.off_road, off_road_speed_kph=spec.off_road_speed_kph)
    except PlannerError as exc:  # pragma: no cover - the models check all of it
        raise _error(path, "roads", exc.message) from exc
