"""Options more than one subcommand takes, each with the function that reads it back.

A builder ``add_<group>(parser)`` declares a group of options; its reader turns
the parsed values into what the command needs, checking what argparse cannot::

    terrain / site     add_terrain_args    terrain_source
    search             add_search_args     plan_options
    truck profile      add_profile_args    vehicle_profile
    shift (sim, demo)  add_shift_args      check_shift
    Zenoh client       add_connect_args,   client_bus, connect_endpoints
                       add_zenoh_config,
                       add_connect_timeout
    logging            add_verbose         dispatcher.cli.output.setup_logging

Defaults that live elsewhere are read from there, never copied: the truck's
from :class:`~planner.vehicle.VehicleProfile` (for ``--help``); the site,
prefix and endpoint where a client command meets a default ``serve`` from
:class:`~dispatcher.settings.ServiceSettings`. Nothing here imports zenoh at
module level: ``plan`` and ``matrix`` load this module.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any, cast

from dispatcher.errors import BadRequest
from dispatcher.settings import ServiceSettings
from dispatcher.site import Site, load_site
from planner.errors import InvalidOptions
from planner.loaders import load_terrain
from planner.search import ALGORITHMS, HEURISTICS, MODES, PlanOptions
from planner.synthetic import SITES
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

if TYPE_CHECKING:
    from dispatcher.transport.zenoh_bus import ZenohBus

__all__ = [
    "Subparsers",
    "add_connect_args",
    "add_connect_timeout",
    "add_profile_args",
    "add_search_args",
    "add_shift_args",
    "add_terrain_args",
    "add_verbose",
    "add_zenoh_config",
    "check_shift",
    "client_bus",
    "connect_endpoints",
    "connect_timeout_s",
    "plan_options",
    "setting_default",
    "terrain_source",
    "vehicle_profile",
    "workers_help",
]

Subparsers = Any
"""argparse's ``_SubParsersAction``, which is private."""


def setting_default(name: str) -> Any:
    """The default of the :class:`~dispatcher.settings.ServiceSettings` field ``name``.

    For ``--help`` texts; a ``default_factory`` is called (``workers`` may be one).

    >>> setting_default("prefix")
    'mine'
    """
    return ServiceSettings.model_fields[name].get_default(call_default_factory=True)


def workers_help(default: int) -> str:
    """The ``--workers`` help of serve and demo, with the command's default at its place.

    >>> workers_help(0).split(", ")[0]
    'planning workers: 0 = threads in this process (default)'
    >>> workers_help(4).split(", ")[1]
    'N = N worker processes for crash isolation (default 4)'
    """
    zero = "0 = threads in this process" + (" (default)" if default == 0 else "")
    many = "N = N worker processes for crash isolation" + (f" (default {default})"
                                                           if default else "")
    return f"planning workers: {zero}, {many}"


def add_verbose(p: argparse.ArgumentParser, default: object = argparse.SUPPRESS) -> None:
    """``-v/--verbose``, counted; the top-level parser gives the default 0, subparsers none.

    So ``pitdispatch -v plan`` and ``pitdispatch plan -v`` both work.
    """
    p.add_argument("-v", "--verbose", action="count", default=default,
                   help="log progress to stderr (-vv for debug; default: warnings only)")


# -- terrain / site ----------------------------------------------------------------------

def add_terrain_args(p: argparse.ArgumentParser) -> None:
    """``--site NAME|FILE.toml`` or ``--terrain FILE [--cell-size M]``."""
    g = p.add_argument_group("terrain")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--site", metavar="NAME|FILE",  # default None: see terrain_source
                     help=f"built-in site ({', '.join(sorted(SITES))}) or site .toml file, "
                          f"whose truck and [planner] defaults apply too (default "
                          f"{setting_default('site')})")
    src.add_argument("--terrain", metavar="FILE",
                     help="terrain file (.npz, .npy, .asc, .tif, .csv, .xyz, .map) instead "
                          "of a site: the default truck, no search budget")
    g.add_argument("--cell-size", type=float, metavar="M",
                   help="cell size in metres for --terrain (needed by .npy, .csv, .xyz; "
                        "default: the file's)")


