"""``pitdispatch dashboard``: the live web page of a site, fed over Zenoh, until Ctrl-C.

Started before its router, it waits ``--connect-timeout`` for it (one line on
stderr says so); a signal meanwhile stops it (``stopped``, exit 0).

With ``--replay FILE`` (a ``pitdispatch record`` file) there is no Zenoh at
all: the page runs on an in-memory bus that a player thread feeds from the
file at ``--speed`` (:func:`dispatcher.recording.replay`), once or
``--loop``. The keys are the recording's; so is the site of the map unless
``--site`` names it (a built-in site by the recording's name; a recording of
a site from a ``.toml`` file needs ``--site FILE.toml``, or the map stays
blank). When the file ends the page keeps its last state until Ctrl-C (the
liveliness tokens alive at the end stay declared); a garbage line stops the
command with ``bad_request``.
"""

from __future__ import annotations

import argparse
import threading
from typing import TYPE_CHECKING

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
from dispatcher.cli.output import error_of, fail, note, out
from dispatcher.cli.record import play_summary, speed_arg
from dispatcher.cli.signals import StopEvent, Stopped, stop_on_signals
from dispatcher.protocol import ErrorCode, Keys
from dispatcher.site import Site, SiteError, load_site

if TYPE_CHECKING:
    from dispatcher.dashboard.server import Dashboard
    from dispatcher.recording import RecordingHeader

__all__ = ["add"]

_PLAYER_JOIN_S = 10.0
"""How long the command waits for the player thread after the page stopped."""


def add(subparsers: Subparsers) -> None:
    """Add the ``dashboard`` subcommand."""
    p = subparsers.add_parser(
        "dashboard", help="serve the live dispatcher dashboard (web page) for a site",
        description="Subscribe to a site over Zenoh (or replay a recording) and serve a live "
                    "page: the terrain with every truck, latency/throughput tiles and charts, "
                    "truck and task tables (pushed by server-sent events). Endpoints: / "
                    "/events /api/state /terrain.png. Stops cleanly on SIGINT/SIGTERM.")
    source = p.add_mutually_exclusive_group()
    add_connect_args(source, "Zenoh router to connect to")
    source.add_argument("--replay", metavar="FILE",
                        help="show a `pitdispatch record` file instead, on an in-memory bus: "
                             "no Zenoh (default: live over --connect)")
    add_connect_timeout(p)
    add_zenoh_config(p)
    p.add_argument("--speed", type=speed_arg, metavar="N",
                   help="with --replay: recorded seconds per second, 0 = as fast as "
                        "possible (default 1)")
    p.add_argument("--loop", action="store_true",
                   help="with --replay: start again at the end (default: once)")
    p.add_argument("--port", type=int, default=8050,
                   help="HTTP port (default %(default)s; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1",
                   help="HTTP address (default %(default)s; 0.0.0.0 serves every interface)")
    p.add_argument("--site", metavar="NAME|FILE",
                   help=f"built-in site or site .toml, the dispatcher's (default "
                        f"{setting_default('site')}; with --replay the recording's)")
    p.add_argument("--prefix",
                   help=f"key prefix, the dispatcher's (default {setting_default('prefix')}; "
                        f"with --replay the recording's)")
    p.add_argument("--credentials", metavar="FILE",
                   help="who may use the HTTP API at /api/v1: a credentials file of users "
                        "and tokens (`pitdispatch credentials`); default: none, so anyone "
                        "may read and nobody may act (no API with --replay)")
    add_verbose(p)
    p.set_defaults(handler=_cmd_dashboard)


