"""The paper's experiments, reproduced: Table I (alpha sweep) and Table II (four routes).

    .venv/bin/python -m bench.paper [--quick] [--out DIR] [--img DIR] [--render JSON]

Maps: the paper's 50 x 50 mine map rebuilt from its Section IV.A
(:mod:`bench._paper_map`, seeded, the recipe in its docstring) and the
synthetic open pit at 500 x 500 cells of 2 m
(:func:`planner.synthetic.build_open_pit`). On each map:

- Table I: ``improved`` with alpha in {0, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 1}
  and dynamic alpha, on one route (the paper's pair 1 / ``shovel-1`` to
  ``crusher``), and the same sweep over the four routes and the random pairs;
- Table II: four routes (the paper's pairs / four named pit routes) for
  ``astar``, ``bidirectional``, ``improved`` and ``exact``: length, nodes
  expanded, search time, gap to the optimum;
- the same four algorithms on 50 seeded random start/goal pairs;
- the same again with 4 moves and with ``heuristic="elevation"``, and a
  table of variants of the improved search (``balance="smaller_open"`` when the
  planner has it, the elevation heuristic, a fixed alpha = 0.7).

It writes ``paper.md`` (tables, quoted by ``docs/PAPER.md``) and
``paper.json`` (every run) into ``--out``, and the figures into ``--img``.
``--quick`` (the 50² map only, 5 random pairs, 1 repetition, no map-seed
check) writes into ``bench/results/quick`` unless ``--out``/``--img`` are
given, so it never overwrites the full results.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import _common, _paper_figs, _paper_report
from bench._common import jsonable, median, time_calls
from bench._paper_map import DEFAULT_CELL_M, build_paper_map, cell_size_sweep
from bench._paper_tables import PAPER_CLAIMS, PAPER_PAIRS
from planner import PlanOptions, Terrain, VehicleProfile, move_graph, plan
from planner import search as _search
from planner.synthetic import build_open_pit

log = logging.getLogger("bench.paper")

_BENCH_DIR = Path(__file__).resolve().parent
REPO = _BENCH_DIR.parent
REL_TOL = 1e-9

ALPHAS: tuple[float | str, ...] = (0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 1.0, "dynamic")
PIT_SIZE, PIT_CELL_M = 500, 2.0
PIT_PAIRS: tuple[tuple[str, str], ...] = (("shovel-1", "crusher"), ("shovel-2", "dump-1"),
                                          ("shovel-3", "park"), ("crusher", "shovel-1"))

HAS_BALANCE = "balance" in getattr(PlanOptions, "__dataclass_fields__", {})

TIME_NOISE_PCT = 20.0
"""A time reduction smaller than this (in %) is "within noise" on a shared machine."""

Config = dict[str, Any]
"""``PlanOptions`` keyword arguments."""

BASE: dict[str, Config] = {
    "astar": {"algorithm": "astar"},
    "bidirectional": {"algorithm": "bidirectional"},
    "improved": {"algorithm": "improved"},
    "exact": {"algorithm": "exact"},
}


def _tables() -> dict[str, dict[str, Config]]:
    """Every table's configurations: label -> ``PlanOptions`` keywords."""
    conn4: dict[str, Config] = {k: {**v, "connectivity": 4} for k, v in BASE.items()}
    # with 4 moves the Manhattan term of eq. 7 never overestimates: A* stays optimal
    conn4["astar, alpha = 1"] = {"algorithm": "astar", "alpha": 1.0, "connectivity": 4}
    elev = {"astar": {"algorithm": "astar", "heuristic": "elevation"},
            "bidirectional": {"algorithm": "bidirectional", "heuristic": "elevation"},
            "improved": {"algorithm": "improved", "heuristic": "elevation"},
            "exact": BASE["exact"]}
    variants: dict[str, Config] = {
        "astar": BASE["astar"],
        "astar, alpha = 1": {"algorithm": "astar", "alpha": 1.0},
        "bidirectional": BASE["bidirectional"],
        "improved (paper: dynamic alpha, alternate)": BASE["improved"],
        "improved, alpha = 0.7": {"algorithm": "improved", "alpha": 0.7},
        "improved + elevation heuristic": elev["improved"],
    }
    if HAS_BALANCE:
        variants.update({
            "improved + smaller_open": {"algorithm": "improved", "balance": "smaller_open"},
            "improved + elevation + smaller_open": {"algorithm": "improved",
                                                    "heuristic": "elevation",
                                                    "balance": "smaller_open"},
            "bidirectional + smaller_open": {"algorithm": "bidirectional",
                                             "balance": "smaller_open"},
            "bidirectional + elevation + smaller_open": {"algorithm": "bidirectional",
                                                         "heuristic": "elevation",
                                                         "balance": "smaller_open"},
        })
    variants["exact"] = BASE["exact"]
    return {"base": dict(BASE), "conn4": conn4, "elevation": elev, "variants": variants}


