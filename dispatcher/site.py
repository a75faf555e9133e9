"""A mine site: terrain, vehicle profiles, fleet and planner defaults, from TOML or built in.

``builtin_site("demo")`` needs no file; :func:`load_site` reads a site file
(``deploy/sites/demo.toml`` is the demo written out). Errors::

    SiteError (ValueError)     a site file or a Site is unusable; the message starts
                               with the file and names the key
    BadRequest (dispatcher.errors)   Site.profile / Site.truck with an unknown name
    UnknownLocation, OutOfBounds (planner.errors)
                               Site.resolve with a point the terrain does not have

The site file
-------------
Every table but ``[terrain]`` is optional. Unknown tables and keys are
errors, so a typo never passes silently::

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

    [truck]                        # the site's default truck: VehicleProfile fields
    payload_kg = 220000.0          # (empty_mass_kg, payload_kg, power_w, efficiency,
    grade_limit = 0.15             #  rolling_resistance, top_speed_mps, grade_limit)

    [profiles.small]               # more profiles: VehicleProfile fields over [truck],
    payload_kg = 90000.0           # plus `loaded` (default true)

    [[fleet]]                      # one entry per truck ...
    truck_id = "truck-1"
    start = "park"                 # a location name
    payload_t = 220.0              # default: the truck's payload_kg / 1000
    profile = "default"            # "default" or a profile name

    # [fleet]                      # ... or a numbered fleet
    # count = 12                   # ids prefix + 1 .. prefix + count
    # prefix = "truck-"
    # start = "park"
    # payload_t = 220.0
    # profile = "default"

    [planner]                      # defaults for requests that leave them out
    algorithm = "improved"         # astar | bidirectional | improved | exact
    # alpha = 0.5                  # a number in [0, 1] or "dynamic"; unset = the algorithm's
    heuristic = "eq7"              # eq7 | elevation
    # max_expansions = 2000000     # unset: max(2,000,000, 2 x the terrain's cells)
    max_time_s = 2.0

    [shift]                        # kept raw for the shift simulation (fleet_sim)

Profiles: ``loaded`` is ``[profiles.loaded]`` if given, else ``[truck]``
laden; ``empty`` is ``[profiles.empty]`` if given, else ``loaded`` without its
payload. A truck with ``profile = "default"`` drives ``empty`` to the loading
point and hauls ``loaded``; one with ``profile = "P"`` drives ``P-empty`` and
``P`` (``P-empty`` is derived from ``P`` unless the file defines it). Fields
a ``[profiles.*]`` table leaves out come from ``[truck]``, whose own defaults
are :class:`~planner.vehicle.VehicleProfile`'s.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from dispatcher.errors import BadRequest
from dispatcher.protocol import check_id
from planner.errors import PlannerError
from planner.loaders import load_terrain
from planner.search import ALGORITHMS, HEURISTICS, PlanOptions
from planner.synthetic import SITES, build_open_pit, builtin_terrain
from planner.terrain import Cell, Terrain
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
MIN_EXPANSION_BUDGET = 2_000_000  # the least default search budget, in expansions
"""``TruckSpec.profile`` of a truck that uses the site's ``loaded`` / ``empty`` profiles."""

_DEMO_FLEET = 12
_DEMO_START = "park"
_DEMO_PAYLOAD_T = 220.0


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
                max_time_s: float | None = None) -> PlanOptions:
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
            max_time_s=max_time_s if max_time_s is not None else self.max_time_s)


@dataclass(frozen=True, eq=False)
class Site:
    """A mine site: its terrain, vehicle profiles, fleet and planner defaults.

    Parameters
    ----------
    name
        Site id (the ``{site}`` chunk of key expressions).
    terrain
        The initial terrain snapshot; updates make new ones (the service holds
        the current one).
    profiles
        ``name -> VehicleProfile``; must hold ``loaded`` and ``empty``. Each
        profile is stored renamed to its key.
    fleet
        The trucks, ids unique, each starting at a location of the terrain.
    planner
        Defaults for requests that leave options out.
    shift
        Raw ``[shift]`` table for the shift simulation; read-only.

    Raises
    ------
    SiteError
        For a missing ``loaded``/``empty`` profile, a bad id, a duplicate
        truck, a truck starting at an unknown location or using an unknown
        profile.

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

    def __post_init__(self) -> None:
        _check_id(self.name, "site name")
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
def builtin_site(name: str = "demo") -> Site:
    """The built-in site ``name``: ``demo`` is the synthetic pit with trucks truck-1..truck-12.

    Its profiles are :class:`VehicleProfile` defaults (``loaded``) and their
    ``empty()``; every truck starts at ``park`` with 220 t.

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
                  for i in range(1, _DEMO_FLEET + 1))
    return Site(name=name, terrain=builtin_terrain(name),
                profiles={"loaded": loaded, "empty": loaded.empty()}, fleet=fleet)


