"""``pitdispatch terrain close|open|raise|lower|history``: terrain edits from the command line.

An area is ``--circle X,Y,R`` (a centre and a radius in world metres, made a
64-sided polygon) or ``--polygon X,Y X,Y X,Y ...`` (world metres); with
``--cells`` the numbers are grid columns and rows instead. ``close`` blocks
the area's cells, ``open`` unblocks them, ``raise``/``lower --by M`` change
their elevation. Each edit prints the new terrain version and the trucks
whose routes were planned again; ``history`` lists the edits applied.
"""

from __future__ import annotations

import argparse
import math
import secrets
from datetime import UTC, datetime

from dispatcher.cli.args import Subparsers
from dispatcher.cli.output import emit_json, fail, out
from dispatcher.cli.remote import Remote, add_remote_args, run
from dispatcher.client import Edit
from dispatcher.protocol import Region, TerrainOp, TerrainUpdate
from planner.terrain import Terrain

__all__ = ["add", "area_region"]

CIRCLE_SIDES = 64
_VERBS = {"close": "block", "open": "unblock", "raise": "add_z", "lower": "add_z"}


def add(subparsers: Subparsers) -> None:
    """Add the ``terrain`` subcommand and its actions."""
    p = subparsers.add_parser("terrain", help="close, open, raise or lower an area; history",
                              description="Edit the terrain of a running dispatcher, over "
                                          "Zenoh; every dispatcher of the site applies it.")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    helps = {"close": "block an area (after a blast, a spill)", "open": "unblock an area",
             "raise": "raise an area's elevation by --by metres",
             "lower": "lower an area's elevation by --by metres"}
    for verb, text in helps.items():
        a = actions.add_parser(verb, help=text, description=text[0].upper() + text[1:] + ".")
        shape = a.add_mutually_exclusive_group(required=True)
        shape.add_argument("--circle", metavar="X,Y,R", help="centre and radius")
        shape.add_argument("--polygon", nargs="+", metavar="X,Y",
                           help="three or more vertices")
        a.add_argument("--cells", action="store_true",
                       help="the numbers are grid columns and rows (default: world metres)")
        if verb in ("raise", "lower"):
            a.add_argument("--by", type=float, required=True, metavar="METRES",
                           help="how much, metres > 0")
        a.add_argument("--id", metavar="ID", help="update id (default: made up)")
        add_remote_args(a)
        a.set_defaults(handler=_cmd_terrain_edit, verb=verb)
    h = actions.add_parser("history", help="the terrain edits applied, oldest first")
    add_remote_args(h)
    h.set_defaults(handler=_cmd_terrain_history)


def _pairs(texts: list[str], what: str) -> list[tuple[float, float]]:
    out_: list[tuple[float, float]] = []
    for text in texts:
        try:
            x, y = (float(v) for v in text.split(","))
        except ValueError:
            raise ValueError(f"{what}: each vertex is X,Y, got {text!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"{what}: a vertex must be finite, got {text!r}")
        out_.append((x, y))
    return out_


def area_region(terrain: Terrain, *, circle: str | None = None,
                polygon: list[str] | None = None, cells: bool = False) -> Region:
    """The :class:`Region` (a polygon in cell units) of a ``--circle`` or ``--polygon``.

    >>> import numpy as np
    >>> t = Terrain(np.zeros((10, 10)), cell_x=2.0, cell_y=2.0)
    >>> area_region(t, polygon=["0,0", "4,0", "4,4"]).polygon
    ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0))
    >>> len(area_region(t, circle="10,10,4").polygon)
    64
    """
    if circle is not None:
        try:
            x, y, r = (float(v) for v in circle.split(","))
        except ValueError:
            raise ValueError(f"--circle is X,Y,R, got {circle!r}") from None
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(r) and r > 0):
            raise ValueError(f"--circle needs a finite centre and a radius > 0, got {circle!r}")
        points = [(x + r * math.cos(2 * math.pi * i / CIRCLE_SIDES),
                   y + r * math.sin(2 * math.pi * i / CIRCLE_SIDES)) for i in range(CIRCLE_SIDES)]
    else:
        points = _pairs(polygon or [], "--polygon")
        if len(points) < 3:
            raise ValueError(f"--polygon needs at least 3 vertices, got {len(points)}")
    if not cells:
        ox, oy = terrain.origin
        points = [((px - ox) / terrain.cell_x, (py - oy) / terrain.cell_y) for px, py in points]
    return Region(polygon=tuple(points))


def edit_line(edit: Edit) -> str:
    """``terrain 3fa2... (update close-1: 52 cells changed); re-routed: truck-1, truck-4``."""
    applied = [o for o in edit.outcomes if o.outcome == "applied"]
    if applied:
        o = applied[0]
        head = (f"terrain {o.version_after} (update {edit.update_id}: {o.changed_cells} cells "
                f"changed)")
    else:
        o = edit.outcomes[0]
        head = f"terrain {o.version_after} (update {edit.update_id}: {o.outcome}"
        head += f": {o.error.message})" if o.error is not None else ")"
    trucks = edit.rerouted
    tail = f"re-routed: {', '.join(trucks)}" if trucks else "no truck re-routed"
    told = len(edit.outcomes)
    if told < edit.dispatchers_alive:
        tail += f" ({told} of {edit.dispatchers_alive} dispatchers answered)"
    return f"{head}; {tail}"


def _cmd_terrain_edit(args: argparse.Namespace) -> int:
    def body(r: Remote) -> int:
        region = area_region(r.site.terrain, circle=args.circle, polygon=args.polygon,
                             cells=args.cells)
        z: float | None = None
        if args.verb in ("raise", "lower"):
            if not (math.isfinite(args.by) and args.by > 0):
                raise ValueError(f"--by must be a number of metres > 0, got {args.by:g}")
            z = args.by if args.verb == "raise" else -args.by
        update_id = args.id or (f"{args.verb}-{datetime.now(UTC):%Y%m%dT%H%M%S}-"
                                f"{secrets.token_hex(3)}")
        update = TerrainUpdate(update_id=update_id, ops=(
            TerrainOp(op=_VERBS[args.verb], region=region, z_m=z),))  # type: ignore[arg-type]
        edit = r.client.edit_terrain(update)
        if args.json:
            emit_json(edit.model_dump(mode="json", exclude_none=True))
        else:
            out(edit_line(edit))
        failed = next((o for o in edit.outcomes if o.outcome == "failed"), None)
        if failed is not None and failed.error is not None:
            return fail(failed.error.code, f"terrain update {update_id}: "
                                           f"{failed.error.message}")
        return 0

    return run(args, body)


def _cmd_terrain_history(args: argparse.Namespace) -> int:
    def body(r: Remote) -> int:
        h = r.client.terrain_history()
        if args.json:
            emit_json(h.model_dump(mode="json", exclude_none=True))
            return 0
        out(f"base {h.base_version}, current {h.current_version} "
            f"({len(h.entries)} edits{', older ones left out' if h.truncated else ''})")
        for e in h.entries:
            ops = ", ".join(op.op for op in e.update.ops)
            out(f"{e.seq} {e.applied_at:%Y-%m-%d %H:%M:%S}Z {e.update.update_id} [{ops}] "
                f"{e.version_before} -> {e.version_after} ({e.changed_cells} cells)")
        return 0

    return run(args, body)
