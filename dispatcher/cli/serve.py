"""``pitdispatch serve``: run the dispatcher over Zenoh until SIGINT or SIGTERM.

With ``--connect`` it is a Zenoh client that waits ``--connect-timeout`` for
its router; a signal while it starts (waiting for the router included) stops
it there: what was opened is closed, it prints ``stopped`` and exits 0.

Settings come from flags > ``PITDISPATCH_*`` environment > ``--settings`` file >
the defaults of :class:`~dispatcher.settings.ServiceSettings`. So every flag's
argparse default is None (a flag left out must not hide the environment or the
file), and ``--help`` reads the defaults it shows from ``ServiceSettings``.
"""

from __future__ import annotations

import argparse
from contextlib import ExitStack

from pydantic import ValidationError

from dispatcher.cli.args import (
    Subparsers,
    add_connect_timeout,
    add_verbose,
    add_zenoh_config,
    setting_default,
    workers_help,
)
from dispatcher.cli.output import error_of, fail, out
from dispatcher.cli.signals import Stopped, stop_on_signals
from dispatcher.settings import SettingsFileError, build_settings
from dispatcher.site import SiteError, load_site
from dispatcher.store import StoreError

__all__ = ["add"]


def add(subparsers: Subparsers) -> None:
    """Add the ``serve`` subcommand."""
    d = setting_default
    p = subparsers.add_parser(
        "serve", help="run the dispatcher over Zenoh",
        description="Run the dispatcher: route requests, haul tasks and terrain updates over "
                    "Zenoh. Starts an embedded Zenoh router on --listen unless --connect is "
                    "given. Settings: flags > PITDISPATCH_* environment > --settings file > "
                    "the defaults shown here. Stops cleanly on SIGINT/SIGTERM.")
    p.add_argument("--site", metavar="NAME|FILE",
                   help=f"built-in site name or site .toml file (default {d('site')})")
    p.add_argument("--settings", metavar="FILE",
                   help="settings file (.toml or .json; default: none, or "
                        "PITDISPATCH_SETTINGS_FILE)")
    p.add_argument("--prefix", help=f"key prefix (default {d('prefix')})")
    p.add_argument("--dispatcher-id", metavar="ID",
                   help=f"this dispatcher's id, unique within the site (default "
                        f"{d('dispatcher_id')})")
    p.add_argument("--mode", choices=("router", "peer", "client"),
                   help=f"Zenoh mode (default {d('zenoh_mode')}; client when --connect is "
                        f"given)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"Zenoh listen endpoint, repeatable (default "
                        f"{', '.join(d('listen'))}; none with --connect)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh router to connect to, repeatable (default: none)")
    add_connect_timeout(p)
    add_zenoh_config(p)
    p.add_argument("--workers", type=int, metavar="N", help=workers_help(d("workers")))
    p.add_argument("--data-dir", metavar="DIR",
                   help=f"task store directory: tasks, statuses, routes and terrain edits "
                        f"survive a restart there (default {d('data_dir')})")
    p.add_argument("--store", metavar="URL",
                   help="task store URL instead of --data-dir: sqlite:///PATH or "
                        "postgresql://USER@HOST[:PORT]/DB (default: SQLite in --data-dir)")
    p.add_argument("--lease-ttl", type=float, metavar="S",
                   help=f"with a store: how long this dispatcher's leases last unrenewed; "
                        f"survivors take a dead one's trucks and tasks after it (default "
                        f"{d('lease_ttl_s'):g})")
    p.add_argument("--queue-bound", type=int, metavar="N",
                   help=f"plans in flight before 'overloaded' (default {d('queue_bound')})")
    p.add_argument("--plan-timeout", type=float, metavar="S",
                   help=f"cap on any search's time, seconds (default {d('plan_timeout_s'):g})")
    metrics = d("metrics_port")
    p.add_argument("--metrics-port", type=int, metavar="PORT",
                   help=f"serve Prometheus /metrics on this port (default: "
                        f"{'off' if metrics is None else metrics})")
    add_verbose(p)
    p.set_defaults(handler=_cmd_serve)


def _cmd_serve(args: argparse.Namespace) -> int:
    from dispatcher.server import Server  # the service and its transport: only to serve

    flags = {"site": args.site, "prefix": args.prefix, "dispatcher_id": args.dispatcher_id,
             "zenoh_mode": args.mode, "listen": args.listen, "connect": args.connect,
             "connect_timeout_s": args.connect_timeout,
             "workers": args.workers, "queue_bound": args.queue_bound,
             "metrics_port": args.metrics_port, "plan_timeout_s": args.plan_timeout,
             "zenoh_config": args.zenoh_config, "data_dir": args.data_dir,
             "store": args.store, "lease_ttl_s": args.lease_ttl}
    try:
        settings = build_settings(flags, settings_file=args.settings)
    except (ValidationError, SettingsFileError) as exc:
        code, message = error_of(exc)
        return fail(code, f"settings: {message}")
    with stop_on_signals() as stop, ExitStack() as stack:
        try:
            site = load_site(settings.site)
            with stop.raising():  # a client may wait for its router here: a signal ends that
                service = stack.enter_context(Server(settings, site))
        except Stopped:  # Server.start closed what it had opened
            out("stopped")
            return 0
        except (SiteError, StoreError, ConnectionError, ValueError) as exc:
            return fail(*error_of(exc))
        where = ", ".join(settings.listen or settings.connect)
        workers = service.pool.workers if service.pool is not None else 0
        out(f"dispatcher {settings.dispatcher_id} serving site {site.name} "
            f"(terrain {site.terrain.version}) on {where} as {settings.zenoh_mode}; "
            f"{workers} planning workers")
        if service.metrics_server is not None:
            out(f"metrics at {service.metrics_server.url}")
        stop.wait()
    out("stopped")
    return 0