# -- site files ----------------------------------------------------------------------------
_PROFILE_FIELDS = tuple(f.name for f in fields(VehicleProfile) if f.name not in ("name", "loaded"))
_SYNTHETIC_KEYS = ("size", "cell_size", "seed", "bench_height_m", "ramp_grade", "ramp_width_m",
                   "face_angle_deg", "obstacles", "grade_limit")
_TOP_KEYS = ("name", "terrain", "locations", "truck", "profiles", "fleet", "planner", "shift")
_FLEET_ENTRY_KEYS = ("truck_id", "start", "payload_t", "profile")
_FLEET_TABLE_KEYS = ("count", "prefix", "first", "start", "payload_t", "profile")
_PLANNER_KEYS = tuple(f.name for f in fields(PlannerDefaults))


def load_site(path_or_name: str | os.PathLike[str]) -> Site:
    """A site from a TOML file, or the built-in site of that name.

    Parameters
    ----------
    path_or_name
        A path to a ``.toml`` site file (see the module docstring), or the name
        of a built-in site (``demo``). A string is a path if it ends in
        ``.toml``, contains a path separator or names an existing file.

    Raises
    ------
    SiteError
        For anything unusable: a missing or malformed file, an unknown table or
        key, a value of the wrong type, a terrain file that cannot be loaded (the
        :class:`~planner.errors.TerrainError` is chained), an unknown location
        or profile. The message starts with the file's path and names the key.
    """
    text = os.fspath(path_or_name)
    p = Path(text)
    is_path = (isinstance(path_or_name, os.PathLike) or p.suffix.lower() == ".toml"
               or os.sep in text or "/" in text or p.is_file())
    if not is_path:
        if text in SITES:
            return builtin_site(text)
        raise SiteError(f"unknown site {text!r}: not a built-in site "
                        f"({', '.join(sorted(SITES))}) and not a .toml site file")
    return _SiteFile(p).load()


