"""The ``pitdispatch`` command line: argument parsing, output, and the one error mapping.

Usage::

    pitdispatch plan [--site NAME | --terrain FILE [--cell-size M]]
                     --from POINT --to POINT [--cells] [search options]
                     [--profile loaded|empty] [profile overrides] [--json] [--plot OUT.png]
    pitdispatch plan [terrain, search and profile options] --pairs PAIRS.csv [--plot OUT.png]
    pitdispatch matrix [--site NAME | --terrain FILE [--cell-size M]]
                       [--locations A,B,...] [search and profile options] [--json]
    pitdispatch serve [--site S] [--listen EP | --connect EP] [--zenoh-config F] [--workers N]
                      [--metrics-port P]
    pitdispatch sim [--site S] [--embedded | --connect EP [--zenoh-config F]] [--trucks N]
                    [--hours H] [--seed S] [--speedup N] [--out DIR]
    pitdispatch dashboard [--connect EP] [--zenoh-config F] [--port N] [--site S]
    pitdispatch demo [--listen EP] [--port N] [--metrics-port P] [--speedup N] [--out DIR]

``--site demo`` (the built-in synthetic pit) is the default terrain.

A POINT is a location name (``crusher``), or, when it contains a comma, world
metres ``x,y`` (the nearest cell), or with ``--cells`` a cell ``col,row``.
A point starting with ``-`` must be attached: ``--from=-20,15``.

``--pairs`` reads a CSV file whose first line is the header ``from,to`` (extra
columns are ignored; quote points with a comma: ``"384,384",crusher``) and
prints one JSON line per pair, in file order: the route as with ``--json``
plus ``from`` and ``to``, or ``{"from", "to", "error": {"code", "message"}}``
for a pair that failed. Blank lines and lines starting with ``#`` are skipped.

Exit status:

- 0: done. With ``--pairs``, 0 once every pair has its line, including pairs
  that failed (their failure is in their line, not in the status);
- 1: a planner error stopped the command (bad terrain file, unknown
  location, point off the map, blocked start or goal, no route, search
  budget, bad option or profile value, unreadable pairs file). One line goes
  to stderr: ``pitdispatch: error [<code>]: <message>``, with the codes of
  :mod:`planner.errors`;
- 2: a usage error (argparse), with the usage on stderr.

Any other exception is a bug and propagates with its traceback.

Adding a subcommand: write ``_add_<name>(subparsers)`` that builds its parser
and calls ``set_defaults(handler=...)``, and list it in :data:`_SUBCOMMANDS`.
Modules with heavy or networked dependencies (zenoh, matplotlib) are imported
inside handlers, never at the top of this module: ``plan`` and ``matrix``
must not import zenoh.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from planner.errors import InvalidOptions, PlannerError
from planner.loaders import load_terrain
from planner.matrix import TravelMatrix, travel_matrix
from planner.search import ALGORITHMS, HEURISTICS, PlanOptions, PlanResult, Point, plan
from planner.synthetic import SITES, builtin_terrain
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

if TYPE_CHECKING:
    from dispatcher.transport.zenoh_bus import ZenohBus

__all__ = ["build_parser", "main"]

logger = logging.getLogger(__name__)

PROG = "pitdispatch"
DEFAULT_SITE = "demo"

_Subparsers = Any  # argparse's _SubParsersAction, which is private

# flag, metavar, VehicleProfile field, converter from the command-line unit, help
_PROFILE_OVERRIDES: tuple[tuple[str, str, str, Callable[[float], float], str], ...] = (
    ("--payload-t", "T", "payload_kg", lambda v: v * 1000.0, "rated payload, tonnes"),
    ("--empty-mass-t", "T", "empty_mass_kg", lambda v: v * 1000.0,
     "empty operating mass, tonnes"),
    ("--power-kw", "KW", "power_w", lambda v: v * 1000.0, "net engine power, kW"),
    ("--efficiency", "E", "efficiency", lambda v: v, "transmission efficiency, in (0, 1]"),
    ("--rolling-resistance", "F", "rolling_resistance", lambda v: v,
     "rolling-resistance coefficient f (0.03 = 3 %%)"),
    ("--top-speed-kmh", "KMH", "top_speed_mps", lambda v: v / 3.6,
     "top speed on the level, km/h"),
    ("--grade-limit", "PCT", "grade_limit", lambda v: v / 100.0,
     "steepest drivable grade, PER CENT (12 = 12 %%)"),
)
_PROFILE_DEFAULTS_SHOWN = {"payload_kg": 1e-3, "empty_mass_kg": 1e-3, "power_w": 1e-3,
                           "efficiency": 1.0, "rolling_resistance": 1.0,
                           "top_speed_mps": 3.6, "grade_limit": 100.0}


# -- output (the only functions that write to stdout or stderr) ------------------------

def _out(text: str = "") -> None:
    print(text, flush=True)


def _emit_json(obj: object) -> None:
    print(json.dumps(obj, allow_nan=False), flush=True)


def _print_error(exc: PlannerError) -> None:
    message = " ".join(str(exc.message).split())
    print(f"{PROG}: error [{exc.code}]: {message}", file=sys.stderr, flush=True)


class _StderrHandler(logging.Handler):
    """Log records to whatever ``sys.stderr`` is at the time (safe under test capture)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # logging's own contract: report, never raise
            self.handleError(record)


