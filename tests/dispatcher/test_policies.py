"""Dispatch policies as pure functions: hand-computed answers, an exact LP oracle, bad inputs.

Oracles: each policy's answer worked out by hand on a view built so that the
policies disagree; the production plan against hand-solved LPs (fleet-, shovel-
and destination-bound), against every vertex of the same polytope (numpy, no
LP solver) and against a grid search over flows; the stage-2 rule against the
plan's split over a sequence of freed trucks. No threads, no bus.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dispatcher.policies import (
    POLICIES,
    BadView,
    Choice,
    DestinationView,
    FleetView,
    FreeTruck,
    NoPlan,
    PolicyError,
    ShovelView,
    UnknownPolicy,
    choose,
    choose_destination,
    group_sizes,
    neediest,
    solve_plan,
)

NOW = 1000.0
REACTIVE = [p for p in POLICIES if p != "plan"]


def both(travel: dict[tuple[str, str], float], a: str, b: str, seconds: float) -> None:
    travel[a, b] = travel[b, a] = seconds


def fleet(shovels: list[ShovelView], dests: list[DestinationView],
          travel: dict[tuple[str, str], float], *, trucks: int = 10,
          now: float = NOW, payload: float = 100.0) -> FleetView:
    return FleetView(now, {s.name: s for s in shovels}, {d.name: d for d in dests}, travel,
                     payload_t=payload, trucks=trucks)


# -- the reactive policies ------------------------------------------------------------------
def four_shovels() -> FleetView:
    """A truck at dump W; each reactive policy picks a different shovel (worked in the test)."""
    shovels = [
        ShovelView("A", 120.0, queue=4, free_at_s=NOW + 480.0, destinations=("W",)),
        ShovelView("B", 120.0, coming=2, free_at_s=0.0, destinations=("W",)),
        ShovelView("C", 120.0, queue=1, free_at_s=NOW + 120.0, destinations=("W",)),
        ShovelView("D", 30.0, queue=2, free_at_s=NOW + 60.0, destinations=("W",)),
    ]
    travel: dict[tuple[str, str], float] = {}
    for name, seconds in (("A", 100.0), ("B", 300.0), ("C", 500.0), ("D", 900.0)):
        both(travel, "W", name, seconds)
    return fleet(shovels, [DestinationView("W", 60.0)], travel, trucks=7)


def test_each_reactive_policy_picks_its_own_shovel() -> None:
    view = four_shovels()
    truck = FreeTruck("t1", at="W", index=0)
    picks = {p: choose(p, truck, view).shovel for p in REACTIVE}
    # nearest: travel A 100 < B 300 < C 500 < D 900
    # shortest-queue: coming + queue = A 4, B 2, C 1, D 2
    # shortest-trip: max(arrival, ready) + load, ready = max(free_at, now) + coming * load_s,
    #   relative to now: A max(100, 480) + 120 = 600, B max(300, 240) + 120 = 420,
    #   C max(500, 120) + 120 = 620, D max(900, 60) + 30 = 930
    # sptf: coming * load_s + wait = A 480, B 240, C 120, D 60
    # fixed-group: productivity 3000, 3000, 3000, 12000 t/h of 7 trucks: 1, 1, 1, 4; index 0: A
    assert picks == {"nearest": "A", "shortest-queue": "C", "shortest-trip": "B", "sptf": "D",
                     "fixed-group": "A"}
    assert choose("fixed-group", FreeTruck("t7", at="W", index=6), view).shovel == "D"


def test_the_order_of_the_mappings_changes_no_decision() -> None:
    view = four_shovels()
    truck = FreeTruck("t1", at="W", index=3)
    want = {p: choose(p, truck, view) for p in REACTIVE}
    for order in itertools.permutations(view.shovels):
        again = FleetView(view.now_s, {n: view.shovels[n] for n in order}, view.destinations,
                          view.travel_s, payload_t=view.payload_t, trucks=view.trucks)
        assert {p: choose(p, truck, again) for p in REACTIVE} == want


def test_ties_go_to_the_first_name() -> None:
    shovels = [ShovelView(n, 120.0, destinations=("W2", "W1")) for n in ("B", "A")]
    travel: dict[tuple[str, str], float] = {}
    for s, d in itertools.product(("A", "B"), ("W1", "W2")):
        both(travel, s, d, 200.0)
    view = fleet(shovels, [DestinationView("W2", 60.0), DestinationView("W1", 60.0)], travel,
                 trucks=2)
    for p in REACTIVE:
        assert choose(p, FreeTruck("t", at="W1", index=0), view) == Choice("A", "W1"), p


def destinations_view(*, w1_free_at_s: float) -> FleetView:
    """Shovel S may send to W1 (near, busy) or W2 (far, idle); the truck is at the park."""
    shovel = ShovelView("S", 600.0, destinations=("W1", "W2"))
    w1 = DestinationView("W1", 60.0, queue=3, free_at_s=w1_free_at_s)
    w2 = DestinationView("W2", 60.0)
    travel = {("park", "S"): 300.0}
    both(travel, "S", "W1", 100.0)
    both(travel, "S", "W2", 500.0)
    return fleet([shovel], [w1, w2], travel)


def test_destination_rules_by_hand() -> None:
    view = destinations_view(w1_free_at_s=NOW + 180.0)
    got = {p: choose_destination(p, "S", view) for p in REACTIVE}
    # nearest, fixed-group: W1 100 s < W2 500 s; shortest-queue: W1 3 > W2 0;
    # shortest-trip (leaving now): W1 max(100, 180) + 60 = 240 < W2 500 + 60 = 560;
    # sptf: W1 waits 180 s > W2 0 s
    assert got == {"nearest": "W1", "fixed-group": "W1", "shortest-queue": "W2",
                   "shortest-trip": "W1", "sptf": "W2"}


def test_shortest_trip_chooses_the_destination_for_when_the_truck_leaves_the_shovel() -> None:
    view = destinations_view(w1_free_at_s=NOW + 1000.0)
    # leaving now: W1 max(100, 1000) + 60 = 1060 > W2 500 + 60 = 560
    assert choose_destination("shortest-trip", "S", view) == "W2"
    # freed at the park: at S after 300 s, loaded at 900; then W1 max(1000, 1000) + 60 = 1060
    # < W2 900 + 500 + 60 = 1460
    assert choose("shortest-trip", FreeTruck("t", at="park", index=0), view) == Choice("S", "W1")
    assert choose_destination("shortest-trip", "S", view, depart_s=NOW + 900.0) == "W1"


def test_material_goes_only_where_it_may() -> None:
    ore = ShovelView("ore", 120.0, destinations=("crusher",))
    travel: dict[tuple[str, str], float] = {}
    both(travel, "ore", "crusher", 900.0)
    both(travel, "ore", "waste-dump", 60.0)  # nearer, idle, but not for ore
    view = fleet([ore], [DestinationView("crusher", 60.0, queue=5, free_at_s=NOW + 300.0),
                         DestinationView("waste-dump", 60.0)], travel)
    for p in REACTIVE:
        assert choose(p, FreeTruck("t", at="crusher", index=0), view).destination == "crusher"


# -- fixed groups -----------------------------------------------------------------------------
def equal_shovels(names: str, trucks: int, load_s: dict[str, float] | None = None,
                  dig: dict[str, float] | None = None) -> FleetView:
    load_s, dig = load_s or {}, dig or {}
    shovels = [ShovelView(n, load_s.get(n, 120.0), destinations=("W",), dig_rate_tph=dig.get(n))
               for n in names]
    travel: dict[tuple[str, str], float] = {}
    for n in names:
        both(travel, n, "W", 100.0)
    return fleet(shovels, [DestinationView("W", 60.0)], travel, trucks=trucks)


@pytest.mark.parametrize(("names", "trucks", "load_s", "dig", "want"), [
    # shares 4/3 each: whole parts 1, 1, 1; the one left goes to the first name
    # (openmines' first fit, filling while below the share, gives 2, 2, 0)
    ("ABC", 4, None, None, {"A": 2, "B": 1, "C": 1}),
    # 60 s vs 120 s: 6000 and 3000 t/h; shares 14/3 and 7/3: 4 + 1 (fraction 2/3 > 1/3), 2
    ("AB", 7, {"A": 60.0}, None, {"A": 5, "B": 2}),
    # A loads 6000 t/h but digs 1000: 1000 vs 3000 t/h of 8 trucks: 2, 6
    ("AB", 8, {"A": 60.0}, {"A": 1000.0}, {"A": 2, "B": 6}),
    # a closed face gets no trucks
    ("AB", 3, None, {"B": 0.0}, {"A": 3, "B": 0}),
])
def test_group_sizes_by_hand(names, trucks, load_s, dig, want) -> None:
    view = equal_shovels(names, trucks, load_s, dig)
    assert group_sizes(view) == want
    groups = [choose("fixed-group", FreeTruck(f"t{i}", at="W", index=i), view).shovel
              for i in range(trucks)]
    assert groups == [n for n in sorted(want) for _ in range(want[n])]  # in fleet order


def test_a_fixed_group_ignores_the_queues() -> None:
    view = equal_shovels("AB", 2)
    busy = dict(view.shovels)
    busy["A"] = ShovelView("A", 120.0, queue=9, free_at_s=NOW + 1080.0, destinations=("W",))
    view = FleetView(NOW, busy, view.destinations, view.travel_s, payload_t=100.0, trucks=2)
    assert choose("fixed-group", FreeTruck("t0", at="W", index=0), view).shovel == "A"
    assert choose("shortest-queue", FreeTruck("t0", at="W", index=0), view).shovel == "B"


# -- stage 1: the production plan --------------------------------------------------------------
def two_pits(trucks: int, crusher_tph: float | None = None) -> FleetView:
    """Ore from A (120 s a load) to the crusher C, waste from B (180 s) to the dump W."""
    shovels = [ShovelView("A", 120.0, destinations=("C",)),
               ShovelView("B", 180.0, destinations=("W",))]
    dests = [DestinationView("C", 60.0, capacity_tph=crusher_tph), DestinationView("W", 60.0)]
    travel = {("park", "A"): 100.0, ("park", "B"): 100.0}
    both(travel, "A", "C", 600.0)  # cycle 600 + 120 + 600 + 60 = 1380 s
    both(travel, "B", "W", 300.0)  # cycle 300 + 180 + 300 + 60 = 840 s
    return fleet(shovels, dests, travel, trucks=trucks)


def test_a_fleet_bound_plan_by_hand() -> None:
    # B yields 3600/840 loads a truck-hour, A 3600/1380: B first, to its 20 loads/h
    # (4 2/3 trucks); the 1/3 truck left gives A 1200/1380 loads/h
    plan = solve_plan(two_pits(trucks=5))
    assert plan.loads_per_h["B", "W"] == pytest.approx(20.0)
    assert plan.loads_per_h["A", "C"] == pytest.approx(1200.0 / 1380.0)
    assert plan.tph == pytest.approx(100.0 * (20.0 + 1200.0 / 1380.0))
    assert plan.shovel_tph == pytest.approx({"A": 100.0 * 1200.0 / 1380.0, "B": 2000.0})
    assert plan.trucks_needed == pytest.approx(5.0)
    assert plan.cycle_s == {("A", "C"): 1380.0, ("B", "W"): 840.0}
    assert plan.limited_by == ("shovels", "fleet")
    gains = {(b.kind, b.name, b.limit): b.gain_tph for b in plan.binding}
    # one truck more goes to A: 3600/1380 loads/h of 100 t; B loading an hour more an hour
    # (20 loads/h more) takes 20 * 840/1380 loads/h of A's trucks
    assert gains == pytest.approx({("fleet", "", "trucks"): 100.0 * 3600.0 / 1380.0,
                                   ("shovel", "B", "loading"): 2000.0 * (1 - 840.0 / 1380.0)})


def test_a_shovel_bound_plan_by_hand() -> None:
    plan = solve_plan(two_pits(trucks=30))
    assert plan.loads_per_h == pytest.approx({("A", "C"): 30.0, ("B", "W"): 20.0})
    assert plan.tph == pytest.approx(5000.0)
    assert plan.trucks_needed == pytest.approx(30 * 1380 / 3600 + 20 * 840 / 3600)
    assert plan.limited_by == ("shovels",)
    # an hour more of loading an hour: A 30 loads of 100 t, B 20
    assert {(b.name, b.limit): b.gain_tph for b in plan.binding} == pytest.approx(
        {("A", "loading"): 3000.0, ("B", "loading"): 2000.0})


def test_a_crusher_bound_plan_by_hand() -> None:
    plan = solve_plan(two_pits(trucks=30, crusher_tph=1000.0))
    assert plan.loads_per_h == pytest.approx({("A", "C"): 10.0, ("B", "W"): 20.0})
    assert plan.shovel_tph == pytest.approx({"A": 1000.0, "B": 2000.0})
    assert plan.destination_tph == pytest.approx({"C": 1000.0, "W": 2000.0})
    assert plan.limited_by == ("shovels", "destinations")
    assert {(b.kind, b.name, b.limit) for b in plan.binding} == {
        ("shovel", "B", "loading"), ("destination", "C", "capacity")}


def full_mesh(loads: tuple[float, float], dumps: tuple[float, float],
              trips: tuple[float, float, float, float], trucks: int,
              dig: tuple[float | None, float | None] = (None, None),
              caps: tuple[float | None, float | None] = (None, None)) -> FleetView:
    """2 shovels, 2 destinations, every path allowed; ``trips``: A-C, A-W, B-C, B-W (both ways)."""
    shovels = [ShovelView(n, t, destinations=("C", "W"), dig_rate_tph=g)
               for n, t, g in zip("AB", loads, dig, strict=True)]
    dests = [DestinationView(n, t, capacity_tph=c) for n, t, c in zip("CW", dumps, caps,
                                                                      strict=True)]
    travel: dict[tuple[str, str], float] = {}
    for (s, d), seconds in zip(itertools.product("AB", "CW"), trips, strict=True):
        both(travel, s, d, seconds)
    return fleet(shovels, dests, travel, trucks=trucks)


def lp_rows(view: FleetView) -> tuple[list[tuple[str, str]], np.ndarray, np.ndarray]:
    """The LP's constraints, written again from docs/POLICIES.md: A f <= b."""
    paths = [(s, d) for s in sorted(view.shovels) for d in view.shovels[s].destinations]
    pay = view.payload_t
    rows, rhs = [], []
    for name, sv in view.shovels.items():
        rows.append([sv.load_s / 3600 if s == name else 0.0 for s, _ in paths])
        rhs.append(1.0)
        if sv.dig_rate_tph is not None:
            rows.append([pay if s == name else 0.0 for s, _ in paths])
            rhs.append(sv.dig_rate_tph)
    for name, dv in view.destinations.items():
        rows.append([dv.dump_s / 3600 if d == name else 0.0 for _, d in paths])
        rhs.append(1.0)
        if dv.capacity_tph is not None:
            rows.append([pay if d == name else 0.0 for _, d in paths])
            rhs.append(dv.capacity_tph)
    rows.append([(view.trip_s(d, s) + view.shovels[s].load_s + view.trip_s(s, d)
                  + view.destinations[d].dump_s) / 3600 for s, d in paths])
    rhs.append(float(view.trucks))
    return paths, np.array(rows), np.array(rhs)