class _SiteFile:
    """One site file being read; every error names the file."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def err(self, where: str, problem: str) -> SiteError:
        return SiteError(f"{self.path}: {where}: {problem}" if where else f"{self.path}: {problem}")

    # -- generic checks -------------------------------------------------------------------
    def table(self, data: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
        v = data.get(key, {})
        if not isinstance(v, dict):
            raise self.err(where, f"must be a table, got {_kind(v)}")
        return v

    def only(self, data: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
        unknown = [k for k in data if k not in allowed]
        if unknown:
            raise self.err(where, f"unknown key {unknown[0]!r}; allowed: {', '.join(allowed)}")

    def number(self, v: object, where: str, *, integer: bool = False) -> float:
        ok = isinstance(v, int) if integer else isinstance(v, int | float)
        if isinstance(v, bool) or not ok or not math.isfinite(v):  # type: ignore[arg-type]
            raise self.err(where, f"must be {'a whole number' if integer else 'a number'}, "
                                  f"got {v!r}")
        return v  # type: ignore[return-value]

    def string(self, v: object, where: str) -> str:
        if not isinstance(v, str) or not v:
            raise self.err(where, f"must be a non-empty string, got {v!r}")
        return v

    # -- the file -------------------------------------------------------------------------
    def load(self) -> Site:
        data = self.read()
        self.only(data, _TOP_KEYS, "top level")
        name = self.string(data.get("name", self.path.stem), "name")
        try:
            check_id(name, "site name")
        except ValueError as exc:
            raise self.err("name", str(exc)) from None
        terrain = self.terrain(self.table(data, "terrain", "[terrain]"), name)
        terrain = self.locations(terrain, self.table(data, "locations", "[locations]"))
        truck = self.profile_values(self.table(data, "truck", "[truck]"), "[truck]",
                                    allow_loaded=False)
        profiles = self.profiles(truck, self.table(data, "profiles", "[profiles]"))
        fleet = self.fleet(data.get("fleet", []), profiles)
        planner = self.planner(self.table(data, "planner", "[planner]"))
        shift = self.table(data, "shift", "[shift]")
        try:
            return Site(name=name, terrain=terrain, profiles=profiles, fleet=fleet,
                        planner=planner, shift=shift)
        except SiteError as exc:
            raise self.err("", str(exc)) from None

    def read(self) -> dict[str, Any]:
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            raise self.err("", "no such site file; check the path") from None
        except IsADirectoryError:
            raise self.err("", "is a directory, not a site file") from None
        except OSError as exc:
            raise self.err("", f"cannot be read: {exc.strerror or exc}") from exc
        try:
            return tomllib.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise self.err("", f"not UTF-8 text (byte {exc.start})") from exc
        except tomllib.TOMLDecodeError as exc:
            raise self.err("", f"not valid TOML: {exc}") from exc

    def terrain(self, spec: dict[str, Any], site_name: str) -> Terrain:
        forms = [k for k in ("builtin", "file", "synthetic") if k in spec]
        if len(forms) != 1:
            raise self.err("[terrain]", "give exactly one of 'builtin', 'file' or a "
                                        "[terrain.synthetic] table"
                                        + (f" (found {', '.join(forms)})" if forms else ""))
        form = forms[0]
        self.only(spec, ("file", "cell_size") if form == "file" else (form,), "[terrain]")
        try:
            if form == "builtin":
                name = self.string(spec["builtin"], "[terrain] builtin")
                if name not in SITES:
                    raise self.err("[terrain] builtin", f"unknown built-in terrain {name!r}; "
                                   f"built-in: {', '.join(sorted(SITES))}")
                return builtin_terrain(name)
            if form == "file":
                rel = Path(self.string(spec["file"], "[terrain] file"))
                cell = spec.get("cell_size")
                if cell is not None:
                    cell = self.number(cell, "[terrain] cell_size")
                target = rel if rel.is_absolute() else self.path.parent / rel
                return load_terrain(target, cell_size=cell)
            syn = self.table(spec, "synthetic", "[terrain.synthetic]")
            self.only(syn, _SYNTHETIC_KEYS, "[terrain.synthetic]")
            kwargs: dict[str, Any] = {}
            for k, v in syn.items():
                if k == "size" and isinstance(v, list):
                    if len(v) != 2:
                        raise self.err("[terrain.synthetic] size",
                                       f"is n or [rows, cols], got {v!r}")
                    kwargs[k] = tuple(int(self.number(x, "[terrain.synthetic] size",
                                                      integer=True)) for x in v)
                else:
                    kwargs[k] = self.number(v, f"[terrain.synthetic] {k}",
                                            integer=k in ("size", "seed", "obstacles"))
            return build_open_pit(**kwargs, name=site_name).terrain
        except PlannerError as exc:
            raise self.err(f"[terrain] {form}", exc.message) from exc

    def locations(self, terrain: Terrain, locs: dict[str, Any]) -> Terrain:
        if not locs:
            return terrain
        merged: dict[str, Cell] = dict(terrain.locations)
        for k, v in locs.items():
            where = f"[locations] {k}"
            try:
                check_id(k, "location name")
            except ValueError as exc:
                raise self.err(where, str(exc)) from None
            if not (isinstance(v, list) and len(v) == 2):
                raise self.err(where, f"must be [col, row], got {v!r}")
            c, r = (int(self.number(x, where, integer=True)) for x in v)
            if not terrain.in_bounds(c, r):
                raise self.err(where, f"cell ({c}, {r}) is outside the grid: columns "
                                      f"0..{terrain.cols - 1}, rows 0..{terrain.rows - 1}")
            merged[k] = (c, r)
        if merged == dict(terrain.locations):
            return terrain  # same content, same version (and the cached derived arrays)
        return terrain.replace(locations=merged)

    def profile_values(self, table: dict[str, Any], where: str, *,
                       allow_loaded: bool) -> dict[str, Any]:
        allowed = _PROFILE_FIELDS + (("loaded",) if allow_loaded else ())
        self.only(table, allowed, where)
        out: dict[str, Any] = {}
        for k, v in table.items():
            if k == "loaded":
                if not isinstance(v, bool):
                    raise self.err(f"{where} loaded", f"must be true or false, got {v!r}")
                out[k] = v
            else:
                out[k] = float(self.number(v, f"{where} {k}"))
        return out

    def make_profile(self, values: dict[str, Any], where: str) -> VehicleProfile:
        try:
            return VehicleProfile(**values)
        except PlannerError as exc:
            key = f" {exc.field}" if exc.field else ""
            raise self.err(f"{where}{key}", exc.message) from exc

    def profiles(self, truck: dict[str, Any],
                 tables: dict[str, Any]) -> dict[str, VehicleProfile]:
        out: dict[str, VehicleProfile] = {}
        for name, table in tables.items():
            where = f"[profiles.{name}]"
            try:
                check_id(name, "profile name")
            except ValueError as exc:
                raise self.err(where, str(exc)) from None
            if name == DEFAULT_PROFILE:
                raise self.err(where, f"{DEFAULT_PROFILE!r} names the loaded/empty pair; "
                                      f"define [profiles.loaded] or [truck] instead")
            if not isinstance(table, dict):
                raise self.err(where, f"must be a table, got {_kind(table)}")
            values = {**truck, **self.profile_values(table, where, allow_loaded=True)}
            state = values.setdefault("loaded", name != "empty")
            if name in ("loaded", "empty") and state != (name == "loaded"):
                raise self.err(f"{where} loaded", f"profile {name!r} must have "
                                                  f"loaded = {str(name == 'loaded').lower()}")
            out[name] = self.make_profile({**values, "name": name}, where)
        if "loaded" not in out:
            out["loaded"] = self.make_profile(truck, "[truck]").laden()
        if "empty" not in out:
            out["empty"] = out["loaded"].empty()
        for name in [n for n in out if n not in ("loaded", "empty")]:
            if not name.endswith("-empty") and f"{name}-empty" not in out:
                out[f"{name}-empty"] = replace(out[name], loaded=False, name=f"{name}-empty")
        return out

    def fleet(self, spec: object, profiles: dict[str, VehicleProfile]) -> tuple[TruckSpec, ...]:
        def default_payload(profile: str, where: str) -> float:
            _, loaded = _truck_profiles(profile)
            if loaded not in profiles:
                raise self.err(f"{where} profile", f"unknown profile {profile!r}; the site has:"
                                                   f" {DEFAULT_PROFILE}, "
                                                   f"{', '.join(sorted(profiles))}")
            return profiles[loaded].payload_kg / 1000.0

        if isinstance(spec, list):
            trucks = []
            for i, entry in enumerate(spec):
                where = f"[[fleet]] #{i + 1}"
                if not isinstance(entry, dict):
                    raise self.err(where, f"must be a table, got {_kind(entry)}")
                self.only(entry, _FLEET_ENTRY_KEYS, where)
                for k in ("truck_id", "start"):
                    if k not in entry:
                        raise self.err(where, f"needs {k!r}")
                tid = self.string(entry["truck_id"], f"{where} truck_id")
                start = self.string(entry["start"], f"{where} start")
                profile = self.string(entry.get("profile", DEFAULT_PROFILE), f"{where} profile")
                payload = entry.get("payload_t")
                payload = (default_payload(profile, where) if payload is None
                           else float(self.number(payload, f"{where} payload_t")))
                trucks.append(TruckSpec(tid, start, payload, profile))
            return tuple(trucks)
        if isinstance(spec, dict):
            where = "[fleet]"
            self.only(spec, _FLEET_TABLE_KEYS, where)
            for k in ("count", "start"):
                if k not in spec:
                    raise self.err(where, f"needs {k!r} (or use [[fleet]] entries)")
            count = int(self.number(spec["count"], f"{where} count", integer=True))
            first = int(self.number(spec.get("first", 1), f"{where} first", integer=True))
            if count < 0 or first < 0:
                raise self.err(where, f"count and first must be >= 0, got {count}, {first}")
            prefix = self.string(spec.get("prefix", "truck-"), f"{where} prefix")
            start = self.string(spec["start"], f"{where} start")
            profile = self.string(spec.get("profile", DEFAULT_PROFILE), f"{where} profile")
            payload = spec.get("payload_t")
            payload = (default_payload(profile, where) if payload is None
                       else float(self.number(payload, f"{where} payload_t")))
            return tuple(TruckSpec(f"{prefix}{i}", start, payload, profile)
                         for i in range(first, first + count))
        raise self.err("fleet", f"must be [[fleet]] entries or a [fleet] table, got {_kind(spec)}")

    def planner(self, table: dict[str, Any]) -> PlannerDefaults:
        self.only(table, _PLANNER_KEYS, "[planner]")
        values: dict[str, Any] = {}
        for k, v in table.items():
            where = f"[planner] {k}"
            if k in ("algorithm", "heuristic"):
                choices = ALGORITHMS if k == "algorithm" else HEURISTICS
                if v not in choices:
                    raise self.err(where, f"must be one of {', '.join(choices)}, got {v!r}")
                values[k] = v
            elif k == "alpha":
                values[k] = v if v == "dynamic" else float(self.number(v, where))
            elif k == "max_expansions":
                values[k] = int(self.number(v, where, integer=True))
            else:
                values[k] = float(self.number(v, where))
        try:
            return PlannerDefaults(**values)
        except PlannerError as exc:
            key = f" {exc.field}" if exc.field else ""
            raise self.err(f"[planner]{key}", exc.message) from exc


def _kind(v: object) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean"}.get(
        type(v), type(v).__name__)
