"""The dashboard's map: the site's terrain as a picture that follows terrain updates.

:class:`TerrainView` subscribes to ``mine/{site}/terrain/updates``, applies
each :class:`~dispatcher.protocol.TerrainUpdate` with the dispatcher's own
:func:`~dispatcher.terrain_edit.apply_update` (so it reaches the same terrain
version the dispatcher serves, or refuses what the dispatcher refuses),
renders the new picture on its own thread and then tells the
:class:`~dispatcher.dashboard.state.DashboardState`, whose next snapshot names
the new version; the page then loads ``/terrain.png?v=<version>``.
"""

from __future__ import annotations

import io
import logging
import queue
import threading
from collections import OrderedDict

import numpy as np
from pydantic import ValidationError

from dispatcher.dashboard.state import DashboardState, TerrainInfo
from dispatcher.errors import DispatchError
from dispatcher.protocol import Keys, TerrainUpdate, decode
from dispatcher.terrain_edit import apply_update
from dispatcher.transport import Bus, Closeable
from planner.errors import PlannerError
from planner.terrain import Terrain

__all__ = ["TerrainView", "render_terrain_png"]

log = logging.getLogger(__name__)

KEEP_PICTURES = 8
"""Pictures kept, newest first (a page still showing an older version can load it)."""


def render_terrain_png(terrain: Terrain, *, max_px: int = 1000) -> bytes:
    """The terrain as a PNG: elevation tint times hillshade, blocked cells dark, north up.

    Ground off the roads (where the site forbids it) is greyed and the roads and
    free zones are drawn on top (:func:`dispatcher.plot.draw_roads`).

    Parameters
    ----------
    terrain
        The terrain to draw.
    max_px
        The longer side of the picture in pixels (the shorter one follows the
        terrain's aspect in metres).

    Returns
    -------
    bytes
        PNG bytes. The picture covers :attr:`planner.terrain.Terrain.extent`
        exactly, edge to edge (no axes or margins), so world metres map
        linearly to pixels.

    Notes
    -----
    The colours of :func:`dispatcher.plot.relief`, as in route plots. Drawn with
    matplotlib's Agg canvas directly: no pyplot, safe off the main thread.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from dispatcher.plot import draw_roads, relief

    base = relief(terrain)[0]
    rgb = base.copy()
    blocked = np.asarray(terrain.blocked)
    if blocked.any():
        rgb[blocked] = rgb[blocked] * 0.25 + np.array([0.15, 0.1, 0.1]) * 0.75
    if terrain.off_limits is not None:  # ground off the roads: greyed, not dark
        off = np.asarray(terrain.off_limits)
        rgb[off] = base[off] * 0.45 + 0.25 * 0.55
    xmin, xmax, ymin, ymax = terrain.extent
    w_m, h_m = xmax - xmin, ymax - ymin
    scale = max_px / max(w_m, h_m)
    w_px, h_px = max(1, round(w_m * scale)), max(1, round(h_m * scale))
    dpi = 100
    fig = Figure(figsize=(w_px / dpi, h_px / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_axis_off()
    ax.imshow(rgb, origin="lower", extent=terrain.extent, interpolation="bilinear",
              aspect="auto")
    draw_roads(ax, terrain, labels=False)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


class TerrainView:
    """The current terrain, its recent pictures, and the thread that draws new ones.

    Parameters
    ----------
    terrain
        The site's terrain at start (drawn before this returns).
    state
        Told of each new version once its picture is ready.

    Notes
    -----
    - Updates are applied in the order this session receives them. With
      several operators publishing at once, another subscriber (the
      dispatcher) could see another order and reach another version; the
      header shows the dispatcher's version next to the map's.
    - An update the dispatcher would refuse (a region off the grid, ...) is
      refused here too: logged, counted as a bad message, the map unchanged.
    """

    def __init__(self, terrain: Terrain, state: DashboardState) -> None:
        self.state = state
        self._lock = threading.Lock()
        self._terrain = terrain
        self._pictures: OrderedDict[str, bytes] = OrderedDict(
            [(terrain.version, render_terrain_png(terrain))])
        self._jobs: queue.Queue[Terrain | None] = queue.Queue()
        self._handle: Closeable | None = None
        self._thread = threading.Thread(target=self._draw_loop, name="dashboard-terrain",
                                        daemon=True)
        self._thread.start()

    @property
    def terrain(self) -> Terrain:
        """The newest terrain (its picture may still be being drawn)."""
        with self._lock:
            return self._terrain

    def picture(self, version: str | None = None) -> bytes | None:
        """The PNG of ``version`` (default: the newest drawn); None if not kept."""
        with self._lock:
            if version is None:
                return next(reversed(self._pictures.values()))
            return self._pictures.get(version)

    def attach(self, bus: Bus, keys: Keys) -> None:
        """Follow ``keys``' terrain updates on ``bus``."""
        self._handle = bus.subscribe(keys.terrain_updates(), self._on_update)

    def close(self) -> None:
        """Stop following updates and stop the drawing thread (idempotent)."""
        if self._handle is not None:
            self._handle.close()
            self._handle = None
        self._jobs.put(None)
        self._thread.join(timeout=10.0)

    def _on_update(self, key: str, payload: bytes) -> None:
        try:
            update = decode(TerrainUpdate, payload)
            with self._lock:
                edit = apply_update(self._terrain, update)
                if edit.terrain is self._terrain:
                    return  # it changed no cell
                self._terrain = edit.terrain
        except (ValidationError, PlannerError, DispatchError) as exc:
            self.state.count_bad(key, exc)
            return
        self._jobs.put(edit.terrain)

    def _draw_loop(self) -> None:
        while (terrain := self._jobs.get()) is not None:
            try:
                png = render_terrain_png(terrain)
            except Exception:  # a picture that cannot be drawn must not stop the map
                log.exception("dashboard: cannot draw terrain %s", terrain.version)
                continue
            with self._lock:
                self._pictures[terrain.version] = png
                while len(self._pictures) > KEEP_PICTURES:
                    self._pictures.popitem(last=False)
            self.state.set_terrain(TerrainInfo.from_terrain(terrain))
            log.info("dashboard: map now shows terrain %s", terrain.version)
