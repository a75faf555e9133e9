"""What a run writes: report.json (KPIs), trips.csv (one row per leg), PNG plots, a summary.

Plots (matplotlib's Agg canvas directly, no ``pyplot``: no display, no global
backend state, safe in any thread):

- ``routes.png``: the paths driven, on the hillshaded terrain (needs the terrain);
- ``cycle.png``: the mean cycle-time breakdown as stacked bars, per feed and for the fleet;
- ``tonnes.png``: cumulative tonnes over the shift;
- ``eta.png``: planned eta against simulated travel time per leg.

:func:`summary_table` formats a report as the plain-text table a CLI prints.
:func:`compare_reports` sets the reports of the same shift under several
planner algorithms side by side (``compare.json``, :func:`comparison_table`).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleet_sim.kpi import BREAKDOWN
from fleet_sim.records import TRACE_COLUMNS, SimResult, TripRecord

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from planner.terrain import Terrain

__all__ = ["PLOTS", "compare_reports", "comparison_table", "summary_table", "write_comparison",
           "write_outputs"]

PLOTS = ("routes.png", "cycle.png", "tonnes.png", "eta.png")
"""The PNG files :func:`write_outputs` draws (``routes.png`` only with a terrain)."""

_PART_LABELS = {"queue_shovel_s": "queue at shovel", "load_s": "load",
                "loaded_haul_s": "loaded haul", "queue_dump_s": "queue at dump",
                "dump_s": "dump", "empty_return_s": "empty return"}
_PART_COLOURS = {"queue_shovel_s": "#d62728", "load_s": "#8c564b", "loaded_haul_s": "#ff7f0e",
                 "queue_dump_s": "#e377c2", "dump_s": "#7f7f7f", "empty_return_s": "#1f77b4"}


def write_outputs(result: SimResult, out_dir: str | Path, *,
                  meta: Mapping[str, Any] | None = None, plots: bool = True,
                  terrain: Terrain | None = None) -> dict[str, Any]:
    """Write ``report.json``, ``trips.csv``, ``trace.csv`` (when the run sampled a trace) and
    (``plots``) the PNGs of :data:`PLOTS`.

    ``meta`` (site, trucks asked for, dispatcher, ...) is stored under ``"run"``,
    :meth:`~fleet_sim.records.SimResult.route_report` under ``"routes"``.
    ``routes.png`` is drawn only when ``terrain`` is given (the one the
    routes were planned on). Returns the report written.

    Raises
    ------
    OSError
        If ``out_dir`` or a file in it cannot be written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = {"run": dict(meta or {}), "routes": result.route_report(), **result.report()}
    (out / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    names = [f.name for f in fields(TripRecord)]
    with (out / "trips.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        w.writerows(result.trip_rows())
    if result.trace:
        with (out / "trace.csv").open("w", newline="") as fh:
            tw = csv.writer(fh)
            tw.writerow(TRACE_COLUMNS)
            tw.writerows(("" if v is None else v for v in row) for row in result.trace)
    if plots:
        if terrain is not None:
            plot_routes(result, terrain, out / "routes.png")
        plot_cycle(report, out / "cycle.png")
        plot_tonnes(result, out / "tonnes.png")
        plot_eta(result, out / "eta.png")
    return report


# -- plots --------------------------------------------------------------------------------
def _figure(w: float, h: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def plot_routes(result: SimResult, terrain: Terrain, path: Path, *, dpi: int = 110) -> Path:
    """The distinct paths driven, on the hillshaded terrain; line width grows with use.

    Notes
    -----
    Paths are grouped by their end points and load state (one line per group,
    the last geometry driven); a re-routed leg shows as its final route.
    Loaded paths are orange, empty ones blue. Axes are world metres, north up.
    """
    import numpy as np

    from planner.hillshade import hillshade

    z = np.asarray(terrain.z)
    shade = hillshade(z, terrain.cell_x, terrain.cell_y)
    span = float(z.max() - z.min()) or 1.0
    tint = 0.55 + 0.45 * (z - z.min()) / span  # lighter high ground
    grey = np.clip((0.3 + 0.7 * shade) * tint, 0.0, 1.0)
    extent = terrain.extent
    aspect = (extent[3] - extent[2]) / (extent[1] - extent[0])
    fig = _figure(8.0, max(3.0, min(14.0, 8.0 * aspect + 0.8)))
    ax = fig.add_subplot()
    ax.imshow(grey, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent,
              interpolation="nearest")
    if terrain.blocked.any():
        overlay = np.zeros((*z.shape, 4))
        overlay[terrain.blocked] = (0.15, 0.1, 0.1, 0.85)
        ax.imshow(overlay, origin="lower", extent=extent, interpolation="nearest")
    most = max((p.legs for p in result.paths), default=1)
    for p in sorted(result.paths, key=lambda p: p.legs):
        w = np.asarray(p.waypoints, dtype=np.float64).reshape(-1, 3)
        ax.plot(w[:, 0], w[:, 1], color="#ff7f0e" if p.loaded else "#1f77b4",
                linewidth=1.0 + 3.0 * p.legs / most, alpha=0.85, solid_capstyle="round")
    for name, (c, r) in sorted(terrain.locations.items()):
        x, y, _ = terrain.world(c, r)
        ax.plot(x, y, marker="^", color="black", markersize=6, markeredgecolor="white",
                linestyle="none")
        ax.annotate(name, (x, y), xytext=(5, 5), textcoords="offset points", fontsize=8,
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none",
                          "alpha": 0.75})
    ax.plot([], [], color="#ff7f0e", label="loaded")
    ax.plot([], [], color="#1f77b4", label="empty")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{len(result.paths)} distinct paths, {len(result.trips)} legs "
                 f"(terrain {terrain.version})", fontsize=10)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path


def plot_cycle(report: Mapping[str, Any], path: Path, *, dpi: int = 100) -> Path:
    """Mean cycle-time breakdown (minutes) as stacked horizontal bars: each feed, then the fleet."""
    rows: list[tuple[str, Mapping[str, Any]]] = [
        (name, f["cycle"]) for name, f in report.get("feeds", {}).items()]
    rows.append(("fleet", report["fleet"]["cycle"]))
    rows = [(n, c) for n, c in rows if c["count"]]
    fig = _figure(8.0, 1.6 + 0.55 * max(1, len(rows)))
    ax = fig.add_subplot()
    for i, (_, cyc) in enumerate(rows):
        left = 0.0
        for part in BREAKDOWN:
            width = cyc["breakdown_mean_s"][part] / 60
            ax.barh(i, width, left=left, color=_PART_COLOURS[part],
                    label=_PART_LABELS[part] if i == 0 else None)
            left += width
        ax.text(left, i, f" {cyc['mean_s'] / 60:.1f} min (n={cyc['count']})", va="center",
                fontsize=8)
    ax.set_yticks(range(len(rows)), [n for n, _ in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("mean cycle time (min)")
    top = max((c["mean_s"] / 60 for _, c in rows), default=1.0)
    ax.set_xlim(0, top * 1.3)
    if rows:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncols=3, fontsize=8,
                  frameon=False)
    else:
        ax.text(0.5, 0.5, "no completed cycle", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_title("cycle-time breakdown", fontsize=10)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path


def plot_tonnes(result: SimResult, path: Path, *, dpi: int = 100) -> Path:
    """Cumulative tonnes delivered over the shift."""
    fig = _figure(7.0, 4.0)
    ax = fig.add_subplot()
    t = [0.0] + [d.t_s / 3600 for d in result.dumps]
    cum = [0.0]
    for d in result.dumps:
        cum.append(cum[-1] + d.tonnes)
    t.append(result.duration_s / 3600)
    cum.append(cum[-1])
    ax.step(t, cum, where="post")
    ax.set_xlabel("shift time (h)")
    ax.set_ylabel("tonnes delivered")
    ax.set_title(f"{len(result.truck_ids)} trucks, {len(result.dumps)} loads")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    return path


def plot_eta(result: SimResult, path: Path, *, dpi: int = 100) -> Path:
    """Planned eta against simulated travel time per leg, the diagonal drawn."""
    fig = _figure(5.0, 5.0)
    ax = fig.add_subplot()
    for loaded, colour in ((False, "tab:blue"), (True, "tab:orange")):
        xs = [tr.planned_eta_s for tr in result.trips if tr.loaded == loaded]
        ys = [tr.travel_time_s for tr in result.trips if tr.loaded == loaded]
        ax.scatter(xs, ys, s=10, c=colour, label="loaded" if loaded else "empty")
    top = max([tr.travel_time_s for tr in result.trips] + [1.0])
    ax.plot([0, top], [0, top], "k--", lw=0.8)
    ax.set_xlabel("planned eta_s")
    ax.set_ylabel("simulated travel_time_s")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    return path


# -- the summary table --------------------------------------------------------------------
def _num(v: Any, spec: str = ",.1f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def _min(seconds: float | None) -> str:
    return "-" if seconds is None else _num(seconds / 60, ".2f")


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    line = "  ".join(h.ljust(w) if i == 0 else h.rjust(w)
                     for i, (h, w) in enumerate(zip(head, widths, strict=True)))
    out = [line, "  ".join("-" * w for w in widths)]
    for r in rows:
        out.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                             for i, (c, w) in enumerate(zip(r, widths, strict=True))))
    return out


def summary_table(report: Mapping[str, Any], *, trucks: bool | None = None) -> str:
    """A plain-text summary of a report: fleet KPIs, the cycle breakdown, shovels, trucks.

    With traffic, the fleet table adds the clearance wait and the segment or
    junction waited for longest; the shovel table gives the median headway
    between arrivals and its bunching index (cv).

    Parameters
    ----------
    report
        What :func:`write_outputs` or :func:`fleet_sim.run.run_shift` returned
        (or report.json read back).
    trucks
        Include the per-truck table; default: when there are at most 20 trucks.

    Returns
    -------
    str
        Lines joined with newlines, no trailing newline; for a terminal.
    """
    f = report["fleet"]
    run = report.get("run", {})
    hours = report.get("duration_s", 0.0) / 3600
    routes = report.get("routes")
    algorithm = run.get("algorithm") or ", ".join((routes or {}).get("algorithms", {})) or "?"
    lines = [f"shift: {run.get('site', '?')}, {_num(hours, '.3g')} h, {f['trucks']} trucks, "
             f"{f.get('loaders', '?')} shovels, seed {report.get('seed')}, "
             f"algorithm {algorithm}", ""]
    cyc = f["cycle"]
    kv = [["tonnes", _num(f["tonnes"], ",.0f")],
          ["tonnes per hour", _num(f["tonnes_per_hour"], ",.0f")],
          ["trips (loads dumped)", str(f["trips"])],
          ["cycle time mean (min)", _min(cyc["mean_s"])],
          ["cycle time p95 (min)", _min(cyc["p95_s"])],
          ["match factor", _num(f["match_factor"], ".2f")],
          ["shovel hang time (h, all shovels)", _num(f["shovel_hang_s"] / 3600, ".2f")],
          ["truck utilisation (mean %)", _num(f["utilisation_pct"], ".1f")],
          ["queued (truck h)", _num(f["queued_s"] / 3600, ".2f")],
          ["eta error (%)", _num(f["eta_error_pct"], ".2f")],
          ["failed tasks", str(f["failed_tasks"])]]
    foreign = report.get("foreign", {})
    if foreign.get("tasks"):  # only when some came: the table is unchanged otherwise
        kv += [["foreign tasks (not this mine control's)", str(foreign["tasks"])],
               ["foreign tonnes (not in tonnes)", _num(foreign["tonnes"], ",.0f")]]
    traffic = report.get("traffic")
    if traffic is not None:  # only a run with traffic has the section
        kv.append(["clearance wait (truck h)",
                   _num(traffic["clearance_wait_s_total"] / 3600, ".2f")])
        segments = traffic.get("wait_by_segment") or {}
        if segments:
            name, most = max(segments.items(), key=lambda item: item[1]["wait_s"])
            kv.append(["most waited for (truck h)", f"{name} {_num(most['wait_s'] / 3600, '.2f')}"])
    lines += _table(["fleet", "value"], kv)
    lines.append("")
    if routes is not None:  # absent from a report.json written before it was recorded
        lines += _table(["routes driven", "value"], _route_rows(routes))
        lines.append("")
    cycles = [*((n, c["cycle"]) for n, c in report.get("feeds", {}).items()), ("fleet", cyc)]
    rows = [[name, str(c["count"]), *(_min(c["breakdown_mean_s"][k]) for k in BREAKDOWN),
             _min(c["mean_s"]), _min(c["p95_s"])] for name, c in cycles if c["count"]]
    lines += _table(["cycle (mean min)", "n", *(_PART_LABELS[k] for k in BREAKDOWN), "total",
                     "p95"], rows)
    lines.append("")
    lines += _table(["shovel", "loads", "loading (h)", "hang (h)", "hang %",
                     "headway p50 (min)", "headway cv"],
                    [[n, str(s["loads_started"]), _num(s["loading_s"] / 3600, ".2f"),
                      _num(s["hang_s"] / 3600, ".2f"), _num(s["hang_pct"], ".1f"),
                      _min((s.get("headway_s") or {}).get("p50")),
                      _num((s.get("headway_s") or {}).get("cv"), ".2f")]
                     for n, s in report.get("shovels", {}).items()])
    per_truck = report.get("trucks", {})
    if trucks if trucks is not None else len(per_truck) <= 20:
        lines.append("")
        lines += _table(["truck", "trips", "tonnes", "loaded (h)", "empty (h)", "queued (h)",
                         "util. %", "cycle (min)"],
                        [[t, str(k["trips"]), _num(k["tonnes"], ",.0f"),
                          _num(k["loaded_travel_s"] / 3600, ".2f"),
                          _num(k["empty_travel_s"] / 3600, ".2f"),
                          _num(k["queued_s"] / 3600, ".2f"), _num(k["utilisation_pct"], ".1f"),
                          _min(k["cycle_mean_s"])]
                         for t, k in per_truck.items()])
    return "\n".join(lines)


def _counts_text(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) or "-"


def _route_rows(routes: Mapping[str, Any]) -> list[list[str]]:
    return [["legs", str(routes["legs"])],
            ["algorithm (legs)", _counts_text(routes["algorithms"])],
            ["method (legs)", _counts_text(routes["methods"])],
            ["optimal cost known (legs)", str(routes["optimal_cost_known"])],
            ["gap to optimum mean / max (%)",
             f"{_num(routes['gap_pct_mean'], '.2f')} / {_num(routes['gap_pct_max'], '.2f')}"],
            ["plan time mean / max (ms)",
             f"{_num(routes['plan_ms_mean'], '.1f')} / {_num(routes['plan_ms_max'], '.1f')}"]]


# -- several algorithms, the same shift ---------------------------------------------------
def compare_reports(reports: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The reports of one shift run under several planner algorithms, side by side.

    Parameters
    ----------
    reports
        ``algorithm -> report`` (as :func:`write_outputs` returns it), in the
        order run; the first is the baseline.

    Returns
    -------
    dict
        ``{"baseline", "site", "seed", "trucks", "hours", "runs": [...]}``, one
        run per algorithm in order: ``algorithm``, ``tonnes``,
        ``tonnes_per_hour``, ``tonnes_per_hour_vs_baseline_pct`` (0 for the
        baseline; None if the baseline delivered nothing), ``trips``,
        ``cycle_mean_s``, ``duration_s``, ``stopped`` and the report's
        ``routes`` section (None for a report without one).

    Raises
    ------
    ValueError
        For no reports.

    Notes
    -----
    The runs are the same shift (site, trucks, seed, hours) only if the
    caller ran them so; this sets side by side what it is given.
    """
    if not reports:
        raise ValueError("no reports to compare")
    baseline, first = next(iter(reports.items()))
    base_tph = first["fleet"]["tonnes_per_hour"]
    runs = []
    for algorithm, rep in reports.items():
        fleet, run = rep["fleet"], rep.get("run", {})
        tph = fleet["tonnes_per_hour"]
        runs.append({
            "algorithm": algorithm, "tonnes": fleet["tonnes"], "tonnes_per_hour": tph,
            "tonnes_per_hour_vs_baseline_pct": ((tph - base_tph) / base_tph * 100
                                                if base_tph > 0 else None),
            "trips": fleet["trips"], "cycle_mean_s": fleet["cycle"]["mean_s"],
            "duration_s": rep.get("duration_s"), "stopped": bool(run.get("stopped")),
            "routes": rep.get("routes")})
    run0 = first.get("run", {})
    return {"baseline": baseline, "site": run0.get("site"), "seed": first.get("seed"),
            "trucks": first["fleet"]["trucks"], "hours": run0.get("hours"), "runs": runs}


def write_comparison(comparison: Mapping[str, Any], out_dir: str | Path) -> Path:
    """Write :func:`compare_reports`' result to ``out_dir/compare.json``; return its path.

    Raises
    ------
    OSError
        If it cannot be written.
    """
    path = Path(out_dir) / "compare.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(comparison, indent=2) + "\n")  # in run order: not sorted
    return path


def comparison_table(comparison: Mapping[str, Any]) -> str:
    """:func:`compare_reports`' result as a plain-text table, one row per algorithm.

    Columns: tonnes, tonnes per hour and its difference in % against the
    baseline, trips, mean cycle time, and the routes driven: legs, legs whose
    optimal cost was known, mean and max gap to it, mean plan time, legs by method.
    """
    base = comparison["baseline"]
    rows = []
    for r in comparison["runs"]:
        routes = r["routes"] or {}
        rows.append([r["algorithm"] + (" (stopped)" if r["stopped"] else ""),
                     _num(r["tonnes"], ",.0f"), _num(r["tonnes_per_hour"], ",.0f"),
                     _num(r["tonnes_per_hour_vs_baseline_pct"], "+.2f"), str(r["trips"]),
                     _min(r["cycle_mean_s"]), str(routes.get("legs", "-")),
                     str(routes.get("optimal_cost_known", "-")),
                     _num(routes.get("gap_pct_mean"), ".2f"),
                     _num(routes.get("gap_pct_max"), ".2f"),
                     _num(routes.get("plan_ms_mean"), ".1f"),
                     _counts_text(routes.get("methods", {}))])
    head = ["algorithm", "tonnes", "t/h", f"t/h vs {base} %", "trips", "cycle (min)", "legs",
            "optimum known", "gap mean %", "gap max %", "plan ms mean", "legs by method"]
    hours = comparison.get("hours")
    title = (f"the same shift per algorithm: {comparison.get('site', '?')}, "
             f"{_num(hours, '.3g')} h, {comparison['trucks']} trucks, "
             f"seed {comparison.get('seed')}")
    return "\n".join([title, "", *_table(head, rows)])
