"""What a simulation is set up with: trucks, stations (shovels, dumps) and the shift plan.

Immutable set-up objects; the simulation is a function of them, a seed and the
dispatcher's answers. Nothing here imports the dispatcher service: the caller
(CLI, tests) turns a site into these objects, e.g. with :func:`trucks_from_site`.

The ``[shift]`` table of a site file (kept raw by ``dispatcher.site``) reads::

    [shift]
    mode = "named"                 # "named": mine control names the truck of each
                                   # HaulTask; "dispatcher": truck_id left out
    state_period_s = 5.0           # TruckState every this many sim seconds
    [[shift.feed]]                 # which shovel feeds which destination
    shovel = "shovel-1"
    destination = "crusher"
    target_t = 20000.0             # optional: stop sending trucks here past it
    [shift.shovels.shovel-1]       # optional per station; defaults below
    bucket_t = 40.0                # load time = ceil(payload / bucket) * cycle_s ...
    cycle_s = 30.0
    # load_s = 180.0               # ... or a fixed load time
    jitter = 0.1                   # optional: time x uniform(1 - j, 1 + j), seeded
    [shift.dumps.crusher]
    dump_s = 60.0
    jitter = 0.0

With no ``feed`` the plan is :data:`DEMO_FEED` when the site has those
locations (the built-in demo pit).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from planner.vehicle import VehicleProfile

__all__ = [
    "DEMO_FEED",
    "Feed",
    "ShiftPlan",
    "StationSpec",
    "TruckSpec",
    "trucks_from_site",
]

DEMO_FEED = (("shovel-1", "crusher"), ("shovel-2", "crusher"), ("shovel-3", "dump-1"))
"""Default feeds for a site with the demo pit's locations."""


@dataclass(frozen=True)
class TruckSpec:
    """One simulated truck: id, its two load states, payload and start point (world m)."""

    truck_id: str
    start: tuple[float, float, float]
    payload_t: float
    loaded: VehicleProfile = field(default_factory=lambda: VehicleProfile().laden())
    empty: VehicleProfile = field(default_factory=lambda: VehicleProfile().empty())

    def profile(self, loaded: bool) -> VehicleProfile:
        return self.loaded if loaded else self.empty