def best_vertex_tph(view: FleetView) -> float:
    """The LP's optimum by brute force: every vertex of {A f <= b, f >= 0}, no solver."""
    paths, a, b = lp_rows(view)
    n = len(paths)
    a_all = np.vstack([a, -np.eye(n)])
    b_all = np.concatenate([b, np.zeros(n)])
    best = 0.0
    for active in itertools.combinations(range(len(b_all)), n):
        m = a_all[list(active)]
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        f = np.linalg.solve(m, b_all[list(active)])
        if np.all(a_all @ f <= b_all + 1e-9 * (1 + np.abs(b_all))):
            best = max(best, float(f.sum()) * view.payload_t)
    return best


def assert_within_the_constraints(view: FleetView, flows: dict[tuple[str, str], float]) -> None:
    paths, a, b = lp_rows(view)
    f = np.array([flows[p] for p in paths])
    assert np.all(f >= 0)
    assert np.all(a @ f <= b * (1 + 1e-7) + 1e-9)


times = st.floats(60.0, 1200.0)
service = st.floats(30.0, 300.0)
caps = st.one_of(st.none(), st.just(0.0), st.floats(1.0, 5000.0))


@settings(max_examples=40, deadline=None)
@given(loads=st.tuples(service, service), dumps=st.tuples(service, service),
       trips=st.tuples(times, times, times, times), trucks=st.integers(1, 40),
       dig=st.tuples(caps, caps), cap=st.tuples(caps, caps))
