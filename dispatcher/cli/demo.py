"""``pitdispatch demo``: router, dispatcher, fleet and dashboard in one process, until Ctrl-C.

The wiring is :func:`dispatcher.demo.run_demo`; this module turns flags into
:class:`~dispatcher.demo.DemoOptions` and prints what it reports.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dispatcher.cli.args import (
    Subparsers,
    add_shift_args,
    add_verbose,
    check_shift,
    setting_default,
    workers_help,
)
from dispatcher.cli.output import error_of, fail, out
from dispatcher.cli.signals import stop_on_signals
from dispatcher.site import SiteError

__all__ = ["add"]


def add(subparsers: Subparsers) -> None:
    """Add the ``demo`` subcommand."""
    p = subparsers.add_parser(
        "demo", help="run router, dispatcher, fleet and dashboard until Ctrl-C",
        description="The whole system on one machine: an embedded Zenoh router and the "
                    "dispatcher, a simulated fleet driving its routes in real time at "
                    "--speedup, the live dashboard and Prometheus /metrics. Prints where "
                    "to look; stops cleanly on Ctrl-C (SIGINT) or SIGTERM.")
    p.add_argument("--site", default=setting_default("site"), metavar="NAME|FILE",
                   help="built-in site or site .toml (default %(default)s)")
    p.add_argument("--listen", default=setting_default("listen")[0], metavar="ENDPOINT",
                   help="the router's endpoint (default %(default)s)")
    p.add_argument("--port", type=int, default=8050,
                   help="dashboard HTTP port (default %(default)s)")
    p.add_argument("--no-dashboard", action="store_true",
                   help="run without the dashboard (default: with it)")
    p.add_argument("--metrics-port", type=int, default=9464, metavar="PORT",
                   help="dispatcher Prometheus /metrics port (default %(default)s)")
    p.add_argument("--workers", type=int, default=setting_default("workers"), metavar="N",
                   help=workers_help(setting_default("workers")))
    p.add_argument("--secure", action="store_true",
                   help="TLS with client certificates and deny-by-default access control, "
                        "certificates made on the fly (openssl), the dashboard behind a "
                        "login (default: plain TCP, open)")
    add_shift_args(p, speedup=20.0)
    add_verbose(p)
    p.set_defaults(handler=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from dispatcher.demo import DemoOptions, run_demo  # router, service, fleet: only here

    check_shift(args)  # --trucks against the fleet: run_demo, once the site is loaded
    opts = DemoOptions(site=args.site, listen=args.listen, metrics_port=args.metrics_port,
                       dashboard_port=None if args.no_dashboard else args.port,
                       workers=args.workers, speedup=args.speedup, hours=args.hours,
                       trucks=args.trucks, seed=args.seed,
                       out=Path(args.out) if args.out else None, secure=args.secure)
    try:
        with stop_on_signals() as stop:
            report = run_demo(opts, stop, out)
    except (SiteError, ConnectionError, ValueError) as exc:
        return fail(*error_of(exc))
    if report is not None:
        from fleet_sim.report import summary_table

        out(summary_table(report))
        if args.out:
            out(f"report, trips and plots in {args.out}")
    out("stopped")
    return 0
