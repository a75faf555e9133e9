"""Roads and drivable routes: what the road layer, drivable polylines and roads mode cost.

    .venv/bin/python -m bench.roads [--quick] [--reps N] [--out bench/results]

Also run as a section of ``bench.planner`` (its ``--no-roads`` leaves it out).
Maps: the built-in demo site with its roads (:func:`dispatcher.site.builtin_site`),
and the synthetic open pit (:func:`planner.synthetic.build_open_pit`) of
2000 x 2000 cells of 1 m with :func:`planner.synthetic.pit_roads` applied
(``--quick``: 500 x 500). Profiles: the site's ``loaded`` and ``empty`` trucks,
both for every ordered pair of named places (the "natural" one, loaded from a
shovel and empty otherwise, is what the per-pair tables show). Measured in one
run:

1. set-up: :func:`planner.roads.apply_roads` and :func:`planner.roads.rasterise`
   on the road-free terrain, :func:`planner.road_graph.road_graph` per profile
   and for both, the graph's nodes and edges, the roads' centreline length and
   the segments closed to a profile (``travel_s`` infinite);
2. drivable against grid, for the ``exact`` and the paper's ``improved``
   algorithm: :func:`planner.answer.answer` with ``drivable=False`` and with
   ``drivable=True``: length, ETA, cost; how much shorter and faster the
   drivable route is; its cost against the exact grid optimum; its tightest
   turn and the turns tighter than the turning radius; the post-processing
   (:func:`planner.answer.drive` timed on its own);
3. roads mode (``mode="roads"``, exact legs) against the exact grid route, and
   :func:`planner.road_graph.travel_time_matrix` against the grid's ETAs;
4. checks on every drivable route (assertions: a broken run stops): its ends
   are the grid path's end cells, every segment's grade is within the limit
   plus 0.005, every point triple (points >= 1 m apart, beyond the first and
   last 30 m, away from reported tight turns) has a circumradius of at least
   the turning radius, every point's nearest cell is unblocked.

A call that raises (a roads-mode query the road graph cannot answer, a
drivable post-processing that fails) is recorded with its error and counted in
the tables, never dropped. ``--quick`` uses a 500 x 500 pit and writes into
``bench/results/quick``.
"""

from __future__ import annotations

import argparse
import gc
import logging
import math
import sys
import textwrap
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from bench import _common
from bench._common import fmt, fmt_ms, md_table, median, time_calls
from dispatcher.site import builtin_site
from planner import PlanOptions, Terrain, VehicleProfile, move_graph
from planner.answer import answer, drive, road_graph_of
from planner.fields import FieldSet
from planner.road_graph import road_graph, travel_time_matrix
from planner.roads import apply_roads, rasterise
from planner.search import PlanResult
from planner.synthetic import build_open_pit, pit_roads

log = logging.getLogger("bench.roads")

ALGORITHMS = ("exact", "improved")
PROFILES = ("loaded", "empty")
ROADS = PlanOptions(algorithm="exact", mode="roads")
MAX_REPS = 3  # plans and drive() are timed over min(--reps, MAX_REPS): the run stays short

# The checks (independent of planner.drivable's own constants, on purpose).
CHECK_GRADE_TOL = 0.005
CHECK_END_M = 30.0
CHECK_SPACING_M = 1.0
CHECK_RADIUS_TOL = 1e-6
CHECK_FLAT_M = 1e-9
TIGHT_ZONE_FACTOR = 2.0  # a triple with a point within this x turning radius of a tight turn
NEAR_M = 60.0  # a tight turn "at" a place or road junction: within this of it


# --------------------------------------------------------------------------- helpers
def _pct(new: float, old: float) -> float:
    """``(old - new) / old`` in per cent: how much smaller ``new`` is than ``old``."""
    return (old - new) / old * 100.0 if old > 0 else math.nan


def _gap(cost: float, optimum: float) -> float:
    return (cost - optimum) / optimum * 100.0 if optimum > 0 else math.nan


def _natural(start: str, profile: str) -> bool:
    """The profile a truck drives from ``start`` with: loaded from a shovel, else empty."""
    return profile == ("loaded" if start.startswith("shovel") else "empty")