def test_the_plan_is_the_best_vertex(loads, dumps, trips, trucks, dig, cap) -> None:
    view = full_mesh(loads, dumps, trips, trucks, dig, cap)
    best = best_vertex_tph(view)
    if best <= 1e-6:
        with pytest.raises(NoPlan):
            solve_plan(view)
        return
    plan = solve_plan(view)
    assert plan.tph == pytest.approx(best, rel=1e-6)
    assert_within_the_constraints(view, dict(plan.loads_per_h))
    assert sum(plan.shovel_tph.values()) == pytest.approx(plan.tph)
    assert sum(plan.destination_tph.values()) == pytest.approx(plan.tph)
    assert plan.trucks_needed <= trucks * (1 + 1e-7)
    assert plan.binding  # something always limits a bounded LP


def test_no_flows_on_a_grid_beat_the_plan() -> None:
    view = full_mesh(loads=(180.0, 240.0), dumps=(120.0, 90.0),
                     trips=(300.0, 600.0, 900.0, 200.0), trucks=6, caps=(1500.0, None))
    plan = solve_plan(view)
    paths, a, b = lp_rows(view)
    step = 0.5
    axes = [np.arange(0.0, 3600.0 / view.shovels[s].load_s + step, step) for s, _ in paths]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(paths))
    feasible = np.all(grid @ a.T <= b + 1e-9, axis=1)
    best = float(grid[feasible].sum(axis=1).max()) * view.payload_t
    # the plan is at least as good as any grid point, and the grid point below the
    # plan's flows (each rounded down: still feasible) is at most one step a path short
    assert best <= plan.tph + 1e-6
    assert plan.tph - best <= view.payload_t * step * len(paths)


