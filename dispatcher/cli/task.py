"""``pitdispatch task submit|status|cancel|list``: haul tasks from the command line.

``submit`` prints the task id and its first status; with ``--wait`` it prints
each status until ``done`` (exit 0) or ``failed`` (exit 1, the task's error
on stderr). ``status`` and ``cancel`` print one status; ``list`` one line a
task, newest first. ``--json`` prints the wire messages instead.
"""

from __future__ import annotations

import argparse
import secrets
from datetime import UTC, datetime

from dispatcher.cli.args import Subparsers
from dispatcher.cli.output import emit_json, fail, fmt_eta, out
from dispatcher.cli.remote import Remote, add_remote_args, run, seconds_above_zero
from dispatcher.protocol import HaulTask, Point, TaskStatus
from dispatcher.protocol.messages import MAX_PAYLOAD_T

__all__ = ["add"]

STATES = ("accepted", "planned", "assigned", "in_progress", "done", "failed")


def add(subparsers: Subparsers) -> None:
    """Add the ``task`` subcommand and its actions."""
    p = subparsers.add_parser("task", help="submit, follow, cancel and list haul tasks",
                              description="Haul tasks on a running dispatcher, over Zenoh.")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")

    s = actions.add_parser("submit", help="send a haul task; print its id and status",
                           description="Send a HaulTask: go to ORIGIN empty, load, haul to "
                                       "DESTINATION. Points are location names, or x,y "
                                       "world metres.")
    s.add_argument("--origin", required=True, metavar="POINT")
    s.add_argument("--destination", required=True, metavar="POINT")
    s.add_argument("--truck", metavar="ID", help="the truck to use (default: the dispatcher "
                                                 "picks the free truck nearest the origin)")
    s.add_argument("--priority", type=int, default=0, metavar="N",
                   help="0..100, higher first among tasks waiting for a truck (default 0)")
    s.add_argument("--payload", type=float, default=0.0, metavar="T",
                   help=f"tonnes, 0..{MAX_PAYLOAD_T:g} (default 0)")
    s.add_argument("--id", metavar="ID", help="task id, the idempotency key (default: made "
                                              "up: task-<UTC time>-<random>)")
    s.add_argument("--wait", action="store_true",
                   help="follow the task until done (exit 0) or failed (exit 1)")
    s.add_argument("--wait-timeout", type=seconds_above_zero, default=3600.0, metavar="S",
                   help="with --wait, give up after this long (default %(default)g)")
    add_remote_args(s)
    s.set_defaults(handler=_cmd_task_submit)

    st = actions.add_parser("status", help="print a task's latest status")
    st.add_argument("task_id", metavar="ID")
    add_remote_args(st)
    st.set_defaults(handler=_cmd_task_status)

    c = actions.add_parser("cancel", help="cancel a task; its truck stops and is free",
                           description="Cancel a task wherever it stands short of finished: "
                                       "it ends failed with the code cancelled; a truck "
                                       "under way stops where it is.")
    c.add_argument("task_id", metavar="ID")
    c.add_argument("--reason", help="why, recorded in the task's error")
    add_remote_args(c)
    c.set_defaults(handler=_cmd_task_cancel)

    ls = actions.add_parser("list", help="the tasks the dispatchers hold, newest first")
    ls.add_argument("--status", action="append", choices=STATES, default=None,
                    help="only tasks in this status (repeatable)")
    ls.add_argument("--limit", type=int, default=100, metavar="N",
                    help="at most N tasks (default %(default)s)")
    add_remote_args(ls)
    ls.set_defaults(handler=_cmd_task_list)


def _point(text: str) -> Point:
    """A location name, or ``x,y`` in world metres."""
    if "," not in text:
        return Point(location=text.strip())
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"a point is a location name or x,y world metres, got {text!r}") \
            from None
    return Point(x=x, y=y)


def status_line(s: TaskStatus) -> str:
    """``t1 assigned truck=truck-3 eta=5:10`` (and the error of a failed task)."""
    parts = [s.task_id, s.status]
    if s.truck_id:
        parts.append(f"truck={s.truck_id}")
    if s.eta_s is not None:
        parts.append(f"eta={fmt_eta(s.eta_s)}")
    if s.error is not None:
        parts.append(f"error={s.error.code.value}: {s.error.message}")
    return " ".join(parts)


def _show(args: argparse.Namespace, s: TaskStatus) -> None:
    if args.json:
        emit_json(s.model_dump(mode="json", exclude_none=True))
    else:
        out(status_line(s))


def _cmd_task_submit(args: argparse.Namespace) -> int:
    task_id = args.id or (f"task-{datetime.now(UTC):%Y%m%dT%H%M%S}-"
                          f"{secrets.token_hex(3)}")

    def body(r: Remote) -> int:
        task = HaulTask(task_id=task_id, origin=_point(args.origin),
                        destination=_point(args.destination), truck_id=args.truck,
                        payload_t=args.payload, priority=args.priority)
        first = r.client.submit(task, r.site.terrain)
        if not args.json:
            out(task.task_id)
        _show(args, first)
        if not args.wait:
            return 0
        last = first
        for s in r.client.follow(task.task_id, timeout_s=args.wait_timeout):
            if s.header.seq != last.header.seq or s.status != last.status:
                _show(args, s)
            last = s
        if last.status == "failed" and last.error is not None:
            return fail(last.error.code, f"task {task.task_id} failed: {last.error.message}")
        return 0

    return run(args, body)


def _cmd_task_status(args: argparse.Namespace) -> int:
    def body(r: Remote) -> int:
        _show(args, r.client.status(args.task_id))
        return 0

    return run(args, body)


def _cmd_task_cancel(args: argparse.Namespace) -> int:
    def body(r: Remote) -> int:
        _show(args, r.client.cancel(args.task_id, args.reason))
        return 0

    return run(args, body)


def _cmd_task_list(args: argparse.Namespace) -> int:
    def body(r: Remote) -> int:
        tasks = r.client.tasks(args.status or (), args.limit)
        if args.json:
            emit_json([t.model_dump(mode="json", exclude_none=True) for t in tasks])
        else:
            for t in tasks:
                out(status_line(t))
            if not tasks:
                out("no tasks")
        return 0

    return run(args, body)
