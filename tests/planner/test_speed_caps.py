"""Speed caps (``Terrain.speed_cap``) in every search cost, against an independent oracle.

The oracle below never calls :mod:`planner.graph` or the kernels: it restates the
move rules (8 or 4 moves, on the grid, into a free cell, no corner cutting past a
blocked cell, ``|dz| / L <= grade_limit``) and the capped cost of a move ``u -> v``,

    ``O * max(1 + |dz| / L / f, v0 / min(cap[u], cap[v]))``  (``O`` the 3-D length),

that is ``v0`` times the travel time at ``min(v0 / (1 + |i| / f), cap)``, and runs
networkx Dijkstra on it. Every exact search (``exact``, ``astar`` with alpha 0, fields,
landmark A*) must find its optimum; ``path_metrics`` must give the kernels' cost and
``cost == v0 * eta``. Caps that never bind must change nothing, bit for bit.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import networkx as nx
import numpy as np
import pytest

from dispatcher.pool.shared_terrain import SharedField, SharedTerrain, attach, attach_field
from planner import PlanOptions, PlanResult, Terrain, Unreachable, VehicleProfile, plan
from planner.answer import answer
from planner.errors import InvalidOptions
from planner.fields import (
    FieldSet,
    build_field,
    build_fields,
    field_key,
    field_kinds,
    route_from_field,
)
from planner.graph import MoveGraph, move_graph
from planner.landmarks import build_landmarks, plan_with_landmarks
from planner.search import path_metrics

REL = 1e-9
LOADED = VehicleProfile()
EMPTY = LOADED.empty()
PROFILES = {"loaded": LOADED, "empty": EMPTY}
CAPS = np.array([np.inf, np.inf, 2.0, 5.0, 9.0, 15.0], dtype=np.float32)
"""Cap values drawn per cell: 15 m/s binds an empty truck (v0 16.7) but not a loaded one (13.7)."""

Cell = tuple[int, int]


# -- the independent oracle ---------------------------------------------------------------


def oracle(terrain: Terrain, profile: VehicleProfile, connectivity: int = 8) -> nx.DiGraph:
    """Every legal move of ``terrain`` for ``profile`` with its capped cost (``weight``) and
    its travel time (``time``), over ``(col, row)`` nodes."""
    z, blocked = np.asarray(terrain.z), np.asarray(terrain.blocked)
    cap = None if terrain.speed_cap is None else np.asarray(terrain.speed_cap, dtype=np.float64)
    rows, cols = z.shape
    f, v0 = profile.rolling_resistance, profile.v0_mps

    def free(c: int, r: int) -> bool:
        return 0 <= c < cols and 0 <= r < rows and not blocked[r, c]

    def cap_of(c: int, r: int) -> float:
        return math.inf if cap is None else float(cap[r, c])

    g = nx.DiGraph()
    moves = [(dc, dr) for dr in (-1, 0, 1) for dc in (-1, 0, 1)
             if (dc, dr) != (0, 0) and (connectivity == 8 or dc == 0 or dr == 0)]
    for r in range(rows):
        for c in range(cols):
            if not free(c, r):
                continue
            g.add_node((c, r))
            for dc, dr in moves:
                cv, rv = c + dc, r + dr
                if not free(cv, rv) or (dc and dr and not (free(cv, r) and free(c, rv))):
                    continue
                L = math.hypot(dc * terrain.cell_x, dr * terrain.cell_y)
                dz = float(z[rv, cv]) - float(z[r, c])
                if abs(dz) / L > profile.grade_limit:
                    continue
                length = math.sqrt(L * L + dz * dz)
                cap_move = min(cap_of(c, r), cap_of(cv, rv))
                speed = min(v0 / (1.0 + abs(dz) / L / f), cap_move)
                factor = max(1.0 + abs(dz) / L / f, v0 / cap_move)
                g.add_edge((c, r), (cv, rv), weight=length * factor, time=length / speed)
    return g


def capped_terrain(seed: int, shape: tuple[int, int] = (12, 15), *,
                   caps: bool = True) -> Terrain:
    """Random heights (some moves steeper than the grade limit), ~12 % blocked, random caps."""
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 0.15, size=shape)
    blocked = rng.random(shape) < 0.12
    cap = rng.choice(CAPS, size=shape)
    return Terrain(z, blocked=blocked, cell_x=2.0, cell_y=3.0,
                   speed_cap=cap if caps else None)


def free_cells(t: Terrain) -> list[Cell]:
    return [(int(c), int(r)) for r, c in np.argwhere(~t.blocked)]


def with_places(t: Terrain) -> Terrain:
    """``t`` with places ``p`` and ``q``: the first and last cells of its largest component
    (for the loaded truck), and ``m`` one in between."""
    main = sorted(max(nx.weakly_connected_components(oracle(t, LOADED)), key=len),
                  key=lambda c: (c[1], c[0]))
    return t.replace(locations={"p": main[0], "m": main[len(main) // 2], "q": main[-1]})


def pairs(t: Terrain, seed: int, n: int = 8) -> list[tuple[Cell, Cell]]:
    free = free_cells(t)
    rng = np.random.default_rng(seed + 1000)
    out = []
    for _ in range(n):
        i, j = rng.choice(len(free), size=2, replace=False)
        out.append((free[int(i)], free[int(j)]))
    return out


def check_route(g: nx.DiGraph, t: Terrain, r: PlanResult, start: Cell, goal: Cell,
                profile: VehicleProfile) -> float:
    """Assert ``r`` is a legal route of ``g`` whose reported numbers are the oracle's; its
    oracle cost."""
    cells = list(r.cells)
    assert cells[0] == start and cells[-1] == goal
    cost = sum(g.edges[u, v]["weight"] for u, v in itertools.pairwise(cells))
    eta = sum(g.edges[u, v]["time"] for u, v in itertools.pairwise(cells))
    assert r.cost == pytest.approx(cost, rel=REL)
    assert r.eta_s == pytest.approx(eta, rel=REL)
    assert r.cost == pytest.approx(profile.v0_mps * r.eta_s, rel=1e-12)
    _, metric_cost, metric_eta, _ = path_metrics(t, r.path, profile)
    assert metric_cost == pytest.approx(r.cost, rel=1e-12)
    assert metric_eta == r.eta_s
    return cost


# -- searches ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("connectivity", [8, 4])
@pytest.mark.parametrize("profile_name", ["loaded", "empty"])
def test_every_search_is_checked_and_the_exact_ones_are_dijkstra(
        seed: int, connectivity: int, profile_name: str) -> None:
    t = capped_terrain(seed)
    profile = PROFILES[profile_name]
    g = oracle(t, profile, connectivity)
    exact = [PlanOptions(algorithm="exact", connectivity=connectivity),  # type: ignore[arg-type]
             PlanOptions(algorithm="astar", alpha=0.0,
                         connectivity=connectivity),  # type: ignore[arg-type]
             PlanOptions(algorithm="astar", heuristic="elevation",
                         connectivity=connectivity)]  # type: ignore[arg-type]
    other = [PlanOptions(algorithm=a, connectivity=connectivity)  # type: ignore[arg-type]
             for a in ("bidirectional", "improved")]
    uncapped = oracle(t.replace(speed_cap=None), profile, connectivity)
    found = binding = 0
    for start, goal in pairs(t, seed):
        try:
            want = nx.dijkstra_path_length(g, start, goal, weight="weight")
        except nx.NetworkXNoPath:
            with pytest.raises(Unreachable):
                plan(t, start, goal, profile, exact[0])
            continue
        found += 1
        binding += want > nx.dijkstra_path_length(uncapped, start, goal) * (1 + 1e-9)
        for options in exact:
            r = plan(t, start, goal, profile, options)
            assert r.optimal
            assert check_route(g, t, r, start, goal, profile) == pytest.approx(want, rel=REL)
        for options in other:  # not optimal, but legal, costed right, and no better
            r = plan(t, start, goal, profile, options)
            assert check_route(g, t, r, start, goal, profile) >= want * (1 - 1e-12)
    assert found >= 3 and binding >= 1  # routes are checked, and the caps matter to some


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("profile_name", ["loaded", "empty"])
def test_a_field_is_dijkstra_at_every_cell_and_its_routes_are_optimal(
        seed: int, profile_name: str) -> None:
    t = capped_terrain(seed)
    profile = PROFILES[profile_name]
    g = oracle(t, profile)
    free = free_cells(t)
    source = free[len(free) // 2]
    f = build_field(t, source, profile)
    assert f.capped
    dist = nx.single_source_dijkstra_path_length(g, source, weight="weight")
    for cell in free:
        got = f.cost_from(t, cell)
        if cell not in dist:
            assert math.isinf(got), cell
            continue
        assert got == pytest.approx(dist[cell], rel=REL, abs=1e-12), cell
        if cell == source:
            continue
        to = route_from_field(f, t, cell)
        back = route_from_field(f, t, cell, reverse=True)
        assert check_route(g, t, to, cell, source, profile) == pytest.approx(dist[cell], rel=REL)
        assert check_route(g, t, back, source, cell, profile) == pytest.approx(dist[cell],
                                                                               rel=REL)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("profile_name", ["loaded", "empty"])
def test_landmark_astar_is_dijkstra(seed: int, profile_name: str) -> None:
    t = capped_terrain(seed)
    profile = PROFILES[profile_name]
    g = oracle(t, profile)
    landmarks = build_landmarks(t, profile, 3)
    assert landmarks and all(f.capped for f in landmarks)
    for start, goal in pairs(t, seed):
        if not nx.has_path(g, start, goal):
            continue
        want = nx.dijkstra_path_length(g, start, goal, weight="weight")
        r = plan_with_landmarks(t, start, goal, landmarks, profile)
        assert check_route(g, t, r, start, goal, profile) == pytest.approx(want, rel=REL)


def test_a_route_takes_a_faster_detour_around_a_slow_stretch() -> None:
    # Flat, 10 m cells. Row 1 is the straight road from (0, 1) to (10, 1); row 0 beside it is
    # open ground; row 2 is blocked. Cells 3..7 of the road are capped at 2 m/s.
    z = np.zeros((3, 11))
    blocked = np.zeros((3, 11), dtype=bool)
    blocked[2] = True
    cap = np.full((3, 11), np.inf, dtype=np.float32)
    cap[1, 3:8] = 2.0
    kw = {"cell_x": 10.0, "cell_y": 10.0, "locations": {"a": (0, 1), "b": (10, 1)}}
    free_run, capped = Terrain(z, blocked, **kw), Terrain(z, blocked, speed_cap=cap, **kw)
    options = PlanOptions(algorithm="exact")
    straight = plan(free_run, "a", "b", LOADED, options)
    assert straight.cells == tuple((c, 1) for c in range(11))
    assert straight.length_m == pytest.approx(100.0)
    r = plan(capped, "a", "b", LOADED, options)
    assert not any(row == 1 and 3 <= col <= 7 for col, row in r.cells)
    assert r.length_m > straight.length_m  # a detour ...
    _, slow_cost, slow_eta, _ = path_metrics(capped, straight.path, LOADED)
    assert r.eta_s < slow_eta and r.cost < slow_cost  # ... and faster than the capped road
    assert slow_eta == pytest.approx(40.0 / LOADED.v0_mps + 60.0 / 2.0)
    assert r.cost == pytest.approx(LOADED.v0_mps * r.eta_s, rel=1e-12)
    assert check_route(oracle(capped, LOADED), capped, r, (0, 1), (10, 1), LOADED) == (
        pytest.approx(nx.dijkstra_path_length(oracle(capped, LOADED), (0, 1), (10, 1))))
    for algorithm in ("astar", "bidirectional", "improved"):  # every search sees the caps
        other = plan(capped, "a", "b", LOADED, PlanOptions(algorithm=algorithm))  # type: ignore[arg-type]
        assert not any(row == 1 and 3 <= col <= 7 for col, row in other.cells), algorithm
    field_route = route_from_field(build_field(capped, "b", LOADED), capped, "a")
    assert field_route.cost == pytest.approx(r.cost, rel=REL)


def _same(a: PlanResult, b: PlanResult) -> None:
    assert a.cells == b.cells
    assert (a.cost, a.eta_s, a.length_m, a.nodes_expanded) == (
        b.cost, b.eta_s, b.length_m, b.nodes_expanded)


@pytest.mark.parametrize("never", [np.inf, 100.0])
def test_caps_that_never_bind_change_nothing_bit_for_bit(never: float) -> None:
    plain = capped_terrain(5, (20, 24), caps=False)
    capped = plain.replace(speed_cap=np.full(plain.shape, never, dtype=np.float32))
    assert move_graph(plain, LOADED.grade_limit).inv_cap is None
    assert move_graph(capped, LOADED.grade_limit).inv_cap is not None
    assert capped.version != plain.version
    for profile in (LOADED, EMPTY):
        for start, goal in pairs(plain, 5, 6):
            for algorithm in ("exact", "astar", "bidirectional", "improved"):
                options = PlanOptions(algorithm=algorithm)  # type: ignore[arg-type]
                try:
                    want = plan(plain, start, goal, profile, options)
                except Unreachable:
                    with pytest.raises(Unreachable):
                        plan(capped, start, goal, profile, options)
                    continue
                _same(plan(capped, start, goal, profile, options), want)
        source = free_cells(plain)[7]
        fp, fc = build_field(plain, source, profile), build_field(capped, source, profile)
        assert np.array_equal(fp.cost, fc.cost)
        lp, lc = build_landmarks(plain, profile, 2), build_landmarks(capped, profile, 2)
        for start, goal in pairs(plain, 6, 4):
            try:
                want = plan_with_landmarks(plain, start, goal, lp, profile)
            except Unreachable:
                continue
            _same(plan_with_landmarks(capped, start, goal, lc, profile), want)


def test_the_version_follows_the_caps() -> None:
    plain = capped_terrain(1, caps=False)
    cap = np.full(plain.shape, np.inf, dtype=np.float32)
    a = plain.replace(speed_cap=cap)
    cap2 = cap.copy()
    cap2[3, 4] = 7.5
    b = plain.replace(speed_cap=cap2)
    assert len({plain.version, a.version, b.version}) == 3
    assert plain.replace(speed_cap=cap2.copy()).version == b.version
    assert plain.replace(speed_cap=None).version == plain.version


def test_the_move_graph_holds_the_padded_inverse_caps() -> None:
    t = capped_terrain(2)
    g = move_graph(t, 0.15)
    assert g.inv_cap is not None and not g.inv_cap.flags.writeable
    inv = g.inv_cap.reshape(t.rows + 2, t.cols + 2)
    assert (inv[0] == 0).all() and (inv[-1] == 0).all()
    assert (inv[:, 0] == 0).all() and (inv[:, -1] == 0).all()
    assert t.speed_cap is not None
    cap = t.speed_cap.astype(np.float64)
    np.testing.assert_array_equal(inv[1:-1, 1:-1], np.where(np.isinf(cap), 0.0, 1.0 / cap))
    plain = move_graph(t.replace(speed_cap=None), 0.15)
    assert g.nbytes == plain.nbytes + g.inv_cap.nbytes


# -- fields: one per level speed with caps, shared without ---------------------------


def test_loaded_and_empty_trucks_share_fields_only_without_caps() -> None:
    capped = with_places(capped_terrain(3))
    plain = capped.replace(speed_cap=None)
    p = capped.locations["p"]
    for t in (capped, plain):
        fs = FieldSet(t.version)
        report = build_fields(t, ["p", "q"], [LOADED, EMPTY], into=fs, threads=1)
        has_caps = t.speed_cap is not None
        assert len(report.built) == (4 if has_caps else 2)
        assert len(field_kinds([LOADED, EMPTY], t)) == (2 if has_caps else 1)
        loaded, empty = fs.get(p, LOADED), fs.get(p, EMPTY)
        assert loaded is not None and empty is not None
        assert (loaded is empty) is not has_caps
        assert loaded.serves(EMPTY, 8) is not has_caps
        assert len(loaded.key) == (5 if has_caps else 4)
        assert loaded.key == field_key(p, LOADED, capped=has_caps)
        assert len(fs.serving(EMPTY)) == 2
        if has_caps:
            assert not np.array_equal(loaded.cost, empty.cost)
            with pytest.raises(InvalidOptions, match="level speed"):
                route_from_field(loaded, t, "q", EMPTY)
            with pytest.raises(InvalidOptions, match="level speed"):
                plan_with_landmarks(t, "m", "q", [loaded], EMPTY)
        else:
            r = route_from_field(loaded, t, "q", EMPTY)
            assert r.eta_s == pytest.approx(r.cost / EMPTY.v0_mps, rel=1e-12)
    assert field_key((1, 1), LOADED) == ((1, 1), 0.15, 0.03, 8)  # today's key, unchanged


def test_answer_uses_only_the_fields_of_the_trucks_level_speed() -> None:
    t = with_places(capped_terrain(3))
    build_fields(t, ["p"], [LOADED], threads=1)
    exact = PlanOptions(algorithm="exact")
    g = oracle(t, EMPTY)
    for start in ("p", "m"):
        r = answer(t, start, "q", EMPTY, exact)  # no field serves the empty truck: a search
        assert r.method == "search"
        want = nx.dijkstra_path_length(g, t.locations[start], t.locations["q"])
        assert r.cost == pytest.approx(want, rel=REL)
    assert answer(t, "q", "p", LOADED, exact).method == "field"
    assert answer(t, "m", "q", LOADED, exact).method == "landmarks"


def test_a_field_set_refuses_fields_that_disagree_about_caps() -> None:
    t = capped_terrain(4)
    f = build_field(t, free_cells(t)[0], LOADED)
    fs = FieldSet(t.version)
    fs.add(f)
    forged = replace(build_field(t.replace(speed_cap=None), f.source, LOADED),
                     terrain_version=t.version)
    with pytest.raises(ValueError, match="capped"):
        fs.add(forged)


# -- worker processes: the caps cross shared memory ---------------------------------------


def test_caps_and_capped_fields_cross_shared_memory() -> None:
    t = with_places(capped_terrain(0))
    graphs = [(0.15, 8), (0.15, 4)]
    f = build_field(t, "q", EMPTY)
    with SharedTerrain.create(t, graphs) as shared, SharedField.create(f) as shared_field:
        assert [a.key for a in shared.spec.arrays] == ["z", "blocked", "speed_cap", "inv_cap"]
        with attach(shared.spec) as at:
            got = at.terrain
            assert got.version == t.version
            assert got.speed_cap is not None and t.speed_cap is not None
            np.testing.assert_array_equal(got.speed_cap, t.speed_cap)
            for grade, conn in graphs:
                mine, want = move_graph(got, grade, conn), MoveGraph.build(t, grade, conn)
                assert mine.inv_cap is not None and not mine.inv_cap.flags.writeable
                np.testing.assert_array_equal(mine.inv_cap, want.inv_cap)
            assert np.shares_memory(move_graph(got, 0.15, 8).inv_cap,
                                    move_graph(got, 0.15, 4).inv_cap)
            for profile in (LOADED, EMPTY):
                _same(plan(got, "p", "q", profile, PlanOptions(algorithm="exact")),
                      plan(t, "p", "q", profile, PlanOptions(algorithm="exact")))
            mm, shared_f = attach_field(shared_field.spec)
            assert shared_f.capped and shared_f.key == f.key
            assert shared_f.serves(EMPTY, 8) and not shared_f.serves(LOADED, 8)
            r = route_from_field(shared_f, got, "p", EMPTY)
            assert r.cost == pytest.approx(route_from_field(f, t, "p").cost, rel=0)
            del shared_f, r, got, mine
            mm.close()