def test_a_plan_that_moves_nothing_is_an_error() -> None:
    view = equal_shovels("AB", 3, dig={"A": 0.0, "B": 0.0})
    with pytest.raises(NoPlan, match="moves nothing") as err:
        solve_plan(view)
    assert err.value.reason == "no_plan"


# -- stage 2: the neediest path ----------------------------------------------------------------
def two_to_one() -> FleetView:
    """A loads 30 an hour, B 15 (shovel-bound): a 2:1 plan; both 100 s from the dump."""
    return equal_shovels("AB", 50, load_s={"A": 120.0, "B": 240.0})


@pytest.mark.parametrize("every_s", [80.0, 40.0, 160.0])  # the plan's 45 an hour, twice, half
def test_the_neediest_rule_keeps_the_plans_split(every_s: float) -> None:
    base = two_to_one()
    plan = solve_plan(base)
    assert plan.loads_per_h == pytest.approx({("A", "W"): 30.0, ("B", "W"): 15.0})
    sent = {("A", "W"): 0, ("B", "W"): 0}
    for k in range(90):
        view = FleetView(k * every_s, base.shovels, base.destinations, base.travel_s,
                         payload_t=100.0, trucks=50)
        choice = choose("plan", FreeTruck(f"t{k % 50}", at="W", index=k % 50), view,
                        plan=plan, sent=sent, since_s=0.0)
        assert choice == neediest(plan, FreeTruck("x", at="W", index=0), view, sent, 0.0)
        sent[choice.shovel, choice.destination] += 1
        assert abs(sent["A", "W"] - 2 * (k + 1) / 3) <= 1.0, (k, sent)