def _key(cfg: Config) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted(cfg.items()))


def _ref(cfg: Config) -> Config:
    """The exact search on the same move graph (same connectivity)."""
    return {"algorithm": "exact", "connectivity": cfg.get("connectivity", 8)}


# --------------------------------------------------------------------------- one run
def _searcher(terrain: Terrain, start: tuple[int, int], goal: tuple[int, int],
              profile: VehicleProfile, opts: PlanOptions) -> tuple[Callable[[], Any], str]:
    """A zero-argument call of the search alone, and what it times.

    The search alone is ``planner.search._run`` on the prebuilt move graph (no
    start/goal checks, no path metrics): on a 50 x 50 map those fixed costs are
    as large as the search itself. Falls back to ``plan()`` if that private
    function is gone or has changed.
    """
    run = getattr(_search, "_run", None)
    if run is not None:
        graph = move_graph(terrain, profile.grade_limit, opts.connectivity)
        s, g = graph.index(*start), graph.index(*goal)
        try:
            run(graph, s, g, profile, opts)
            return (lambda: run(graph, s, g, profile, opts)), "search"
        except TypeError:
            pass
    return (lambda: plan(terrain, start, goal, profile, opts)), "plan"


class Runner:
    """Runs and caches one configuration on one route of one terrain."""

    def __init__(self, terrain: Terrain, profile: VehicleProfile) -> None:
        self.terrain = terrain
        self.profile = profile
        self.cache: dict[Any, dict[str, Any]] = {}
        self.batches = 0

    def run(self, start: tuple[int, int], goal: tuple[int, int], cfg: Config, reps: int, *,
            plan_reps: int = 0, keep_cells: bool = False) -> dict[str, Any]:
        key = (start, goal, _key(cfg))
        hit = self.cache.get(key)
        if hit is not None and len(hit["ms_all"]) >= reps and len(hit["plan_ms_all"]) >= \
                plan_reps and (hit.get("cells") is not None or not keep_cells):
            return hit
        opts = PlanOptions(**cfg)
        r = plan(self.terrain, start, goal, self.profile, opts)
        cells = np.asarray(r.cells, dtype=np.int64)
        d = np.diff(cells, axis=0)
        horiz = float(np.hypot(d[:, 0] * self.terrain.cell_x,
                               d[:, 1] * self.terrain.cell_y).sum()) if len(d) else 0.0
        out: dict[str, Any] = {
            "nodes": r.nodes_expanded, "cost": r.cost, "length_m": r.length_m,
            "length_cells": horiz / self.terrain.cell_x, "steps": len(cells) - 1,
            "max_grade_pct": r.max_grade_pct, "eta_s": r.eta_s, "optimal_claimed": r.optimal,
            "ms_all": [], "plan_ms_all": [], "ms": None, "plan_ms": None, "timer": None}
        self.batches += 1
        if self.batches % 256 == 0:
            gc.collect()
        if reps:
            fn, what = _searcher(self.terrain, start, goal, self.profile, opts)
            times, res = time_calls(fn, reps, warmup=0, collect=False)
            if what == "search" and int(res[2]) != r.nodes_expanded:
                raise RuntimeError(f"search and plan() disagree on {cfg}: {res[2]} vs "
                                   f"{r.nodes_expanded} expansions")
            out["ms_all"] = [t * 1e3 for t in times]
            out["ms"] = median(out["ms_all"])
            out["timer"] = what
        if plan_reps:
            times, _ = time_calls(lambda: plan(self.terrain, start, goal, self.profile, opts),
                                  plan_reps, warmup=0, collect=False)
            out["plan_ms_all"] = [t * 1e3 for t in times]
            out["plan_ms"] = median(out["plan_ms_all"])
        if keep_cells:
            out["cells"] = cells.tolist()
        self.cache[key] = out
        return out


