"""The ``pitdispatch`` command line: one module per subcommand, one error map.

Usage::

    pitdispatch plan [--site NAME|FILE.toml | --terrain FILE [--cell-size M]]
                     --from POINT --to POINT [--cells] [search options]
                     [--profile loaded|empty] [truck overrides] [--json] [--plot OUT.png]
    pitdispatch plan [terrain, search and truck options] --pairs PAIRS.csv [--plot OUT.png]
    pitdispatch matrix [--site NAME|FILE.toml | --terrain FILE [--cell-size M]]
                       [--locations A,B,...] [search and truck options] [--json]
    pitdispatch serve [--site S] [--settings F] [--listen EP | --connect EP [--connect-timeout S]]
                      [--zenoh-config F] [--workers N] [--metrics-port P]
    pitdispatch sim [--site S] [--embedded | --connect EP [--connect-timeout S]
                    [--zenoh-config F]] [--trucks N] [--hours H] [--seed S] [--speedup N]
                    [--out DIR]
    pitdispatch dashboard [--connect EP] [--connect-timeout S] [--zenoh-config F] [--port N]
                          [--site S]
    pitdispatch dashboard --replay FILE [--speed N] [--loop] [--port N] [--site S]
    pitdispatch demo [--listen EP] [--port N] [--metrics-port P] [--speedup N] [--out DIR]
    pitdispatch record --out FILE [--force] [--max-mb MB] [--duration S] [--site S]
                       [--prefix P] [--connect EP] [--connect-timeout S] [--zenoh-config F]
    pitdispatch replay FILE [--speed N] [--loop] [--connect EP] [--connect-timeout S]
                       [--zenoh-config F]

``pitdispatch COMMAND --help`` lists every option with its default.

Terrain: ``--site`` takes a built-in site (``demo``, the default; ``pit``, the
2 km pit with 6 shovels and 50 trucks; ``demo-single-ramp``, the traffic stress
site) or a site ``.toml`` file (:mod:`dispatcher.site`); ``plan`` and ``matrix`` then use the
site's truck (``[truck]``, ``[profiles.loaded]``/``[profiles.empty]``) and,
for options not given, its ``[planner]`` defaults and search budget, as the
dispatcher would (``matrix`` keeps ``exact`` unless told otherwise).
``--terrain FILE`` is a bare terrain: the default truck, no search budget.
Units on the command line are the flags' (``--grade-limit 12`` is 12 per
cent; a site file's ``grade_limit = 0.12`` is a fraction), and a grade limit
below 1 is refused as a fraction given by mistake.

A POINT is a location name (``crusher``), or, when it contains a comma, world
metres ``x,y`` (the nearest cell), or with ``--cells`` a cell ``col,row``.
A bare number (``13``) is neither, and is refused. A point starting with
``-`` must be attached: ``--from=-20,15``.

``--pairs`` reads a CSV file whose first line is the header ``from,to`` (extra
columns are ignored; blank lines and lines starting with ``#`` are skipped).
A point with a comma must be quoted: ``"384,384",crusher``. The whole file is
checked before anything is planned: an unreadable file, a missing header, a
row without both columns, or a bare number where a point goes (``13,70``
unquoted, which CSV reads as two points ``13`` and ``70``) is an error of
the command (status 1, naming the line): a file written wrong once is
usually wrong throughout, and one error beats a line of errors per row. A
well-formed file prints one JSON line per pair, in file order: the route as
with ``--json`` plus ``from`` and ``to``, or ``{"from", "to", "error": {"code",
"message"}}`` for a pair that could not be planned (unknown location, off the
map, blocked, no route, search budget).

Exit status:

- 0: done; ``serve``, ``dashboard``, ``demo``, ``record`` and ``replay`` stopped by
  SIGINT or SIGTERM (also while waiting for their router); ``record`` stopped by
  ``--duration`` or ``--max-mb`` (it says which); ``sim`` stopped by one, its report
  covering the shift so far (``run.stopped``).
  With ``--pairs``, 0 once every pair has its line, including pairs that
  failed (their failure is in their line, not in the status);
- 1: the command failed. One line goes to stderr:
  ``pitdispatch: error [<code>]: <message>``, the code a
  :class:`dispatcher.protocol.ErrorCode` as on the dispatcher's wire:
  ``unknown_location``, ``out_of_bounds``, ``start_blocked``,
  ``goal_blocked``, ``unreachable``; ``timeout`` for a spent search budget
  or a dispatcher that does not answer; ``unavailable`` for a Zenoh router
  that did not accept the session within ``--connect-timeout`` or a port in
  use (the same command can work later); ``bad_request`` for everything the
  user can fix in the arguments or files: an option or truck value, a terrain,
  site, settings, Zenoh config, pairs or recording file. The planner's own
  ``bad_terrain`` and ``budget_exceeded`` print as ``bad_request`` and
  ``timeout``, as the dispatcher sends them. :mod:`dispatcher.cli.output` holds the map;
- 2: a usage error (argparse), with the usage on stderr.

Any other exception is a bug and propagates with its traceback.

Adding a subcommand: a module ``dispatcher/cli/<name>.py`` with
``add(subparsers)``, which builds its parser (shared options from
:mod:`dispatcher.cli.args`) and calls ``set_defaults(handler=_cmd_<name>)`` (the
deploy tests check a unit's command by that name), listed in
:data:`SUBCOMMANDS`. Handlers print through
:mod:`dispatcher.cli.output` only. Modules with heavy or networked
dependencies (zenoh, matplotlib, the service) are imported inside handlers,
never at the top of a module of this package: ``plan`` and ``matrix`` must
not import zenoh.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Sequence

from dispatcher.cli import (
    acl,
    credentials,
    dashboard,
    demo,
    matrix,
    plan,
    record,
    serve,
    sim,
    task,
    terrain,
    trucks,
)
from dispatcher.cli.args import Subparsers, add_verbose
from dispatcher.cli.output import PROG, error_of, fail, setup_logging
from dispatcher.errors import DispatchError
from dispatcher.site import SiteError
from planner.errors import PlannerError

__all__ = ["SUBCOMMANDS", "build_parser", "main"]

logger = logging.getLogger(__name__)

SUBCOMMANDS: tuple[Callable[[Subparsers], None], ...] = (
    plan.add, matrix.add, serve.add, sim.add, dashboard.add, demo.add, record.add, task.add,
    terrain.add, trucks.add, credentials.add, acl.add)
"""Each adds one subcommand, in the order ``--help`` lists them."""

_FAILURES = (PlannerError, DispatchError, SiteError)
"""What a handler may let escape: failures the user can act on, not bugs."""


def build_parser() -> argparse.ArgumentParser:
    """The ``pitdispatch`` argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Fleet dispatch for unmanned open-pit mining trucks.")
    add_verbose(parser, default=0)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``pitdispatch`` with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    Failures print one line to stderr and give 1; usage errors raise
    ``SystemExit(2)`` from argparse; other exceptions propagate.
    """
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        return int(args.handler(args))
    except _FAILURES as exc:
        logger.debug("command %s failed", args.command, exc_info=True)
        return fail(*error_of(exc))
