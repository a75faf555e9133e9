"""``pitdispatch sim``: a shift of simulated trucks against a dispatcher.

The dispatcher is a running ``serve`` reached over Zenoh (``--connect``), or
one started in this process on an in-memory bus (``--embedded``). The flags
are checked before either is started: ``--hours 0`` or more ``--trucks`` than
the site's fleet is a ``bad_request``, not a run that fails later.

Started before its router, it waits ``--connect-timeout`` for it (one line on
stderr says so). SIGINT or SIGTERM ends the shift at the sim time reached:
report.json (``run.stopped`` true), trips.csv and the plots cover the shift so
far, the summary is printed, and the status is 0. A signal while it waits for
a dispatcher gives the report of a shift of 0 s; one while it waits for the
router prints ``stopped`` (there is no shift yet) and exits 0 too.
"""

from __future__ import annotations

import argparse
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING

from dispatcher.cli.args import (
    Subparsers,
    add_connect_args,
    add_connect_timeout,
    add_shift_args,
    add_verbose,
    add_zenoh_config,
    check_shift,
    client_bus,
    setting_default,
)
from dispatcher.cli.output import error_of, fail, out
from dispatcher.cli.signals import Stopped, stop_on_signals
from dispatcher.protocol import ErrorCode, Keys
from dispatcher.site import load_site

if TYPE_CHECKING:
    from dispatcher.transport import Bus

__all__ = ["add"]


def add(subparsers: Subparsers) -> None:
    """Add the ``sim`` subcommand."""
    p = subparsers.add_parser(
        "sim", help="run a shift of simulated trucks against a dispatcher",
        description="Simulate a shift: trucks drive the dispatcher's routes under the "
                    "slope-speed model; writes report.json, trips.csv and plots to --out.")
    p.add_argument("--site", default=setting_default("site"), metavar="NAME|FILE",
                   help="built-in site or site .toml, the dispatcher's (default %(default)s)")
    add_shift_args(p, speedup=None)
    p.add_argument("--prefix", default=setting_default("prefix"),
                   help="key prefix, the dispatcher's (default %(default)s)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--embedded", action="store_true",
                       help="start a dispatcher in this process, on an in-memory bus (default:"
                            " connect to a running one)")
    add_connect_args(where, "Zenoh router of a running dispatcher")
    add_connect_timeout(p)
    add_zenoh_config(p)
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (default: a bar on stderr)")
    add_verbose(p)
    p.set_defaults(handler=_cmd_sim)


def _cmd_sim(args: argparse.Namespace) -> int:
    from fleet_sim.model import DispatcherTimeout
    from fleet_sim.run import run_shift

    for flag, given in (("--zenoh-config", args.zenoh_config),
                        ("--connect-timeout", args.connect_timeout)):
        if args.embedded and given is not None:
            return fail(ErrorCode.BAD_REQUEST, f"{flag} configures a Zenoh session; "
                                               f"--embedded has none (drop one of them)")
    site = load_site(args.site)
    check_shift(args, len(site.fleet))
    try:
        keys = Keys(args.prefix, site.name)
    except ValueError as exc:
        return fail(*error_of(exc))
    with stop_on_signals() as stop:
        bus_ctx: AbstractContextManager[Bus]
        if args.embedded:
            from dispatcher.server import in_process  # the whole service, only when embedded

            bus_ctx = in_process(site, prefix=args.prefix)
        else:
            try:
                with stop.raising():  # waiting for the router: a signal ends the wait
                    bus_ctx = client_bus(args)
            except Stopped:
                out("stopped before the Zenoh router answered: no shift ran")
                return 0
            except (ConnectionError, ValueError) as exc:
                return fail(*error_of(exc))
        try:
            with bus_ctx as bus:
                report = run_shift(site, bus, keys, trucks=args.trucks, hours=args.hours,
                                   seed=args.seed, out_dir=args.out, speedup=args.speedup,
                                   progress=not args.no_progress, stop=stop)
        except (TimeoutError, DispatcherTimeout, ValueError) as exc:  # ValueError: [shift]
            return fail(*error_of(exc))
    from fleet_sim.report import summary_table

    out(summary_table(report))
    if report["run"]["stopped"]:
        out(f"stopped by a signal at sim time {report['duration_s'] / 3600:.2f} h of "
            f"{args.hours:g} h")
    if args.out:
        out(f"report, trips and plots in {args.out}")
    return 0
