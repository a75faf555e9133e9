"""Every search against an independent oracle: the cost model re-implemented here in
plain Python (METHOD.md), and networkx Dijkstra on the exported move graph.

The rules below never call :mod:`planner.graph`; they restate METHOD.md:
8 moves (4 optional); ``u -> v`` is legal iff ``v`` is on the grid and free, a
diagonal does not cut a blocked corner, and ``|dz| / L <= grade_limit``; its cost
is ``sqrt(L^2 + dz^2) * (1 + |dz| / L / f)``.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import ndimage

from planner import PlanOptions, PlanResult, Terrain, Unreachable, VehicleProfile, plan
from planner.export import to_networkx

REL = 1e-9
G = 9.81  # the paper's g, restated rather than imported

# -- the independent oracle ---------------------------------------------------


@dataclass(frozen=True)
class Model:
    """What the oracle needs: raw arrays and numbers, no planner objects."""

    z: np.ndarray
    blocked: np.ndarray
    cell_x: float
    cell_y: float
    origin: tuple[float, float]
    grade_limit: float
    f: float
    connectivity: int

    @classmethod
    def of(cls, terrain: Terrain, profile: VehicleProfile, connectivity: int) -> Model:
        return cls(np.array(terrain.z), np.array(terrain.blocked), float(terrain.cell_x),
                   float(terrain.cell_y), tuple(terrain.origin), float(profile.grade_limit),
                   float(profile.rolling_resistance), connectivity)

    @property
    def rows(self) -> int:
        return self.z.shape[0]

    @property
    def cols(self) -> int:
        return self.z.shape[1]

    def offsets(self) -> list[tuple[int, int]]:
        """``(d_col, d_row)`` of the allowed moves."""
        return [(dc, dr) for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                if (dc, dr) != (0, 0) and (self.connectivity == 8 or dc == 0 or dr == 0)]

    def free(self, c: int, r: int) -> bool:
        return 0 <= c < self.cols and 0 <= r < self.rows and not bool(self.blocked[r, c])

    def refusal(self, u: tuple[int, int], v: tuple[int, int]) -> str | None:
        """Why the move ``u -> v`` is illegal, or None if it is legal."""
        (cu, ru), (cv, rv) = u, v
        dc, dr = cv - cu, rv - ru
        if (dc, dr) not in self.offsets():
            return f"{u} -> {v} is not one of the {self.connectivity} moves"
        if not self.free(cu, ru):
            return f"{u} is off the grid or blocked"
        if not self.free(cv, rv):
            return f"{v} is off the grid or blocked"
        if dc and dr and not (self.free(cv, ru) and self.free(cu, rv)):
            return f"{u} -> {v} cuts the corner of a blocked cell"
        if abs(self.dz(u, v)) / self.horizontal(u, v) > self.grade_limit:
            return f"{u} -> {v} is steeper than {self.grade_limit}"
        return None

    def horizontal(self, u: tuple[int, int], v: tuple[int, int]) -> float:
        dc, dr = v[0] - u[0], v[1] - u[1]
        if dr == 0:
            return self.cell_x
        if dc == 0:
            return self.cell_y
        return math.hypot(self.cell_x, self.cell_y)

    def dz(self, u: tuple[int, int], v: tuple[int, int]) -> float:
        return float(self.z[v[1], v[0]]) - float(self.z[u[1], u[0]])

    def step(self, u: tuple[int, int], v: tuple[int, int]) -> tuple[float, float, float]:
        """``(cost, 3-D length, signed grade)`` of a legal move."""
        L = self.horizontal(u, v)
        dz = self.dz(u, v)
        length = math.sqrt(L * L + dz * dz)
        return length * (1.0 + abs(dz) / L / self.f), length, dz / L

    def edges(self) -> dict[tuple[tuple[int, int], tuple[int, int]], tuple[float, float, float]]:
        """Every legal move with its ``step``."""
        out = {}
        for r in range(self.rows):
            for c in range(self.cols):
                for dc, dr in self.offsets():
                    u, v = (c, r), (c + dc, r + dr)
                    if self.refusal(u, v) is None:
                        out[u, v] = self.step(u, v)
        return out

    def grade_refusals(self) -> int:
        """Moves between free cells (corner rule satisfied) refused only for their slope."""
        n = 0
        for r in range(self.rows):
            for c in range(self.cols):
                for dc, dr in self.offsets():
                    u, v = (c, r), (c + dc, r + dr)
                    reason = self.refusal(u, v)
                    n += reason is not None and "steeper" in reason
        return n


def speed(profile: VehicleProfile, grade: float) -> float:
    """Eq. 4-5 restated: ``v0 = min(eta P / (m g f), v_max)``, ``v_i = v0 / (1 + |i| / f)``."""
    mass = profile.empty_mass_kg + (profile.payload_kg if profile.loaded else 0.0)
    v0 = min(profile.efficiency * profile.power_w / (mass * G * profile.rolling_resistance),
             profile.top_speed_mps)
    return v0 / (1.0 + abs(grade) / profile.rolling_resistance)


def check_route(model: Model, result: PlanResult, start: tuple[int, int],
                goal: tuple[int, int], profile: VehicleProfile) -> float:
    """Assert the route is legal and its reported numbers are right; return its cost."""
    cells = [tuple(c) for c in result.cells]
    assert cells[0] == start and cells[-1] == goal, (cells[0], cells[-1])
    assert len(set(cells)) == len(cells), "the route visits a cell twice"
    cost = length = eta = 0.0
    steepest = 0.0
    for u, v in itertools.pairwise(cells):
        reason = model.refusal(u, v)
        assert reason is None, reason
        w, ln, grade = model.step(u, v)
        cost += w
        length += ln
        eta += ln / speed(profile, grade)
        steepest = max(steepest, abs(grade))
    assert math.isclose(result.cost, cost, rel_tol=REL, abs_tol=1e-12), (result.cost, cost)
    assert math.isclose(result.length_m, length, rel_tol=REL, abs_tol=1e-12)
    assert math.isclose(result.eta_s, eta, rel_tol=REL, abs_tol=1e-12)
    assert math.isclose(result.max_grade_pct, steepest * 100, rel_tol=REL, abs_tol=1e-12)
    ox, oy = model.origin
    for (c, r), (x, y, zz) in zip(cells, result.waypoints, strict=True):
        assert math.isclose(x, ox + c * model.cell_x, abs_tol=1e-9)
        assert math.isclose(y, oy + r * model.cell_y, abs_tol=1e-9)
        assert zz == float(model.z[r, c])
    return cost


# -- seeded random terrains ---------------------------------------------------

N_TERRAINS = 60
SEEDS = list(range(N_TERRAINS))


@dataclass(frozen=True)
class Case:
    terrain: Terrain
    profile: VehicleProfile
    connectivity: int
    model: Model


@functools.cache
def case(seed: int) -> Case:
    """A random pit-like terrain whose slopes straddle the grade limit."""
    rng = np.random.default_rng(seed)
    rows, cols = (int(v) for v in rng.integers(8, 41, size=2))
    cell_x = float(rng.choice([1.0, 2.0, 5.0, 3.5]))
    cell_y = cell_x if rng.random() < 0.5 else cell_x * float(rng.choice([0.5, 1.5, 2.0]))
    grade_limit = 0.15 if rng.random() < 0.7 else float(rng.uniform(0.08, 0.25))
    f = float(rng.choice([0.02, 0.03, 0.05]))
    kind = seed % 3
    if kind == 0:  # smooth hills, median orthogonal slope near the limit
        z = ndimage.gaussian_filter(rng.normal(size=(rows, cols)), float(rng.uniform(1, 3)))
        slopes = np.concatenate([np.abs(np.diff(z, axis=1)).ravel() / cell_x,
                                 np.abs(np.diff(z, axis=0)).ravel() / cell_y])
        z *= grade_limit * float(rng.uniform(0.5, 1.3)) / max(float(np.median(slopes)), 1e-12)
    elif kind == 1:  # terraces: orthogonal steps land exactly on the limit or twice it
        z = rng.integers(0, 3, size=(rows, cols)) * grade_limit * min(cell_x, cell_y)
    else:  # a tilted plane near the limit plus noise
        gx, gy = rng.uniform(-1, 1, size=2) * grade_limit
        cc, rr = np.meshgrid(np.arange(cols) * cell_x, np.arange(rows) * cell_y)
        z = gx * cc + gy * rr + rng.normal(scale=0.05 * grade_limit * min(cell_x, cell_y),
                                           size=(rows, cols))
    z = z + float(rng.uniform(-50, 50))
    blocked = rng.random((rows, cols)) < float(rng.choice([0.0, 0.05, 0.15, 0.3]))
    if rng.random() < 0.3:  # a wall with at most one gap
        r = int(rng.integers(1, rows - 1))
        blocked[r, :] = True
        if rng.random() < 0.5:
            blocked[r, int(rng.integers(0, cols))] = False
    connectivity = 4 if rng.random() < 0.25 else 8
    terrain = Terrain(z, blocked=blocked, cell_x=cell_x, cell_y=cell_y,
                      origin=(float(rng.uniform(-1e3, 1e3)), float(rng.uniform(-1e3, 1e3))))
    profile = VehicleProfile(grade_limit=grade_limit, rolling_resistance=f)
    return Case(terrain, profile, connectivity, Model.of(terrain, profile, connectivity))


@functools.cache
def exported(seed: int) -> nx.DiGraph:
    c = case(seed)
    return to_networkx(c.terrain, c.profile, c.connectivity)


def pairs(seed: int) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Random free start/goal pairs, plus one across components when there are several."""
    c = case(seed)
    rng = np.random.default_rng(10_000 + seed)
    rows, cols = np.nonzero(~c.terrain.blocked)
    free = [(int(x), int(y)) for x, y in zip(cols, rows, strict=True)]
    out = [(free[i], free[j]) for i, j in rng.integers(0, len(free), size=(6, 2)) if i != j]
    comps = sorted(nx.weakly_connected_components(exported(seed)), key=min)
    if len(comps) > 1:
        out.append((min(comps[0]), min(comps[-1])))
    return out