def test_the_neediest_rule_by_hand() -> None:
    plan = solve_plan(two_to_one())
    view = two_to_one()  # now 1000 s, at W: both shovels reached at 1100 s
    # A's next (10th) load is due at 10 * 120 = 1200 s, B's (4th) at 4 * 240 = 960 s: B is late
    truck = FreeTruck("t", at="W", index=0)
    assert neediest(plan, truck, view, {("A", "W"): 9, ("B", "W"): 3}, 0.0) == Choice("B", "W")
    # A's 8th due at 960 s, B's 4th at 960 s: a tie, to the first name
    assert neediest(plan, truck, view, {("A", "W"): 7, ("B", "W"): 3}, 0.0) == Choice("A", "W")


def test_a_path_the_plan_leaves_empty_is_never_taken() -> None:
    shovels = [ShovelView("A", 120.0, destinations=("C", "W"))]
    travel: dict[tuple[str, str], float] = {}
    both(travel, "A", "C", 60.0)
    both(travel, "A", "W", 600.0)
    view = fleet(shovels, [DestinationView("C", 60.0, capacity_tph=0.0),
                           DestinationView("W", 60.0)], travel, trucks=20)
    plan = solve_plan(view)
    assert plan.loads_per_h["A", "C"] == 0.0
    many = {("A", "W"): 10_000}
    assert neediest(plan, FreeTruck("t", at="W", index=0), view, many, 0.0) == Choice("A", "W")


