"""``pitdispatch plan``: one route, or one JSON line per row of a ``--pairs`` CSV file.

Points, pairs files and exit statuses are described in :mod:`dispatcher.cli`.
This module must not import zenoh (nor, unless ``--plot`` is given, matplotlib).
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
import re
from collections.abc import Collection, Sequence
from pathlib import Path

from dispatcher.cli.args import (
    Subparsers,
    add_profile_args,
    add_search_args,
    add_terrain_args,
    add_verbose,
    plan_options,
    terrain_source,
    vehicle_profile,
)
from dispatcher.cli.output import emit_json, error_of, fmt_eta, note, out
from planner.answer import answer
from planner.errors import InvalidOptions, PlannerError
from planner.fields import FieldSet, build_fields, fields_of
from planner.search import PlanOptions, PlanResult, Point
from planner.terrain import Terrain
from planner.vehicle import VehicleProfile

__all__ = ["add"]

logger = logging.getLogger(__name__)

_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


def add(subparsers: Subparsers) -> None:
    """Add the ``plan`` subcommand."""
    p = subparsers.add_parser(
        "plan", help="plan one route (or many with --pairs)",
        description="Plan a route and print a summary, JSON (--json) or a picture (--plot). "
                    "Options left out come from the site (a site file's [truck] and "
                    "[planner]), as the dispatcher would use them.",
        epilog="POINT: a location name; x,y world metres (with a comma); col,row with --cells."
               " Attach a point starting with '-': --from=-20,15. --pairs: a CSV file with "
               "the header from,to, points with a comma quoted (\"384,384\",crusher); it "
               "prints one JSON line per pair and exits 0 once every pair is answered, "
               "failed ones included; a malformed file is an error before any planning.")
    add_terrain_args(p)
    g = p.add_argument_group("route")
    g.add_argument("--from", dest="start", metavar="POINT", help="start point")
    g.add_argument("--to", dest="goal", metavar="POINT", help="goal point")
    g.add_argument("--cells", action="store_true",
                   help="numeric points are cells col,row instead of world metres x,y")
    g.add_argument("--pairs", metavar="FILE.csv",
                   help="plan every from,to row of a CSV file (header 'from,to' required)")
    g.add_argument("--fields", choices=("auto", "all", "none"), default="auto",
                   help="distance fields to build before planning: auto (default) the named "
                        "places a --pairs file uses, none for one route; all: every named "
                        "place; none. An exact route with a field at an endpoint is read out "
                        "of it; any other route carries the optimum beside its cost")
    add_search_args(p, None)
    add_profile_args(p)
    o = p.add_argument_group("output")
    o.add_argument("--json", action="store_true",
                   help="print the route as one JSON object (default: a short summary)")
    o.add_argument("--plot", metavar="OUT.png",
                   help="draw the route(s) on the terrain into this PNG (default: no plot)")
    add_verbose(p)
    p.set_defaults(handler=_cmd_plan, parser=p)


def _cmd_plan(args: argparse.Namespace) -> int:
    if args.pairs is None and (args.start is None or args.goal is None):
        args.parser.error("give --from and --to, or --pairs FILE.csv")
    if args.pairs is not None and (args.start is not None or args.goal is not None):
        args.parser.error("--pairs replaces --from and --to; give one or the other")
    terrain, site = terrain_source(args)
    profile = vehicle_profile(args, site)
    options = plan_options(args, site, algorithm=None)
    plot = _plot_target(args.plot)
    if args.pairs is not None:
        return _run_pairs(args, terrain, profile, options, plot)
    start = _point(args.start, terrain, cells=args.cells, field="start")
    goal = _point(args.goal, terrain, cells=args.cells, field="goal")
    fields = _build_fields(terrain, profile, sorted(terrain.locations)
                           if args.fields == "all" else [])
    result = answer(terrain, start, goal, profile, options)
    logger.info("route %s -> %s on terrain %s: %d cells, %.1f s", args.start, args.goal,
                result.terrain_version, len(result.cells), result.eta_s)
    if plot is not None:
        _write_plot(terrain, [result], plot,
                    title=f"{args.start} -> {args.goal} on {terrain.name or 'terrain'} "
                          f"({result.algorithm}, {profile.name})")
    if args.json:
        emit_json({**_plan_json(result, profile), "fields": [f.describe() for f in fields]})
    else:
        for line in _summary(result, profile, terrain, args.start, args.goal, plot):
            out(line)
    return 0


# -- points ------------------------------------------------------------------------------

def _is_bare_number(text: str, locations: Collection[str]) -> bool:
    """``text`` is one number and no location's name: half of a point split at its comma."""
    text = text.strip()
    return _NUMBER.fullmatch(text) is not None and text not in locations