def _gap_pct(cost: float, optimum: float) -> float:
    gap = (cost - optimum) / optimum * 100.0 if optimum > 0 else 0.0
    return 0.0 if abs(gap) < REL_TOL * 100.0 else gap


def _strip(run: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in run.items() if k != "cells"}


_SLIM_KEYS = ("nodes", "cost", "length_m", "length_cells", "steps", "ms", "gap_pct",
              "vs_opt8_pct")


def _slim(run: dict[str, Any]) -> dict[str, Any]:
    """What the random-pair tables need of a run, floats to 7 significant digits (keeps
    the results file small; a gap of 1e-9 % stays distinct from 0)."""
    return {k: (float(f"{run[k]:.7g}") if isinstance(run[k], float) else run[k])
            for k in _SLIM_KEYS if k in run}


# --------------------------------------------------------------------------- pairs
def random_pairs(terrain: Terrain, profile: VehicleProfile, n: int, seed: int,
                 min_dist_cells: float) -> tuple[list[tuple[tuple[int, int], tuple[int, int]]],
                                                 dict[str, int]]:
    """``n`` seeded start/goal pairs of free cells, connected with 8 and with 4 moves.

    Draws start and goal uniformly among the free cells (``default_rng(seed)``);
    rejects (and counts) pairs closer than ``min_dist_cells``, pairs in different
    components of the 8-connected move graph, and pairs connected with 8 moves
    but not with 4.
    """
    g8 = move_graph(terrain, profile.grade_limit, 8)
    g4 = move_graph(terrain, profile.grade_limit, 4)
    free = np.flatnonzero(~terrain.blocked.ravel())
    rng = np.random.default_rng(seed)
    pairs: list[tuple[tuple[int, int], tuple[int, int]]] = []
    stats = {"draws": 0, "too_close": 0, "unreachable_8": 0, "unreachable_4_only": 0}
    while len(pairs) < n and stats["draws"] < 1000 * n:
        stats["draws"] += 1
        a, b = (int(v) for v in rng.choice(free, 2, replace=False))
        (ra, ca), (rb, cb) = divmod(a, terrain.cols), divmod(b, terrain.cols)
        if math.hypot(ra - rb, ca - cb) < min_dist_cells:
            stats["too_close"] += 1
            continue
        if g8.component[g8.index(ca, ra)] != g8.component[g8.index(cb, rb)]:
            stats["unreachable_8"] += 1
            continue
        if g4.component[g4.index(ca, ra)] != g4.component[g4.index(cb, rb)]:
            stats["unreachable_4_only"] += 1
            continue
        pairs.append(((ca, ra), (cb, rb)))
    stats["accepted"] = len(pairs)
    return pairs, stats


# --------------------------------------------------------------------------- summaries
def _red(x: float, ref: float) -> float:
    """Reduction in percent of ``x`` against ``ref`` (positive: ``x`` is smaller)."""
    return (1.0 - x / ref) * 100.0 if ref else math.nan


def _geomean(values: Sequence[float]) -> float:
    vals = [v for v in values if v and v > 0 and math.isfinite(v)]
    return math.exp(sum(math.log(v) for v in vals) / len(vals)) if vals else math.nan