def _err(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _stats(values: Iterable[float | None]) -> dict[str, float | None]:
    v = [float(x) for x in values if x is not None and math.isfinite(x)]
    if not v:
        return {"n": 0, "mean": None, "median": None, "min": None, "max": None}
    return {"n": len(v), "mean": float(np.mean(v)), "median": median(v), "min": min(v),
            "max": max(v)}


def _timed(fn: Callable[[], PlanResult], reps: int) -> tuple[PlanResult, float, float]:
    """``fn()`` once untimed and ``reps`` times: (last result, median plan_ms, median wall ms)."""
    plan_ms: list[float] = []

    def call() -> PlanResult:
        r = fn()
        plan_ms.append(r.plan_ms)
        return r

    times, r = time_calls(call, reps, collect=False)
    return r, median(plan_ms[1:]), median(t * 1e3 for t in times)


def _landmarks(terrain: Terrain, graph: Any) -> list[tuple[str, float, float]]:
    """Named places and road junctions (``junction ramp/park-road``) with their world x, y."""
    out = []
    for name, (c, r) in terrain.locations.items():
        x, y, _ = terrain.world(c, r)
        out.append((name, float(x), float(y)))
    for _, d in graph.nodes(data=True):
        if d["kind"] == "junction":
            out.append((f"junction {'/'.join(d['roads'])}", float(d["xy"][0]),
                        float(d["xy"][1])))
    return out


def _where(marks: list[tuple[str, float, float]], x: float, y: float) -> tuple[str, float]:
    """The nearest place or junction to ``(x, y)`` and its distance; "elsewhere" beyond
    :data:`NEAR_M`."""
    name, d = min(((n, math.hypot(px - x, py - y)) for n, px, py in marks),
                  key=lambda v: v[1])
    return (name if d <= NEAR_M else "elsewhere"), d


# --------------------------------------------------------------------------- maps
def _maps(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The demo site and the large pit: terrain with roads, the road-free one, layer, profiles."""
    site = builtin_site("demo")
    bare = builtin_site("demo", roads=False).terrain
    out = [{"name": "demo", "terrain": site.terrain, "bare": bare, "layer": site.roads,
            "profiles": dict(site.profiles), "note": "builtin_site('demo')"}]
    t0 = time.perf_counter()
    pit = build_open_pit(args.roads_pit, 1.0, seed=args.seed)
    t1 = time.perf_counter()
    layer = pit_roads(pit)
    t2 = time.perf_counter()
    loaded = VehicleProfile().laden()
    out.append({"name": f"pit{args.roads_pit}", "terrain": apply_roads(pit.terrain, layer),
                "bare": pit.terrain, "layer": layer,
                "profiles": {"loaded": loaded, "empty": loaded.empty()},
                "note": f"build_open_pit({args.roads_pit}, 1.0, seed={args.seed}) + pit_roads",
                "build_pit_s": t1 - t0, "pit_roads_s": t2 - t1})
    return out


def bench_setup(m: dict[str, Any], reps: int) -> dict[str, Any]:
    t, bare, layer = m["terrain"], m["bare"], m["layer"]
    profiles: dict[str, VehicleProfile] = m["profiles"]
    log.info("== %s: set-up", m["name"])
    apply_t, _ = time_calls(lambda: apply_roads(bare, layer), reps)
    rast_t, _ = time_calls(lambda: rasterise(bare, layer), reps)
    graph_ms = {}
    for name, p in profiles.items():
        tg, _ = time_calls(partial(road_graph, t, layer, [p]), reps)
        graph_ms[name] = median(x * 1e3 for x in tg)
    both_t, both = time_calls(lambda: road_graph(t, layer, list(profiles.values())), reps)
    closed: dict[str, list[str]] = {}
    for name in profiles:
        closed[name] = sorted({d["segment_id"] for _, _, d in both.edges(data=True)
                               if not math.isfinite(d["travel_s"][name])})
    steepest: dict[str, float] = {}
    for _, _, d in both.edges(data=True):
        steepest[d["segment_id"]] = max(steepest.get(d["segment_id"], 0.0), d["grade_pct"])
    t0 = time.perf_counter()
    for lim in sorted({p.grade_limit for p in profiles.values()}):
        move_graph(t, lim, 8)  # the searches' graph, built once before any timing
    move_graph_ms = (time.perf_counter() - t0) * 1e3
    for p in profiles.values():
        road_graph_of(t, p)  # the graph answer() uses, built once before any timing
    return {
        "shape": list(t.shape), "cell_m": t.cell_x, "places": sorted(t.locations),
        "roads": len(layer.roads), "zones": len(layer.zones), "off_road": layer.off_road,
        "roads_km": sum(shapely.LineString(r.points).length for r in layer.roads) / 1e3,
        "allowed_cells": int((~t.blocked).sum()),
        "apply_roads_ms": median(x * 1e3 for x in apply_t),
        "rasterise_ms": median(x * 1e3 for x in rast_t),
        "road_graph_ms": graph_ms, "road_graph_both_ms": median(x * 1e3 for x in both_t),
        "move_graph_ms": move_graph_ms,
        "nodes": both.number_of_nodes(), "edges": both.number_of_edges(),
        "segments": len({d["segment_id"] for _, _, d in both.edges(data=True)}),
        "blocked_segments": sorted({d["segment_id"] for _, _, d in both.edges(data=True)
                                    if d["blocked"]}),
        "closed_segments": closed,
        "closed_grade_pct": {s: steepest[s] for s in sorted(set().union(*closed.values()))},
        "build_pit_s": m.get("build_pit_s"), "pit_roads_s": m.get("pit_roads_s")}


# --------------------------------------------------------------------------- checks
def _circumradii(xy: np.ndarray) -> np.ndarray:
    """Circumradius of each consecutive triple (``abc / 4 area``); inf where collinear."""
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    la = np.hypot(*(b - c).T)
    lb = np.hypot(*(a - c).T)
    lc = np.hypot(*(a - b).T)
    cross = np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                   - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = la * lb * lc / (2.0 * cross)
    return np.where(cross <= 1e-12 * np.maximum(lc * la, 1e-300), np.inf, r)


def check_drivable(terrain: Terrain, grid: PlanResult, d: PlanResult,
                   profile: VehicleProfile, what: str) -> dict[str, Any]:
    """Assert the drivable route's properties (module notes, 4); returns what was checked."""
    pts = np.asarray(d.points, dtype=np.float64)
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 1, f"{what}: points {pts.shape}"
    assert np.array_equal(np.asarray(d.path), np.asarray(grid.path)), \
        f"{what}: drivable=True planned another grid path than drivable=False"
    for i, k in ((0, 0), (-1, -1)):
        c, r = (int(v) for v in grid.path[k])
        want = np.array(terrain.world(c, r), dtype=np.float64)
        assert np.allclose(pts[i], want, rtol=0, atol=1e-9), \
            f"{what}: point {i} {pts[i].tolist()} is not the grid path's end {want.tolist()}"
    dd = np.diff(pts, axis=0)
    h = np.hypot(dd[:, 0], dd[:, 1])
    moving = h > CHECK_FLAT_M
    grade = np.abs(dd[moving, 2]) / h[moving]
    limit = profile.grade_limit + CHECK_GRADE_TOL
    if grade.size:
        i = int(np.argmax(grade))
        assert grade[i] <= limit, f"{what}: a segment's grade {grade[i]:.4f} > {limit:.4f}"
    # every point's nearest cell: on the grid and unblocked
    ox, oy = terrain.origin
    col = np.floor((pts[:, 0] - ox) / terrain.cell_x + 0.5).astype(np.int64)
    row = np.floor((pts[:, 1] - oy) / terrain.cell_y + 0.5).astype(np.int64)
    on = (col >= 0) & (col < terrain.cols) & (row >= 0) & (row < terrain.rows)
    assert on.all(), f"{what}: point {int(np.argmin(on))} lies off the grid"
    bad = terrain.blocked[row, col]
    assert not bad.any(), (f"{what}: point {int(np.argmax(bad))} "
                           f"{pts[int(np.argmax(bad))].tolist()} has a blocked nearest cell")
    out = {"points": len(pts), "segments": len(pts) - 1,
           "max_grade_pct": float(grade.max() * 100) if grade.size else 0.0,
           "triples": 0, "triples_near_tight": 0, "min_radius_checked_m": None,
           "min_radius_m": None}
    if len(pts) < 3:
        return out
    xy = pts[:, :2]
    s = np.concatenate([[0.0], np.cumsum(h)])
    total = float(s[-1])
    rad = _circumradii(xy)
    ac = np.hypot(*(xy[2:] - xy[:-2]).T)
    eligible = ((s[:-2] >= CHECK_END_M) & (s[2:] <= total - CHECK_END_M)
                & (h[:-1] >= CHECK_SPACING_M) & (h[1:] >= CHECK_SPACING_M)
                & (ac >= CHECK_SPACING_M))
    near = np.zeros(len(rad), dtype=bool)
    zone = TIGHT_ZONE_FACTOR * profile.turning_radius_m
    for tt in d.tight_turns:
        close = np.hypot(xy[:, 0] - tt.x, xy[:, 1] - tt.y) <= zone
        near |= close[:-2] | close[1:-1] | close[2:]
    checked = eligible & ~near
    out["triples"] = int(checked.sum())
    out["triples_near_tight"] = int((eligible & near).sum())
    fin = eligible & np.isfinite(rad)
    if fin.any():
        out["min_radius_m"] = float(rad[fin].min())
    if (checked & np.isfinite(rad)).any():
        low = float(rad[checked & np.isfinite(rad)].min())
        out["min_radius_checked_m"] = low
        assert low >= profile.turning_radius_m - CHECK_RADIUS_TOL, (
            f"{what}: a point triple turns with radius {low:.3f} m < the turning radius "
            f"{profile.turning_radius_m:g} m, away from the {len(d.tight_turns)} reported "
            f"tight turns")
    # the route's own figure is the same triples' minimum (before the tight-turn exclusion)
    if d.min_turn_radius_m is not None and out["min_radius_m"] is not None:
        assert abs(d.min_turn_radius_m - out["min_radius_m"]) <= 1e-6 * max(
            1.0, out["min_radius_m"]), (f"{what}: min_turn_radius_m {d.min_turn_radius_m} "
                                        f"but the triples' minimum is {out['min_radius_m']}")
    return out


# --------------------------------------------------------------------------- the routes
def bench_routes(m: dict[str, Any], reps: int) -> dict[str, Any]:
    t: Terrain = m["terrain"]
    profiles: dict[str, VehicleProfile] = m["profiles"]
    places = sorted(t.locations)
    none = FieldSet(t.version)  # no fields: every grid answer is a search
    log.info("== %s: %d ordered pairs x %d profiles", m["name"],
             len(places) * (len(places) - 1), len(profiles))
    marks = _landmarks(t, road_graph_of(t, next(iter(profiles.values()))))
    drv_rows: list[dict[str, Any]] = []
    road_rows: list[dict[str, Any]] = []
    matrices: dict[str, dict[str, Any]] = {}
    for pname, prof in profiles.items():
        gc.collect()  # once a profile: a collection costs ~0.1 s with the maps in memory
        t0 = time.perf_counter()
        try:
            mat: dict[tuple[str, str], float] | None = travel_time_matrix(
                road_graph_of(t, prof), t, t.locations, prof)
            mat_err = None
        except Exception as exc:  # recorded, counted
            mat, mat_err = None, _err(exc)
        matrices[pname] = {"ms": (time.perf_counter() - t0) * 1e3, "error": mat_err}
        for a in places:
            for b in places:
                if a == b:
                    continue
                base = {"from": a, "to": b, "profile": pname, "natural": _natural(a, pname)}
                grids: dict[str, PlanResult] = {}
                exact_ms = math.nan
                for alg in ALGORITHMS:
                    opts = PlanOptions(algorithm=alg)  # type: ignore[arg-type]
                    g, g_ms, _ = _timed(partial(answer, t, a, b, prof, opts, fields=none), reps)
                    if alg == "exact":
                        exact_ms = g_ms
                    grids[alg] = g
                    row: dict[str, Any] = {
                        **base, "algorithm": alg, "grid_length_m": g.length_m,
                        "grid_eta_s": g.eta_s, "grid_cost": g.cost, "grid_plan_ms": g_ms,
                        "grid_cells": len(g.path), "grid_method": g.method}
                    exact = grids["exact"]
                    row["grid_gap_pct"] = _gap(g.cost, exact.cost)
                    try:
                        d = answer(t, a, b, prof, replace(opts, drivable=True), fields=none)
                        times, _ = time_calls(partial(drive, t, g, prof), reps, collect=False)
                    except Exception as exc:  # recorded, counted
                        row["error"] = _err(exc)
                        log.warning("   %s -> %s (%s, %s): drivable failed: %s", a, b, pname,
                                    alg, row["error"])
                        drv_rows.append(row)
                        continue
                    what = f"{m['name']} {a} -> {b} ({pname}, {alg})"
                    row["checks"] = check_drivable(t, g, d, prof, what)
                    turns = []
                    for tt in d.tight_turns:
                        place, dist = _where(marks, tt.x, tt.y)
                        turns.append({"x": tt.x, "y": tt.y, "radius_m": tt.radius_m,
                                      "near": place, "near_m": dist})
                    row.update(length_m=d.length_m, eta_s=d.eta_s, cost=d.cost,
                               search_cost=d.search_cost, max_grade_pct=d.max_grade_pct,
                               shorter_pct=_pct(d.length_m, g.length_m),
                               faster_pct=_pct(d.eta_s, g.eta_s),
                               gap_pct=_gap(d.cost, exact.cost),
                               min_turn_radius_m=d.min_turn_radius_m, tight_turns=turns,
                               drive_ms=median(x * 1e3 for x in times),
                               answer_plan_ms_diff=d.plan_ms - g.plan_ms)
                    drv_rows.append(row)
                ex = grids["exact"]
                rrow: dict[str, Any] = {**base, "grid_length_m": ex.length_m,
                                        "grid_eta_s": ex.eta_s, "grid_plan_ms": exact_ms}
                if mat is not None:
                    rrow["matrix_eta_s"] = mat.get((a, b))
                    rrow["matrix_vs_grid_pct"] = -_pct(mat[(a, b)], ex.eta_s) if math.isfinite(
                        mat[(a, b)]) else None
                try:
                    r, r_ms, _ = _timed(partial(answer, t, a, b, prof, ROADS), reps)
                except Exception as exc:  # recorded, counted
                    rrow["error"] = _err(exc)
                    road_rows.append(rrow)
                    continue
                rrow.update(method=r.method, length_m=r.length_m, eta_s=r.eta_s, cost=r.cost,
                            plan_ms=r_ms, longer_pct=-_pct(r.length_m, ex.length_m),
                            slower_pct=-_pct(r.eta_s, ex.eta_s),
                            cells=len(r.path))
                if rrow.get("matrix_eta_s") is not None and math.isfinite(rrow["matrix_eta_s"]):
                    rrow["matrix_vs_route_pct"] = -_pct(rrow["matrix_eta_s"], r.eta_s)
                road_rows.append(rrow)
    return {"drivable": drv_rows, "roads": road_rows, "matrix": matrices}


# --------------------------------------------------------------------------- summaries
def summarise(rows: list[dict[str, Any]], road_rows: list[dict[str, Any]]
              ) -> dict[str, Any]:
    drv: dict[str, Any] = {}
    for alg in ALGORITHMS:
        for prof in (*PROFILES, "natural"):
            sel = [r for r in rows if r["algorithm"] == alg
                   and (r["natural"] if prof == "natural" else r["profile"] == prof)]
            ok = [r for r in sel if "error" not in r]
            tight = [r for r in ok if r["tight_turns"]]
            radii = [r["min_turn_radius_m"] for r in ok if r["min_turn_radius_m"] is not None]
            drv[f"{alg}/{prof}"] = {
                "algorithm": alg, "profile": prof, "routes": len(sel),
                "failures": len(sel) - len(ok),
                "errors": sorted({r["error"] for r in sel if "error" in r}),
                "shorter_pct": _stats(r["shorter_pct"] for r in ok),
                "faster_pct": _stats(r["faster_pct"] for r in ok),
                "gap_pct": _stats(r["gap_pct"] for r in ok),
                "grid_gap_pct": _stats(r["grid_gap_pct"] for r in sel),
                "below_optimum": sum(1 for r in ok if r["gap_pct"] < 0),
                "longer": sum(1 for r in ok if r["shorter_pct"] < 0),
                "slower": sum(1 for r in ok if r["faster_pct"] < 0),
                "min_turn_radius_m": min(radii) if radii else None,
                "pairs_tight": len(tight), "tight_turns": sum(len(r["tight_turns"]) for r in ok),
                "tight_pairs": [f"{r['from']}→{r['to']}" for r in tight],
                "tight_near": dict(Counter(
                    tt["near"] for r in ok for tt in r["tight_turns"]).most_common()),
                "drive_ms_p50": median(r["drive_ms"] for r in ok),
                "drive_ms_max": max((r["drive_ms"] for r in ok), default=None),
                "grid_plan_ms_p50": median(r["grid_plan_ms"] for r in sel)}
    roads: dict[str, Any] = {}
    for prof in (*PROFILES, "natural"):
        sel = [r for r in road_rows if (r["natural"] if prof == "natural"
                                        else r["profile"] == prof)]
        ok = [r for r in sel if "error" not in r]
        kinds = Counter(r["error"].split(":")[0] for r in sel if "error" in r)
        roads[prof] = {
            "profile": prof, "routes": len(sel), "failures": len(sel) - len(ok),
            "error_kinds": dict(kinds),
            "failed_places": dict(Counter(p for r in sel if "error" in r
                                          for p in (r["from"], r["to"])).most_common()),
            "longer_pct": _stats(r["longer_pct"] for r in ok),
            "slower_pct": _stats(r["slower_pct"] for r in ok),
            "plan_ms_p50": median(r["plan_ms"] for r in ok),
            "grid_plan_ms_p50": median(r["grid_plan_ms"] for r in ok),
            "matrix_vs_grid_pct": _stats(r.get("matrix_vs_grid_pct") for r in sel),
            "matrix_vs_route_pct": _stats(r.get("matrix_vs_route_pct") for r in ok),
            "matrix_inf": sum(1 for r in sel if r.get("matrix_eta_s") is not None
                              and not math.isfinite(r["matrix_eta_s"])),
            "methods": dict(Counter(r["method"] for r in ok))}
    return {"drivable": drv, "roads": roads}


def _checks_total(rows: list[dict[str, Any]]) -> dict[str, int]:
    ok = [r["checks"] for r in rows if "checks" in r]
    return {"routes": len(ok), "points": sum(c["points"] for c in ok),
            "segments": sum(c["segments"] for c in ok),
            "triples": sum(c["triples"] for c in ok),
            "triples_near_tight": sum(c["triples_near_tight"] for c in ok)}


def run(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """Every measurement of this module (the ``roads`` section of a report)."""
    del tmp  # nothing written
    t0 = time.perf_counter()
    reps = max(1, min(args.reps, MAX_REPS))
    maps = _maps(args)
    # compile and load the kernels (searches, drivable) before timing
    demo = maps[0]["terrain"].replace()  # its own object: nothing cached on the site's
    p = maps[0]["profiles"]["loaded"]
    for alg in ALGORITHMS:
        opts = PlanOptions(algorithm=alg, drivable=True)  # type: ignore[arg-type]
        answer(demo, "shovel-1", "crusher", p, opts, fields=FieldSet(demo.version))
    out: dict[str, Any] = {"maps": {}, "reps": reps}
    for m in maps:
        setup = bench_setup(m, reps)
        routes = bench_routes(m, reps)
        out["maps"][m["name"]] = {
            "note": m["note"], "setup": setup, **routes,
            "summary": summarise(routes["drivable"], routes["roads"]),
            "checks": _checks_total(routes["drivable"]),
            "turning_radius_m": {k: v.turning_radius_m for k, v in m["profiles"].items()},
            "grade_limit": {k: v.grade_limit for k, v in m["profiles"].items()}}
    out["wall_s"] = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------- the report
def _pm(v: Any, spec: str = "+.2f") -> str:
    return fmt(v, spec)


def _s3(s: Mapping[str, Any], spec: str = "+.2f") -> str:
    """``mean / median / max`` of a :func:`_stats` result."""
    if not s["n"]:
        return "—"
    return f"{fmt(s['mean'], spec)} / {fmt(s['median'], spec)} / {fmt(s['max'], spec)}"


def _s4(s: Mapping[str, Any], spec: str = "+.2f") -> str:
    """``mean / median / min / max``."""
    if not s["n"]:
        return "—"
    return (f"{fmt(s['mean'], spec)} / {fmt(s['median'], spec)} / {fmt(s['min'], spec)} / "
            f"{fmt(s['max'], spec)}")


def section(res: dict[str, Any]) -> list[str]:
    """The report's markdown for :func:`run`'s results."""
    maps = res["maps"]
    names = list(maps)
    any_map = maps[names[0]]
    radius = any_map["turning_radius_m"]["loaded"]
    listed = ", ".join(f"`{n}` ({maps[n]['note']})" for n in names)
    lines = ["## Roads and drivable routes (bench/roads.py)", "",
             textwrap.dedent(f"""\
             Written by `bench/roads.py` ({res['wall_s']:.0f} s, plans and `drive()` timed
             over {res['reps']} repetitions after one untimed call, medians). Maps:
             {listed}; every ordered pair of
             named places for both profiles, `loaded` and `empty` (the "natural" profile,
             loaded from a shovel and empty otherwise, is what the per-pair tables show).
             *Grid* routes are `answer(..., PlanOptions(algorithm=a))` without fields (a
             search on the terrain with the roads applied, off-road ground blocked),
             *drivable* ones the same with `drivable=True` (`planner.drivable`: string
             pulling, fillets of the turning radius, {radius:g} m, resampling), measured on
             the polyline. *Shorter* and *faster* are the drivable route's length and ETA
             below the grid route's of the same algorithm (negative: longer, slower);
             *gap* is its cost (`v0 * ETA`) against the exact grid optimum (negative:
             cheaper). Caveats: a drivable polyline is not the optimum of anything (a greedy
             shortening of one grid route), and being any-angle it can beat the grid
             optimum, which is optimal over 8-neighbour moves only; roads mode
             (`mode="roads"`: exact grid legs to and from the road graph, the graph's fastest
             way between them) is not optimal either and is compared with the exact grid
             route; `travel_time_matrix` times the centrelines, the roads-mode route its
             cells. A call that raised is a *failure*, counted and listed, never dropped.
             """), "", "### Set-up", ""]
    rows = []
    for n in names:
        s = maps[n]["setup"]
        gm = s["road_graph_ms"]
        rows.append([f"`{n}`", f"{s['shape'][0]}×{s['shape'][1]}", fmt(s["cell_m"], "g"),
                     s["roads"], s["zones"], fmt(s["roads_km"], ".2f"),
                     fmt_ms(s["apply_roads_ms"]), fmt_ms(s["rasterise_ms"]),
                     " / ".join(fmt_ms(gm[p]) for p in PROFILES),
                     fmt_ms(s["road_graph_both_ms"]), fmt_ms(s["move_graph_ms"]), s["nodes"],
                     s["edges"], s["segments"],
                     ", ".join(f"`{x}` ({s['closed_grade_pct'][x]:.0f} %)"
                               for x in s["closed_segments"]["loaded"]) or "none",
                     fmt(s["pit_roads_s"], ".1f")])
    lines.append(md_table(
        ["map", "cells", "cell m", "roads", "zones", "centrelines km", "apply_roads ms",
         "rasterise ms", "road_graph ms (loaded / empty)", "both profiles ms",
         "move_graph ms", "nodes",
         "edges", "segments", "segments closed to loaded (steepest sample grade)",
         "pit_roads s"], rows))
    lines += ["", textwrap.dedent("""\
        `apply_roads` (rasterise, block off-road ground, set the speed caps) and `rasterise`
        run on the road-free terrain; `road_graph` on the terrain with roads; `move_graph`
        (the grid searches' graph of the terrain with roads, built once, first call) is
        built before anything is timed. A segment is
        closed (`travel_s` infinite) when a centreline sample lies in a blocked cell or a
        step between samples (bilinear ground) is steeper than the grade limit;
        `pit_roads` (the synthetic layer's own generation, exact grid searches) is not a
        per-query cost."""), ""]

    lines += ["### Drivable against grid", "", textwrap.dedent(f"""\
        Per map, algorithm and profile over the ordered pairs: mean / median / min / max in
        per cent. *below opt.*: routes cheaper than the exact grid optimum; *grid gap*:
        the grid route's own gap (0 for `exact`). Tight turns: routes with a curve tighter
        than the turning radius anywhere (the first and last {CHECK_END_M:g} m included),
        and the smallest `min_turn_radius_m` (which leaves those ends out). `drive` ms:
        `planner.answer.drive` on the grid result, p50 / max over the routes."""), ""]
    rows = []
    for n in names:
        for v in maps[n]["summary"]["drivable"].values():
            rows.append([f"`{n}`", f"`{v['algorithm']}`", v["profile"], v["routes"],
                         v["failures"], _s4(v["shorter_pct"]), _s4(v["faster_pct"]),
                         _s4(v["gap_pct"]), f"{v['below_optimum']}/{v['routes']}",
                         _s3(v["grid_gap_pct"]), f"{v['pairs_tight']}/{v['routes']}",
                         fmt(v["min_turn_radius_m"], ".2f"),
                         f"{fmt_ms(v['drive_ms_p50'])} / {fmt_ms(v['drive_ms_max'])}"])
    lines.append(md_table(
        ["map", "algorithm", "profile", "routes", "failures", "shorter %", "faster %",
         "gap to exact grid opt. %", "below opt.", "grid gap % (mean/med/max)",
         "routes with tight turns", "min turn radius m", "drive ms"], rows))
    lines += ["", "Where the tight turns are (count of turns by the nearest named place or "
              f"road junction within {NEAR_M:g} m, over both profiles):", ""]
    rows = []
    for n in names:
        for alg in ALGORITHMS:
            near: Counter[str] = Counter()
            pairs: dict[str, list[str]] = {}
            for prof in PROFILES:
                v = maps[n]["summary"]["drivable"][f"{alg}/{prof}"]
                near.update(v["tight_near"])
                for p in v["tight_pairs"]:
                    pairs.setdefault(p, []).append(prof[0])
            routes = sum(len(v) for v in pairs.values())
            rows.append([f"`{n}`", f"`{alg}`", sum(near.values()),
                         ", ".join(f"{k}: {c}" for k, c in near.most_common()) or "none",
                         f"{routes} routes" + (": " + ", ".join(
                             f"{p} ({', '.join(v)})" for p, v in pairs.items())
                             if n == "demo" and pairs else "")])
    lines.append(md_table(["map", "algorithm", "tight turns", "near", "routes (l: loaded, "
                                                                     "e: empty)"], rows))

    demo = maps.get("demo")
    if demo is not None:
        lines += ["", "### Drivable against grid, per pair (`demo`, natural profile)", "",
                  "Grid length in metres and the drivable route's change; ETA likewise; gap "
                  "to the exact grid optimum; tightest turn (m) and count of tight turns.", ""]
        by = {(r["from"], r["to"], r["algorithm"]): r for r in demo["drivable"]
              if r["natural"]}
        rows = []
        for (a, b, alg), r in by.items():
            if alg != "exact":
                continue
            im = by[(a, b, "improved")]
            cells: list[Any] = [a, b, r["profile"], fmt(r["grid_length_m"], ".0f"),
                                fmt(r["grid_eta_s"], ".1f")]
            for x in (r, im):
                if "error" in x:
                    cells += [x["error"], "", "", "", ""]
                    continue
                cells += [_pm(x["shorter_pct"]), _pm(x["faster_pct"]), _pm(x["gap_pct"]),
                          fmt(x["min_turn_radius_m"], ".1f"), len(x["tight_turns"])]
            cells += [_pm(im["grid_gap_pct"]), fmt_ms(r.get("drive_ms")),
                      fmt_ms(im.get("drive_ms"))]
            rows.append(cells)
        lines.append(md_table(
            ["from", "to", "profile", "grid m", "grid ETA s",
             "exact: shorter %", "faster %", "gap %", "min r m", "tight",
             "improved: shorter %", "faster %", "gap %", "min r m", "tight",
             "improved grid gap %", "drive ms (exact)", "drive ms (improved)"], rows))

    lines += ["", "### Roads mode against the exact grid route", "", textwrap.dedent("""\
        `answer(..., PlanOptions(algorithm="exact", mode="roads"))` against
        `answer(..., PlanOptions(algorithm="exact"))`: how much longer and slower (mean /
        median / min / max, per cent), plan time p50 (each route's own `plan_ms`, the
        graph built beforehand); `travel_time_matrix` (one call a profile, all pairs)
        against the grid ETAs and against the roads-mode routes' ETAs."""), ""]
    rows = []
    for n in names:
        for prof, v in maps[n]["summary"]["roads"].items():
            mat = maps[n]["matrix"].get(prof, {})
            rows.append([f"`{n}`", prof, v["routes"], v["failures"], _s4(v["longer_pct"]),
                         _s4(v["slower_pct"]), fmt_ms(v["plan_ms_p50"]),
                         fmt_ms(v["grid_plan_ms_p50"]), _s4(v["matrix_vs_grid_pct"]),
                         _s4(v["matrix_vs_route_pct"]), v["matrix_inf"],
                         fmt_ms(mat.get("ms")) if mat else "—"])
    lines.append(md_table(
        ["map", "profile", "routes", "failures", "longer %", "slower %", "roads plan ms p50",
         "grid plan ms p50", "matrix vs grid ETA %", "matrix vs roads route %",
         "matrix inf", "matrix ms"], rows))
    fails = []
    for n in names:
        for prof in PROFILES:
            v = maps[n]["summary"]["roads"][prof]
            if v["failures"]:
                fails.append(f"- `{n}`, {prof}: {v['failures']} of {v['routes']} failed ("
                             + ", ".join(f"{k} {c}" for k, c in v["error_kinds"].items())
                             + "); places in failed pairs: "
                             + ", ".join(f"{k} {c}" for k, c in v["failed_places"].items()))
        closed = maps[n]["setup"]["closed_segments"]
        if any(closed.values()):
            fails.append(f"- `{n}`: closed segments " + "; ".join(
                f"{p}: {', '.join(f'`{s}`' for s in closed[p]) or 'none'}" for p in PROFILES))
    if fails:
        lines += ["", "Failures (roads mode raised; the message of the first):", "", *fails]
        first = next((r["error"] for n in names for r in maps[n]["roads"] if "error" in r),
                     None)
        if first:
            lines += ["", f"    {first}"]
    if demo is not None:
        lines += ["", "Per pair (`demo`, natural profile):", ""]
        rows = []
        for r in demo["roads"]:
            if not r["natural"]:
                continue
            if "error" in r:
                rows.append([r["from"], r["to"], r["profile"], fmt(r["grid_length_m"], ".0f"),
                             fmt(r["grid_eta_s"], ".1f"), r["error"].split(":")[0], "", "",
                             fmt(r.get("matrix_eta_s"), ".1f"), "", fmt_ms(r["grid_plan_ms"])])
                continue
            rows.append([r["from"], r["to"], r["profile"], fmt(r["grid_length_m"], ".0f"),
                         fmt(r["grid_eta_s"], ".1f"), fmt(r["length_m"], ".0f"),
                         fmt(r["eta_s"], ".1f"), _pm(r["slower_pct"]),
                         fmt(r.get("matrix_eta_s"), ".1f"), fmt_ms(r["plan_ms"]),
                         fmt_ms(r["grid_plan_ms"])])
        lines.append(md_table(["from", "to", "profile", "grid m", "grid ETA s", "roads m",
                               "roads ETA s", "slower %", "matrix ETA s", "roads plan ms",
                               "grid plan ms"], rows))

    lines += ["", "### Checks", "", textwrap.dedent(f"""\
        Asserted on every drivable route (a failure stops the run): its `path` is the grid
        route's; its first and last points are the grid path's end cells' centres; every
        segment's grade is at most the grade limit + {CHECK_GRADE_TOL:g}; every triple of
        consecutive points at least {CHECK_SPACING_M:g} m apart, beyond the first and last
        {CHECK_END_M:g} m and with no point within {TIGHT_ZONE_FACTOR:g}x the turning radius
        of a reported tight turn has a circumradius of at least the turning radius
        (- {CHECK_RADIUS_TOL:g}); `min_turn_radius_m` is the minimum over the same triples
        before the tight-turn exclusion; every point's nearest cell is on the grid and
        unblocked."""), ""]
    lines.append(md_table(
        ["map", "routes checked", "points", "segments", "triples checked",
         "triples left out near tight turns"],
        [[f"`{n}`", c["routes"], f"{c['points']:,}", f"{c['segments']:,}",
          f"{c['triples']:,}", f"{c['triples_near_tight']:,}"]
         for n in names for c in [maps[n]["checks"]]]))
    return lines


def write_report(res: dict[str, Any], path: Path) -> None:
    _common.write_section_report(res, path, "Roads and drivable routes benchmark",
                                 section(res["roads"]))


def add_args(ap: argparse.ArgumentParser) -> None:
    """The options this section reads (shared with ``bench.planner``)."""
    ap.add_argument("--roads-pit", type=int, default=None,
                    help="side of the synthetic pit with roads in cells of 1 m (default 2000; "
                         "500 with --quick)")


def settle_args(a: argparse.Namespace) -> None:
    a.roads_pit = a.roads_pit or (500 if a.quick else 2000)


def main(argv: Sequence[str] | None = None) -> int:
    return _common.section_main(
        argv, "roads", __doc__, run=run, write_report=write_report, add_args=add_args,
        settle_args=settle_args,
        reps_help=f"timed repetitions (default 5, at most {MAX_REPS} used; 2 with --quick)")


if __name__ == "__main__":
    sys.exit(main())