def _setup_logging(verbose: int) -> None:
    if verbose <= 0:
        return  # logging.lastResort prints warnings and errors to stderr
    root = logging.getLogger()
    if not any(isinstance(h, _StderrHandler) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose > 1 else logging.INFO)


def _fmt_eta(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    m, s = divmod(round(seconds), 60)
    return f"{m}:{s:02d}"


def _print_plan_summary(result: PlanResult, profile: VehicleProfile, terrain: Terrain,
                        start: str, goal: str, plot: Path | None) -> None:
    alpha = result.alpha if isinstance(result.alpha, str) else f"{result.alpha:g}"
    rows = [
        ("algorithm", f"{result.algorithm} (heuristic {result.heuristic}, alpha {alpha})"),
        ("cells", f"{len(result.cells)}"),
        ("length", f"{result.length_m:.1f} m"),
        ("ETA", f"{_fmt_eta(result.eta_s)} ({result.eta_s:.1f} s)"),
        ("cost", f"{result.cost:.1f}"),
        ("max grade", f"{result.max_grade_pct:.1f} %"),
        ("expanded", f"{result.nodes_expanded} nodes"),
        ("plan time", f"{result.plan_ms:.1f} ms"),
        ("optimal", "yes" if result.optimal else "no"),
    ]
    if plot is not None:
        rows.append(("plot", str(plot)))
    _out(f"{start} -> {goal} on {terrain.name or 'terrain'} (version {result.terrain_version}),"
         f" {profile.name} truck")
    for key, value in rows:
        _out(f"  {key:<10} {value}")


def _print_matrix_table(m: TravelMatrix, terrain: Terrain) -> None:
    def table(heading: str, cells: Sequence[Sequence[str]]) -> None:
        corner = "from \\ to"
        first = max(len(corner), *(len(n) for n in m.names))
        widths = [max(len(name), *(len(row[j]) for row in cells))
                  for j, name in enumerate(m.names)]
        _out(heading)
        _out("  ".join([corner.ljust(first), *(n.rjust(w) for n, w in zip(m.names, widths,
                                                                            strict=True))]))
        for name, row in zip(m.names, cells, strict=True):
            _out("  ".join([name.ljust(first), *(v.rjust(w) for v, w in zip(row, widths,
                                                                            strict=True))]))

    optimal = ", optimal" if m.optimal else ""
    _out(f"{len(m.names)} locations on {terrain.name or 'terrain'} (version "
         f"{m.terrain_version}), {m.profile} truck, {m.algorithm}{optimal}; - = no route")
    _out()
    table("travel time (min:s)", [[_fmt_eta(v) for v in row] for row in m.eta_s])
    _out()
    table("distance (km)", [["-" if v is None else f"{v / 1000:.2f}" for v in row]
                            for row in m.length_m])


# -- turning arguments into planner inputs -------------------------------------------

def _alpha(text: str) -> float | str:
    """A number, ``dynamic``, or the text as given (which PlanOptions then refuses)."""
    if text == "dynamic":
        return text
    try:
        return float(text)
    except ValueError:
        return text


def _profile(args: argparse.Namespace) -> VehicleProfile:
    overrides: dict[str, Any] = {fld: conv(getattr(args, fld))
                                 for _, _, fld, conv, _ in _PROFILE_OVERRIDES
                                 if getattr(args, fld) is not None}
    base = VehicleProfile(**overrides)
    return base.empty() if args.profile == "empty" else base.laden()


def _options(args: argparse.Namespace) -> PlanOptions:
    return PlanOptions(algorithm=args.algorithm, alpha=cast(Any, args.alpha),
                       heuristic=args.heuristic, connectivity=args.connectivity,
                       max_expansions=args.max_expansions, max_time_s=args.max_time)


def _terrain(args: argparse.Namespace) -> Terrain:
    if args.terrain is not None:
        return load_terrain(args.terrain, cell_size=args.cell_size)
    if args.cell_size is not None:
        args.parser.error("--cell-size applies to --terrain files only")
    return builtin_terrain(DEFAULT_SITE if args.site is None else args.site)


def _point(text: str, terrain: Terrain, *, cells: bool, field: str) -> Point:
    """A location name, or (text with a comma) a world point ``x,y`` or a cell ``c,r``."""
    text = text.strip()
    if "," not in text:
        if not text:
            raise InvalidOptions(f"{field} is empty: give a location name or a point",
                                 field=field)
        return text
    parts = [p.strip() for p in text.split(",")]
    what = "cell col,row" if cells else "world point x,y in metres"
    try:
        if len(parts) != 2:
            raise ValueError(text)
        a, b = float(parts[0]), float(parts[1])
    except ValueError:
        raise InvalidOptions(f"{field} {text!r} is not a {what} (a point with a comma is "
                             f"numeric; a location name has no comma)", field=field) from None
    if cells:
        if not (a.is_integer() and b.is_integer()):
            raise InvalidOptions(f"{field} {text!r}: cell indices must be integers",
                                 field=field)
        return terrain.check_cell((int(a), int(b)), field=field)
    return terrain.cell_of_world(a, b, field=field)


def _plot_target(text: str | None) -> Path | None:
    if text is None:
        return None
    p = Path(text)
    if not p.parent.is_dir():
        raise InvalidOptions(f"cannot write plot {p}: directory {p.parent} does not exist",
                             field="plot")
    return p


def _write_plot(terrain: Terrain, results: Sequence[PlanResult], target: Path, *,
                title: str, labels: Sequence[str] | None = None) -> None:
    from dispatcher.plot import plot_route  # matplotlib only when asked for

    try:
        plot_route(terrain, results, target, title=title, labels=labels)
    except OSError as exc:
        raise InvalidOptions(f"cannot write plot {target}: {exc.strerror or exc}",
                             field="plot") from exc


def _plan_json(result: PlanResult, profile: VehicleProfile) -> dict[str, object]:
    obj = result.as_dict()
    obj["profile"] = profile.as_dict()
    return obj


def _read_pairs(path: str) -> list[tuple[int, list[str]]]:
    """``(line number, row)`` of each data row; the header ``from,to`` is checked."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            rows = [(reader.line_num, row) for row in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InvalidOptions(f"cannot read pairs file {path}: {exc}", field="pairs") from exc
    rows = [(n, r) for n, r in rows
            if any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise InvalidOptions(f"pairs file {path} is empty; its first line must be the header "
                             f"'from,to'", field="pairs")
    header = [c.strip().lower() for c in rows[0][1]]
    if "from" not in header or "to" not in header:
        raise InvalidOptions(f"pairs file {path}: the first line must be the header 'from,to',"
                             f" got {','.join(rows[0][1])!r}", field="pairs")
    i, j = header.index("from"), header.index("to")
    width = max(i, j) + 1
    return [(n, [r[i], r[j]] if len(r) >= width else r) for n, r in rows[1:]]


def _run_pairs(args: argparse.Namespace, terrain: Terrain, profile: VehicleProfile,
               options: PlanOptions, plot: Path | None) -> int:
    pairs = _read_pairs(args.pairs)
    routes: list[PlanResult] = []
    labels: list[str] = []
    failed = 0
    for lineno, row in pairs:
        if len(row) != 2:
            failed += 1
            _emit_json({"line": lineno, "error": {
                "code": InvalidOptions.code,
                "message": f"{args.pairs} line {lineno}: expected the columns from,to"}})
            continue
        src, dst = row
        try:
            start = _point(src, terrain, cells=args.cells, field="start")
            goal = _point(dst, terrain, cells=args.cells, field="goal")
            result = plan(terrain, start, goal, profile, options)
        except PlannerError as exc:
            failed += 1
            _emit_json({"from": src, "to": dst,
                        "error": {"code": exc.code, "message": exc.message}})
            continue
        _emit_json({"from": src, "to": dst, **_plan_json(result, profile)})
        routes.append(result)
        labels.append(f"{src.strip()} -> {dst.strip()}")
    logger.info("planned %d pairs from %s on terrain %s: %d failed", len(pairs), args.pairs,
                terrain.version, failed)
    if plot is not None:
        _write_plot(terrain, routes, plot, labels=labels,
                    title=f"{len(routes)} routes on {terrain.name or 'terrain'}")
    return 0


# -- subcommands -----------------------------------------------------------------------

def _cmd_plan(args: argparse.Namespace) -> int:
    if args.pairs is None and (args.start is None or args.goal is None):
        args.parser.error("give --from and --to, or --pairs FILE.csv")
    if args.pairs is not None and (args.start is not None or args.goal is not None):
        args.parser.error("--pairs replaces --from and --to; give one or the other")
    profile, options = _profile(args), _options(args)
    plot = _plot_target(args.plot)
    terrain = _terrain(args)
    if args.pairs is not None:
        return _run_pairs(args, terrain, profile, options, plot)
    start = _point(args.start, terrain, cells=args.cells, field="start")
    goal = _point(args.goal, terrain, cells=args.cells, field="goal")
    result = plan(terrain, start, goal, profile, options)
    logger.info("route %s -> %s on terrain %s: %d cells, %.1f s", args.start, args.goal,
                result.terrain_version, len(result.cells), result.eta_s)
    if plot is not None:
        _write_plot(terrain, [result], plot,
                    title=f"{args.start} -> {args.goal} on {terrain.name or 'terrain'} "
                          f"({result.algorithm}, {profile.name})")
    if args.json:
        _emit_json(_plan_json(result, profile))
    else:
        _print_plan_summary(result, profile, terrain, args.start, args.goal, plot)
    return 0


def _cmd_matrix(args: argparse.Namespace) -> int:
    profile, options = _profile(args), _options(args)
    terrain = _terrain(args)
    names = None
    if args.locations is not None:
        names = [n.strip() for n in args.locations.split(",") if n.strip()]
    m = travel_matrix(terrain, profile, names, options)
    if args.json:
        obj = m.as_dict()
        obj["profile"] = profile.as_dict()
        _emit_json(obj)
    else:
        _print_matrix_table(m, terrain)
    return 0


def _add_terrain_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("terrain")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--site", metavar="NAME",  # default None: see _terrain
                     help=f"built-in site: {', '.join(sorted(SITES))} (default {DEFAULT_SITE})")
    src.add_argument("--terrain", metavar="FILE",
                     help="terrain file (.npz, .npy, .asc, .tif, .csv, .xyz, .map)")
    g.add_argument("--cell-size", type=float, metavar="M",
                   help="cell size in metres for --terrain (needed by .npy, .csv, .xyz; "
                        "overrides the file's)")


def _add_search_args(p: argparse.ArgumentParser, default_algorithm: str) -> None:
    g = p.add_argument_group("search")
    g.add_argument("--algorithm", choices=ALGORITHMS, default=default_algorithm,
                   help="search algorithm (default %(default)s)")
    g.add_argument("--alpha", type=_alpha, metavar="A",
                   help="eq. 7 weight: a number in [0, 1] or 'dynamic' (default: the "
                        "algorithm's)")
    g.add_argument("--heuristic", choices=HEURISTICS, default="eq7",
                   help="heuristic (default %(default)s; exact always uses elevation)")
    g.add_argument("--connectivity", type=int, choices=(4, 8), default=8,
                   help="moves per cell (default %(default)s)")
    g.add_argument("--max-expansions", type=int, metavar="N", help="search budget, nodes")
    g.add_argument("--max-time", type=float, metavar="S", help="search budget, seconds")


def _add_profile_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("truck")
    g.add_argument("--profile", choices=("loaded", "empty"), default="loaded",
                   help="load state (default %(default)s)")
    defaults = VehicleProfile()
    for flag, metavar, fld, _, text in _PROFILE_OVERRIDES:
        shown = getattr(defaults, fld) * _PROFILE_DEFAULTS_SHOWN[fld]
        g.add_argument(flag, dest=fld, type=float, metavar=metavar,
                       help=f"{text} (default {shown:g})")


def _add_plan(subparsers: _Subparsers) -> None:
    p = subparsers.add_parser(
        "plan", help="plan one route (or many with --pairs)",
        description="Plan a route and print a summary, JSON (--json) or a picture (--plot).",
        epilog="POINT: a location name; x,y world metres (with a comma); col,row with --cells."
               " Attach a point starting with '-': --from=-20,15. --pairs prints one JSON "
               "line per pair and exits 0 once every pair is answered, failed ones included.")
    _add_terrain_args(p)
    g = p.add_argument_group("route")
    g.add_argument("--from", dest="start", metavar="POINT", help="start point")
    g.add_argument("--to", dest="goal", metavar="POINT", help="goal point")
    g.add_argument("--cells", action="store_true",
                   help="numeric points are cells col,row instead of world metres x,y")
    g.add_argument("--pairs", metavar="FILE.csv",
                   help="plan every from,to row of a CSV file (header 'from,to' required)")
    _add_search_args(p, "improved")
    _add_profile_args(p)
    o = p.add_argument_group("output")
    o.add_argument("--json", action="store_true", help="print the route as one JSON object")
    o.add_argument("--plot", metavar="OUT.png", help="draw the route(s) on the terrain")
    _add_verbose(p)
    p.set_defaults(handler=_cmd_plan, parser=p)


def _add_matrix(subparsers: _Subparsers) -> None:
    p = subparsers.add_parser(
        "matrix", help="travel-time and distance matrix among named locations",
        description="Plan every ordered pair of named locations and print travel times "
                    "(min:s) and distances (km), or JSON.")
    _add_terrain_args(p)
    p.add_argument("--locations", metavar="A,B,...",
                   help="comma-separated location names (default: all, sorted)")
    _add_search_args(p, "exact")
    _add_profile_args(p)
    p.add_argument("--json", action="store_true", help="print the matrix as one JSON object")
    _add_verbose(p)
    p.set_defaults(handler=_cmd_matrix, parser=p)


def _add_verbose(p: argparse.ArgumentParser, default: object = argparse.SUPPRESS) -> None:
    p.add_argument("-v", "--verbose", action="count", default=default,
                   help="log progress to stderr (-vv for debug)")


def _cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from dispatcher.server import Server
    from dispatcher.settings import SettingsFileError, build_settings
    from dispatcher.site import SiteError

    flags = {"site": args.site, "prefix": args.prefix, "dispatcher_id": args.dispatcher_id,
             "zenoh_mode": args.mode, "listen": args.listen, "connect": args.connect,
             "workers": args.workers, "queue_bound": args.queue_bound,
             "metrics_port": args.metrics_port, "plan_timeout_s": args.plan_timeout,
             "zenoh_config": args.zenoh_config}
    try:
        settings = build_settings(flags, settings_file=args.settings)
    except (ValidationError, SettingsFileError) as exc:
        return _fail("bad_request", f"settings: {_one_line(exc)}")
    stop = _stop_on_signals()
    try:
        service = Server(settings)
    except (SiteError, ConnectionError, ValueError) as exc:
        return _fail("bad_request", _one_line(exc))
    with service:
        where = ", ".join(settings.listen or settings.connect)
        _out(f"dispatcher {settings.dispatcher_id} serving site {service.site.name} "
             f"(terrain {service.site.terrain.version}) on {where} as {settings.zenoh_mode}; "
             f"{service.pool.workers if service.pool else 0} planning workers")
        if service.metrics_server is not None:
            _out(f"metrics at {service.metrics_server.url}")
        sys.stdout.flush()
        service.run(stop)
    _out("stopped")
    return 0


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _fail(code: str, text: str) -> int:
    """One error line on stderr (``pitdispatch: error [code]: text``); exit status 1."""
    print(f"{PROG}: error [{code}]: {text}", file=sys.stderr, flush=True)
    return 1


def _stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set: the long-running commands wait on it."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _add_serve(subparsers: _Subparsers) -> None:
    p = subparsers.add_parser(
        "serve", help="run the dispatcher over Zenoh",
        description="Run the dispatcher: route requests, haul tasks and terrain updates over "
                    "Zenoh. Starts an embedded Zenoh router on --listen unless --connect is "
                    "given. Settings: flags > PITDISPATCH_* environment > --settings file. "
                    "Stops cleanly on SIGINT/SIGTERM.")
    p.add_argument("--site", help="built-in site name or site .toml file (default demo)")
    p.add_argument("--settings", help="settings file (.toml or .json)")
    p.add_argument("--prefix", help="key prefix (default mine)")
    p.add_argument("--dispatcher-id", help="this dispatcher's id (default dispatcher-1)")
    p.add_argument("--mode", choices=("router", "peer", "client"),
                   help="Zenoh mode (default router; client when --connect is given)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh listen endpoint, repeatable (default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh router to connect to, repeatable")
    _add_zenoh_config(p)
    p.add_argument("--workers", type=int, help="planning worker processes (0: threads)")
    p.add_argument("--queue-bound", type=int, help="plans in flight before 'overloaded'")
    p.add_argument("--plan-timeout", type=float, metavar="S", help="search time limit")
    p.add_argument("--metrics-port", type=int, help="serve Prometheus /metrics on this port")
    _add_verbose(p)
    p.set_defaults(handler=_cmd_serve)


def _add_zenoh_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh config file (JSON5/YAML: TLS, auth, access control; see "
                        "deploy/zenoh/) under the mode and endpoints given here")


def _client_bus(args: argparse.Namespace) -> ZenohBus:
    """A client session to ``args.connect`` (default the local router) over ``--zenoh-config``.

    Raises ``ConnectionError`` naming the endpoints, or ``ValueError`` for a config file
    zenoh or pitdispatch refuses.
    """
    from dispatcher.transport.zenoh_bus import ZenohBus, client_config

    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    try:
        return ZenohBus(client_config(endpoints), base_file=args.zenoh_config)
    except ConnectionError as exc:
        raise ConnectionError(f"cannot reach the Zenoh router at {', '.join(endpoints)}: "
                              f"{_one_line(exc)}") from exc


def _cmd_sim(args: argparse.Namespace) -> int:
    from contextlib import AbstractContextManager

    from dispatcher.protocol import Keys
    from dispatcher.server import in_process
    from dispatcher.site import SiteError, load_site
    from dispatcher.transport import Bus
    from fleet_sim.model import DispatcherTimeout
    from fleet_sim.run import run_shift

    try:
        site = load_site(args.site)
    except SiteError as exc:
        return _fail("bad_request", _one_line(exc))
    bus_ctx: AbstractContextManager[Bus]
    if args.embedded and args.zenoh_config:
        return _fail("bad_request", "--zenoh-config configures a Zenoh session; --embedded "
                                    "has none (drop one of them)")
    if args.embedded:
        bus_ctx = in_process(site, prefix=args.prefix)
    else:
        try:
            bus_ctx = _client_bus(args)
        except (ConnectionError, ValueError) as exc:
            return _fail("bad_request", _one_line(exc))
    try:
        with bus_ctx as bus:
            report = run_shift(site, bus, Keys(args.prefix, site.name), trucks=args.trucks,
                               hours=args.hours, seed=args.seed, out_dir=args.out,
                               speedup=args.speedup, progress=not args.no_progress)
    except (TimeoutError, DispatcherTimeout, ValueError) as exc:
        return _fail("timeout", _one_line(exc))
    from fleet_sim.report import summary_table

    _out(summary_table(report))
    if args.out:
        _out(f"report, trips and plots in {args.out}")
    return 0


def _add_sim(subparsers: _Subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="run a shift of simulated trucks against a dispatcher",
        description="Simulate a shift: trucks drive the dispatcher's routes under the "
                    "slope-speed model; writes report.json, trips.csv and plots to --out.")
    p.add_argument("--site", default="demo", help="built-in site or site .toml (default demo)")
    p.add_argument("--trucks", type=int, help="trucks of the site's fleet to use (default all)")
    p.add_argument("--hours", type=float, default=8.0, help="shift length in sim hours")
    p.add_argument("--seed", type=int, default=1, help="seed of every random draw")
    p.add_argument("--out", help="directory for report.json, trips.csv and plots")
    p.add_argument("--speedup", type=float,
                   help="pace at N x real time (default: as fast as possible)")
    p.add_argument("--prefix", default="mine", help="key prefix (default mine)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--embedded", action="store_true",
                       help="start a dispatcher in this process (no network)")
    where.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                       help="Zenoh router of a running dispatcher (default tcp/127.0.0.1:7447)")
    _add_zenoh_config(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_verbose(p)
    p.set_defaults(handler=_cmd_sim)


def _cmd_dashboard(args: argparse.Namespace) -> int:
    from dispatcher.dashboard.server import Dashboard, run_dashboard
    from dispatcher.protocol import Keys
    from dispatcher.site import SiteError, load_site

    try:
        site = load_site(args.site)
        keys = Keys(args.prefix, site.name)
    except (SiteError, ValueError) as exc:
        return _fail("bad_request", _one_line(exc))
    endpoints = args.connect or ["tcp/127.0.0.1:7447"]
    try:
        bus = _client_bus(args)
    except (ConnectionError, ValueError) as exc:
        return _fail("bad_request", _one_line(exc))
    stop = _stop_on_signals()

    def ready(dash: Dashboard) -> None:
        _out(f"dashboard at {dash.url} for {keys.root} (Zenoh {', '.join(endpoints)}); "
             f"Ctrl-C to stop")
        sys.stdout.flush()

    try:
        with bus:
            run_dashboard(bus, keys, site, args.host, args.port, stop, on_ready=ready)
    except ConnectionError as exc:
        return _fail("bad_request", _one_line(exc))
    _out("stopped")
    return 0


def _add_dashboard(subparsers: _Subparsers) -> None:
    p = subparsers.add_parser(
        "dashboard", help="serve the live dispatcher dashboard (web page) for a site",
        description="Subscribe to a site over Zenoh and serve a live page: the terrain with "
                    "every truck, latency/throughput tiles and charts, truck and task tables "
                    "(pushed by server-sent events). Endpoints: / /events /api/state "
                    "/terrain.png. Stops cleanly on SIGINT/SIGTERM.")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh router to connect to, repeatable (default tcp/127.0.0.1:7447)")
    _add_zenoh_config(p)
    p.add_argument("--port", type=int, default=8050, help="HTTP port (default 8050; 0: any)")
    p.add_argument("--host", default="127.0.0.1",
                   help="HTTP address (default 127.0.0.1; 0.0.0.0 serves every interface)")
    p.add_argument("--site", default="demo", help="built-in site or site .toml (default demo)")
    p.add_argument("--prefix", default="mine", help="key prefix (default mine)")
    _add_verbose(p)
    p.set_defaults(handler=_cmd_dashboard)


def _cmd_demo(args: argparse.Namespace) -> int:
    from dispatcher.demo import DemoOptions, run_demo
    from dispatcher.site import SiteError

    opts = DemoOptions(site=args.site, listen=args.listen, metrics_port=args.metrics_port,
                       dashboard_port=None if args.no_dashboard else args.port,
                       workers=args.workers, speedup=args.speedup, hours=args.hours,
                       trucks=args.trucks, seed=args.seed,
                       out=Path(args.out) if args.out else None)
    stop = _stop_on_signals()

    def say(line: str) -> None:
        _out(line)
        sys.stdout.flush()

    try:
        report = run_demo(opts, stop, say)
    except (SiteError, ConnectionError, ValueError) as exc:
        return _fail("bad_request", _one_line(exc))
    if report is not None:
        from fleet_sim.report import summary_table

        _out(summary_table(report))
        if args.out:
            _out(f"report, trips and plots in {args.out}")
    _out("stopped")
    return 0


def _add_demo(subparsers: _Subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="run router, dispatcher, fleet and dashboard until Ctrl-C",
        description="The whole system on one machine: an embedded Zenoh router and the "
                    "dispatcher, a simulated fleet driving its routes in real time at "
                    "--speedup, the live dashboard and Prometheus /metrics. Prints where "
                    "to look; stops cleanly on Ctrl-C (SIGINT) or SIGTERM.")
    p.add_argument("--site", default="demo", help="built-in site or site .toml (default demo)")
    p.add_argument("--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the router's endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--port", type=int, default=8050, help="dashboard HTTP port (default 8050)")
    p.add_argument("--no-dashboard", action="store_true", help="run without the dashboard")
    p.add_argument("--metrics-port", type=int, default=9464,
                   help="dispatcher Prometheus /metrics port (default 9464)")
    p.add_argument("--workers", type=int, default=1,
                   help="planning worker processes (default 1; 0: threads)")
    p.add_argument("--speedup", type=float, default=20.0,
                   help="sim time per wall second (default 20)")
    p.add_argument("--hours", type=float, default=8.0, help="shift length in sim hours")
    p.add_argument("--trucks", type=int, help="trucks of the site's fleet (default all)")
    p.add_argument("--seed", type=int, default=1, help="seed of every random draw")
    p.add_argument("--out", help="write the fleet's report, trips and plots here on exit")
    _add_verbose(p)
    p.set_defaults(handler=_cmd_demo)


_SUBCOMMANDS: tuple[Callable[[_Subparsers], None], ...] = (_add_plan, _add_matrix, _add_serve,
                                                          _add_sim, _add_dashboard, _add_demo)
"""Each adds one subcommand."""


def build_parser() -> argparse.ArgumentParser:
    """The ``pitdispatch`` argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Fleet dispatch for unmanned open-pit mining trucks.")
    _add_verbose(parser, default=0)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``pitdispatch`` with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    Planner errors print one line to stderr and give 1; usage errors raise
    ``SystemExit(2)`` from argparse; other exceptions propagate.
    """
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return int(args.handler(args))
    except PlannerError as exc:
        logger.debug("command %s failed", args.command, exc_info=True)
        _print_error(exc)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