CONFIGS: list[tuple[str, float | str | None, str]] = [
    ("exact", None, "eq7"),
    ("astar", 0.0, "eq7"),
    ("astar", 0.0, "elevation"),
    ("astar", 0.5, "elevation"),  # alpha is ignored by the elevation heuristic
    ("astar", 0.5, "eq7"),
    ("astar", 1.0, "eq7"),
    ("astar", "dynamic", "eq7"),
    ("bidirectional", None, "eq7"),
    ("bidirectional", 0.7, "eq7"),
    ("bidirectional", None, "elevation"),
    ("improved", None, "eq7"),
    ("improved", "dynamic", "eq7"),
    ("improved", 0.0, "eq7"),
    ("improved", 0.7, "eq7"),
    ("improved", 1.0, "eq7"),
]


def proves_optimum(algorithm: str, alpha: float | str | None, heuristic: str) -> bool:
    return algorithm == "exact" or (algorithm == "astar"
                                    and (heuristic == "elevation" or alpha in (0, 0.0)))


@pytest.mark.parametrize("seed", SEEDS)
def test_export_matches_independent_rules(seed: int) -> None:
    c = case(seed)
    mine = c.model.edges()
    graph = exported(seed)
    assert set(graph.edges) == set(mine)
    free = {(x, y) for y in range(c.model.rows) for x in range(c.model.cols)
            if not c.model.blocked[y, x]}
    assert set(graph.nodes) == free
    for (u, v), (w, ln, grade) in mine.items():
        data = graph.edges[u, v]
        assert math.isclose(data["weight"], w, rel_tol=1e-12)
        assert math.isclose(data["length_m"], ln, rel_tol=1e-12)
        assert math.isclose(data["grade"], grade, rel_tol=1e-12, abs_tol=1e-15)