@dataclass(frozen=True)
class StationSpec:
    """A shovel (loads) or a dump/crusher (dumps): one truck at a time.

    ``fixed_s`` set: that service time. Otherwise (shovels) ``ceil(payload /
    bucket_t) * cycle_s``. ``jitter`` j > 0 multiplies the time by a seeded
    ``uniform(1 - j, 1 + j)``.
    """

    name: str
    kind: Literal["shovel", "dump"]
    fixed_s: float | None = None
    bucket_t: float = 40.0
    cycle_s: float = 30.0
    jitter: float = 0.0

    def __post_init__(self) -> None:
        for k in ("bucket_t", "cycle_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"station {self.name}: {k} must be > 0, got {v!r}")
        if self.fixed_s is not None and not (math.isfinite(self.fixed_s) and self.fixed_s >= 0):
            raise ValueError(f"station {self.name}: fixed time must be >= 0, got {self.fixed_s!r}")
        if not (0 <= self.jitter < 1):
            raise ValueError(f"station {self.name}: jitter must be in [0, 1), got {self.jitter!r}")

    def base_time_s(self, payload_t: float) -> float:
        if self.fixed_s is not None:
            return self.fixed_s
        return math.ceil(payload_t / self.bucket_t - 1e-9) * self.cycle_s

    def service_time_s(self, payload_t: float, rng: np.random.Generator) -> float:
        """Load or dump time; draws from ``rng`` only when ``jitter > 0``."""
        base = self.base_time_s(payload_t)
        if self.jitter > 0:
            base *= float(rng.uniform(1.0 - self.jitter, 1.0 + self.jitter))
        return base


@dataclass(frozen=True)
class Feed:
    """A shovel feeding a destination, up to ``target_t`` tonnes (None: no target)."""

    shovel: str
    destination: str
    target_t: float | None = None


@dataclass(frozen=True)
class ShiftPlan:
    """Feeds, station specs and how mine control issues tasks."""

    feeds: tuple[Feed, ...]
    stations: Mapping[str, StationSpec] = field(default_factory=dict)
    mode: Literal["named", "dispatcher"] = "named"
    state_period_s: float = 5.0
    retry_s: float = 60.0

    def __post_init__(self) -> None:
        if not self.feeds:
            raise ValueError("a shift plan needs at least one feed (shovel -> destination)")
        if self.mode not in ("named", "dispatcher"):
            raise ValueError(f"shift mode must be 'named' or 'dispatcher', got {self.mode!r}")
        if not (self.state_period_s > 0 and self.retry_s > 0):
            raise ValueError("state_period_s and retry_s must be > 0")

    def station(self, name: str, kind: Literal["shovel", "dump"]) -> StationSpec:
        spec = self.stations.get(name)
        if spec is None:
            return StationSpec(name, kind, fixed_s=None if kind == "shovel" else 60.0)
        return spec

    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any], locations: Sequence[str] = ()) -> ShiftPlan:
        """Read a site's raw ``[shift]`` table (see the module docstring).

        Raises
        ------
        ValueError
            For an unknown key, a missing location or a bad value (the message names it).
        """
        raw = dict(raw)
        allowed = {"mode", "state_period_s", "retry_s", "feed", "shovels", "dumps"}
        unknown = sorted(set(raw) - allowed)
        if unknown:
            raise ValueError(f"[shift]: unknown key {unknown[0]!r}; allowed: "
                             f"{', '.join(sorted(allowed))}")
        feeds_raw = raw.get("feed") or []
        if not feeds_raw and all(n in locations for pair in DEMO_FEED for n in pair):
            feeds_raw = [{"shovel": s, "destination": d} for s, d in DEMO_FEED]
        feeds = []
        for i, f in enumerate(feeds_raw):
            extra = sorted(set(f) - {"shovel", "destination", "target_t"})
            if extra:
                raise ValueError(f"[shift.feed] #{i + 1}: unknown key {extra[0]!r}")
            feed = Feed(str(f["shovel"]), str(f["destination"]),
                        None if f.get("target_t") is None else float(f["target_t"]))
            for name in (feed.shovel, feed.destination):
                if locations and name not in locations:
                    raise ValueError(f"[shift.feed] #{i + 1}: unknown location {name!r}")
            feeds.append(feed)
        stations: dict[str, StationSpec] = {}
        for table, kind in (("shovels", "shovel"), ("dumps", "dump")):
            for name, spec in dict(raw.get(table) or {}).items():
                spec = dict(spec)
                keys = {"load_s", "bucket_t", "cycle_s", "jitter"} if kind == "shovel" \
                    else {"dump_s", "jitter"}
                extra = sorted(set(spec) - keys)
                if extra:
                    raise ValueError(f"[shift.{table}.{name}]: unknown key {extra[0]!r}")
                fixed = spec.get("load_s" if kind == "shovel" else "dump_s",
                                 None if kind == "shovel" else 60.0)
                stations[name] = StationSpec(
                    name, kind,  # type: ignore[arg-type]
                    fixed_s=None if fixed is None else float(fixed),
                    bucket_t=float(spec.get("bucket_t", 40.0)),
                    cycle_s=float(spec.get("cycle_s", 30.0)),
                    jitter=float(spec.get("jitter", 0.0)))
        return cls(feeds=tuple(feeds), stations=stations,
                   mode=raw.get("mode", "named"),
                   state_period_s=float(raw.get("state_period_s", 5.0)),
                   retry_s=float(raw.get("retry_s", 60.0)))


class _TruckEntry(Protocol):
    truck_id: str
    start: str
    payload_t: float


class TerrainLike(Protocol):
    """What fleet_sim reads of a ``planner.terrain.Terrain`` (duck-typed: fleet_sim does not
    import the planner's terrain)."""

    def cell_of_location(self, name: str, *, field: str | None = None) -> tuple[int, int]: ...

    def world(self, col: int, row: int) -> tuple[float, float, float]: ...


class SiteLike(Protocol):
    """What :func:`trucks_from_site` reads of a ``dispatcher.site.Site`` (duck-typed)."""

    @property
    def terrain(self) -> TerrainLike: ...

    @property
    def fleet(self) -> Sequence[_TruckEntry]: ...

    def profile_for(self, truck_id: str, *, loaded: bool) -> VehicleProfile: ...


def trucks_from_site(site: SiteLike, count: int | None = None) -> tuple[TruckSpec, ...]:
    """The first ``count`` trucks of a site's fleet (all by default), at their start cells."""
    fleet = list(site.fleet)[:count] if count is not None else list(site.fleet)
    if count is not None and len(fleet) < count:
        raise ValueError(f"the site has {len(fleet)} trucks, {count} asked for")
    out = []
    for t in fleet:
        c, r = site.terrain.cell_of_location(t.start, field="start")
        out.append(TruckSpec(t.truck_id, site.terrain.world(c, r), float(t.payload_t),
                             loaded=site.profile_for(t.truck_id, loaded=True),
                             empty=site.profile_for(t.truck_id, loaded=False)))
    return tuple(out)