def summarise(rows: list[dict[str, dict[str, Any]]], labels: Sequence[str]) -> dict[str, Any]:
    """Per configuration over many routes: nodes, time, gaps, and reductions against
    the table's ``astar`` and ``bidirectional`` rows, route by route."""
    out: dict[str, Any] = {}
    for lab in labels:
        runs = [r[lab] for r in rows]
        gaps = [x["gap_pct"] for x in runs]
        ms = [x["ms"] for x in runs if x["ms"] is not None]
        s: dict[str, Any] = {
            "routes": len(runs),
            "nodes_mean": float(np.mean([x["nodes"] for x in runs])),
            "nodes_median": float(np.median([x["nodes"] for x in runs])),
            "ms_median": median(ms) if ms else None,
            "ms_sum": sum(ms) if ms else None,
            "gap_mean_pct": float(np.mean(gaps)), "gap_median_pct": float(np.median(gaps)),
            "gap_max_pct": float(np.max(gaps)),
            "optimal_share": float(np.mean([g == 0.0 for g in gaps])),
            "length_cells_mean": float(np.mean([x["length_cells"] for x in runs])),
        }
        for ref in ("astar", "bidirectional"):
            if ref not in labels or ref == lab:
                continue
            nred = [_red(r[lab]["nodes"], r[ref]["nodes"]) for r in rows]
            s[f"nodes_red_vs_{ref}_mean"] = float(np.mean(nred))
            s[f"nodes_red_vs_{ref}_median"] = float(np.median(nred))
            s[f"nodes_fewer_vs_{ref}_share"] = float(np.mean([v > 0 for v in nred]))
            claim = PAPER_CLAIMS.get(f"nodes_vs_{ref}")
            if claim is not None:
                s[f"nodes_claim_vs_{ref}_share"] = float(np.mean([v >= claim for v in nred]))
            s[f"nodes_red_vs_{ref}_total"] = _red(sum(r[lab]["nodes"] for r in rows),
                                                  sum(r[ref]["nodes"] for r in rows))
            if ms and all(r[ref]["ms"] for r in rows):
                ratio = [r[lab]["ms"] / r[ref]["ms"] for r in rows]
                s[f"time_ratio_vs_{ref}_median"] = float(np.median(ratio))
                s[f"time_ratio_vs_{ref}_geomean"] = _geomean(ratio)
                s[f"time_faster_vs_{ref}_share"] = float(np.mean([v < 1 for v in ratio]))
                tclaim = PAPER_CLAIMS.get(f"time_vs_{ref}")
                if tclaim is not None:
                    s[f"time_claim_vs_{ref}_share"] = float(
                        np.mean([(1 - v) * 100 >= tclaim for v in ratio]))
                s[f"time_red_vs_{ref}_total"] = _red(sum(r[lab]["ms"] for r in rows),
                                                     sum(r[ref]["ms"] for r in rows))
        out[lab] = s
    return out


# --------------------------------------------------------------------------- one map
def run_map(name: str, terrain: Terrain, routes: list[dict[str, Any]], table1_route: int,
            args: argparse.Namespace, profile: VehicleProfile, *,
            reps: int, random_reps: int, describe: dict[str, Any]) -> dict[str, Any]:
    log.info("== %s: %d x %d cells of %g m", name, terrain.cols, terrain.rows, terrain.cell_x)
    runner = Runner(terrain, profile)
    tables = _tables()
    out: dict[str, Any] = {"map": name, "describe": describe, "cell_m": terrain.cell_x,
                           "rows": terrain.rows, "cols": terrain.cols, "routes": routes,
                           "table1_route": table1_route}

    def gapped(start: Any, goal: Any, cfg: Config, r: int, **kw: Any) -> dict[str, Any]:
        run = dict(runner.run(start, goal, cfg, r, **kw))
        ref = runner.run(start, goal, _ref(cfg), r)
        run["gap_pct"] = _gap_pct(run["cost"], ref["cost"])
        if cfg.get("connectivity", 8) != 8:
            opt8 = runner.run(start, goal, BASE["exact"], r)
            run["vs_opt8_pct"] = _gap_pct(run["cost"], opt8["cost"])
        return run

    # Table I
    log.info("   Table I (alpha sweep)")
    t1 = routes[table1_route]
    out["table1"] = []
    for alpha in ALPHAS:
        cfg = {"algorithm": "improved", "alpha": alpha}
        out["table1"].append({"alpha": alpha,
                              **_strip(gapped(t1["start"], t1["goal"], cfg, reps))})
    # the same sweep on every route (nodes and gaps; time from the runs above)
    out["table1_routes"] = [
        [{"alpha": alpha, **_slim(gapped(rt["start"], rt["goal"],
                                          {"algorithm": "improved", "alpha": alpha}, 0))}
         for alpha in ALPHAS] for rt in routes]

    # Table II and the other tables on the fixed routes
    log.info("   Table II and friends on %d routes", len(routes))
    out["fixed"] = {}
    for tname, cfgs in tables.items():
        out["fixed"][tname] = [
            {lab: (gapped(rt["start"], rt["goal"], cfg, reps, plan_reps=reps,
                          keep_cells=tname == "base") if tname == "base" else
                   _strip(gapped(rt["start"], rt["goal"], cfg, reps)))
             for lab, cfg in cfgs.items()} for rt in routes]
    out["fixed_summary"] = {t: summarise(out["fixed"][t], list(tables[t]))
                            for t in tables}

    # random pairs
    pairs, stats = random_pairs(terrain, profile, args.pairs, args.pairs_seed,
                                max(terrain.rows, terrain.cols) / 4)
    log.info("   %d random pairs (%d draws)", len(pairs), stats["draws"])
    out["random_pairs"] = [[list(a), list(b)] for a, b in pairs]
    out["random_stats"] = stats
    out["random"] = {}
    t0 = time.perf_counter()
    for tname, cfgs in tables.items():
        out["random"][tname] = [{lab: _slim(gapped(a, b, cfg, random_reps))
                                 for lab, cfg in cfgs.items()} for a, b in pairs]
        log.info("     %s: %.1f s", tname, time.perf_counter() - t0)
    out["random_summary"] = {t: summarise(out["random"][t], list(tables[t])) for t in tables}
    sweep = []
    for a, b in pairs:
        row = {}
        for alpha in ALPHAS:
            row[str(alpha)] = _slim(gapped(a, b, {"algorithm": "improved", "alpha": alpha}, 0))
        sweep.append(row)
    out["random_sweep"] = sweep
    out["random_sweep_summary"] = _sweep_summary(sweep)
    out["fixed_sweep_summary"] = _sweep_summary(
        [{str(x["alpha"]): x for x in rs} for rs in out["table1_routes"]])
    return out