# -- bad inputs -------------------------------------------------------------------------------
def test_an_unknown_policy_names_the_known_ones() -> None:
    with pytest.raises(UnknownPolicy, match="known: nearest, fixed-group, shortest-queue, "
                                            "shortest-trip, sptf, plan") as err:
        choose("fifo", FreeTruck("t", at="W", index=0), four_shovels())
    assert isinstance(err.value, ValueError) and err.value.reason == "unknown_policy"


def test_bad_choices_raise() -> None:
    view = four_shovels()
    with pytest.raises(BadView, match="from 'moon' to 'A'"):
        choose("nearest", FreeTruck("t", at="moon", index=0), view)
    with pytest.raises(BadView, match="outside a fleet of 7"):
        choose("fixed-group", FreeTruck("t", at="W", index=7), view)
    with pytest.raises(BadView, match="needs plan="):
        choose("plan", FreeTruck("t", at="W", index=0), view)
    with pytest.raises(PolicyError, match="use choose"):
        choose_destination("plan", "A", view)
    with pytest.raises(BadView, match="unknown shovel 'Z'"):
        choose_destination("nearest", "Z", view)


def test_bad_plan_inputs_raise() -> None:
    view = two_to_one()
    plan = solve_plan(view)
    truck = FreeTruck("t", at="W", index=0)
    with pytest.raises(BadView, match="not a path of the plan"):
        neediest(plan, truck, view, {("A", "C"): 1}, 0.0)
    with pytest.raises(BadView, match="integer >= 0"):
        neediest(plan, truck, view, {("A", "W"): -1}, 0.0)
    with pytest.raises(BadView, match="since_s"):
        neediest(plan, truck, view, {}, NOW + 1.0)
    with pytest.raises(BadView, match="not in the view"):
        neediest(solve_plan(two_pits(5)), truck, view, {}, 0.0)


