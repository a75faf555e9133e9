"""Route pictures: a hillshaded terrain with routes, start and goal markers, and locations.

Drawn with matplotlib's Agg canvas directly (``matplotlib.figure.Figure``,
no ``pyplot``), so it needs no display, touches no global backend state and
is safe in a server thread.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from os import PathLike
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import ListedColormap, Normalize
from matplotlib.figure import Figure

from planner.hillshade import hillshade
from planner.search import PlanResult
from planner.terrain import Terrain

__all__ = ["draw_roads", "plot_route", "relief"]

logger = logging.getLogger(__name__)

_ROUTE_COLOURS = ("#d62728", "#1f77b4", "#ff7f0e", "#9467bd", "#17becf", "#e377c2",
                  "#8c564b", "#bcbd22")
_BLOCKED_RGBA = (0.15, 0.1, 0.1, 0.9)
_OFF_LIMITS_RGBA = (0.25, 0.25, 0.28, 0.55)
_ROAD_COLOUR = "#fff3b0"
_ZONE_COLOUR = "#00bcd4"


def draw_roads(ax: Axes, terrain: Terrain, *, labels: bool = True) -> None:
    """Draw the terrain's road layer on ``ax`` (world metres): roads, free zones, and names.

    Each road's centreline in pale yellow (solid two-lane, dashed one-lane, an
    arrow on a one-way road), each free zone's outline in cyan. Nothing for a
    terrain without roads.
    """
    layer = terrain.roads
    if layer is None:
        return
    for zone in layer.zones:
        xy = np.asarray((*zone.polygon, zone.polygon[0]), dtype=np.float64)
        ax.plot(xy[:, 0], xy[:, 1], color=_ZONE_COLOUR, linewidth=1.2, zorder=3)
        if labels:
            ax.annotate(zone.name, tuple(xy[:-1].mean(axis=0)), fontsize=6, color=_ZONE_COLOUR,
                        ha="center", zorder=3)
    for road in layer.roads:
        xy = np.asarray(road.points, dtype=np.float64)
        ax.plot(xy[:, 0], xy[:, 1], color=_ROAD_COLOUR, linewidth=1.0 + 0.6 * road.lanes,
                linestyle="-" if road.lanes == 2 else "--", zorder=3, alpha=0.9)
        if road.one_way and len(xy) >= 2:
            ax.annotate("", xy=tuple(xy[-1]), xytext=tuple(xy[-2]), zorder=3,
                        arrowprops={"arrowstyle": "->", "color": _ROAD_COLOUR})


def _blocked_overlay(terrain: Terrain) -> np.ndarray | None:
    """RGBA over the grid: obstacles near black, off-limits ground (off the roads) grey."""
    if not terrain.blocked.any():
        return None
    overlay = np.zeros((*terrain.shape, 4))
    overlay[terrain.blocked] = _BLOCKED_RGBA
    if terrain.off_limits is not None:
        overlay[terrain.off_limits] = _OFF_LIMITS_RGBA
    return overlay


def relief(terrain: Terrain) -> tuple[np.ndarray, Normalize, ListedColormap]:
    """The terrain's picture: RGB in ``[0, 1]``, shape ``(rows, cols, 3)``, north at the top row.

    Elevation tinted with the ``terrain`` colour map (green low, white high;
    its sea blues cut off) times :func:`planner.hillshade.hillshade`. Returns
    the colours with the normalisation and colour map (for a colour bar).
    Blocked cells are not marked here.
    """
    z = np.asarray(terrain.z, dtype=np.float64)
    lo, hi = float(z.min()), float(z.max())
    norm = Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1.0)
    cmap = ListedColormap(colormaps["terrain"](np.linspace(0.25, 0.95, 256)), name="pit")
    shade = hillshade(z, terrain.cell_x, terrain.cell_y)
    rgb = cmap(norm(z))[..., :3] * (0.35 + 0.65 * shade[..., None])
    return np.clip(rgb, 0.0, 1.0), norm, cmap


def _fmt_eta(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m}:{s:02d}"


def plot_route(terrain: Terrain, results: PlanResult | Sequence[PlanResult],
               path_png: str | PathLike[str], *, title: str | None = None,
               labels: Sequence[str] | None = None, dpi: int = 120) -> Path:
    """Draw routes on the terrain and write the picture as a PNG.

    Parameters
    ----------
    terrain
        The terrain the routes were planned on.
    results
        One route or several; each is drawn in its own colour, its start as a
        circle and its goal as a star.
    path_png
        The file to write (overwritten).
    title
        Figure title; default the terrain's name and version.
    labels
        Legend labels, one per route; default the algorithm, length and ETA.
    dpi
        Resolution of the PNG.

    Returns
    -------
    pathlib.Path
        ``path_png``.

    Raises
    ------
    OSError
        If the file cannot be written.

    Notes
    -----
    The background is the elevation tinted with a terrain colour map (green
    low, white high) and multiplied by :func:`planner.hillshade.hillshade`;
    blocked cells are near black, ground off the roads where the site forbids it
    grey, roads pale yellow and free zones cyan (:func:`draw_roads`); named
    locations are black triangles with their names. Axes are world metres with
    north up. A drivable route is drawn as its polyline, a grid route through
    its cells' centres.
    """
    routes = [results] if isinstance(results, PlanResult) else list(results)
    if labels is not None and len(labels) != len(routes):
        raise ValueError(f"{len(labels)} labels for {len(routes)} routes")
    rgb, norm, cmap = relief(terrain)
    extent = terrain.extent

    aspect = (extent[3] - extent[2]) / (extent[1] - extent[0])
    width_in = 8.0
    fig = Figure(figsize=(width_in, max(3.0, min(14.0, width_in * aspect * 0.9 + 1.0))))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.imshow(rgb, origin="lower", extent=extent, interpolation="nearest")
    overlay = _blocked_overlay(terrain)
    if overlay is not None:
        ax.imshow(overlay, origin="lower", extent=extent, interpolation="nearest")
    draw_roads(ax, terrain)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="elevation (m)",
                 shrink=0.8)

    for name, (c, r) in sorted(terrain.locations.items()):
        x, y, _ = terrain.world(c, r)
        ax.plot(x, y, marker="^", color="black", markersize=6, markeredgecolor="white",
                linestyle="none", zorder=4)
        ax.annotate(name, (x, y), xytext=(5, 5), textcoords="offset points", fontsize=8,
                    color="black", zorder=5,
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none",
                          "alpha": 0.75})

    for k, route in enumerate(routes):
        colour = _ROUTE_COLOURS[k % len(_ROUTE_COLOURS)]
        w = np.asarray(route.waypoints, dtype=np.float64).reshape(-1, 3)
        label = (labels[k] if labels is not None else
                 f"{route.algorithm}: {route.length_m / 1000:.2f} km, ETA "
                 f"{_fmt_eta(route.eta_s)}")
        ax.plot(w[:, 0], w[:, 1], color=colour, linewidth=2.0, label=label, zorder=6)
        ax.plot(w[0, 0], w[0, 1], marker="o", color=colour, markersize=9,
                markeredgecolor="white", linestyle="none", zorder=7)
        ax.plot(w[-1, 0], w[-1, 1], marker="*", color=colour, markersize=14,
                markeredgecolor="white", linestyle="none", zorder=7)
    if routes:
        ax.plot([], [], marker="o", color="grey", linestyle="none", label="start")
        ax.plot([], [], marker="*", color="grey", markersize=12, linestyle="none", label="goal")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncols=min(3, len(routes) + 2),
                  fontsize=8, frameon=False)

    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title if title is not None else
                 f"{terrain.name or 'terrain'} (version {terrain.version})", fontsize=10)
    out = Path(path_png)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    logger.info("wrote route plot %s: %d route(s) on terrain %s", out, len(routes),
                terrain.version)
    return out