def _point(text: str, terrain: Terrain, *, cells: bool, field: str) -> Point:
    """A location name, or (text with a comma) a world point ``x,y`` or a cell ``c,r``.

    Raises
    ------
    planner.errors.InvalidOptions
        For empty text, a bare number, or numbers that are not a point.
    planner.errors.UnknownLocation, planner.errors.OutOfBounds
        From the terrain, for a name it does not have or a point off the map.
    """
    text = text.strip()
    what = "cell col,row" if cells else "world point x,y in metres"
    if "," not in text:
        if not text:
            raise InvalidOptions(f"{field} is empty: give a location name or a point",
                                 field=field)
        if _is_bare_number(text, terrain.locations):
            raise InvalidOptions(f"{field} {text!r} is a bare number, not a location: a point"
                                 f" is a {what}, with a comma", field=field)
        return text
    parts = [p.strip() for p in text.split(",")]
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


# -- output ------------------------------------------------------------------------------

def _summary(result: PlanResult, profile: VehicleProfile, terrain: Terrain, start: str,
             goal: str, plot: Path | None) -> list[str]:
    """The short human summary of one route: a heading and one line per figure."""
    alpha = result.alpha if isinstance(result.alpha, str) else f"{result.alpha:g}"
    rows = [
        ("algorithm", f"{result.algorithm} (heuristic {result.heuristic}, alpha {alpha})"),
        ("cells", f"{len(result.cells)}"),
        ("length", f"{result.length_m:.1f} m"),
        ("ETA", f"{fmt_eta(result.eta_s)} ({result.eta_s:.1f} s)"),
        ("cost", f"{result.cost:.1f}"),
        ("max grade", f"{result.max_grade_pct:.1f} %"),
        ("expanded", f"{result.nodes_expanded} nodes"),
        ("plan time", f"{result.plan_ms:.1f} ms"),
        ("answered by", result.method),
        ("optimal", ("yes" if result.optimal else "no")
         + (" (its grid path; the polyline is smoothed from it)" if result.drivable else "")),
    ]
    if result.drivable:
        rows.insert(2, ("drivable", f"{len(result.points)} points, grid path cost "
                                    f"{result.search_cost or 0.0:.1f}"))
        rows.append(("turns", _turns(result, profile)))
    if result.optimal_cost is not None:
        what = "its grid path" if result.drivable else "this route"
        rows.append(("optimum", f"{result.optimal_cost:.1f} ({what} "
                                f"{result.gap_pct or 0.0:.2f} % over it)"))
    if plot is not None:
        rows.append(("plot", str(plot)))
    heading = (f"{start} -> {goal} on {terrain.name or 'terrain'} (version "
               f"{result.terrain_version}), {profile.name} truck")
    return [heading, *(f"  {key:<10} {value}" for key, value in rows)]


def _turns(result: PlanResult, profile: VehicleProfile) -> str:
    """The tightest turn of a drivable route, and where it turns tighter than the truck can."""
    if result.min_turn_radius_m is None:
        return "none (straight)"
    text = f"tightest {result.min_turn_radius_m:.1f} m (truck {profile.turning_radius_m:g} m)"
    if result.tight_turns:
        places = ", ".join(f"({t.x:.0f}, {t.y:.0f}) {t.radius_m:.1f} m"
                           for t in result.tight_turns[:4])
        more = f" and {len(result.tight_turns) - 4} more" if len(result.tight_turns) > 4 else ""
        text += f"; {len(result.tight_turns)} tighter than the truck: {places}{more}"
    return text


def _build_fields(terrain: Terrain, profile: VehicleProfile,
                  places: Sequence[str]) -> FieldSet:
    """The fields of ``places`` for ``profile``, built now; their build time on stderr."""
    fields = fields_of(terrain)
    if places:
        report = build_fields(terrain, places, [profile], threads=os.cpu_count() or 1)
        note(f"fields: {len(report.built)} built in {report.wall_ms / 1e3:.2f} s "
             f"({report.nbytes / 1e6:.1f} MB, {', '.join(places)})"
             + "".join(f"; none for {s}: {why}" for s, why in report.skipped))
    return fields