def _cmd_dashboard(args: argparse.Namespace) -> int:
    if args.replay is not None:
        return _replay_dashboard(args)
    for flag, given in (("--speed", args.speed), ("--loop", args.loop or None)):
        if given is not None:
            return fail(ErrorCode.BAD_REQUEST, f"{flag} applies to --replay only")
    from dispatcher.credentials import load_credentials
    from dispatcher.dashboard.server import run_dashboard

    try:
        site = load_site(args.site or setting_default("site"))
        keys = Keys(args.prefix or setting_default("prefix"), site.name)
        credentials = load_credentials(args.credentials) if args.credentials else None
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
                run_dashboard(bus, keys, site, args.host, args.port, stop, on_ready=ready,
                              credentials=credentials)
        except ConnectionError as exc:
            return fail(*error_of(exc))
    out("stopped")
    return 0


# -- --replay: the page on an in-memory bus, fed from a file ----------------------------------

def _replay_dashboard(args: argparse.Namespace) -> int:
    from dispatcher.recording import RecordingError, open_recording

    for flag, given in (("--zenoh-config", args.zenoh_config),
                        ("--connect-timeout", args.connect_timeout),
                        ("--credentials", args.credentials)):
        if given is not None:
            return fail(ErrorCode.BAD_REQUEST, f"{flag} configures a Zenoh session; "
                                               f"--replay has none (drop one of them)")
    try:
        with open_recording(args.replay) as rec:
            header = rec.header
        site = _replay_site(args, header)
    except (RecordingError, SiteError, ValueError) as exc:
        return fail(*error_of(exc))
    with stop_on_signals() as stop:
        failure = _serve_replay(args, header.keys, site, stop)
    if failure is not None:
        return fail(*error_of(failure))
    out("stopped")
    return 0


def _replay_site(args: argparse.Namespace, header: RecordingHeader) -> Site | None:
    """The map's site: ``--site``'s (which must be the recording's), or the recording's by name.

    None (a blank map, said on stderr) when the recording's site is not a built-in one.

    Raises
    ------
    ValueError
        ``--site`` or ``--prefix`` is another site's than the recording's.
    SiteError
        ``--site`` cannot be loaded.
    """
    if args.prefix is not None and args.prefix != header.prefix:
        raise ValueError(f"the recording's key prefix is {header.prefix!r}, not "
                         f"{args.prefix!r} (drop --prefix)")
    if args.site is not None:
        site = load_site(args.site)
        if site.name != header.site:
            raise ValueError(f"the recording is of site {header.site!r}; --site {args.site} "
                             f"is {site.name!r}")
        return site
    try:
        return load_site(header.site)
    except SiteError:
        note(f"the recording's site {header.site!r} is not a built-in site: the map is blank "
             f"(give --site FILE.toml for its terrain)")
        return None


def _serve_replay(args: argparse.Namespace, keys: Keys, site: Site | None,
                  stop: StopEvent) -> Exception | None:
    """Serve the page on an in-memory bus while a thread replays into it; what failed, if any."""
    from dispatcher.dashboard.server import run_dashboard
    from dispatcher.recording import RecordingError, replay
    from dispatcher.transport import InMemoryBus

    speed = 1.0 if args.speed is None else args.speed
    failures: list[Exception] = []
    bus = InMemoryBus()
    feeder = bus.connect()  # its own session, as a router's other client would be

    def play() -> None:
        try:
            summary = replay(args.replay, feeder, stop, speed=speed, loop=args.loop,
                             hold_tokens=True)
        except (RecordingError, ValueError) as exc:
            failures.append(exc)
            stop.set()
            return
        out(play_summary(summary) + ("" if summary.stopped else "; Ctrl-C to stop"))

    player = threading.Thread(target=play, name="dashboard-replay", daemon=True)

    def ready(dash: Dashboard) -> None:
        out(f"dashboard at {dash.url} for {keys.root} (replay of {args.replay} at speed "
            f"{speed:g}); Ctrl-C to stop")
        player.start()  # once the page subscribed: nothing of the file is missed

    try:
        run_dashboard(bus, keys, site, args.host, args.port, stop, on_ready=ready, api=False)
    except ConnectionError as exc:
        failures.append(exc)
    finally:
        stop.set()
        if player.is_alive():
            player.join(timeout=_PLAYER_JOIN_S)
        feeder.close()
        bus.close()
    return failures[0] if failures else None
