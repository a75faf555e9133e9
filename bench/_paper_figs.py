"""Figures of :mod:`bench.paper`, like the paper's Figures 5-8, drawn with matplotlib Agg.

The terrains are rebuilt from the seeds in the results (the builders are
deterministic), so the results file need not carry elevation grids.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LightSource, ListedColormap, Normalize
from matplotlib.figure import Figure

from bench._paper_map import build_paper_map
from bench._paper_tables import PAPER_TABLE2
from planner.hillshade import hillshade
from planner.synthetic import build_open_pit

COLOURS = {"astar": "#d62728", "bidirectional": "#1f77b4", "improved": "#ff7f0e",
           "exact": "#2ca02c"}
NAMES = {"astar": "A*", "bidirectional": "bidirectional A*", "improved": "improved (paper)",
         "exact": "exact"}
_CMAP = ListedColormap(colormaps["terrain"](np.linspace(0.25, 0.95, 256)), name="mine")


def _new(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _path_xyz(cells: list[list[int]], z: np.ndarray) -> np.ndarray:
    c = np.asarray(cells, dtype=np.int64)
    return np.column_stack([c[:, 0], c[:, 1], z[c[:, 1], c[:, 0]]]).astype(float)


def map_3d(res: dict[str, Any], m: dict[str, Any], out: Path) -> Path:
    """The paper map as a 3-D surface with the A*, bidirectional and improved routes of
    pair 1 (the paper's Figures 5-7), one panel each, the optimum dashed in each."""
    st = res["settings"]
    t = build_paper_map(st["seed"], st["cell_m"]).terrain
    z = t.z
    rows, cols = z.shape
    X, Y = np.meshgrid(np.arange(cols), np.arange(rows))
    route = m["fixed"]["base"][m["table1_route"]]
    rt = m["routes"][m["table1_route"]]
    fig = _new(22, 6.0)
    ls = LightSource(azdeg=315, altdeg=45)
    norm = Normalize(float(z.min()), float(z.max()))
    rgb = ls.shade(z, cmap=_CMAP, norm=norm, vert_exag=1.0, blend_mode="soft")
    opt = _path_xyz(route["exact"]["cells"], z)
    by, bx = np.nonzero(t.blocked)
    for k, alg in enumerate(("astar", "bidirectional", "improved")):
        ax = fig.add_subplot(1, 4, k + 1, projection="3d")
        ax.computed_zorder = False  # draw in zorder: routes always on top of the surface
        ax.plot_surface(X, Y, z, facecolors=rgb, rstride=1, cstride=1, linewidth=0,
                        antialiased=False, shade=False, zorder=1)
        if len(bx):
            ax.scatter(bx, by, z[by, bx] + 0.5, color="black", marker="s", s=9,
                       depthshade=False, label="obstacle", zorder=2)
        p = _path_xyz(route[alg]["cells"], z)
        ax.plot(opt[:, 0], opt[:, 1], opt[:, 2] + 1.2, color="black", linestyle="--",
                linewidth=1.2, label="optimum (exact)", zorder=9)
        ax.plot(p[:, 0], p[:, 1], p[:, 2] + 1.5, color=COLOURS[alg], linewidth=2.4,
                label=NAMES[alg], zorder=10)
        ax.scatter(*p[0, :2], p[0, 2] + 2, color="yellow", edgecolor="black", s=60,
                   depthshade=False, label="start", zorder=11)
        ax.scatter(*p[-1, :2], p[-1, 2] + 2, color="lime", edgecolor="black", s=60,
                   depthshade=False, label="goal", zorder=11)
        r = route[alg]
        ax.set_title(f"{NAMES[alg]}: {r['nodes']:,} nodes, {r['length_cells']:.1f} cells, "
                     f"cost +{r['gap_pct']:.1f} %", fontsize=10)
        ax.set_xlabel("x (cells)")
        ax.set_ylabel("y (cells)")
        ax.set_zlabel("z (m)")
        ax.set_zlim(0, max(35.0, float(z.max()) + 3))
        ax.view_init(elev=42, azim=-60)
        ax.legend(loc="upper left", fontsize=7, framealpha=0.7)
    # top view, all routes: the unambiguous picture
    ax = fig.add_subplot(1, 4, 4)
    shade = hillshade(z, t.cell_x, t.cell_y)
    top = _CMAP(norm(z))[..., :3] * (0.35 + 0.65 * shade[..., None])
    top[t.blocked] = (0.1, 0.05, 0.05)
    ax.imshow(np.clip(top, 0, 1), origin="lower", extent=(-0.5, cols - 0.5, -0.5, rows - 0.5),
              interpolation="nearest")
    cs = ax.contour(X, Y, z, levels=np.arange(5, 35, 5), colors="black", linewidths=0.4,
                    alpha=0.5)
    ax.clabel(cs, fontsize=6, fmt="%d m")
    for alg in ("exact", "astar", "bidirectional", "improved"):
        p = _path_xyz(route[alg]["cells"], z)
        ax.plot(p[:, 0], p[:, 1], color=COLOURS[alg] if alg != "exact" else "black",
                linewidth=3.0 if alg == "exact" else 1.6, linestyle="--" if alg == "exact"
                else "-", label=NAMES[alg])
    ax.plot(*opt[0, :2], "o", color="yellow", markeredgecolor="black")
    ax.plot(*opt[-1, :2], "o", color="lime", markeredgecolor="black")
    ax.set_title("from above, all routes (contours every 5 m)", fontsize=10)
    ax.set_xlabel("x (cells)")
    ax.set_ylabel("y (cells)")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.7)
    fig.suptitle(f"Paper map (rebuilt, seed {st['seed']}, {st['cell_m']:g} m cells): "
                 f"{rt['label']} {tuple(rt['start'])} → {tuple(rt['goal'])}, 8 moves",
                 fontsize=12)
    fig.subplots_adjust(left=0.0, right=0.98, top=0.9, bottom=0.08, wspace=0.18)
    fig.savefig(out, dpi=90, bbox_inches="tight")
    return out


