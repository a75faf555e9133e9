"""The route cache: keys, LRU order, counters, and invalidation against a brute-force check."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from dispatcher.protocol import TerrainUpdate
from dispatcher.route_cache import BYTES_PER_CELL, CacheKey, RouteCache
from dispatcher.terrain_edit import apply_update
from planner import PlanOptions, PlanResult, Terrain, VehicleProfile, plan
from planner.synthetic import builtin_terrain


def fake_result(cells: list[tuple[int, int]], version: str = "v1") -> PlanResult:
    """A PlanResult with the given cells (the cache reads only the cells)."""
    return PlanResult(path=np.array(cells, dtype=np.int64).reshape(-1, 2),
                      points=np.array([(float(c), float(r), 0.0) for c, r in cells]).reshape(-1, 3),
                      length_m=float(len(cells)), cost=float(len(cells)), eta_s=1.0,
                      max_grade_pct=0.0, nodes_expanded=len(cells), plan_ms=0.1,
                      algorithm="astar", optimal=True, alpha=0.0, heuristic="eq7",
                      terrain_version=version)


def key(i: int, version: str = "v1") -> CacheKey:
    return RouteCache.key(version, (i, 0), (0, i), "loaded", PlanOptions())


def random_walk(rng: np.random.Generator, shape: tuple[int, int], n: int) -> list[tuple[int, int]]:
    rows, cols = shape
    c, r = int(rng.integers(cols)), int(rng.integers(rows))
    out = [(c, r)]
    for _ in range(n - 1):
        dc, dr = rng.integers(-1, 2, size=2)
        c, r = min(max(c + int(dc), 0), cols - 1), min(max(r + int(dr), 0), rows - 1)
        out.append((c, r))
    return out


# -- keys -----------------------------------------------------------------------------------
def test_key_counts_what_changes_the_route() -> None:
    base = RouteCache.key("v", (1, 2), (3, 4), "loaded", PlanOptions())
    # equivalent options share a key: improved's default alpha is dynamic; budgets do not count
    assert base == RouteCache.key("v", (1, 2), (3, 4), "loaded", PlanOptions(alpha="dynamic"))
    assert base == RouteCache.key("v", (1, 2), (3, 4), "loaded",
                                  PlanOptions(max_expansions=10, max_time_s=0.1))
    assert base == RouteCache.key("v", np.array([1, 2]), (3, 4), "loaded",  # type: ignore[arg-type]
                                  PlanOptions())
    others = [RouteCache.key("w", (1, 2), (3, 4), "loaded", PlanOptions()),
              RouteCache.key("v", (2, 1), (3, 4), "loaded", PlanOptions()),
              RouteCache.key("v", (1, 2), (4, 3), "loaded", PlanOptions()),
              RouteCache.key("v", (1, 2), (3, 4), "empty", PlanOptions()),
              RouteCache.key("v", (1, 2), (3, 4), "loaded", PlanOptions(algorithm="astar")),
              RouteCache.key("v", (1, 2), (3, 4), "loaded", PlanOptions(alpha=0.5)),
              RouteCache.key("v", (1, 2), (3, 4), "loaded", PlanOptions(connectivity=4)),
              RouteCache.key("v", (1, 2), (3, 4), "loaded", PlanOptions(heuristic="elevation")),
              RouteCache.key("v", (1, 2), (3, 4), "loaded", PlanOptions(balance="smaller_open")),
              RouteCache.key("v", (1, 2), (3, 4), VehicleProfile(), PlanOptions())]
    assert len({base, *others}) == len(others) + 1
    # the elevation heuristic ignores alpha, so alpha does not split its entries
    assert (RouteCache.key("v", (0, 0), (1, 1), "p", PlanOptions(heuristic="elevation"))
            == RouteCache.key("v", (0, 0), (1, 1), "p",
                              PlanOptions(heuristic="elevation", alpha=0.7)))
    # a profile object keys by all its parameters
    heavy = replace(VehicleProfile(), payload_kg=300_000.0)
    assert (RouteCache.key("v", (0, 0), (1, 1), heavy, PlanOptions())
            != RouteCache.key("v", (0, 0), (1, 1), VehicleProfile(), PlanOptions()))


# -- lookups -----------------------------------------------------------------------------------
def test_get_put_with_real_plans_and_counters() -> None:
    t = Terrain(np.zeros((10, 10)), locations={"a": (0, 0), "b": (9, 9)})
    cache = RouteCache(8)
    k = RouteCache.key(t.version, (0, 0), (9, 9), "loaded", PlanOptions())
    assert cache.get(k) is None
    r = plan(t, (0, 0), (9, 9))
    cache.put(k, r)
    assert cache.get(k) is r and cache.get(k) is r
    assert (cache.hits, cache.misses, len(cache)) == (2, 1, 1)
    assert k in cache
    cache.put(k, r)  # replacing keeps one entry
    assert len(cache) == 1


def test_lru_eviction_order() -> None:
    cache = RouteCache(3)
    for i in range(3):
        cache.put(key(i), fake_result([(i, 0)]))
    assert cache.get(key(0)) is not None  # 0 is now the most recent; 1 the least
    cache.put(key(3), fake_result([(3, 0)]))
    assert key(1) not in cache
    assert all(key(i) in cache for i in (0, 2, 3))
    cache.put(key(2), fake_result([(2, 1)]))  # re-put refreshes 2; 0 is now the least recent
    cache.put(key(4), fake_result([(4, 0)]))
    assert key(0) not in cache
    assert sorted(k.start[0] for k in [key(i) for i in range(5)] if k in cache) == [2, 3, 4]
    assert len(cache) == 3 and cache.evictions == 2
    # evicted entries leave the index: invalidating their cells drops nothing
    changed = np.zeros((5, 5), bool)
    changed[0, 0] = changed[0, 1] = True
    assert cache.drop_crossing(changed) == 0


def test_zero_entries_disables_the_cache() -> None:
    cache = RouteCache(0)
    cache.put(key(1), fake_result([(1, 0)]))
    assert len(cache) == 0 and cache.get(key(1)) is None and cache.misses == 1
    with pytest.raises(ValueError):
        RouteCache(-1)
    with pytest.raises(ValueError):
        RouteCache(5, tile=0)


# -- invalidation -------------------------------------------------------------------------------
@pytest.mark.parametrize("tile", [1, 5, 16, 64])
def test_drop_crossing_matches_brute_force(tile: int) -> None:
    rng = np.random.default_rng(1234 + tile)
    shape = (50, 70)
    for _ in range(20):
        cache = RouteCache(500, tile=tile)
        routes: dict[CacheKey, list[tuple[int, int]]] = {}
        for i in range(int(rng.integers(20, 120))):
            cells = random_walk(rng, shape, int(rng.integers(1, 60)))
            k = key(i, version=str(rng.integers(3)))
            routes[k] = cells
            cache.put(k, fake_result(cells))
        changed = np.zeros(shape, bool)
        n = int(rng.integers(0, 12))
        changed[rng.integers(shape[0], size=n), rng.integers(shape[1], size=n)] = True
        expected_dropped = {k for k, cells in routes.items() if any(changed[r, c]
                                                                   for c, r in cells)}
        assert cache.drop_crossing(changed) == len(expected_dropped)
        assert len(cache) == len(routes) - len(expected_dropped)
        for k in routes:
            assert (k in cache) == (k not in expected_dropped)


def test_drop_crossing_for_one_version_only() -> None:
    cache = RouteCache(10)
    cache.put(key(1, "old"), fake_result([(1, 1), (2, 2)]))
    cache.put(key(1, "new"), fake_result([(1, 1), (2, 2)]))
    cache.put(key(2, "new"), fake_result([(5, 5)]))
    changed = np.zeros((8, 8), bool)
    changed[2, 2] = True
    assert cache.drop_crossing(changed, version="new") == 1
    assert key(1, "old") in cache and key(1, "new") not in cache and key(2, "new") in cache
    assert cache.drop_crossing(np.zeros((8, 8), bool)) == 0
    with pytest.raises(ValueError):
        cache.drop_crossing(np.zeros(8, bool))


def test_drop_version() -> None:
    cache = RouteCache(10)
    for i in range(3):
        cache.put(key(i, "a"), fake_result([(i, 0)]))
    cache.put(key(0, "b"), fake_result([(0, 0)]))
    assert cache.drop_version("a") == 3
    assert cache.drop_version("a") == 0
    assert len(cache) == 1 and key(0, "b") in cache
    cache.clear()
    assert len(cache) == 0


def test_a_terrain_update_drops_exactly_the_routes_it_crosses() -> None:
    t = builtin_terrain("demo")
    names = ["shovel-1", "shovel-2", "shovel-3", "dump-1", "park"]
    cache = RouteCache(100)
    results: dict[CacheKey, PlanResult] = {}
    for a in names:
        k = RouteCache.key(t.version, t.locations[a], t.locations["crusher"], "loaded",
                           PlanOptions())
        results[k] = plan(t, a, "crusher")
        cache.put(k, results[k])
    c, r = results[next(iter(results))].cells[5]  # a cell on shovel-1's route
    u = TerrainUpdate.model_validate({"update_id": "u", "ops": [
        {"op": "block", "region": {"rect": [c, r, c, r]}}]})
    edit = apply_update(t, u)
    crossing = {k for k, res in results.items() if any(edit.changed[rr, cc]
                                                       for cc, rr in res.cells)}
    assert crossing  # at least shovel-1's
    assert cache.drop_crossing(edit.changed) == len(crossing)
    assert {k for k in results if k in cache} == set(results) - crossing
    assert cache.drop_version(t.version) == len(results) - len(crossing)
    assert len(cache) == 0


def test_thread_safety_under_concurrent_use() -> None:
    cache = RouteCache(64, tile=4)
    shape = (40, 40)
    errors: list[BaseException] = []

    def worker(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            for i in range(400):
                k = key(int(rng.integers(200)), version=str(seed % 2))
                if rng.random() < 0.5:
                    cache.put(k, fake_result(random_walk(rng, shape, 20)))
                else:
                    cache.get(k)
                if i % 50 == 0:
                    changed = np.zeros(shape, bool)
                    changed[rng.integers(40), rng.integers(40)] = True
                    cache.drop_crossing(changed)
        except BaseException as exc:  # collected and re-raised in the test thread
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(s,)) for s in range(8)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    assert not errors
    assert len(cache) <= 64
    lookups = cache.hits + cache.misses
    assert lookups > 0
    # the index stayed consistent: invalidating every cell drops every entry
    n = len(cache)
    assert cache.drop_crossing(np.ones(shape, bool)) == n
    assert len(cache) == 0


# -- bodies beside their results --------------------------------------------------------
def test_lookup_returns_the_body_beside_the_result() -> None:
    cache = RouteCache(10)
    r = fake_result([(0, 0), (1, 0)])
    cache.put(key(1), r, b'"algorithm":"astar"')
    cache.put(key(2), r)
    assert cache.lookup(key(1)) == (r, b'"algorithm":"astar"')
    assert cache.lookup(key(2)) == (r, None)
    assert cache.lookup(key(3)) is None
    assert (cache.hits, cache.misses) == (2, 1)


def test_carried_entries_stay_indexed() -> None:
    shape = (10, 10)
    cache = RouteCache(10)
    cache.put(key(2), fake_result([(0, 0), (1, 0)]), b"a")  # crosses (1, 0)
    cache.put(key(3), fake_result([(5, 5), (6, 6)]), b"b")  # does not
    cache.put(key(5), fake_result([(7, 7)]), b"c")
    touched = np.zeros(shape, bool)
    touched[0, 1] = True  # row 0, col 1
    kept, dropped = cache.carry_over("v1", "v2", touched)
    assert (kept, dropped) == (2, 1)  # keys 3 and 5 moved, key 2 dropped
    assert cache.lookup(key(3, "v2")) == (cache.get(key(3, "v2")), b"b")
    assert key(2) not in cache and key(2, "v2") not in cache and key(3) not in cache
    changed = np.zeros(shape, bool)
    changed[7, 7] = True
    assert cache.drop_crossing(changed, version="v2") == 1  # the carried entry is indexed
    assert key(5, "v2") not in cache


def test_an_entry_stored_before_its_index_is_found_and_dropped_by_any_invalidation() -> None:
    shape = (10, 10)
    far = np.zeros(shape, bool)
    far[9, 9] = True  # crosses none of the routes below
    cache = RouteCache(10)
    cache.put(key(1), fake_result([(0, 0), (1, 0)]), b"a", index=False)
    assert cache.lookup(key(1)) is not None  # found at once
    assert cache.drop_crossing(far) == 1  # its route is not indexed yet: dropped, safely
    cache.put(key(1), fake_result([(0, 0), (1, 0)]), b"a", index=False)
    cache.index(key(1))  # now indexed: only a change on its route drops it
    assert cache.drop_crossing(far) == 0 and key(1) in cache
    cache.put(key(2), fake_result([(5, 5)]), b"b", index=False)
    kept, dropped = cache.carry_over("v1", "v2", far)
    assert (kept, dropped) == (1, 1) and key(1, "v2") in cache and key(2, "v2") not in cache
    cache.index(key(2))  # gone meanwhile: nothing to do
    assert key(2) not in cache and len(cache) == 1


def test_the_byte_cap_evicts_the_least_recently_used_until_the_total_fits() -> None:
    per = BYTES_PER_CELL * 10 + 4  # a route of 10 cells with a 4-byte body
    cache = RouteCache(1000, max_bytes=3 * per)
    for i in range(3):
        cache.put(key(i), fake_result([(j, 0) for j in range(10)]), b"body")
    assert len(cache) == 3 and cache.nbytes == 3 * per and cache.evictions == 0
    cache.get(key(0))  # now the most recently used
    cache.put(key(3), fake_result([(j, 0) for j in range(10)]), b"body")
    assert key(1) not in cache and all(key(i) in cache for i in (0, 2, 3))
    cache.put(key(4), fake_result([(j, 0) for j in range(25)]), b"body")  # 2.5 routes' worth
    assert cache.nbytes == BYTES_PER_CELL * 25 + 4 and len(cache) == 1 and key(4) in cache
    assert cache.evictions == 4  # key 1, then keys 2, 0 and 3 for the big one
    # moves keep the count right
    cache.carry_over("v1", "v2", np.zeros((30, 30), bool))
    assert cache.nbytes == sum(BYTES_PER_CELL * len(cache.get(k).cells) + 4  # type: ignore[union-attr]
                               for k in [key(4, "v2")])
    cache.clear()
    assert cache.nbytes == 0