def _sweep_summary(rows: list[dict[str, dict[str, Any]]]) -> dict[str, Any]:
    """The alpha sweep over many routes, and which alpha the paper's rule would pick.

    The paper's rule (Section IV.B): among the alphas whose path is no longer
    than alpha = 0's, take the one with the fewest nodes searched.
    """
    out: dict[str, Any] = {"per_alpha": {}, "picked": {}}
    keys = [str(a) for a in ALPHAS]
    for k in keys:
        nodes = [r[k]["nodes"] for r in rows]
        gaps = [r[k]["gap_pct"] for r in rows]
        out["per_alpha"][k] = {
            "nodes_mean": float(np.mean(nodes)),
            "nodes_vs_alpha0_mean_pct": float(np.mean([_red(r[k]["nodes"], r["0.0"]["nodes"])
                                                       for r in rows])),
            "gap_mean_pct": float(np.mean(gaps)), "gap_max_pct": float(np.max(gaps)),
            "longer_than_alpha0_share": float(np.mean(
                [r[k]["length_m"] > r["0.0"]["length_m"] * (1 + 1e-9) for r in rows]))}
    fixed = [k for k in keys if k != "dynamic"]
    for r in rows:
        ok = [k for k in fixed if r[k]["length_m"] <= r["0.0"]["length_m"] * (1 + 1e-9)]
        best = min(ok, key=lambda k: (r[k]["nodes"], float(k)))
        out["picked"][best] = out["picked"].get(best, 0) + 1
    return out


# --------------------------------------------------------------------------- claims
def _verdict_nodes(measured: float, claimed: float) -> str:
    if measured >= claimed - 5.0:
        return "holds"
    if measured > 0:
        return "weaker"
    return "does not hold"


def _verdict_time(measured: float, claimed: float) -> str:
    if measured >= claimed - 5.0:
        return "holds"
    if abs(measured) < TIME_NOISE_PCT:
        return "within noise"
    if measured > 0:
        return "weaker"
    return "does not hold"


def _share_txt(v: float | None) -> str:
    return "—" if v is None else f"{v * 100:.0f} %"