def bars(res: dict[str, Any], m: dict[str, Any], out: Path) -> Path:
    """Nodes and time per algorithm over the four routes, ours above the paper's
    (the paper's Figure 8)."""
    paper = m["map"] == "paper50"
    algs = ("astar", "bidirectional", "improved", "exact")
    n = len(m["routes"])
    x = np.arange(n)
    fig = _new(13, 8.5 if paper else 4.5)
    nrows = 2 if paper else 1
    w = 0.2
    panels = [("nodes", "nodes expanded", lambda r: r["nodes"]),
              ("ms", "search time (ms, median)", lambda r: r["ms"] or 0.0)]
    for j, (_, label, get) in enumerate(panels):
        ax = fig.add_subplot(nrows, 2, j + 1)
        for k, alg in enumerate(algs):
            vals = [get(row[alg]) for row in m["fixed"]["base"]]
            ax.bar(x + (k - 1.5) * w, vals, w, color=COLOURS[alg], label=NAMES[alg],
                   hatch="//" if alg == "exact" else None, edgecolor="white")
        ax.set_xticks(x, [r["label"] for r in m["routes"]], fontsize=8)
        ax.set_ylabel(label)
        ax.set_title(f"this reproduction: {label}", fontsize=10)
        ax.legend(fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    if paper:
        for j, (idx, label) in enumerate(((1, "nodes searched"), (2, "time (s, MATLAB)"))):
            ax = fig.add_subplot(nrows, 2, 3 + j)
            for k, alg in enumerate(algs[:3]):
                vals = [v[idx] for v in PAPER_TABLE2[alg]]
                ax.bar(x + (k - 1) * w, vals, w, color=COLOURS[alg], label=NAMES[alg],
                       edgecolor="white")
            ax.set_xticks(x, [r["label"] for r in m["routes"]], fontsize=8)
            ax.set_ylabel(label)
            ax.set_title(f"the paper's Table II: {label}", fontsize=10)
            ax.legend(fontsize=8)
            ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Table II routes" + (" on the rebuilt paper map" if paper else
                                      " on the synthetic pit"), fontsize=12)
    fig.tight_layout()
    fig.savefig(out, dpi=90, bbox_inches="tight")
    return out


