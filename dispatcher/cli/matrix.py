"""``pitdispatch matrix``: travel times and distances among a site's named locations.

This module must not import zenoh.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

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
from dispatcher.cli.output import emit_json, fmt_eta, out
from planner.matrix import TravelMatrix, travel_matrix
from planner.terrain import Terrain

__all__ = ["add"]

DEFAULT_ALGORITHM = "exact"
"""A matrix is for comparing travel times, so by default every entry is optimal."""


def add(subparsers: Subparsers) -> None:
    """Add the ``matrix`` subcommand."""
    p = subparsers.add_parser(
        "matrix", help="travel-time and distance matrix among named locations",
        description="Plan every ordered pair of named locations and print travel times "
                    "(min:s) and distances (km), or JSON. Options left out come from the "
                    "site (a site file's [truck] and [planner]), except the algorithm: "
                    f"{DEFAULT_ALGORITHM} unless given.")
    add_terrain_args(p)
    p.add_argument("--locations", metavar="A,B,...",
                   help="comma-separated location names (default: all, sorted)")
    add_search_args(p, DEFAULT_ALGORITHM)
    add_profile_args(p)
    p.add_argument("--json", action="store_true",
                   help="print the matrix as one JSON object (default: two tables)")
    add_verbose(p)
    p.set_defaults(handler=_cmd_matrix, parser=p)


def _cmd_matrix(args: argparse.Namespace) -> int:
    terrain, site = terrain_source(args)
    profile = vehicle_profile(args, site)
    options = plan_options(args, site, algorithm=DEFAULT_ALGORITHM)
    names = None
    if args.locations is not None:
        names = [n.strip() for n in args.locations.split(",") if n.strip()]
    m = travel_matrix(terrain, profile, names, options)
    if args.json:
        obj = m.as_dict()
        obj["profile"] = profile.as_dict()
        emit_json(obj)
    else:
        for line in _tables(m, terrain):
            out(line)
    return 0


def _tables(m: TravelMatrix, terrain: Terrain) -> list[str]:
    """A heading, then the travel-time and the distance table, ``-`` where there is no route."""
    def table(heading: str, cells: Sequence[Sequence[str]]) -> list[str]:
        corner = "from \\ to"
        first = max(len(corner), *(len(n) for n in m.names))
        widths = [max(len(name), *(len(row[j]) for row in cells))
                  for j, name in enumerate(m.names)]
        lines = [heading, "  ".join([corner.ljust(first),
                                     *(n.rjust(w) for n, w in zip(m.names, widths,
                                                                  strict=True))])]
        for name, row in zip(m.names, cells, strict=True):
            lines.append("  ".join([name.ljust(first),
                                    *(v.rjust(w) for v, w in zip(row, widths, strict=True))]))
        return lines

    optimal = ", optimal" if m.optimal else ""
    heading = (f"{len(m.names)} locations on {terrain.name or 'terrain'} (version "
               f"{m.terrain_version}), {m.profile} truck, {m.algorithm}{optimal}; - = no route")
    eta = table("travel time (min:s)", [[fmt_eta(v) for v in row] for row in m.eta_s])
    km = table("distance (km)", [["-" if v is None else f"{v / 1000:.2f}" for v in row]
                                 for row in m.length_m])
    return [heading, "", *eta, "", *km]