def test_a_travel_function_that_does_not_know_a_place_raises() -> None:
    def travel(a: str, b: str) -> float:
        return {("park", "A"): 100.0, ("A", "W"): 300.0}[a, b]

    view = FleetView(NOW, {"A": ShovelView("A", 120.0, destinations=("W",))},
                     {"W": DestinationView("W", 60.0)}, travel, payload_t=100.0, trucks=1)
    assert choose("nearest", FreeTruck("t", at="park", index=0), view) == Choice("A", "W")
    with pytest.raises(BadView, match="from 'W' to 'A'"):  # the plan's empty return
        solve_plan(view)


@pytest.mark.parametrize(("build", "match"), [
    (lambda: ShovelView("A", -5.0, destinations=("W",)), "load_s must be"),
    (lambda: ShovelView("A", 120.0, destinations=()), "no allowed destination"),
    (lambda: ShovelView("A", 120.0, destinations=("W", "W")), "twice"),
    (lambda: ShovelView("A", 120.0, queue=-1, destinations=("W",)), "queue must be"),
    (lambda: ShovelView("A", 120.0, free_at_s=math.nan, destinations=("W",)), "free_at_s"),
    (lambda: ShovelView("A", 120.0, dig_rate_tph=-1.0, destinations=("W",)), "dig_rate_tph"),
    (lambda: DestinationView("W", 0.0), "dump_s must be a finite number > 0"),
    (lambda: FreeTruck("t", at="", index=0), "nowhere"),
    (lambda: FreeTruck("t", at="W", index=-1), "index"),
    (lambda: fleet([ShovelView("A", 120.0, destinations=("X",))], [DestinationView("W", 60.0)],
                   {}), r"unknown destinations \['X'\]"),
    (lambda: fleet([ShovelView("A", 120.0, destinations=("W",))], [DestinationView("W", 60.0)],
                   {("A", "W"): 10.0}), "from 'W' to 'A'"),
    (lambda: fleet([ShovelView("A", 120.0, destinations=("W",))], [DestinationView("W", 60.0)],
                   {("A", "W"): 10.0, ("W", "A"): -3.0}), "travel_s"),
    (lambda: fleet([ShovelView("W", 120.0, destinations=("W",))], [DestinationView("W", 60.0)],
                   {}), "both a shovel and a destination"),
    (lambda: FleetView(NOW, {"A": ShovelView("B", 120.0, destinations=("W",))},
                       {"W": DestinationView("W", 60.0)}, {}, payload_t=100.0, trucks=1),
     r"shovels\['A'\] holds 'B'"),
    (lambda: equal_shovels("A", 0), "at least one truck"),
    (lambda: FleetView(-1.0, {}, {}, {}, payload_t=100.0, trucks=1), "now_s"),
])
def test_bad_views_raise(build, match) -> None:
    with pytest.raises(BadView, match=match) as err:
        build()
    assert isinstance(err.value, ValueError) and err.value.reason == "bad_view"


def test_a_view_is_read_only_and_a_copy() -> None:
    shovels = {"A": ShovelView("A", 120.0, destinations=("W",))}
    travel = {("A", "W"): 10.0, ("W", "A"): 10.0}
    view = FleetView(NOW, shovels, {"W": DestinationView("W", 60.0)}, travel,
                     payload_t=100.0, trucks=1)
    shovels["B"] = ShovelView("B", 1.0, destinations=("W",))
    travel["W", "A"] = 1e6
    assert list(view.shovels) == ["A"] and view.trip_s("W", "A") == 10.0
    with pytest.raises(TypeError):
        view.shovels["C"] = shovels["B"]  # type: ignore[index]


def test_a_policy_error_is_a_bad_request_on_the_wire() -> None:
    """The policies' errors are a branch of the dispatcher's one error tree."""
    from dispatcher.errors import to_error
    from dispatcher.protocol import ErrorCode

    err = to_error(UnknownPolicy("no policy 'x'", field="policy"))
    assert err.code == ErrorCode.BAD_REQUEST and err.field == "policy"
    assert "no policy 'x'" in err.message
