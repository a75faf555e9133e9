"""The planner pools' distance fields: built in the background per terrain version, read by
the planning threads or worker processes (fields in shared memory), and never a field of
another version (a gate holds the build, so the time before the fields are ready is tested,
not raced)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import pytest

from dispatcher.pool import PlanJob, PlannerPool, PlanOutcome, ProcessPool, ThreadPool
from dispatcher.pool import fields as pool_fields
from dispatcher.protocol import ErrorCode, TerrainUpdate
from dispatcher.server import site_fields
from dispatcher.site import builtin_site
from dispatcher.terrain_edit import apply_update
from planner import PlanOptions, Terrain, VehicleProfile, plan
from planner.fields import field_bytes
from planner.landmarks import pick_landmarks

SITE = builtin_site("demo", roads=False)  # no speed caps: loaded and empty share fields
LOADED = SITE.profile("loaded")
EXACT = PlanOptions(algorithm="exact")
TIMEOUT = 60.0  # generous: a busy machine
KEPT = len(SITE.terrain.locations) + SITE.planner.landmarks  # one profile kind: loaded = empty


class Gate:
    """Holds every field build until opened (wraps the real ``build_fields``)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.open = threading.Event()
        self.waiting = threading.Event()
        real = pool_fields.build_fields

        def held(*args: Any, **kwargs: Any) -> Any:
            self.waiting.set()
            assert self.open.wait(TIMEOUT), "the gate was never opened"
            return real(*args, **kwargs)

        monkeypatch.setattr(pool_fields, "build_fields", held)


@pytest.fixture(params=["thread", "process"])
def pool(request: pytest.FixtureRequest) -> Iterator[PlannerPool]:
    cls = ThreadPool if request.param == "thread" else ProcessPool
    p = cls(SITE.terrain.replace(), workers=2, fields=site_fields(SITE))
    yield p
    p.close()


def ask(pool: PlannerPool, terrain: Terrain, start: str, goal: str,
        options: PlanOptions = EXACT, profile: VehicleProfile = LOADED) -> PlanOutcome:
    got: list[PlanOutcome] = []
    done = threading.Event()

    def callback(outcome: PlanOutcome) -> None:
        got.append(outcome)
        done.set()

    pool.submit(PlanJob(1, terrain.version, terrain.locations[start], terrain.locations[goal],
                        profile, options), callback)
    assert done.wait(TIMEOUT), "no outcome"
    return got[0]


def closed_road(terrain: Terrain) -> tuple[Terrain, set[tuple[int, int]]]:
    """The terrain with a 3 x 3 block on the middle of the exact park -> crusher route."""
    route = plan(terrain, "park", "crusher", LOADED, EXACT).cells
    c, r = route[len(route) // 2]
    update = TerrainUpdate.model_validate({"update_id": "closed", "ops": [
        {"op": "block", "region": {"rect": [c - 1, r - 1, c + 1, r + 1]}}]})
    return apply_update(terrain, update).terrain, {(c + i, r + j) for i in (-1, 0, 1)
                                                   for j in (-1, 0, 1)}


def test_fields_are_built_in_the_background_and_routes_read_from_them(pool: PlannerPool) -> None:
    assert pool.fields is not None and pool.fields.wait(TIMEOUT)
    status = pool.fields.status()
    assert status.terrain_version == SITE.terrain.version
    assert (status.ready, status.pending, status.skipped) == (KEPT, 0, 0)
    assert status.nbytes == status.ready * field_bytes(SITE.terrain)
    # the places' fields, and the landmarks picked farthest from them
    assert sorted(f.name for f in status.fields if f.name) == sorted(SITE.terrain.locations)
    picked = pick_landmarks(SITE.terrain, LOADED, SITE.planner.landmarks,
                            seed_points=sorted(SITE.terrain.locations))
    assert sorted(f.source for f in status.fields if f.name is None) == sorted(picked)
    got = ask(pool, SITE.terrain, "park", "crusher")
    assert got.result is not None and got.result.method == "field"
    assert got.result.cost == pytest.approx(plan(SITE.terrain, "park", "crusher", LOADED,
                                                 EXACT).cost, rel=1e-9)
    assert b'"method":"field"' in (got.planned_json or b"")
    if isinstance(pool, ProcessPool):  # a worker read the field out of shared memory
        assert got.worker.startswith("pid ") and pool.shm_bytes > status.nbytes


def test_until_the_new_versions_fields_are_built_its_routes_are_searched(
        pool: PlannerPool, monkeypatch: pytest.MonkeyPatch) -> None:
    assert pool.fields is not None and pool.fields.wait(TIMEOUT)
    gate = Gate(monkeypatch)
    new, block = closed_road(SITE.terrain)
    pool.set_terrain(new)
    assert gate.waiting.wait(TIMEOUT)
    status = pool.fields.status()
    assert (status.terrain_version, status.ready, status.pending) == (new.version, 0, KEPT)
    want = plan(new, "park", "crusher", LOADED, EXACT)
    searched = ask(pool, new, "park", "crusher")
    assert searched.result is not None and searched.result.method == "search"
    assert not set(searched.result.cells) & block
    assert searched.result.cost == pytest.approx(want.cost, rel=1e-9)
    assert searched.result.terrain_version == new.version
    old = ask(pool, SITE.terrain, "park", "crusher")  # the old version is no longer served
    assert old.error is not None and old.error.code == ErrorCode.CONFLICT
    gate.open.set()
    assert pool.fields.wait(TIMEOUT)
    read = ask(pool, new, "park", "crusher")
    assert read.result is not None and read.result.method == "field"
    assert not set(read.result.cells) & block
    assert read.result.cost == pytest.approx(want.cost, rel=1e-9)


def test_a_cap_below_one_field_keeps_none_and_says_so() -> None:
    policy = pool_fields.field_policy(list(SITE.profiles.values()), 0.1,  # 0.1 MB
                                      landmarks=SITE.planner.landmarks)
    terrain = SITE.terrain.replace()  # its own object: no field any other test built
    with ThreadPool(terrain, workers=1, fields=policy) as p:
        assert p.fields is not None and p.fields.wait(TIMEOUT)
        status = p.fields.status()
        assert (status.ready, status.pending, status.skipped) == (0, 0, KEPT)
        got = ask(p, terrain, "park", "crusher")
        assert got.result is not None and got.result.method == "search"


def test_on_the_demo_roads_loaded_and_empty_trucks_have_fields_of_their_own() -> None:
    """Speed limits make a field's cost depend on the truck's level speed: twice the fields."""
    site = builtin_site("demo")
    assert site.terrain.speed_cap is not None
    with ThreadPool(site.terrain.replace(), workers=1, fields=site_fields(site)) as p:
        assert p.fields is not None and p.fields.wait(TIMEOUT)
        status = p.fields.status()
        kinds = {f.profile.v0_mps for f in status.fields}
        assert kinds == {site.profile("loaded").v0_mps, site.profile("empty").v0_mps}
        assert status.ready == 2 * KEPT
        for profile in (site.profile("loaded"), site.profile("empty")):
            r = ask(p, site.terrain, "park", "crusher", profile=profile)
            assert r.result is not None and r.result.method == "field"
            want = plan(site.terrain, "park", "crusher", profile, EXACT)
            assert r.result.cost == pytest.approx(want.cost, rel=1e-9)