def terrain_source(args: argparse.Namespace) -> tuple[Terrain, Site | None]:
    """The terrain of ``--terrain`` (and no site), or the site of ``--site`` and its terrain.

    Raises
    ------
    planner.errors.TerrainError
        For a terrain file that cannot be loaded.
    dispatcher.site.SiteError
        For an unknown site name or an unusable site file.
    SystemExit
        ``--cell-size`` without ``--terrain`` (a usage error, status 2).
    """
    if args.terrain is not None:
        return load_terrain(args.terrain, cell_size=args.cell_size), None
    if args.cell_size is not None:
        args.parser.error("--cell-size applies to --terrain files only")
    site = load_site(setting_default("site") if args.site is None else args.site)
    return site.terrain, site


# -- search ------------------------------------------------------------------------------

def _alpha(text: str) -> float | str:
    """A number, ``dynamic``, or the text as given (which PlanOptions then refuses)."""
    if text == "dynamic":
        return text
    try:
        return float(text)
    except ValueError:
        return text


def add_search_args(p: argparse.ArgumentParser, algorithm: str | None) -> None:
    """The search options; ``algorithm`` is the command's own default (None: the site's).

    Every default but ``--connectivity``'s (a site has none) is None, so
    :func:`plan_options` can tell a flag the user gave from one to fill in from
    the site.
    """
    g = p.add_argument_group("search")
    default_algorithm = algorithm or ("the site's [planner] algorithm; improved for built-in "
                                      "sites and --terrain")
    g.add_argument("--algorithm", choices=ALGORITHMS,
                   help=f"search algorithm (default: {default_algorithm})")
    g.add_argument("--alpha", type=_alpha, metavar="A",
                   help="eq. 7 weight: a number in [0, 1] or 'dynamic' (default: the site's "
                        "if the algorithm is the site's, else the algorithm's own)")
    g.add_argument("--heuristic", choices=HEURISTICS,
                   help="heuristic (default: the site's; eq7 for built-in sites and "
                        "--terrain; exact always uses elevation)")
    g.add_argument("--connectivity", type=int, choices=(4, 8), default=8,
                   help="moves per cell (default %(default)s)")
    g.add_argument("--max-expansions", type=int, metavar="N",
                   help="search budget, nodes (default: the site's, for built-in sites "
                        "max(2,000,000, 2 x the cells); none with --terrain)")
    g.add_argument("--max-time", type=float, metavar="S",
                   help="search budget, seconds (default: the site's [planner] max_time_s, "
                        "2 for built-in sites; none with --terrain)")
    g.add_argument("--mode", choices=MODES,
                   help="grid: a search over the terrain's cells; roads: the road graph's "
                        "fastest way between the road nodes nearest the ends, the legs to "
                        "them searched (default: the site's [planner] mode, grid)")
    shape = g.add_mutually_exclusive_group()
    shape.add_argument("--drivable", dest="drivable", action="store_true", default=None,
                       help="answer with the polyline a truck steers: any-angle straights, "
                            "curves no tighter than the turning radius (default: the site's "
                            "[planner] drivable: on where the site has roads, as the demo)")
    shape.add_argument("--grid-path", dest="drivable", action="store_false",
                       help="answer with the grid cells' centres")


def plan_options(args: argparse.Namespace, site: Site | None, *,
                 algorithm: str | None) -> PlanOptions:
    """:class:`PlanOptions` from the search flags; those left out come from the site.

    Parameters
    ----------
    args
        Parsed flags of :func:`add_search_args`.
    site
        The site of ``--site``, or None for ``--terrain``.
    algorithm
        The command's default algorithm (``matrix``: ``exact``), or None to take
        the site's (``improved`` without a site).

    Notes
    -----
    With a site this is what the dispatcher would use for a request naming the
    same options (:meth:`~dispatcher.site.PlannerDefaults.options` and the
    site's expansion budget), without the server's caps. With ``--terrain``
    there is no budget unless one is given.

    Raises
    ------
    planner.errors.InvalidOptions
        For options the planner refuses (alpha 2, alpha 0.5 with ``exact``).
    """
    algo: str | None = args.algorithm if args.algorithm is not None else algorithm
    if site is None:
        return PlanOptions(algorithm=cast(Any, algo or "improved"), alpha=cast(Any, args.alpha),
                           heuristic=cast(Any, args.heuristic or "eq7"),
                           connectivity=args.connectivity,
                           max_expansions=args.max_expansions, max_time_s=args.max_time,
                           mode=args.mode or "grid",
                           drivable=bool(args.drivable))
    budget = args.max_expansions
    if budget is None:
        budget = site.planner.expansion_budget(site.terrain.shape)
    options = site.planner.options(algorithm=algo, alpha=args.alpha, heuristic=args.heuristic,
                                   max_expansions=budget, max_time_s=args.max_time,
                                   mode=args.mode, drivable=args.drivable)
    return replace(options, connectivity=args.connectivity)