def claims(res: dict[str, Any]) -> list[dict[str, Any]]:
    """The headline claims, per map and route set, with mechanical verdicts.

    Reductions: ``holds`` (within 5 points of the claim or better), ``weaker``
    (same direction, smaller), ``within noise`` (time only: under 20 %),
    ``does not hold`` (the other way). ``docs/PAPER.md`` gives the reading.
    """
    out: list[dict[str, Any]] = []

    def add(m: dict[str, Any], where: str, claim: str, paper: str, measured: str,
            better: str, reached: str, verdict: str, value: float | None = None) -> None:
        out.append({"map": m["map"], "where": where, "claim": claim, "paper": paper,
                    "measured": measured, "better_share": better, "claim_share": reached,
                    "verdict": verdict, "value": value})

    for m in res["maps"]:
        sets = (("fixed routes", m["fixed_summary"]["base"], m["fixed"]["base"]),
                (f"{len(m['random_pairs'])} random pairs", m["random_summary"]["base"],
                 m["random"]["base"]))
        for where, summ, rows in sets:
            imp = summ["improved"]
            fixed = where == "fixed routes"
            for ref in ("astar", "bidirectional"):
                claimed = PAPER_CLAIMS[f"nodes_vs_{ref}"]
                v = imp[f"nodes_red_vs_{ref}_total"] if fixed else imp[f"nodes_red_vs_{ref}_mean"]
                add(m, where, f"nodes: improved vs {ref}", f"-{claimed:g} %",
                    f"{-v:+.1f} %" + ("" if fixed else
                                      f" (median {-imp[f'nodes_red_vs_{ref}_median']:+.1f} %)"),
                    _share_txt(imp.get(f"nodes_fewer_vs_{ref}_share")),
                    _share_txt(imp.get(f"nodes_claim_vs_{ref}_share")),
                    _verdict_nodes(v, claimed), v)
                claimed = PAPER_CLAIMS[f"time_vs_{ref}"]
                if f"time_red_vs_{ref}_total" in imp:
                    v = imp[f"time_red_vs_{ref}_total"] if fixed else \
                        (1 - imp[f"time_ratio_vs_{ref}_geomean"]) * 100
                    add(m, where, f"search time: improved vs {ref}", f"-{claimed:g} %",
                        f"{-v:+.1f} %", _share_txt(imp.get(f"time_faster_vs_{ref}_share")),
                        _share_txt(imp.get(f"time_claim_vs_{ref}_share")),
                        _verdict_time(v, claimed), v)
            # path length: the paper's Table II has equal lengths, its text "more concise"
            for ref in ("astar", "bidirectional"):
                d = [r["improved"]["length_m"] / r[ref]["length_m"] - 1 for r in rows]
                no_longer = float(np.mean([x <= 1e-9 for x in d]))
                add(m, where, f"path length: improved no longer than {ref}",
                    "equal in Table II; \"more concise\" in the text",
                    f"{np.mean(d) * 100:+.1f} % mean, {np.max(d) * 100:+.1f} % worst",
                    _share_txt(no_longer), "—",
                    "holds" if no_longer == 1.0 else
                    ("does not hold" if no_longer == 0.0 else "holds on some routes"))
            add(m, where, "improved finds the optimal route", "\"globally optimal paths\"",
                f"gap {imp['gap_mean_pct']:.1f} % mean, {imp['gap_max_pct']:.1f} % worst",
                _share_txt(imp["optimal_share"]), "—",
                "holds" if imp["optimal_share"] == 1.0 else "does not hold")
        # Table I: alpha = 0.7
        t1 = {_alpha_key(x["alpha"]): x for x in m["table1"]}
        ok = [k for k in t1 if k != "dynamic"
              and t1[k]["length_m"] <= t1["0.0"]["length_m"] * (1 + 1e-9)]
        best = min(ok, key=lambda k: (t1[k]["nodes"], float(k)))
        picked = m["random_sweep_summary"]["picked"]
        n = len(m["random_sweep"])
        add(m, "Table I route", "alpha = 0.7 is the best fixed weight (fewest nodes, no "
            "longer path)", "0.7", f"{float(best):g} on the Table I route",
            "—", f"0.7 picked on {picked.get('0.7', 0)} of {n} random pairs",
            "holds" if best == "0.7" else "does not hold")
    return out


def _alpha_key(a: float | str) -> str:
    return a if isinstance(a, str) else str(float(a))