def pit(res: dict[str, Any], m: dict[str, Any], out: Path) -> Path:
    """The 500² pit from above with the four algorithms' routes of the first route, and
    the nodes per route (the pit's version of Figures 5-8)."""
    d = m["describe"]
    t = build_open_pit(m["rows"], m["cell_m"], seed=d["seed"]).terrain
    z = t.z
    norm = Normalize(float(z.min()), float(z.max()))
    rgb = _CMAP(norm(z))[..., :3] * (0.35 + 0.65 * hillshade(z, t.cell_x, t.cell_y)[..., None])
    rgb[t.blocked] = (0.1, 0.05, 0.05)
    fig = _new(15, 6.8)
    ax = fig.add_subplot(1, 2, 1)
    ext = (-0.5 * t.cell_x, (t.cols - 0.5) * t.cell_x, -0.5 * t.cell_y, (t.rows - 0.5) * t.cell_y)
    ax.imshow(np.clip(rgb, 0, 1), origin="lower", extent=ext, interpolation="nearest")
    route = m["fixed"]["base"][0]
    rt = m["routes"][0]
    for alg in ("exact", "astar", "bidirectional", "improved"):
        c = np.asarray(route[alg]["cells"], dtype=float)
        r = route[alg]
        ax.plot(c[:, 0] * t.cell_x, c[:, 1] * t.cell_y,
                color=COLOURS[alg] if alg != "exact" else "black",
                linewidth=1.3 if alg != "exact" else 3.2,
                linestyle="-" if alg != "exact" else "--",
                label=f"{NAMES[alg]}: {r['nodes']:,} nodes, cost +{r['gap_pct']:.1f} %")
    for name, (col, row) in t.locations.items():
        ax.plot(col * t.cell_x, row * t.cell_y, marker="^", color="black",
                markeredgecolor="white")
        ax.annotate(name, (col * t.cell_x, row * t.cell_y), xytext=(4, 4),
                    textcoords="offset points", fontsize=8)
    ax.set_title(f"{rt['label']} on the {m['rows']}² pit ({m['cell_m']:g} m cells)",
                 fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), fontsize=8, ncols=2)
    ax2 = fig.add_subplot(1, 2, 2)
    algs = ("astar", "bidirectional", "improved", "exact")
    x = np.arange(len(m["routes"]))
    w = 0.2
    for k, alg in enumerate(algs):
        vals = [row[alg]["nodes"] for row in m["fixed"]["base"]]
        ax2.bar(x + (k - 1.5) * w, vals, w, color=COLOURS[alg], label=NAMES[alg],
                hatch="//" if alg == "exact" else None, edgecolor="white")
    ax2.set_xticks(x, [r["label"] for r in m["routes"]], fontsize=8, rotation=10)
    ax2.set_ylabel("nodes expanded")
    ax2.set_title("nodes expanded per route", fontsize=10)
    ax2.legend(fontsize=8)
    ax2.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=90, bbox_inches="tight")
    return out


def pairs(res: dict[str, Any], out: Path) -> Path:
    """Random pairs, per map: nodes relative to A* and the cost gap, per configuration."""
    maps = res["maps"]
    fig = _new(6.5 * len(maps), 9)
    for j, m in enumerate(maps):
        rows = m["random"]["variants"]
        labels = [lab for lab in rows[0] if lab != "astar"]
        ratio = [[r[lab]["nodes"] / r["astar"]["nodes"] for r in rows] for lab in labels]
        gaps = [[r[lab]["gap_pct"] for r in rows] for lab in labels]
        short = [lab.replace(" (paper: dynamic alpha, alternate)", " (paper)")
                 .replace(" heuristic", "").replace("bidirectional", "bidir.") for lab in labels]
        for i, (data, ylabel) in enumerate(((ratio, "nodes / A*'s nodes"),
                                            (gaps, "cost gap to the optimum (%)"))):
            ax = fig.add_subplot(2, len(maps), i * len(maps) + j + 1)
            ax.boxplot(data, vert=False, tick_labels=short, showmeans=True)
            if i == 0:
                ax.axvline(1.0, color="grey", linewidth=0.8)
                ax.axvline(1 - 0.6628, color="#d62728", linestyle="--", linewidth=0.8,
                           label="paper's claim vs A* (-66 %)")
                ax.legend(fontsize=7, loc="lower right")
            ax.set_xlabel(f"{ylabel}; box: quartiles, line: median, triangle: mean")
            ax.tick_params(axis="y", labelsize=7)
            ax.grid(axis="x", alpha=0.3)
            name = ("paper map 50²" if m["map"] == "paper50" else f"pit {m['rows']}²")
            ax.set_title(f"{name}: {len(rows)} random pairs", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=90, bbox_inches="tight")
    return out


def draw_all(res: dict[str, Any], img: Path) -> list[str]:
    """Every figure into ``img``; returns their paths (relative to the repo if inside)."""
    img.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for m in res["maps"]:
        if m["map"] == "paper50":
            written.append(map_3d(res, m, img / "paper_map.png"))
            written.append(bars(res, m, img / "paper_bars.png"))
        else:
            written.append(pit(res, m, img / f"paper_pit{m['rows']}.png"))
    written.append(pairs(res, img / "paper_pairs.png"))
    repo = Path(__file__).resolve().parents[1]
    out = []
    for p in written:
        p = p.resolve()
        out.append(str(p.relative_to(repo)) if p.is_relative_to(repo) else str(p))
    return out