def _plan_json(result: PlanResult, profile: VehicleProfile) -> dict[str, object]:
    obj = result.as_dict()
    obj["profile"] = profile.as_dict()
    return obj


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


# -- pairs files ---------------------------------------------------------------------------

def _read_pairs(path: str, locations: Collection[str]) -> list[tuple[int, str, str]]:
    """``(line number, from, to)`` of each data row, the whole file checked first.

    Raises
    ------
    planner.errors.InvalidOptions
        For a file that cannot be read, has no ``from,to`` header, a row without
        both columns, or a bare number where a point goes (``13,70`` unquoted),
        naming the line. Nothing is planned from a malformed file.
    """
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
    pairs = []
    for n, row in rows[1:]:
        if len(row) <= max(i, j):
            raise InvalidOptions(f"pairs file {path} line {n}: expected the columns from,to, "
                                 f"got {','.join(row)!r}", field="pairs")
        src, dst = row[i], row[j]
        bare = [f"{name} {v.strip()!r}" for name, v in (("from", src), ("to", dst))
                if _is_bare_number(v, locations)]
        if bare:
            what = " and ".join(bare)
            fixed = _requoted(row, locations)
            numbers = "is a bare number" if len(bare) == 1 else "are bare numbers"
            hint = (f"{what} {numbers}: a point x,y split at its comma? Quote it, as in {fixed}"
                    if fixed is not None else
                    f"{what} {numbers}, not a point: a point is a location name or x,y, its "
                    f'comma quoted in CSV, as in "384,384",crusher')
            raise InvalidOptions(f"pairs file {path} line {n}: {hint}", field="pairs")
        pairs.append((n, src, dst))
    return pairs


def _requoted(row: Sequence[str], locations: Collection[str]) -> str | None:
    """``row`` as CSV with two adjacent bare numbers joined into one quoted point, if any.

    >>> _requoted(["13", "70", "crusher"], ())
    '"13,70",crusher'
    >>> _requoted(["13", "70"], ["crusher"])
    '"13,70",crusher'
    >>> _requoted(["1,2", "13", "70"], ())
    '"1,2","13,70"'
    >>> _requoted(["crusher", "13"], ["crusher"]) is None
    True
    """
    for k in range(len(row) - 1):
        if _is_bare_number(row[k], locations) and _is_bare_number(row[k + 1], locations):
            cells = [*row[:k], f"{row[k].strip()},{row[k + 1].strip()}", *row[k + 2:]]
            if len(cells) < 2:  # the other point is missing too: show where it goes
                cells.append(min(locations, default="crusher"))
            return ",".join(_csv_cell(c) for c in cells)
    return None


def _csv_cell(text: str) -> str:
    """``text`` stripped, quoted as CSV writes it when it holds a comma or a quote."""
    text = text.strip()
    return f'"{text.replace(chr(34), chr(34) * 2)}"' if "," in text or '"' in text else text


def _run_pairs(args: argparse.Namespace, terrain: Terrain, profile: VehicleProfile,
               options: PlanOptions, plot: Path | None) -> int:
    pairs = _read_pairs(args.pairs, terrain.locations)
    places = sorted({p.strip() for _, a, b in pairs for p in (a, b)} & set(terrain.locations))
    _build_fields(terrain, profile, {"auto": places, "all": sorted(terrain.locations),
                                     "none": []}[args.fields])
    routes: list[PlanResult] = []
    labels: list[str] = []
    failed = 0
    for _, src, dst in pairs:
        try:
            start = _point(src, terrain, cells=args.cells, field="start")
            goal = _point(dst, terrain, cells=args.cells, field="goal")
            result = answer(terrain, start, goal, profile, options)
        except PlannerError as exc:
            failed += 1
            code, message = error_of(exc)
            emit_json({"from": src, "to": dst, "error": {"code": code.value,
                                                         "message": message}})
            continue
        emit_json({"from": src, "to": dst, **_plan_json(result, profile)})
        routes.append(result)
        labels.append(f"{src.strip()} -> {dst.strip()}")
    logger.info("planned %d pairs from %s on terrain %s: %d failed", len(pairs), args.pairs,
                terrain.version, failed)
    if plot is not None:
        _write_plot(terrain, routes, plot, labels=labels,
                    title=f"{len(routes)} routes on {terrain.name or 'terrain'}")
    return 0
