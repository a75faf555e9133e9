"""Planner benchmark: every search side by side, in one run, on the same maps.

    .venv/bin/python -m bench.planner [--quick] [--reps N] [--out bench/results]

Maps: the synthetic open pit (:func:`planner.synthetic.build_open_pit`) at
50 x 50 cells of 5 m, 500 x 500 of 2 m and 2000 x 2000 of 1 m, routed from
``shovel-1`` on the pit floor to the ``crusher`` on the rim (every such route
must use the spiral ramp), and the MovingAI map ``maze512-32-9`` with its
longest scenarios (flat, 1 m cells). Implementations: the four
:func:`planner.plan` algorithms, the C reference A* in ``../shared/reference``
(run as a subprocess, never imported or copied), ``scipy.sparse.csgraph``
Dijkstra on the same move graph, ``skimage.graph.MCP_Geometric`` (a node-cost
approximation) and ``networkx.astar_path``. It writes ``planner.md`` (quoted
by the docs) and ``planner.json`` (raw numbers) into ``--out``.

``--quick`` (a smoke run: 50² and 500² only, 2 repetitions, networkx at 50²
only) writes into ``bench/results/quick`` unless ``--out`` is given, so it
never overwrites the full results.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import _common
from bench import fields as bench_fields
from bench import roads as bench_roads
from bench._common import (
    environment_section,
    fmt,
    fmt_ms,
    md_table,
    median,
    time_calls,
)
from planner import (
    ALGORITHMS,
    PlanOptions,
    Terrain,
    Unreachable,
    VehicleProfile,
    move_graph,
    path_metrics,
    plan,
)
from planner.graph import DIRECTIONS, MoveGraph
from planner.loaders import load_terrain, read_scenarios, save_npz
from planner.synthetic import build_open_pit

log = logging.getLogger("bench.planner")

_BENCH_DIR = Path(__file__).resolve().parent
REPO = _BENCH_DIR.parent
CREF = REPO.parent / "shared" / "reference" / "astar_ref.py"
MAZE = REPO.parent / "shared" / "benchmarks" / "movingai" / "maze512-32-9.map"
PITS: dict[str, tuple[int, float]] = {"pit50": (50, 5.0), "pit500": (500, 2.0),
                                      "pit2000": (2000, 1.0)}
ALL_MAPS = (*PITS, "maze512")
FLOOR, RIM = "shovel-1", "crusher"
REL_TOL = 1e-9
FIRST_QUERY_PIT = "pit500"
TARGET_PIT = "pit2000"
NX_TARGET_PIT = "pit500"

# Targets from the issue, on the 2-core machine.
TARGET_MS = 150.0
TARGET_MNODES_S = 5.0
TARGET_NX_SPEEDUP = 30.0
TARGET_UNREACHABLE_MS = 1.0
TARGET_FIRST_QUERY_S = 1.0
KERNEL_CREF_RATIO = 1.3  # issue 12: exact and astar against the C reference
KERNEL_RATE_OF_ASTAR = 0.8  # issue 12: two-sided searches' expansion rate against astar's


# --------------------------------------------------------------------------- helpers
def _ms(seconds: Sequence[float]) -> list[float]:
    return [s * 1e3 for s in seconds]


def _gap_pct(cost: float | None, optimum: float | None) -> float | None:
    if cost is None or optimum is None or not math.isfinite(cost) or optimum <= 0:
        return None
    gap = (cost - optimum) / optimum * 100.0
    return 0.0 if abs(gap) < REL_TOL * 100.0 else gap  # float noise is no gap


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def _illegal_steps(graph: MoveGraph, cells: np.ndarray) -> int:
    """How many consecutive cell pairs of a ``(col, row)`` route are not legal moves."""
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    if len(cells) < 2:
        return 0
    d = np.diff(cells, axis=0)
    lookup = {(dr, dc): k for k, (dr, dc) in enumerate(DIRECTIONS)}
    bad = 0
    for (c, r), (dc, dr) in zip(cells[:-1].tolist(), d.tolist(), strict=True):
        k = lookup.get((dr, dc))
        if k is None or not (int(graph.moves[graph.index(c, r)]) >> k) & 1:
            bad += 1
    return bad


def _row(impl: str, *, ms: float | None, nodes: int | None, cost: float | None,
         times_ms: Sequence[float] = (), **extra: Any) -> dict[str, Any]:
    mnps = (nodes / (ms / 1e3) / 1e6) if (nodes and ms and ms > 0) else None
    return {"impl": impl, "ms": ms, "nodes": nodes, "mnodes_per_s": mnps, "cost": cost,
            "times_ms": list(times_ms), **extra}


# --------------------------------------------------------------------------- the planner
def bench_plan(terrain: Terrain, start: Any, goal: Any, algorithm: str, reps: int,
               profile: VehicleProfile, graph: MoveGraph) -> dict[str, Any]:
    """``plan()`` timed from outside (median of ``reps`` after one warm-up)."""
    opts = PlanOptions(algorithm=algorithm)  # type: ignore[arg-type]
    results: list[Any] = []

    def call() -> Any:
        r = plan(terrain, start, goal, profile, opts)
        results.append(r)
        return r

    times, r = time_calls(call, reps)
    timed = results[1:]
    _, cost_check, _, _ = path_metrics(terrain, np.asarray(r.cells), profile)
    return _row(algorithm, ms=median(_ms(times)), nodes=r.nodes_expanded, cost=r.cost,
                times_ms=_ms(times), plan_ms=median(x.plan_ms for x in timed),
                plan_ms_all=[x.plan_ms for x in timed], length_m=r.length_m,
                optimal_claimed=r.optimal, max_grade_pct=r.max_grade_pct, cells=len(r.cells),
                cost_recomputed=cost_check, illegal_steps=_illegal_steps(graph, r.cells))


# --------------------------------------------------------------------------- C reference
def run_cref(npz: Path, start: tuple[int, int], goal: tuple[int, int], reps: int,
             profile: VehicleProfile, cref: Path) -> dict[str, Any]:
    """The C reference A* as a subprocess: ``{cost, expansions, ms}`` or ``{error}``."""
    if not cref.is_file():
        return {"error": f"{cref} not found"}
    cmd = [sys.executable, str(cref), str(npz), f"{start[0]},{start[1]}",
           f"{goal[0]},{goal[1]}", "--f", repr(profile.rolling_resistance),
           "--grade-limit", repr(profile.grade_limit * 100.0), "--reps", str(reps)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}
    if out.returncode != 0:
        return {"error": f"exit {out.returncode}: {out.stderr.strip()[-300:]}"}
    try:
        data = json.loads(out.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": f"unparsable output {out.stdout[-200:]!r}"}
    data["cmd"] = " ".join(cmd[1:])
    return data


def cref_row(data: dict[str, Any]) -> dict[str, Any]:
    if "error" in data:
        return _row("C reference A*", ms=None, nodes=None, cost=None, error=data["error"])
    return _row("C reference A*", ms=float(data["ms"]), nodes=int(data["expansions"]),
                cost=data["cost"], times_ms=[float(data["ms"])])


# --------------------------------------------------------------------------- scipy
def csr_from_graph(graph: MoveGraph, profile: VehicleProfile) -> Any:
    """The move graph as a CSR matrix over padded flat indices, weights by eq. 6 (vectorised)."""
    from scipy.sparse import csr_matrix

    n = graph.z.size
    bits = np.unpackbits(graph.moves.reshape(-1, 1), axis=1, bitorder="little")  # (n, 8)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(bits.sum(axis=1, dtype=np.int64), out=indptr[1:])
    flat = np.flatnonzero(bits)  # row-major: u ascending, then k ascending
    del bits
    u = flat >> 3
    k = flat & 7
    del flat
    v = u + graph.offsets[k]  # offsets ascend with k, so each row's columns are sorted
    L = graph.step_xy[k]
    dz = graph.z[v] - graph.z[u]
    w = np.sqrt(L * L + dz * dz) * (1.0 + np.abs(dz) / L / profile.rolling_resistance)
    return csr_matrix((w, v.astype(np.int32), indptr), shape=(n, n))


def bench_scipy(csg: Any, s: int, g: int, reps: int) -> dict[str, Any]:
    from scipy.sparse.csgraph import dijkstra

    times, dist = time_calls(lambda: dijkstra(csg, directed=True, indices=s), reps)
    settled = int(np.isfinite(dist).sum())
    cost = float(dist[g])
    return _row("scipy csgraph dijkstra (full)", ms=median(_ms(times)), nodes=settled,
                cost=cost if math.isfinite(cost) else None, times_ms=_ms(times))


# --------------------------------------------------------------------------- skimage
def mcp_costs(terrain: Terrain, profile: VehicleProfile) -> np.ndarray:
    """Node costs for MCP_Geometric: ``1 + |grad z| / f``; impassable (inf) where blocked or
    where any move to a free neighbour is steeper than the grade limit."""
    z, blocked = terrain.z, terrain.blocked
    gy, gx = np.gradient(z, terrain.cell_y, terrain.cell_x) if min(z.shape) > 1 else (
        np.zeros_like(z), np.zeros_like(z))
    factor = 1.0 + np.hypot(gx, gy) / profile.rolling_resistance
    zp = np.pad(z, 1, mode="edge")
    bp = np.pad(blocked, 1, constant_values=True)
    steep = np.zeros(z.shape, dtype=bool)
    rows, cols = z.shape
    for dr, dc in DIRECTIONS:
        tz = zp[1 + dr:rows + 1 + dr, 1 + dc:cols + 1 + dc]
        tb = bp[1 + dr:rows + 1 + dr, 1 + dc:cols + 1 + dc]
        L = math.hypot(dr * terrain.cell_y, dc * terrain.cell_x)
        steep |= ~tb & (np.abs(tz - z) / L > profile.grade_limit)
    return np.where(blocked | steep, np.inf, factor)


def bench_mcp(terrain: Terrain, costs: np.ndarray, start: tuple[int, int],
              goal: tuple[int, int], reps: int, profile: VehicleProfile,
              graph: MoveGraph) -> dict[str, Any]:
    import skimage.graph as sg

    s_rc, g_rc = (start[1], start[0]), (goal[1], goal[0])
    state: dict[str, Any] = {}

    def call() -> Any:
        m = sg.MCP_Geometric(costs, fully_connected=True,
                             sampling=(terrain.cell_y, terrain.cell_x))
        cum, _ = m.find_costs([s_rc], [g_rc], find_all_ends=True)
        state["m"], state["cum"] = m, cum
        return cum

    times, cum = time_calls(call, reps)
    name = "skimage MCP_Geometric (node cost)"
    if not math.isfinite(float(cum[g_rc])):
        return _row(name, ms=median(_ms(times)), nodes=None, cost=None, times_ms=_ms(times),
                    note="no route under the node-cost model")
    rc = np.asarray(state["m"].traceback(g_rc), dtype=np.int64)
    cells = rc[:, ::-1]
    length, cost, _, max_grade = path_metrics(terrain, cells, profile)
    return _row(name, ms=median(_ms(times)), nodes=int(np.isfinite(cum).sum()), cost=cost,
                times_ms=_ms(times), mcp_own_cost=float(cum[g_rc]), length_m=length,
                max_grade_pct=max_grade, illegal_steps=_illegal_steps(graph, cells),
                nodes_are="cells reached (finite cumulative cost)")


# --------------------------------------------------------------------------- networkx
def bench_networkx(terrain: Terrain, start: tuple[int, int], goal: tuple[int, int], reps: int,
                   profile: VehicleProfile) -> tuple[dict[str, Any], dict[str, Any]]:
    import networkx as nx

    from planner.export import to_networkx

    t0 = time.perf_counter()
    G = to_networkx(terrain, profile)
    build_s = time.perf_counter() - t0
    zl = terrain.z.tolist()
    cx, cy = terrain.cell_x, terrain.cell_y

    def h(a: tuple[int, int], b: tuple[int, int]) -> float:  # 3-D Euclidean: consistent
        dz = zl[a[1]][a[0]] - zl[b[1]][b[0]]
        return math.sqrt(((a[0] - b[0]) * cx) ** 2 + ((a[1] - b[1]) * cy) ** 2 + dz * dz)

    times, path = time_calls(lambda: nx.astar_path(G, start, goal, heuristic=h,
                                                   weight="weight"), reps)
    cost = float(nx.path_weight(G, path, "weight"))
    expanded: set[Any] = set()

    def counting(u: Any, v: Any, d: dict[str, Any]) -> float:
        expanded.add(u)
        return float(d["weight"])

    nx.astar_path(G, start, goal, heuristic=h, weight=counting)  # instrumented, untimed
    build = {"networkx_build_s": build_s, "networkx_nodes": G.number_of_nodes(),
             "networkx_edges": G.number_of_edges()}
    return _row("networkx astar_path", ms=median(_ms(times)), nodes=len(expanded) + 1,
                cost=cost, times_ms=_ms(times)), build


# --------------------------------------------------------------------------- probes
def bench_overhead(terrain: Terrain, graph: MoveGraph, calls: int,
                   profile: VehicleProfile) -> list[dict[str, Any]]:
    """``plan()`` on a one-move query: its fixed cost per call, per algorithm."""
    c, r = terrain.locations[FLOOR]
    goal = next(((c + dc, r + dr) for k, (dr, dc) in enumerate(DIRECTIONS)
                 if (int(graph.moves[graph.index(c, r)]) >> k) & 1), None)
    if goal is None:
        return []
    out = []
    for alg in ALGORITHMS:
        opts = PlanOptions(algorithm=alg)  # type: ignore[arg-type]
        times, res = time_calls(lambda o=opts: plan(terrain, (c, r), goal, profile, o), calls)
        out.append({"impl": alg, "ms": median(_ms(times)), "min_ms": min(_ms(times)),
                    "nodes": res.nodes_expanded, "times_ms": _ms(times)})
    return out


def bench_unreachable(terrain: Terrain, calls: int, profile: VehicleProfile) -> dict[str, Any]:
    """Enclose the rim goal in a ring of blocked cells; time ``plan()`` refusing it."""
    c, r = terrain.locations[RIM]
    mask = terrain.blocked.copy()
    mask[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = True
    mask[r, c] = False
    walled = terrain.replace(blocked=mask)
    t0 = time.perf_counter()
    move_graph(walled, profile.grade_limit, 8)
    build_ms = (time.perf_counter() - t0) * 1e3
    per_alg = {}
    for alg in ALGORITHMS:
        opts = PlanOptions(algorithm=alg)  # type: ignore[arg-type]

        def refuse(o: PlanOptions = opts) -> str:
            try:
                plan(walled, FLOOR, RIM, profile, o)
            except Unreachable as exc:
                return str(exc.code)
            raise RuntimeError("plan() found a route to an enclosed goal")

        times, code = time_calls(refuse, calls)
        per_alg[alg] = {"ms": median(_ms(times)), "max_ms": max(_ms(times)), "code": code}
    worst = max(v["ms"] for v in per_alg.values())
    return {"goal": [c, r], "movegraph_build_ms": build_ms, "calls": calls,
            "per_algorithm": per_alg, "ms": worst}


_FIRST_QUERY = textwrap.dedent("""
    import json, sys, time
    t0 = time.perf_counter()
    import planner
    t1 = time.perf_counter()
    from planner.synthetic import build_open_pit
    terrain = build_open_pit({size}, {cell}, seed={seed}).terrain
    opts = planner.PlanOptions(algorithm={alg!r})
    t2 = time.perf_counter()
    r = planner.plan(terrain, {floor!r}, {rim!r}, options=opts)
    t3 = time.perf_counter()
    r2 = planner.plan(terrain, {floor!r}, {rim!r}, options=opts)
    t4 = time.perf_counter()
    print(json.dumps({{"import_s": t1 - t0, "first_plan_s": t3 - t2, "second_plan_s": t4 - t3,
                      "cost": r.cost, "nodes": r.nodes_expanded}}))