CONFIGS_WITH_BALANCE = [(*cfg, "alternate") for cfg in CONFIGS] + [
    (*cfg, "smaller_open") for cfg in CONFIGS if cfg[0] in ("bidirectional", "improved")]


@pytest.mark.parametrize("seed", SEEDS)
def test_every_algorithm_against_dijkstra(seed: int) -> None:
    c = case(seed)
    graph = exported(seed)
    for start, goal in pairs(seed):
        try:
            best = nx.dijkstra_path_length(graph, start, goal, weight="weight")
        except nx.NetworkXNoPath:
            best = None
        for algorithm, alpha, heuristic, balance in CONFIGS_WITH_BALANCE:
            options = PlanOptions(algorithm=algorithm, alpha=alpha,  # type: ignore[arg-type]
                                  heuristic=heuristic,  # type: ignore[arg-type]
                                  connectivity=c.connectivity,  # type: ignore[arg-type]
                                  balance=balance)  # type: ignore[arg-type]
            label = (seed, start, goal, algorithm, alpha, heuristic, balance)
            if best is None:
                with pytest.raises(Unreachable):
                    plan(c.terrain, start, goal, c.profile, options)
                continue
            result = plan(c.terrain, start, goal, c.profile, options)
            cost = check_route(c.model, result, start, goal, c.profile)
            assert cost >= best * (1 - REL) - 1e-9, label
            assert result.optimal is proves_optimum(algorithm, alpha, heuristic), label
            if result.optimal:
                assert math.isclose(result.cost, best, rel_tol=REL), (label, result.cost, best)
            assert result.algorithm == algorithm
            assert result.terrain_version == c.terrain.version


