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

``--algorithm A[,B...]`` (``--embedded`` only: a running dispatcher plans
with its own site's defaults) sets the embedded dispatcher's default planner
algorithm. With several, the same shift (site, trucks, seed, hours) runs once
per algorithm, each against a fresh dispatcher, into ``--out/<algorithm>/``,
and ``--out/compare.json`` and the printed table set them side by side
(:func:`fleet_sim.report.compare_reports`). A signal ends the shift under way
and runs no further algorithm; the comparison covers the runs made.
"""

from __future__ import annotations

import argparse
from contextlib import AbstractContextManager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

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
from dispatcher.cli.signals import StopEvent, Stopped, stop_on_signals
from dispatcher.protocol import ErrorCode, Keys
from dispatcher.site import Site, load_site
from planner.search import ALGORITHMS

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
    p.add_argument("--algorithm", type=_algorithms, metavar="A[,B...]",
                   help=f"planner algorithm of the --embedded dispatcher, one of "
                        f"{', '.join(ALGORITHMS)}; a comma list runs the same shift once per "
                        f"algorithm into --out/<algorithm>/ and compares them in "
                        f"--out/compare.json (default: the site's [planner] algorithm)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (default: a bar on stderr)")
    p.add_argument("--trace", action="store_true",
                   help="write trace.csv in --out: every truck's position each second of "
                        "sim time")
    p.add_argument("--no-traffic", action="store_true",
                   help="trucks drive their routes without clearances even where the site "
                        "has [traffic] (the --embedded dispatcher grants none)")
    add_verbose(p)
    p.set_defaults(handler=_cmd_sim)


def _algorithms(text: str) -> tuple[str, ...]:
    """``--algorithm``: a comma list of distinct :data:`~planner.search.ALGORITHMS` (argparse
    ``type``)."""
    names = tuple(n.strip() for n in text.split(","))
    for n in names:
        if n not in ALGORITHMS:
            raise argparse.ArgumentTypeError(f"unknown algorithm {n!r} (choose from "
                                             f"{', '.join(ALGORITHMS)}; a comma list for several)")
    if len(set(names)) < len(names):
        raise argparse.ArgumentTypeError(f"{text!r} names an algorithm twice")
    return names


def _with_algorithm(site: Site, algorithm: str) -> Site:
    """``site`` with ``algorithm`` as its planner's default (the site's own: ``site`` itself).

    The site's ``alpha`` belongs to its own algorithm, so another one gets its own
    default alpha, as a request naming that algorithm would
    (:meth:`~dispatcher.site.PlannerDefaults.options`).
    """
    if algorithm == site.planner.algorithm:
        return site
    return replace(site, planner=replace(site.planner, algorithm=algorithm, alpha=None))


def _cmd_sim(args: argparse.Namespace) -> int:
    for flag, given in (("--zenoh-config", args.zenoh_config),
                        ("--connect-timeout", args.connect_timeout)):
        if args.embedded and given is not None:
            return fail(ErrorCode.BAD_REQUEST, f"{flag} configures a Zenoh session; "
                                               f"--embedded has none (drop one of them)")
    if args.algorithm is not None and not args.embedded:
        return fail(ErrorCode.BAD_REQUEST, "--algorithm sets the planner of the dispatcher "
                                           "--embedded starts; over --connect the running "
                                           "dispatcher plans with its own site's algorithm "
                                           "(add --embedded, or drop --algorithm)")
    site = load_site(args.site)
    if args.no_traffic and site.traffic is not None:
        site = replace(site, traffic=None)
    check_shift(args, len(site.fleet))
    try:
        keys = Keys(args.prefix, site.name)
    except ValueError as exc:
        return fail(*error_of(exc))
    algorithms: tuple[str, ...] = args.algorithm or (site.planner.algorithm,)
    several = len(algorithms) > 1
    reports: dict[str, dict[str, Any]] = {}
    with stop_on_signals() as stop:
        for algorithm in algorithms:
            out_dir = Path(args.out, algorithm) if several and args.out else args.out
            rc, got = _shift(args, _with_algorithm(site, algorithm), keys, stop, out_dir)
            if got is None:
                return rc
            reports[algorithm] = report = got
            if stop.is_set():
                break  # a signal ends the comparison too: no further algorithm runs
    from fleet_sim.report import compare_reports, comparison_table, summary_table

    if several:
        comparison = compare_reports(reports)
        out(comparison_table(comparison))
    else:
        out(summary_table(report))
    if report["run"]["stopped"]:
        out(f"stopped by a signal at sim time {report['duration_s'] / 3600:.2f} h of "
            f"{args.hours:g} h" + (f" ({report['run']['algorithm']})" if several else ""))
    if args.out and several:
        from fleet_sim.report import write_comparison

        path = write_comparison(comparison, args.out)
        out(f"reports, trips and plots in {Path(args.out, '<algorithm>')}/, the comparison "
            f"in {path}")
    elif args.out:
        out(f"report, trips and plots in {args.out}")
    return 0


def _shift(args: argparse.Namespace, site: Site, keys: Keys, stop: StopEvent,
           out_dir: str | Path | None) -> tuple[int, dict[str, Any] | None]:
    """One shift against the embedded or the connected dispatcher: ``(0, report)``, or the exit
    status and None once the failure is printed (or the wait for the router stopped)."""
    from fleet_sim.model import DispatcherTimeout
    from fleet_sim.run import run_shift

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
            return 0, None
        except (ConnectionError, ValueError) as exc:
            return fail(*error_of(exc)), None
    try:
        with bus_ctx as bus:
            report = run_shift(site, bus, keys, trucks=args.trucks, hours=args.hours,
                               seed=args.seed, out_dir=out_dir, speedup=args.speedup,
                               progress=not args.no_progress, stop=stop,
                               algorithm=site.planner.algorithm if args.embedded else None,
                               trace_period_s=1.0 if args.trace else None)
    except (TimeoutError, DispatcherTimeout, ValueError) as exc:  # ValueError: [shift]
        return fail(*error_of(exc)), None
    return 0, report