""")


def bench_first_query(repeats: int, seed: int) -> dict[str, Any]:
    """A fresh process per measurement: the terrain is built before the clock starts."""
    size, cell = PITS[FIRST_QUERY_PIT]
    out: dict[str, Any] = {"map": FIRST_QUERY_PIT, "repeats": repeats, "per_algorithm": {}}
    for alg in ALGORITHMS:
        runs = []
        for _ in range(repeats):
            code = _FIRST_QUERY.format(size=size, cell=cell, seed=seed, alg=alg, floor=FLOOR,
                                       rim=RIM)
            p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               cwd=REPO, timeout=600, check=False)
            if p.returncode != 0:
                runs.append({"error": p.stderr.strip()[-300:]})
                continue
            runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
        ok = [x for x in runs if "error" not in x]
        out["per_algorithm"][alg] = {
            "runs": runs,
            "import_s": median(x["import_s"] for x in ok),
            "first_plan_s": median(x["first_plan_s"] for x in ok),
            "second_plan_s": median(x["second_plan_s"] for x in ok),
        }
    return out


# --------------------------------------------------------------------------- one map
def bench_pit(name: str, args: argparse.Namespace, profile: VehicleProfile, tmp: Path,
              *, with_nx: bool, with_reverse: bool) -> dict[str, Any]:
    size, cell = PITS[name]
    reps = args.reps
    log.info("== %s: %d x %d cells of %g m", name, size, size, cell)
    t0 = time.perf_counter()
    pit = build_open_pit(size, cell, seed=args.seed)
    terrain: Terrain = getattr(pit, "terrain", pit)
    build_pit_s = time.perf_counter() - t0
    start, goal = terrain.locations[FLOOR], terrain.locations[RIM]
    t0 = time.perf_counter()
    graph = move_graph(terrain, profile.grade_limit, 8)
    mg_ms = (time.perf_counter() - t0) * 1e3
    builds: dict[str, Any] = {
        "terrain_build_s": build_pit_s, "movegraph_build_ms": mg_ms,
        "movegraph_mb": (graph.nbytes + graph.offsets.nbytes + graph.step_xy.nbytes) / 1e6,
        "cells": terrain.rows * terrain.cols, "blocked_cells": int(terrain.blocked.sum())}
    rows: list[dict[str, Any]] = []
    for alg in ALGORITHMS:
        log.info("   plan %s", alg)
        rows.append(bench_plan(terrain, FLOOR, RIM, alg, reps, profile, graph))

    npz = tmp / f"{name}.npz"
    save_npz(terrain, npz)
    log.info("   C reference")
    cref = run_cref(npz, start, goal, reps, profile, args.cref)
    rows.append(cref_row(cref))

    log.info("   scipy")
    t0 = time.perf_counter()
    csg = csr_from_graph(graph, profile)
    builds["csr_build_ms"] = (time.perf_counter() - t0) * 1e3
    builds["csr_mb"] = (csg.data.nbytes + csg.indices.nbytes + csg.indptr.nbytes) / 1e6
    builds["csr_edges"] = int(csg.nnz)
    rows.append(bench_scipy(csg, graph.index(*start), graph.index(*goal), reps))
    del csg

    if args.skimage:
        log.info("   skimage")
        t0 = time.perf_counter()
        costs = mcp_costs(terrain, profile)
        builds["mcp_costs_build_ms"] = (time.perf_counter() - t0) * 1e3
        rows.append(bench_mcp(terrain, costs, start, goal, reps, profile, graph))
        del costs

    if with_nx:
        log.info("   networkx")
        nx_row, nx_build = bench_networkx(terrain, start, goal, reps, profile)
        rows.append(nx_row)
        builds.update(nx_build)

    reverse: list[dict[str, Any]] = []
    if with_reverse:
        log.info("   reverse direction")
        for alg in ALGORITHMS:
            reverse.append(bench_plan(terrain, RIM, FLOOR, alg, reps, profile, graph))
        reverse.append(cref_row(run_cref(npz, goal, start, reps, profile, args.cref)))
    npz.unlink()

    out = {"map": name, "size": size, "cell_m": cell, "start": list(start), "goal": list(goal),
           "builds": builds, "rows": rows, "reverse": reverse}
    _finish(out, rows)
    if reverse:
        _finish(out, reverse, key="reverse_optimum")
    out["overhead"] = bench_overhead(terrain, graph, args.overhead_calls, profile) \
        if name == args.overhead_map else []
    return out


def _finish(out: dict[str, Any], rows: list[dict[str, Any]], key: str = "optimum") -> None:
    """Optimum (= exact's cost), gaps, ratios to the C reference, cross-checks."""
    by = {r["impl"]: r for r in rows}
    opt = by["exact"]["cost"]
    out[key] = opt
    c_ms = by.get("C reference A*", {}).get("ms")
    checks = out.setdefault("consistency", [])
    for r in rows:
        r["gap_pct"] = _gap_pct(r["cost"], opt)
        r["ratio_to_cref"] = (r["ms"] / c_ms) if (c_ms and r["ms"]) else None
        if "cost_recomputed" in r and r["cost"] is not None and \
                _rel(r["cost"], r["cost_recomputed"]) > REL_TOL:
            checks.append(f"{out['map']} {r['impl']}: search cost {r['cost']!r} differs from "
                          f"the route recomputed by path_metrics {r['cost_recomputed']!r}")
        if r.get("illegal_steps"):
            checks.append(f"{out['map']} {r['impl']}: the route has {r['illegal_steps']} "
                          f"illegal moves under the grade limit / corner rule")
    for impl in ("C reference A*", "scipy csgraph dijkstra (full)", "astar",
                 "networkx astar_path"):
        r = by.get(impl)
        if r is None or r["cost"] is None:
            continue
        rel = _rel(r["cost"], opt)
        r["agrees_with_exact"] = rel <= REL_TOL
        if rel > REL_TOL:
            checks.append(f"{out['map']} ({key}): {impl} cost {r['cost']!r} differs from exact "
                          f"{opt!r} by {rel:.2e} relative")


# --------------------------------------------------------------------------- maze
def bench_maze(args: argparse.Namespace, profile: VehicleProfile, tmp: Path) -> dict[str, Any]:
    log.info("== maze512")
    terrain = load_terrain(MAZE)
    scen = sorted(read_scenarios(Path(str(MAZE) + ".scen")),
                  key=lambda s: s.optimal_length)[-args.maze_scenarios:]
    t0 = time.perf_counter()
    graph = move_graph(terrain, profile.grade_limit, 8)
    mg_ms = (time.perf_counter() - t0) * 1e3
    npz = tmp / "maze512.npz"
    save_npz(terrain, npz)
    t0 = time.perf_counter()
    csg = csr_from_graph(graph, profile)
    csr_ms = (time.perf_counter() - t0) * 1e3
    costs = mcp_costs(terrain, profile) if args.skimage else None
    per: dict[str, list[dict[str, Any]]] = {}
    for alg in ALGORITHMS:
        log.info("   plan %s", alg)
        plan(terrain, scen[0].start, scen[0].goal, profile,
             PlanOptions(algorithm=alg))  # type: ignore[arg-type]
        per[alg] = [bench_plan(terrain, s.start, s.goal, alg, args.reps, profile, graph)
                    for s in scen]
    log.info("   C reference (%d subprocesses)", len(scen))
    per["C reference A*"] = [cref_row(run_cref(npz, s.start, s.goal, args.reps, profile,
                                               args.cref)) for s in scen]
    log.info("   scipy")
    per["scipy csgraph dijkstra (full)"] = [
        bench_scipy(csg, graph.index(*s.start), graph.index(*s.goal), args.reps) for s in scen]
    if costs is not None:
        log.info("   skimage")
        per["skimage MCP_Geometric (node cost)"] = [
            bench_mcp(terrain, costs, s.start, s.goal, args.reps, profile, graph) for s in scen]
    npz.unlink()
    optimum = [r["cost"] for r in per["exact"]]
    scen_ok = sum(_rel(o, s.optimal_length) <= 1e-4 for o, s in zip(optimum, scen, strict=True))
    checks: list[str] = []
    if scen_ok != len(scen):
        checks.append(f"maze512: exact matches the .scen optimal length in {scen_ok} of "
                      f"{len(scen)} scenarios")
    summary = []
    c_ms = None
    for impl, rs in per.items():
        gaps = [_gap_pct(r["cost"], o) for r, o in zip(rs, optimum, strict=True)]
        for r, gap in zip(rs, gaps, strict=True):
            r["gap_pct"] = gap
        ok_gaps = [x for x in gaps if x is not None]
        ms = [r["ms"] for r in rs if r["ms"] is not None]
        nodes = [r["nodes"] for r in rs if r["nodes"] is not None]
        illegal = sum(int(r.get("illegal_steps") or 0) for r in rs)
        if illegal:
            checks.append(f"maze512 {impl}: {illegal} illegal moves over the {len(rs)} routes "
                          f"(cutting corners of blocked cells)")
        if impl in ("C reference A*", "scipy csgraph dijkstra (full)", "astar"):
            bad = sum(1 for r, o in zip(rs, optimum, strict=True)
                      if r["cost"] is not None and _rel(r["cost"], o) > REL_TOL)
            if bad:
                checks.append(f"maze512: {impl} differs from exact beyond {REL_TOL:g} relative "
                              f"in {bad} of {len(rs)} scenarios")
        errors = [r["error"] for r in rs if "error" in r]
        row = {"impl": impl, "ms": median(ms) if ms else None,
               "nodes_mean": (sum(nodes) / len(nodes)) if nodes else None,
               "mnodes_per_s": (sum(nodes) / (sum(ms) / 1e3) / 1e6) if nodes and ms else None,
               "cost_mean": (sum(r["cost"] for r in rs if r["cost"] is not None) / len(rs))
               if all(r["cost"] is not None for r in rs) else None,
               "gap_mean_pct": (sum(ok_gaps) / len(ok_gaps)) if ok_gaps else None,
               "gap_max_pct": max(ok_gaps) if ok_gaps else None,
               "illegal_steps": illegal, "error": errors[0] if errors else None}
        if impl == "C reference A*":
            c_ms = row["ms"]
        summary.append(row)
    for row in summary:
        row["ratio_to_cref"] = (row["ms"] / c_ms) if (c_ms and row["ms"]) else None
    return {"map": "maze512", "scenarios": [
                {"start": list(s.start), "goal": list(s.goal), "optimal_length": s.optimal_length,
                 "bucket": s.bucket} for s in scen],
            "builds": {"movegraph_build_ms": mg_ms, "csr_build_ms": csr_ms,
                       "csr_edges": int(csg.nnz)},
            "per_scenario": per, "summary": summary, "consistency": checks,
            "scen_optimum_matches": scen_ok}


# --------------------------------------------------------------------------- targets
def targets(res: dict[str, Any]) -> list[dict[str, Any]]:
    maps = {m["map"]: m for m in res["pits"]}
    out: list[dict[str, Any]] = []

    def add(target: str, measured: float | None, holds: bool | None, unit: str,
            note: str = "") -> None:
        out.append({"target": target, "measured": measured, "unit": unit,
                    "holds": None if measured is None else holds, "note": note})

    big = maps.get(TARGET_PIT)
    nxm = maps.get(NX_TARGET_PIT)
    for alg in ("astar", "improved"):
        r = {x["impl"]: x for x in big["rows"]}[alg] if big else None
        add(f"`{alg}` median at 2000² <= {TARGET_MS:g} ms", r and r["ms"],
            bool(r and r["ms"] <= TARGET_MS), "ms")
        add(f"`{alg}` at 2000² >= {TARGET_MNODES_S:g} M expansions/s",
            r and r["mnodes_per_s"], bool(r and r["mnodes_per_s"] >= TARGET_MNODES_S), "M/s")
    nx_row = None
    if nxm:
        nx_row = {x["impl"]: x for x in nxm["rows"]}.get("networkx astar_path")
    for alg in ("astar", "improved"):
        speed = None
        if nx_row:
            r = {x["impl"]: x for x in nxm["rows"]}[alg]
            speed = nx_row["ms"] / r["ms"]
        add(f"`{alg}` >= {TARGET_NX_SPEEDUP:g}x networkx astar_path at 500²", speed,
            bool(speed and speed >= TARGET_NX_SPEEDUP), "x", "graph build excluded")
    un = res.get("unreachable")
    un_ok = un and un["map"] == TARGET_PIT
    add(f"unreachable goal refused at 2000² in < {TARGET_UNREACHABLE_MS:g} ms",
        un["ms"] if un_ok else None, bool(un_ok and un["ms"] < TARGET_UNREACHABLE_MS), "ms",
        "slowest of the four algorithms' medians")
    fq = res.get("first_query")
    if fq:
        worst = max(v["first_plan_s"] for v in fq["per_algorithm"].values())
        add(f"first `plan()` in a fresh process <= {TARGET_FIRST_QUERY_S:g} s (cache warm)",
            worst, worst <= TARGET_FIRST_QUERY_S, "s",
            "slowest of the four algorithms; 500² pit, MoveGraph build included")
        both = max(v["import_s"] + v["first_plan_s"] for v in fq["per_algorithm"].values())
        add(f"the same, counting `import planner` too <= {TARGET_FIRST_QUERY_S:g} s", both,
            both <= TARGET_FIRST_QUERY_S, "s", "a stricter reading of the target")
    rows = {x["impl"]: x for x in big["rows"]} if big else {}
    for alg in ("exact", "astar"):
        ratio = rows[alg]["ratio_to_cref"] if alg in rows else None
        add(f"`{alg}` at 2000² floor → rim <= {KERNEL_CREF_RATIO:g}x the C reference", ratio,
            bool(ratio and ratio <= KERNEL_CREF_RATIO), "x", "issue 12; same run")
    astar_rate = rows["astar"]["mnodes_per_s"] if "astar" in rows else None
    for alg in ("improved", "bidirectional"):
        rate = rows[alg]["mnodes_per_s"] if alg in rows else None
        rel = rate / astar_rate if (rate and astar_rate) else None
        add(f"`{alg}` >= {KERNEL_RATE_OF_ASTAR:g}x `astar`'s expansions per second at 2000²",
            rel, bool(rel and rel >= KERNEL_RATE_OF_ASTAR), "x", "issue 12; same run")
    return out


# --------------------------------------------------------------------------- report
_IMPL_NOTES = {
    "astar": "plan(), A*, eq. 7 heuristic with alpha 0 (3-D Euclidean): optimal",
    "bidirectional": "plan(), traditional bidirectional A*: not optimal",
    "improved": "plan(), the paper's improved bidirectional A* (dynamic alpha, virtual "
                "targets): not optimal",
    "exact": "plan(), A* with the octile + elevation heuristic: optimal",
}


def _map_table(rows: list[dict[str, Any]]) -> str:
    body = []
    for r in rows:
        impl = r["impl"] if r["impl"] not in ALGORITHMS else f"`{r['impl']}`"
        if r.get("error"):
            body.append([impl, "—", "—", "—", "—", "—", "—", "—", f"skipped: {r['error']}"])
            continue
        note = r.get("note", "")
        if r.get("illegal_steps"):
            note = (note + "; " if note else "") + f"{r['illegal_steps']} illegal moves"
        if r.get("nodes_are"):
            note = (note + "; " if note else "") + "nodes = cells reached"
        if r["impl"].startswith("scipy"):
            note = (note + "; " if note else "") + "settles every reachable cell"
        body.append([impl, fmt_ms(r["ms"]), fmt_ms(r.get("plan_ms")),
                     fmt(r.get("ratio_to_cref"), ".2f"), fmt(r["nodes"], ","),
                     fmt(r["mnodes_per_s"], ".2f"), fmt(r["cost"], ".4f"),
                     fmt(r.get("gap_pct"), ".3g"), note])
    return md_table(["implementation", "median ms", "plan_ms", "ratio to C ref",
                     "nodes expanded", "M nodes/s", "cost", "gap to optimum %", "notes"], body)


def write_report(res: dict[str, Any], path: Path) -> None:
    env = res["env"]
    st = res["settings"]
    L: list[str] = []
    L.append("# Planner benchmark")
    L.append("")
    L.append(f"Written by `bench/planner.py` ({'quick smoke run' if st['quick'] else 'full run'}"
             f"): `{st['command']}`, {env['date_utc']} UTC, {st['wall_s']:.0f} s in all. "
             f"Medians of {st['reps']} timed calls after one warm-up; differences under about "
             f"20 % are noise on this shared 2-core machine (load average "
             f"{env['loadavg_at_start']} at the start, {st['loadavg_at_end']} at the end).")
    L.append("")
    L += environment_section(env)
    maze_line = (f" maze512: MovingAI `maze512-32-9`, flat, 1 m cells, the "
                 f"{st['maze_scenarios']} longest scenarios." if res.get("maze") else "")
    L.append("## Method")
    L.append("")
    L.append(textwrap.dedent(f"""\
        - Cost model (all implementations but skimage): 8 moves, no corner cutting, a move
          steeper than {st['grade_limit_pct']:g} % is impassable, edge cost eq. 6
          `sqrt(L² + dz²) · (1 + |dz| / L / f)` with f = {st['f']:g} (`VehicleProfile()`).
        - Pits: `build_open_pit(n, cell, seed={st['seed']})`, route `{FLOOR}` (pit floor) →
          `{RIM}` (rim): every such route climbs the spiral ramp.{maze_line}
        - `plan()` rows: wall time around `plan()` (start/goal checks, component test, search,
          path building); `plan_ms` is the planner's own figure. The `MoveGraph` is built once
          per terrain before timing and reported apart. M nodes/s = nodes expanded / median
          wall time.
        - C reference: `../shared/reference/astar_ref.py` (gcc -O3, indexed binary heap,
          octile + elevation heuristic) run as a subprocess on the terrain saved with
          `save_npz`; its own median over `--reps` runs. Every "ratio to C ref" is the median
          time of the row over the C reference's median on the same map in this run.
        - scipy: `scipy.sparse.csgraph.dijkstra(g, directed=True, indices=s)` on a CSR matrix
          of the same move graph, built vectorised from the `MoveGraph` arrays (build timed
          apart). It is a full single-source search: it settles every reachable cell, so its
          "nodes expanded" is that count.
        - skimage: `MCP_Geometric(costs, fully_connected=True, sampling=cell)` with node
          costs `1 + |∇z| / f` (central differences), impassable where blocked or where any
          move to a free neighbour is over the grade limit; timed with construction and
          `find_costs(start, [goal])`. Its model is not eq. 6 (node costs, no corner rule), so
          its route is re-costed under eq. 6 with `planner.path_metrics`; its "nodes" are the
          cells it reached.
        - networkx: `planner.export.to_networkx` (build timed apart), then
          `nx.astar_path` with the 3-D Euclidean heuristic (consistent); nodes expanded
          counted in one extra, untimed run.
        - Optimum: `exact`'s cost, cross-checked against the C reference, scipy, `astar`
          (alpha 0) and networkx; disagreements beyond {REL_TOL:g} relative are listed under
          Consistency."""))
    L.append("")
    for m in res["pits"]:
        b = m["builds"]
        L.append(f"## Synthetic pit {m['size']}² at {m['cell_m']:g} m, floor → rim")
        L.append("")
        parts = [f"terrain generated in {b['terrain_build_s']:.2f} s",
                 f"`MoveGraph` {b['movegraph_build_ms']:.0f} ms, {b['movegraph_mb']:.1f} MB",
                 f"scipy CSR {b['csr_build_ms']:.0f} ms, {b['csr_mb']:.0f} MB, "
                 f"{b['csr_edges']:,} edges"]
        if "mcp_costs_build_ms" in b:
            parts.append(f"skimage cost array {b['mcp_costs_build_ms']:.0f} ms")
        if "networkx_build_s" in b:
            parts.append(f"networkx graph {b['networkx_build_s']:.2f} s "
                         f"({b['networkx_nodes']:,} nodes, {b['networkx_edges']:,} edges)")
        L.append(f"Start {tuple(m['start'])}, goal {tuple(m['goal'])} (col, row); "
                 f"{b['cells']:,} cells, {b['blocked_cells']:,} blocked. Precompute, apart from "
                 f"the queries: " + "; ".join(parts) + ".")
        L.append("")
        L.append(_map_table(m["rows"]))
        L.append("")
        if m["reverse"]:
            fwd = {r["impl"]: r for r in m["rows"]}
            L.append(f"### Direction matters: rim → floor on the {m['size']}² pit")
            L.append("")
            body = []
            for r in m["reverse"]:
                impl = r["impl"] if r["impl"] not in ALGORITHMS else f"`{r['impl']}`"
                f_ = fwd.get(r["impl"], {})
                body.append([impl, fmt_ms(r["ms"]), fmt(r.get("ratio_to_cref"), ".2f"),
                             fmt(r["nodes"], ","), fmt(f_.get("nodes"), ","),
                             fmt(r["mnodes_per_s"], ".2f"), fmt(r["cost"], ".4f"),
                             fmt(r.get("gap_pct"), ".3g")])
            L.append(md_table(["implementation", "median ms", "ratio to C ref",
                               "nodes expanded", "nodes floor → rim", "M nodes/s", "cost",
                               "gap to optimum %"], body))
            L.append("")
    if res.get("maze"):
        mz = res["maze"]
        L.append(f"## maze512 (MovingAI maze512-32-9), {len(mz['scenarios'])} longest "
                 f"scenarios")
        L.append("")
        L.append(f"Flat, 1 m cells, so the cost is the octile length; `exact` matches the "
                 f".scen optimal length in {mz['scen_optimum_matches']} of "
                 f"{len(mz['scenarios'])} scenarios (1e-4 relative). `MoveGraph` "
                 f"{mz['builds']['movegraph_build_ms']:.0f} ms, scipy CSR "
                 f"{mz['builds']['csr_build_ms']:.0f} ms. Median ms is the median over the "
                 f"scenarios of each scenario's median; M nodes/s is total nodes over total "
                 f"time.")
        L.append("")
        body = []
        for r in mz["summary"]:
            impl = r["impl"] if r["impl"] not in ALGORITHMS else f"`{r['impl']}`"
            note = f"skipped: {r['error']}" if r.get("error") else ""
            if r["illegal_steps"]:
                note = f"{r['illegal_steps']} illegal moves (corner cutting)"
            body.append([impl, fmt_ms(r["ms"]), fmt(r["ratio_to_cref"], ".2f"),
                         fmt(r["nodes_mean"], ",.0f"), fmt(r["mnodes_per_s"], ".2f"),
                         fmt(r["cost_mean"], ".2f"), fmt(r["gap_mean_pct"], ".3g"),
                         fmt(r["gap_max_pct"], ".3g"), note])
        L.append(md_table(["implementation", "median ms", "ratio to C ref",
                           "mean nodes expanded", "M nodes/s", "mean cost", "mean gap %",
                           "max gap %", "notes"], body))
        L.append("")
    ov = next((m for m in res["pits"] if m["overhead"]), None)
    if ov:
        L.append(f"## Fixed cost of a `plan()` call ({ov['size']}² pit, one-move query)")
        L.append("")
        L.append(md_table(["algorithm", "median ms", "min ms", "nodes expanded"],
                          [[f"`{r['impl']}`", fmt_ms(r["ms"]), fmt_ms(r["min_ms"]),
                            r["nodes"]] for r in ov["overhead"]]))
        L.append("")
    un = res.get("unreachable")
    if un:
        L.append(f"## Unreachable goal ({un['map']})")
        L.append("")
        L.append(f"The goal `{RIM}` {tuple(un['goal'])} enclosed by a ring of blocked cells "
                 f"(`terrain.replace(blocked=...)`); the new terrain's `MoveGraph` "
                 f"({un['movegraph_build_ms']:.0f} ms) is built before timing; median of "
                 f"{un['calls']} `plan()` calls each raising `Unreachable`.")
        L.append("")
        L.append(md_table(["algorithm", "median ms", "max ms", "error code"],
                          [[f"`{k}`", fmt_ms(v["ms"]), fmt_ms(v["max_ms"]),
                            f"`{v['code']}`"] for k, v in un["per_algorithm"].items()]))
        L.append("")
    fq = res.get("first_query")
    if fq:
        size, cell = PITS[fq["map"]]
        L.append("## First query in a fresh process")
        L.append("")
        L.append(f"`python -c` per measurement, numba's cache warm (this run compiled "
                 f"everything first); the {size}² pit at {cell:g} m is generated before the "
                 f"clock starts, so the first `plan()` includes loading the compiled kernels, "
                 f"the `MoveGraph` build and the search. Medians of {fq['repeats']} processes.")
        L.append("")
        L.append(md_table(["algorithm", "import planner s", "first plan() s",
                           "second plan() s"],
                          [[f"`{k}`", fmt(v["import_s"], ".3f"), fmt(v["first_plan_s"], ".3f"),
                            fmt(v["second_plan_s"], ".3f")]
                           for k, v in fq["per_algorithm"].items()]))
        L.append("")
    L.append("## Targets (2-core machine)")
    L.append("")
    body = []
    for t in res["targets"]:
        holds = "not measured" if t["holds"] is None else ("yes" if t["holds"] else "**no**")
        meas = "—" if t["measured"] is None else f"{t['measured']:.3g} {t['unit']}"
        body.append([t["target"], meas, holds, t["note"]])
    L.append(md_table(["target", "measured", "holds", "notes"], body))
    L.append("")
    L.append("## Consistency")
    L.append("")
    checks = res["consistency"]
    if not any("differs" in c for c in checks):
        L.append(f"- Every optimal implementation (C reference, scipy, `astar`, networkx) "
                 f"agrees with `exact` within {REL_TOL:g} relative on every map and scenario, "
                 f"and every `plan()` cost equals its route re-costed by `path_metrics`.")
    L.extend(f"- {c}" for c in checks)
    L.append("")
    if "fields" in res:
        L.extend(bench_fields.section(res["fields"]))
        L.append("")
    if "roads" in res:
        L.extend(bench_roads.section(res["roads"]))
        L.append("")
    path.write_text("\n".join(L))


# --------------------------------------------------------------------------- main
def _warm_up(profile: VehicleProfile) -> float:
    """Load every compiled kernel once (numba cache) on a tiny pit, so maps are steady state."""
    t0 = time.perf_counter()
    pit = build_open_pit(50, 5.0, seed=1)
    t = getattr(pit, "terrain", pit)
    for alg in ALGORITHMS:
        plan(t, FLOOR, RIM, profile, PlanOptions(algorithm=alg))  # type: ignore[arg-type]
    return time.perf_counter() - t0


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 50² and 500² pits only, 2 reps, networkx at 50² only")
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions (default 5; 2 "
                                                           "with --quick)")
    ap.add_argument("--out", type=Path, default=None,
                    help="output directory (default bench/results; bench/results/quick with "
                         "--quick)")
    ap.add_argument("--maps", default=None,
                    help=f"comma-separated subset of {','.join(ALL_MAPS)}")
    ap.add_argument("--maze-scenarios", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="synthetic pit seed")
    ap.add_argument("--cref", type=Path, default=CREF, help="path of astar_ref.py")
    ap.add_argument("--no-skimage", dest="skimage", action="store_false")
    ap.add_argument("--no-fields", dest="fields", action="store_false",
                    help="leave out the distance-field section (bench/fields.py)")
    bench_fields.add_args(ap)
    ap.add_argument("--no-roads", dest="roads", action="store_false",
                    help="leave out the roads and drivable-routes section (bench/roads.py)")
    bench_roads.add_args(ap)
    ap.add_argument("--render", type=Path, default=None, metavar="JSON",
                    help="measure nothing: rewrite planner.md in --out from an earlier "
                         "planner.json")
    a = ap.parse_args(argv)
    a.reps = a.reps or (2 if a.quick else 5)
    if a.reps < 1:
        ap.error("--reps must be >= 1")
    a.out = a.out or (_BENCH_DIR / "results" / ("quick" if a.quick else ""))
    maps = a.maps.split(",") if a.maps else (["pit50", "pit500"] if a.quick else list(ALL_MAPS))
    unknown = set(maps) - set(ALL_MAPS)
    if unknown:
        ap.error(f"unknown maps {sorted(unknown)}; choose from {', '.join(ALL_MAPS)}")
    a.maps = [m for m in ALL_MAPS if m in maps]
    a.nx_maps = ["pit50"] if a.quick else ["pit50", "pit500"]
    a.overhead_map = "pit50"
    a.overhead_calls = 5 if a.quick else 20
    a.unreachable_calls = 20 if a.quick else 200
    a.first_query_repeats = 1 if a.quick else 3
    bench_fields.settle_args(a)
    bench_roads.settle_args(a)
    if a.skimage:
        try:
            import skimage.graph  # noqa: F401
        except ImportError:
            a.skimage = False
    return a


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    args = parse_args(argv)
    if args.render:
        return _common.render_again(args.render, args.out / "planner.md", write_report,
                                    lambda res: res.update(targets=targets(res)))
    t_start = time.perf_counter()
    env = _common.environment()
    _common.print_environment(env)
    if not args.cref.is_file():
        log.warning("C reference %s not found: its column is skipped", args.cref)
    profile = VehicleProfile()
    log.info("warm-up (numba cache load): %.2f s", _warm_up(profile))
    pit_maps = [m for m in args.maps if m in PITS]
    largest = pit_maps[-1] if pit_maps else None
    res: dict[str, Any] = {"env": env, "pits": [], "consistency": []}
    with tempfile.TemporaryDirectory(prefix="bench_planner_") as d:
        tmp = Path(d)
        for name in pit_maps:
            m = bench_pit(name, args, profile, tmp, with_nx=name in args.nx_maps,
                          with_reverse=name == largest)
            res["pits"].append(m)
            res["consistency"].extend(m.pop("consistency", []))
            if name == largest:
                log.info("   unreachable goal")
                pit = build_open_pit(*PITS[name], seed=args.seed)
                un = bench_unreachable(getattr(pit, "terrain", pit), args.unreachable_calls,
                                       profile)
                un["map"] = name
                res["unreachable"] = un
                del pit
        if "maze512" in args.maps:
            if MAZE.is_file():
                res["maze"] = bench_maze(args, profile, tmp)
                res["consistency"].extend(res["maze"]["consistency"])
            else:
                log.warning("%s not found: maze512 skipped", MAZE)
        if args.fields:
            res["fields"] = bench_fields.run(args, tmp)
        if args.roads:
            res["roads"] = bench_roads.run(args, tmp)
    if pit_maps:
        log.info("== first query in fresh processes")
        res["first_query"] = bench_first_query(args.first_query_repeats, args.seed)
    res["targets"] = targets(res)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    res["settings"] = {
        "quick": args.quick, "reps": args.reps, "maps": args.maps, "seed": args.seed,
        "maze_scenarios": args.maze_scenarios, "f": profile.rolling_resistance,
        "grade_limit_pct": profile.grade_limit * 100, "cref": str(args.cref),
        "cref_found": args.cref.is_file(), "skimage": args.skimage,
        "command": " ".join([".venv/bin/python", "-m", "bench.planner", *(argv or sys.argv[1:])]),
        "wall_s": time.perf_counter() - t_start, "loadavg_at_end": [round(v, 2) for v in load]}
    return _common.write_results(res, args.out, "planner", write_report)


if __name__ == "__main__":
    sys.exit(main())