def test_random_terrains_exercise_every_rule() -> None:
    """The seeded terrains are not vacuous: they hit each rule the oracle checks."""
    cases = [case(s) for s in SEEDS]
    assert sum(c.model.grade_refusals() > 0 for c in cases) >= N_TERRAINS // 2
    assert sum(c.model.cell_x != c.model.cell_y for c in cases) >= 10
    assert sum(c.connectivity == 4 for c in cases) >= 5
    assert sum(bool(c.model.blocked.any()) for c in cases) >= N_TERRAINS // 2
    unreachable = 0
    for s in SEEDS:
        graph = exported(s)
        unreachable += any(not nx.has_path(graph, a, b) for a, b in pairs(s))
    assert unreachable >= 10


# -- properties on small grids ------------------------------------------------


@st.composite
def small_terrains(draw: st.DrawFn) -> Terrain:
    rows = draw(st.integers(1, 6))
    cols = draw(st.integers(2, 6))
    cell_x = draw(st.sampled_from([1.0, 2.0, 5.0]))
    cell_y = draw(st.sampled_from([1.0, 2.0, 5.0]))
    zmax = draw(st.sampled_from([0.0, 0.3, 1.0, 3.0]))
    z = draw(hnp.arrays(np.float64, (rows, cols), elements=st.floats(0.0, 1.0)))
    blocked = draw(hnp.arrays(bool, (rows, cols),
                              elements=st.sampled_from([False, False, False, True])))
    return Terrain(z * zmax, blocked=blocked, cell_x=cell_x, cell_y=cell_y)


def free_cell(terrain: Terrain) -> st.SearchStrategy[tuple[int, int]]:
    return st.tuples(st.integers(0, terrain.cols - 1),
                     st.integers(0, terrain.rows - 1)).filter(
        lambda c: not terrain.blocked[c[1], c[0]])


def exact_cost(terrain: Terrain, a: tuple[int, int], b: tuple[int, int],
               connectivity: int = 8) -> float | None:
    try:
        return plan(terrain, a, b, options=PlanOptions(
            algorithm="exact", connectivity=connectivity)).cost  # type: ignore[arg-type]
    except Unreachable:
        return None


PROPERTY = settings(max_examples=200, deadline=None,
                    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])


@PROPERTY
@given(terrain=small_terrains(), conn=st.sampled_from([4, 8]), data=st.data())
def test_exact_cost_is_symmetric(terrain: Terrain, conn: int, data: st.DataObject) -> None:
    assume((~terrain.blocked).sum() >= 2)
    a = data.draw(free_cell(terrain))
    b = data.draw(free_cell(terrain))
    ab, ba = exact_cost(terrain, a, b, conn), exact_cost(terrain, b, a, conn)
    assert (ab is None) == (ba is None)
    if ab is not None and ba is not None:
        assert math.isclose(ab, ba, rel_tol=REL, abs_tol=1e-12)


@PROPERTY
@given(terrain=small_terrains(), conn=st.sampled_from([4, 8]), data=st.data())
def test_exact_cost_triangle_inequality(terrain: Terrain, conn: int,
                                        data: st.DataObject) -> None:
    assume((~terrain.blocked).sum() >= 2)
    a, b, c = (data.draw(free_cell(terrain)) for _ in range(3))
    ab, bc, ac = (exact_cost(terrain, a, b, conn), exact_cost(terrain, b, c, conn),
                  exact_cost(terrain, a, c, conn))
    if ab is not None and bc is not None:
        assert ac is not None
        assert ac <= (ab + bc) * (1 + REL) + 1e-12


@PROPERTY
@given(terrain=small_terrains(), data=st.data(),
       algorithm=st.sampled_from(["exact", "astar", "bidirectional", "improved"]),
       loaded=st.booleans())
def test_eta_times_v0_is_cost_and_length_below_cost(terrain: Terrain, data: st.DataObject,
                                                    algorithm: str, loaded: bool) -> None:
    assume((~terrain.blocked).sum() >= 1)
    a = data.draw(free_cell(terrain))
    b = data.draw(free_cell(terrain))
    profile = VehicleProfile() if loaded else VehicleProfile().empty()
    try:
        r = plan(terrain, a, b, profile,
                 PlanOptions(algorithm=algorithm))  # type: ignore[arg-type]
    except Unreachable:
        return
    assert math.isclose(r.eta_s * profile.v0_mps, r.cost, rel_tol=REL, abs_tol=1e-12)
    assert r.length_m <= r.cost * (1 + 1e-12)
    assert r.profile == profile.name