# --------------------------------------------------------------------------- maps
def paper_map_routes(seed: int, cell_m: float) -> tuple[Terrain, list[dict[str, Any]],
                                                        dict[str, Any]]:
    pm = build_paper_map(seed, cell_m)
    routes = [{"label": f"pair {i + 1}", "start": a, "goal": b,
               "paper_start": list(PAPER_PAIRS[i][0]), "paper_goal": list(PAPER_PAIRS[i][1])}
              for i, (a, b) in enumerate(pm.pairs)]
    return pm.terrain, routes, pm.describe()


def pit_routes(seed: int) -> tuple[Terrain, list[dict[str, Any]], dict[str, Any]]:
    pit = build_open_pit(PIT_SIZE, PIT_CELL_M, seed=seed)
    t = pit.terrain
    routes = [{"label": f"{a} → {b}", "start": t.locations[a], "goal": t.locations[b]}
              for a, b in PIT_PAIRS]
    desc = {"seed": seed, "size": PIT_SIZE, "cell_m": PIT_CELL_M, "z_min_m": float(t.z.min()),
            "z_max_m": float(t.z.max()), "blocked_cells": int(t.blocked.sum()),
            "bench_height_m": pit.bench_height_m, "n_benches": len(pit.bench_levels) - 1,
            "ramp_grade": pit.ramp_grade, "locations": {k: list(v) for k, v in
                                                        t.locations.items()}}
    return t, routes, desc


def map_seed_check(seeds: Sequence[int], cell_m: float,
                   profile: VehicleProfile) -> list[dict[str, Any]]:
    """Table II (nodes and gaps only) on the paper map rebuilt with other seeds."""
    out = []
    for seed in seeds:
        terrain, routes, desc = paper_map_routes(seed, cell_m)
        runner = Runner(terrain, profile)
        g8 = move_graph(terrain, profile.grade_limit, 8)
        rows, skipped = [], 0
        for rt in routes:
            if g8.component[g8.index(*rt["start"])] != g8.component[g8.index(*rt["goal"])]:
                skipped += 1
                continue
            row = {}
            for lab, cfg in BASE.items():
                run = dict(runner.run(rt["start"], rt["goal"], cfg, 0))
                run["gap_pct"] = _gap_pct(run["cost"],
                                          runner.run(rt["start"], rt["goal"], _ref(cfg),
                                                     0)["cost"])
                run["ms"] = None
                row[lab] = run
            rows.append(row)
        s = summarise(rows, list(BASE)) if rows else {}
        out.append({"seed": seed, "routes": len(rows), "unreachable_routes": skipped,
                    "obstacles": len(desc["obstacles"]), "summary": s})
    return out


# --------------------------------------------------------------------------- main
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: the 50² map only, 5 random pairs, 1 repetition")
    ap.add_argument("--out", type=Path, default=None,
                    help="results directory (default bench/results; bench/results/quick "
                         "with --quick)")
    ap.add_argument("--img", type=Path, default=None,
                    help="figures directory (default docs/img; <out>/img with --quick)")
    ap.add_argument("--maps", default=None, help="comma-separated subset of paper50,pit500")
    ap.add_argument("--pairs", type=int, default=None, help="random pairs per map (default 50)")
    ap.add_argument("--pairs-seed", type=int, default=1)
    ap.add_argument("--reps", type=int, default=None,
                    help="timed repetitions on the fixed routes (default 15 at 50², 5 at 500²)")
    ap.add_argument("--random-reps", type=int, default=None,
                    help="timed repetitions per random pair (default 5 at 50², 3 at 500²)")
    ap.add_argument("--seed", type=int, default=0, help="paper map seed")
    ap.add_argument("--cell", type=float, default=DEFAULT_CELL_M,
                    help=f"paper map cell size in metres (default {DEFAULT_CELL_M:g})")
    ap.add_argument("--pit-seed", type=int, default=0)
    ap.add_argument("--map-seeds", default=None,
                    help="other paper-map seeds for the robustness check (default 1,2,3,4,5; "
                         "none with --quick)")
    ap.add_argument("--no-figures", dest="figures", action="store_false")
    ap.add_argument("--render", type=Path, default=None, metavar="JSON",
                    help="measure nothing: rewrite paper.md and the figures from a paper.json")
    a = ap.parse_args(argv)
    a.out = a.out or (_BENCH_DIR / "results" / ("quick" if a.quick else ""))
    a.img = a.img or ((a.out / "img") if a.quick else (REPO / "docs" / "img"))
    maps = a.maps.split(",") if a.maps else (["paper50"] if a.quick else ["paper50", "pit500"])
    if set(maps) - {"paper50", "pit500"}:
        ap.error(f"unknown maps {sorted(set(maps) - {'paper50', 'pit500'})}")
    a.maps = [m for m in ("paper50", "pit500") if m in maps]
    a.pairs = a.pairs if a.pairs is not None else (5 if a.quick else 50)
    if a.map_seeds is None:
        a.map_seeds = [] if a.quick else [1, 2, 3, 4, 5]
    else:
        a.map_seeds = [int(s) for s in a.map_seeds.split(",") if s.strip()]
    for k in ("reps", "random_reps"):
        v = getattr(a, k)
        if v is not None and v < 1:
            ap.error(f"--{k.replace('_', '-')} must be >= 1")
    return a


