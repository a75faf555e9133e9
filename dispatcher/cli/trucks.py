"""``pitdispatch trucks``: each truck's state, task, position and time left, one line each."""

from __future__ import annotations

import argparse

from dispatcher.cli.args import Subparsers
from dispatcher.cli.output import emit_json, fmt_eta, out
from dispatcher.cli.remote import Remote, add_remote_args, run
from dispatcher.protocol import TruckInfo

__all__ = ["add", "truck_line"]


def add(subparsers: Subparsers) -> None:
    """Add the ``trucks`` subcommand."""
    p = subparsers.add_parser("trucks", help="each truck's state, task, position and ETA",
                              description="Ask the site's dispatchers for their trucks: the "
                                          "last state each reported, its task and the time "
                                          "left on it (an estimate: queues not counted).")
    add_remote_args(p)
    p.set_defaults(handler=_cmd_trucks)


def truck_line(t: TruckInfo) -> str:
    """``truck-1 to_origin task=t1 (in_progress) at 512,380 eta=3:05`` (``offline``, ``-``)."""
    parts = [t.truck_id, (t.status or "unreported") if t.alive else "offline"]
    if t.task_id:
        parts.append(f"task={t.task_id}" + (f" ({t.task_status})" if t.task_status else ""))
    if t.x is not None and t.y is not None:
        parts.append(f"at {t.x:.0f},{t.y:.0f}")
    if t.loaded:
        parts.append(f"loaded {t.payload_t:g} t")
    parts.append(f"eta={fmt_eta(t.eta_s)}")
    return " ".join(parts)


def _cmd_trucks(args: argparse.Namespace) -> int:
    def body(r: Remote) -> int:
        trucks = r.client.trucks()
        if args.json:
            emit_json([t.model_dump(mode="json", exclude_none=True) for t in trucks])
        else:
            for t in trucks:
                out(truck_line(t))
        return 0

    return run(args, body)