# -- truck profile -------------------------------------------------------------------------

def _grade_fraction(pct: float) -> float:
    """``--grade-limit`` (per cent) as the profile's fraction; a fraction given is refused."""
    if 0 < pct < 1:
        raise InvalidOptions(f"--grade-limit is in per cent: {pct:g} would be {pct:g} %; did "
                             f"you mean {pct * 100:g}? (a site file's grade_limit is the "
                             f"fraction, {pct:g})", field="grade_limit")
    return pct / 100.0


# flag, metavar, VehicleProfile field, converter from the command-line unit, help,
# factor from the field's unit to the shown one
_PROFILE_OVERRIDES: tuple[tuple[str, str, str, Callable[[float], float], str, float], ...] = (
    ("--payload-t", "T", "payload_kg", lambda v: v * 1000.0, "rated payload, tonnes", 1e-3),
    ("--empty-mass-t", "T", "empty_mass_kg", lambda v: v * 1000.0,
     "empty operating mass, tonnes", 1e-3),
    ("--power-kw", "KW", "power_w", lambda v: v * 1000.0, "net engine power, kW", 1e-3),
    ("--efficiency", "E", "efficiency", lambda v: v, "transmission efficiency, in (0, 1]", 1.0),
    ("--rolling-resistance", "F", "rolling_resistance", lambda v: v,
     "rolling-resistance coefficient f, a fraction (0.03 = 3 %%)", 1.0),
    ("--top-speed-kmh", "KMH", "top_speed_mps", lambda v: v / 3.6,
     "top speed on the level, km/h", 3.6),
    ("--grade-limit", "PCT", "grade_limit", _grade_fraction,
     "steepest drivable grade in PER CENT, 12 = 12 %% (a site file's [truck] grade_limit is "
     "the fraction, 0.12; below 1 is refused here)", 100.0),
    ("--turning-radius", "M", "turning_radius_m", lambda v: v,
     "tightest turn the truck steers, metres (drivable routes turn no tighter)", 1.0),
)


def add_profile_args(p: argparse.ArgumentParser) -> None:
    """``--profile loaded|empty`` and one override flag per truck parameter."""
    g = p.add_argument_group("truck", "The site's truck (a site file's [truck]), or with "
                                      "--terrain the default truck, with these overrides.")
    g.add_argument("--profile", choices=("loaded", "empty"), default="loaded",
                   help="load state (default %(default)s)")
    defaults = VehicleProfile()
    for flag, metavar, fld, _, text, shown in _PROFILE_OVERRIDES:
        g.add_argument(flag, dest=fld, type=float, metavar=metavar,
                       help=f"{text} (default: the site's; {getattr(defaults, fld) * shown:g} "
                            f"for built-in sites and --terrain)")


def vehicle_profile(args: argparse.Namespace, site: Site | None) -> VehicleProfile:
    """The site's ``loaded`` or ``empty`` profile, with the override flags the user gave.

    Without a site (``--terrain``), the default :class:`VehicleProfile`'s.

    Raises
    ------
    planner.errors.InvalidOptions
        For a value the profile refuses, or ``--grade-limit`` below 1 (per cent).
    """
    overrides: dict[str, Any] = {fld: conv(getattr(args, fld))
                                 for _, _, fld, conv, _, _ in _PROFILE_OVERRIDES
                                 if getattr(args, fld) is not None}
    if site is not None:
        base = site.profiles[args.profile]
    else:
        base = VehicleProfile().empty() if args.profile == "empty" else VehicleProfile().laden()
    return replace(base, **overrides) if overrides else base


# -- shift (sim, demo) ---------------------------------------------------------------------

def add_shift_args(p: argparse.ArgumentParser, *, speedup: float | None) -> None:
    """``--trucks --hours --seed --speedup --out`` of a simulated shift.

    ``speedup`` is the command's default pace (None: as fast as possible).
    """
    p.add_argument("--trucks", type=int, metavar="N",
                   help="trucks of the site's fleet to use, the first N (default: all)")
    p.add_argument("--hours", type=float, default=8.0, metavar="H",
                   help="shift length in sim hours, > 0 (default %(default)g)")
    p.add_argument("--seed", type=int, default=1, help="seed of every random draw "
                                                       "(default %(default)s)")
    pace = "as fast as possible" if speedup is None else f"{speedup:g}"
    p.add_argument("--speedup", type=float, default=speedup, metavar="N",
                   help=f"pace: N seconds of sim time per wall second (default: {pace})")
    p.add_argument("--out", metavar="DIR",
                   help="write report.json, trips.csv and plots here (default: none)")


