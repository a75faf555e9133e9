"""``pitdispatch record`` and ``pitdispatch replay``: a site's bus traffic to a file and back.

``record`` subscribes over Zenoh to everything under ``{prefix}/{site}/``
(puts and liveliness tokens) and writes it, time-stamped, to a gzip JSON
Lines file (:mod:`dispatcher.recording`) until Ctrl-C, ``--duration`` or
``--max-mb``; a bound reached is said on stdout, and so are messages dropped
because the writer fell behind. ``replay`` publishes such a file again, at
``--speed`` x the recorded pace (``0``: as fast as possible), once or
``--loop``; ``pitdispatch dashboard --replay FILE`` shows one without Zenoh.

A file that is not a recording (not gzip, another format or version, a
garbage line) is a ``bad_request``; ``replay`` checks the header before it
connects, and stops at a garbage line further on (what came before it was
published). A file cut short plays up to its last complete line, and the
summary says it was truncated. SIGINT or SIGTERM stops either command
cleanly: its summary, then ``stopped``, exit 0.
"""

from __future__ import annotations

import argparse
import math
from contextlib import closing
from pathlib import Path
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
from dispatcher.cli.output import error_of, fail, out
from dispatcher.cli.signals import Stopped, stop_on_signals
from dispatcher.protocol import ErrorCode, Keys, check_id

if TYPE_CHECKING:
    from dispatcher.recording import PlaySummary, RecordingHeader, RecordSummary

__all__ = ["add", "play_summary", "speed_arg"]

_MB = 1_000_000
"""``--max-mb`` counts megabytes of 10^6 bytes."""


def add(subparsers: Subparsers) -> None:
    """Add the ``record`` and ``replay`` subcommands."""
    _add_record(subparsers)
    _add_replay(subparsers)


def _add_record(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "record", help="record a site's bus traffic (gzip JSON Lines) until Ctrl-C or a bound",
        description="Subscribe over Zenoh to every put and liveliness token under the "
                    "site's key root and write them with their receive times to a "
                    "gzip-compressed JSON Lines file (docs/RECORDING.md), flushed about "
                    "once a second. Stops on SIGINT/SIGTERM, --duration or --max-mb.")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="the recording to write, e.g. shift.jsonl.gz (required)")
    p.add_argument("--force", action="store_true",
                   help="overwrite --out if it exists (default: refuse)")
    p.add_argument("--max-mb", type=_positive_mb, default=256.0, metavar="MB",
                   help="stop before the file passes this many megabytes (10^6 bytes) "
                        "compressed (default %(default)g)")
    p.add_argument("--duration", type=_seconds_arg, metavar="S",
                   help="stop after this many seconds (default: until Ctrl-C)")
    _add_site_args(p)
    add_connect_args(p, "Zenoh router of the site")
    add_connect_timeout(p)
    add_zenoh_config(p)
    add_verbose(p)
    p.set_defaults(handler=_cmd_record)


def _add_replay(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="publish a recording again over Zenoh, at its pace or faster",
        description="Publish the messages of a `pitdispatch record` file on their keys, "
                    "with the recorded spacing divided by --speed, declaring the recorded "
                    "liveliness tokens at their times; prints a summary at the end. "
                    "Replay into a router of its own: live dispatchers and trucks act on "
                    "what they receive.")
    p.add_argument("file", metavar="FILE", help="the recording")
    p.add_argument("--speed", type=speed_arg, default=1.0, metavar="N",
                   help="recorded seconds per second; 0 = as fast as possible "
                        "(default %(default)g)")
    p.add_argument("--loop", action="store_true",
                   help="start again at the end, until Ctrl-C (default: once)")
    add_connect_args(p, "Zenoh router to publish on")
    add_connect_timeout(p)
    add_zenoh_config(p)
    add_verbose(p)
    p.set_defaults(handler=_cmd_replay)


def _add_site_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--site", default=setting_default("site"), metavar="NAME|FILE",
                   help="the site's name (or its .toml file), the dispatcher's "
                        "(default %(default)s)")
    p.add_argument("--prefix", default=setting_default("prefix"),
                   help="key prefix, the dispatcher's (default %(default)s)")


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    return value


def _positive_mb(text: str) -> float:
    """``--max-mb``: a number > 0 (argparse ``type``)."""
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"a number of megabytes > 0, got {text!r}")
    return value


def _seconds_arg(text: str) -> float:
    """``--duration``: a number of seconds > 0 (argparse ``type``)."""
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"a number of seconds > 0, got {text!r}")
    return value


def speed_arg(text: str) -> float:
    """``--speed``: a number >= 0, 0 meaning as fast as possible (argparse ``type``)."""
    value = _number(text)
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"a speed >= 0 (0: as fast as possible), got {text!r}")
    return value