def _warm_up(profile: VehicleProfile) -> float:
    """Load every compiled kernel variant once (numba cache), so timings are steady."""
    t0 = time.perf_counter()
    pm = build_paper_map(0, DEFAULT_CELL_M)
    start, goal = pm.pairs[1]
    cfgs = [cfg for table in _tables().values() for cfg in table.values()]
    cfgs += [{"algorithm": "improved", "alpha": alpha} for alpha in ALPHAS]
    for cfg in cfgs:
        plan(pm.terrain, start, goal, profile, PlanOptions(**cfg))
    return time.perf_counter() - t0


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    args = parse_args(argv)
    if args.render:
        def figures(res: dict[str, Any]) -> None:
            if args.figures:
                res["figures"] = _paper_figs.draw_all(res, args.img)

        return _common.render_again(args.render, args.out / "paper.md",
                                    _paper_report.write_report, figures)
    t_start = time.perf_counter()
    env = _common.environment()
    _common.print_environment(env)
    profile = VehicleProfile()
    log.info("warm-up (numba cache load): %.2f s", _warm_up(profile))
    res: dict[str, Any] = {"env": env, "maps": []}
    for name in args.maps:
        if name == "paper50":
            terrain, routes, desc = paper_map_routes(args.seed, args.cell)
            reps = args.reps or (1 if args.quick else 15)
            rreps = args.random_reps or (1 if args.quick else 5)
        else:
            terrain, routes, desc = pit_routes(args.pit_seed)
            reps = args.reps or (1 if args.quick else 5)
            rreps = args.random_reps or (1 if args.quick else 3)
        m = run_map(name, terrain, routes, 0, args, profile, reps=reps, random_reps=rreps,
                    describe=desc)
        m["reps"], m["random_reps"] = reps, rreps
        res["maps"].append(m)
    log.info("== cell-size sweep and map-seed check")
    res["cell_sweep"] = cell_size_sweep(args.seed)
    res["map_seeds"] = map_seed_check(args.map_seeds, args.cell, profile)
    res["claims"] = claims(res)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    res["settings"] = {
        "quick": args.quick, "maps": args.maps, "pairs": args.pairs,
        "pairs_seed": args.pairs_seed, "seed": args.seed, "cell_m": args.cell,
        "pit_seed": args.pit_seed, "map_seeds": args.map_seeds, "has_balance": HAS_BALANCE,
        "f": profile.rolling_resistance, "grade_limit_pct": profile.grade_limit * 100,
        "command": " ".join([".venv/bin/python", "-m", "bench.paper",
                             *(sys.argv[1:] if argv is None else argv)]),
        "wall_s": time.perf_counter() - t_start, "loadavg_at_end": [round(v, 2) for v in load]}
    args.out.mkdir(parents=True, exist_ok=True)
    if args.figures:
        res["figures"] = _paper_figs.draw_all(res, args.img)
    (args.out / "paper.json").write_text(json.dumps(res, separators=(",", ":"),
                                                    default=jsonable))
    _paper_report.write_report(res, args.out / "paper.md")
    print((args.out / "paper.md").read_text())
    log.info("wrote %s, %s and %d figures in %s", args.out / "paper.md",
             args.out / "paper.json", len(res.get("figures", [])), args.img)
    return 0


if __name__ == "__main__":
    sys.exit(main())