def check_shift(args: argparse.Namespace, fleet: int | None = None) -> None:
    """Refuse shift flags that no run could use, before anything is started.

    Parameters
    ----------
    args
        Parsed flags of :func:`add_shift_args`.
    fleet
        Trucks in the site's fleet, if known; ``--trucks`` must be 1..fleet.

    Raises
    ------
    dispatcher.errors.BadRequest
        ``--hours`` not a number > 0, ``--speedup`` not > 0, ``--trucks`` outside
        the fleet.
    """
    if not (math.isfinite(args.hours) and args.hours > 0):
        raise BadRequest(f"--hours must be a number of sim hours > 0, got {args.hours:g}",
                         field="hours")
    if args.speedup is not None and not (math.isfinite(args.speedup) and args.speedup > 0):
        raise BadRequest(f"--speedup must be > 0 (sim seconds per wall second), got "
                         f"{args.speedup:g}", field="speedup")
    if args.trucks is not None:
        if fleet is not None and not 1 <= args.trucks <= fleet:
            raise BadRequest(f"--trucks {args.trucks}: the site has {fleet} trucks; give "
                             f"1..{fleet}, or leave it out for all", field="trucks")
        if args.trucks < 1:
            raise BadRequest(f"--trucks must be at least 1, got {args.trucks}", field="trucks")


# -- Zenoh client (sim, dashboard) -----------------------------------------------------------

def add_zenoh_config(p: argparse.ArgumentParser) -> None:
    """``--zenoh-config FILE``: TLS, auth and access control under the flags' endpoints."""
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh config file (JSON5/YAML: TLS, auth, access control; see "
                        "deploy/zenoh/) under the mode and endpoints given here (default: "
                        "none)")


def add_connect_args(p: argparse._ActionsContainer, what: str) -> None:
    """``--connect ENDPOINT`` (repeatable) to ``what``; the default is serve's listener."""
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"{what}, repeatable (default {', '.join(setting_default('listen'))}"
                        f", where serve listens by default)")


def _seconds(text: str) -> float:
    """A number of seconds >= 0 (argparse ``type``)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"a number of seconds >= 0, got {text!r}")
    return value


def add_connect_timeout(p: argparse._ActionsContainer) -> None:
    """``--connect-timeout S``: how long a client waits for its router (default None: the
    setting's, read back by :func:`connect_timeout_s`)."""
    p.add_argument("--connect-timeout", type=_seconds, metavar="S",
                   help=f"as a Zenoh client, wait this long for the router to accept the "
                        f"session, seconds; 0 = fail at once (default "
                        f"{setting_default('connect_timeout_s'):g}; a --zenoh-config file's "
                        f"connect/timeout_ms wins)")


def connect_timeout_s(args: argparse.Namespace) -> float:
    """``--connect-timeout``, or the :class:`~dispatcher.settings.ServiceSettings` default."""
    given: float | None = args.connect_timeout
    return float(setting_default("connect_timeout_s")) if given is None else given


def client_bus(args: argparse.Namespace) -> ZenohBus:
    """A client session to ``args.connect`` (default serve's listener) over ``--zenoh-config``.

    Waits ``--connect-timeout`` for a router that is not there yet (saying so
    once on stderr); a signal handler's exception ends the wait (see
    :mod:`dispatcher.cli.signals`).

    Raises
    ------
    ConnectionError
        Naming the endpoints, when no router accepts the session in time.
    ValueError
        For a config file zenoh or pitdispatch refuses.
    """
    from dispatcher.transport.zenoh_bus import ZenohBus, client_config  # the network, on demand

    return ZenohBus(client_config(connect_endpoints(args),
                                  connect_timeout_s=connect_timeout_s(args)),
                    base_file=args.zenoh_config)


def connect_endpoints(args: argparse.Namespace) -> list[str]:
    """The endpoints of ``--connect``, or serve's default listener."""
    return list(args.connect or setting_default("listen"))