def _site_name(site: str) -> str:
    """The site name of ``--site``: a name as given, a ``.toml`` file's from the file.

    Raises
    ------
    ValueError
        A name that is not an id (SiteError, a ValueError, for a bad file).
    """
    if site.lower().endswith(".toml") or "/" in site or Path(site).is_file():
        from dispatcher.site import load_site

        return load_site(site).name
    return check_id(site, "site")


# -- record -------------------------------------------------------------------------------

def _cmd_record(args: argparse.Namespace) -> int:
    from dispatcher.recording import Recorder, RecordingError

    try:
        keys = Keys(args.prefix, _site_name(args.site))
    except ValueError as exc:
        return fail(*error_of(exc))
    if Path(args.out).exists() and not args.force:
        return fail(ErrorCode.BAD_REQUEST, f"{args.out} exists (--force overwrites it)")
    recorder = Recorder(args.out, keys, max_bytes=int(args.max_mb * _MB),
                        duration_s=args.duration)
    endpoints = connect_endpoints(args)
    with stop_on_signals() as stop:
        try:
            with stop.raising():  # waiting for the router: a signal ends the wait
                bus = client_bus(args)
        except Stopped:
            out("stopped")
            return 0
        except (ConnectionError, ValueError) as exc:
            return fail(*error_of(exc))
        with closing(bus):
            try:
                recorder.start(bus, on_finish=stop.set)
            except RecordingError as exc:
                return fail(*error_of(exc))
            out(f"recording {keys.root}/** from {', '.join(endpoints)} to {args.out}; "
                f"Ctrl-C to stop")
            stop.wait()
            summary = recorder.close()
    return _report_record(summary, args)


def _report_record(s: RecordSummary, args: argparse.Namespace) -> int:
    """Print why the recording stopped and what it holds; the exit status."""
    if s.stopped == "max-mb":
        out(f"recording stopped: reached --max-mb {args.max_mb:g}")
    elif s.stopped == "duration":
        out(f"recording stopped: reached --duration {args.duration:g} s")
    out(record_summary(s))
    if s.stopped == "error":
        return fail(ErrorCode.BAD_REQUEST, s.error or f"cannot write {s.path}")
    if s.stopped == "signal":
        out("stopped")
    return 0


def record_summary(s: RecordSummary) -> str:
    """The one line that says what a recording holds.

    >>> from dispatcher.recording import RecordSummary
    >>> line = record_summary(RecordSummary("a.gz", 10, 2, 1, 0, 900, 3.04, "signal"))
    >>> line.split("; ")
    ['recorded 10 messages, 2 liveliness changes in 3.0 s: 900 bytes to a.gz',
     '1 dropped (the writer fell behind)']
    """
    text = (f"recorded {s.messages} messages, {s.alive} liveliness changes in "
            f"{s.duration_s:.1f} s: {s.bytes} bytes to {s.path}")
    if s.dropped:
        text += f"; {s.dropped} dropped (the writer fell behind)"
    if s.after_stop:
        text += f"; {s.after_stop} more arrived after it stopped (not written)"
    return text


# -- replay -------------------------------------------------------------------------------

def _cmd_replay(args: argparse.Namespace) -> int:
    from dispatcher.recording import RecordingError, open_recording, replay

    try:
        open_recording(args.file).close()  # a bad file fails before any connection
    except RecordingError as exc:
        return fail(*error_of(exc))
    endpoints = connect_endpoints(args)

    def started(h: RecordingHeader) -> None:
        out(f"replaying {args.file} ({h.keys.root}, recorded {h.started_utc:%Y-%m-%d %H:%M:%S}"
            f" UTC) at speed {args.speed:g} on {', '.join(endpoints)}; Ctrl-C to stop")

    with stop_on_signals() as stop:
        try:
            with stop.raising():
                bus = client_bus(args)
        except Stopped:
            out("stopped")
            return 0
        except (ConnectionError, ValueError) as exc:
            return fail(*error_of(exc))
        with closing(bus):
            try:
                summary = replay(args.file, bus, stop, speed=args.speed, loop=args.loop,
                                 on_start=started)
            except (RecordingError, ValueError) as exc:
                return fail(*error_of(exc))
    out(play_summary(summary))
    if summary.stopped:
        out("stopped")
    return 0


def play_summary(s: PlaySummary) -> str:
    """The one line that says what a replay published.

    >>> from dispatcher.recording import PlaySummary
    >>> line = play_summary(PlaySummary("a.gz", 10, 2, 1, 30.0, 3.0, 10.0, True, 13, False))
    >>> line.split("; ")
    ['replayed 10 messages, 2 liveliness changes (30.0 s recorded) in 3.0 s at speed 10 from a.gz',
     'the file was truncated after line 13']
    """
    passes = f" in {s.passes} passes" if s.passes > 1 else ""
    text = (f"replayed {s.messages} messages, {s.alive} liveliness changes{passes} "
            f"({s.span_s:.1f} s recorded) in {s.elapsed_s:.1f} s at speed {s.speed:g} "
            f"from {s.path}")
    if s.truncated:
        text += f"; the file was truncated after line {s.lines}"
    return text
