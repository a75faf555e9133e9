"""What the operator's commands (``task``, ``terrain``, ``trucks``) share: their options and
a :class:`~dispatcher.client.ConsoleClient` over a Zenoh client session.

Each command connects, does one thing (or follows one task), and exits:
0 done, 1 with the one line ``pitdispatch: error [<code>]: ...`` (the code a
dispatcher answered with, ``timeout`` when none answered, ``unavailable`` when
the router is not there); a signal while connecting exits 0, ``stopped``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from dispatcher.cli.args import (
    add_connect_args,
    add_connect_timeout,
    add_verbose,
    add_zenoh_config,
    client_bus,
    setting_default,
)
from dispatcher.cli.signals import Stopped, stop_on_signals
from dispatcher.client import ConsoleClient
from dispatcher.protocol import Keys
from dispatcher.site import Site, load_site

__all__ = ["Remote", "add_remote_args", "remote", "seconds_above_zero"]


def seconds_above_zero(text: str) -> float:
    """A number of seconds > 0 (argparse ``type``)."""
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"a number of seconds > 0, got {text!r}")
    return value


def add_remote_args(p: argparse.ArgumentParser) -> None:
    """The options of a command that asks the site's dispatchers something."""
    g = p.add_argument_group("connection")
    add_connect_args(g, "Zenoh router to connect to")
    add_connect_timeout(g)
    add_zenoh_config(p)
    g.add_argument("--site", default=setting_default("site"), metavar="NAME|FILE",
                   help="built-in site or site .toml, the dispatcher's (default %(default)s)")
    g.add_argument("--prefix", default=setting_default("prefix"),
                   help="key prefix, the dispatcher's (default %(default)s)")
    g.add_argument("--timeout", type=seconds_above_zero, default=10.0, metavar="S",
                   help="wait this long for the dispatchers' answer (default %(default)g)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    add_verbose(p)


@dataclass(frozen=True)
class Remote:
    """A connected console: the client, and the site it speaks to."""

    client: ConsoleClient
    site: Site


@contextmanager
def remote(args: argparse.Namespace) -> Iterator[Remote | None]:
    """The console of ``args`` (None if a signal stopped the connection: say ``stopped``).

    Raises what :func:`load_site` and :func:`client_bus` raise (a bad site,
    ``ConnectionError``): the CLI's error map prints them.
    """
    site = load_site(args.site)
    keys = Keys(args.prefix, site.name)
    with stop_on_signals() as stop:
        try:
            with stop.raising():
                bus = client_bus(args)
        except Stopped:
            yield None
            return
        with bus:
            yield Remote(ConsoleClient(bus, keys, sender="pitdispatch-cli",
                                       timeout_s=args.timeout), site)


def run(args: argparse.Namespace, body: Callable[[Remote], int]) -> int:
    """Connect, run ``body``; ``stopped`` and 0 when a signal came while connecting.

    A bad value (``ValueError``, pydantic's included), a router that is not
    there (``ConnectionError``) or a signal while ``body`` waits becomes one
    line and the exit status; the dispatcher's own errors pass to the CLI's
    error map (``Answered``, ``NoAnswer`` are :class:`~dispatcher.errors.DispatchError` s).
    """
    from dispatcher.cli.output import error_of, fail, out

    try:
        with remote(args) as r:
            if r is None:
                out("stopped")
                return 0
            return body(r)
    except (ValueError, ConnectionError) as exc:
        return fail(*error_of(exc))
    except KeyboardInterrupt:
        out("stopped")
        return 0
