"""``pitdispatch dashboard``: the live web page of a site, fed over Zenoh, until Ctrl-C.

Started before its router, it waits ``--connect-timeout`` for it (one line on
stderr says so); a signal meanwhile stops it (``stopped``, exit 0).
"""

from __future__ import annotations

import argparse

from dispatcher.cli.args import (
    Subparsers,
    add_connect_args,
    add_connect_timeout,
    add_verbose,
    add_zenoh_config,
    client_bus,
    connect_endpoints,
    setting_default,
)
from dispatcher.cli.output import error_of, fail, out
from dispatcher.cli.signals import Stopped, stop_on_signals
from dispatcher.protocol import Keys
from dispatcher.site import SiteError, load_site

__all__ = ["add"]


def add(subparsers: Subparsers) -> None:
    """Add the ``dashboard`` subcommand."""
    p = subparsers.add_parser(
        "dashboard", help="serve the live dispatcher dashboard (web page) for a site",
        description="Subscribe to a site over Zenoh and serve a live page: the terrain with "
                    "every truck, latency/throughput tiles and charts, truck and task tables "
                    "(pushed by server-sent events). Endpoints: / /events /api/state "
                    "/terrain.png. Stops cleanly on SIGINT/SIGTERM.")
    add_connect_args(p, "Zenoh router to connect to")
    add_connect_timeout(p)
    add_zenoh_config(p)
    p.add_argument("--port", type=int, default=8050,
                   help="HTTP port (default %(default)s; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1",
                   help="HTTP address (default %(default)s; 0.0.0.0 serves every interface)")
    p.add_argument("--site", default=setting_default("site"), metavar="NAME|FILE",
                   help="built-in site or site .toml, the dispatcher's (default %(default)s)")
    p.add_argument("--prefix", default=setting_default("prefix"),
                   help="key prefix, the dispatcher's (default %(default)s)")
    add_verbose(p)
    p.set_defaults(handler=_cmd_dashboard)


def _cmd_dashboard(args: argparse.Namespace) -> int:
    from dispatcher.dashboard.server import Dashboard, run_dashboard

    try:
        site = load_site(args.site)
        keys = Keys(args.prefix, site.name)
    except (SiteError, ValueError) as exc:
        return fail(*error_of(exc))
    endpoints = connect_endpoints(args)

    def ready(dash: Dashboard) -> None:
        out(f"dashboard at {dash.url} for {keys.root} (Zenoh {', '.join(endpoints)}); "
            f"Ctrl-C to stop")

    with stop_on_signals() as stop:
        try:
            with stop.raising():  # waiting for the router: a signal ends the wait
                bus = client_bus(args)
        except Stopped:
            out("stopped")
            return 0
        except (ConnectionError, ValueError) as exc:
            return fail(*error_of(exc))
        try:
            with bus:
                run_dashboard(bus, keys, site, args.host, args.port, stop, on_ready=ready)
        except ConnectionError as exc:
            return fail(*error_of(exc))
    out("stopped")
    return 0
