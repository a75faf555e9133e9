"""Terrain updates: regions (rect, polygon) against hand-counted cells, ops, masks, errors.

Routes before and after an update are checked with the planner itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from dispatcher.errors import BadRequest, to_error
from dispatcher.protocol import ErrorCode, Region, TerrainUpdate
from dispatcher.terrain_edit import TerrainEdit, apply_update, region_mask
from planner import PlanOptions, Terrain, plan
from planner.errors import GoalBlocked, OutOfBounds, Unreachable
from planner.synthetic import builtin_terrain

EXACT = PlanOptions(algorithm="exact")


def update(*ops: dict[str, Any]) -> TerrainUpdate:
    return TerrainUpdate.model_validate({"update_id": "u-1", "ops": list(ops)})


def rect(op: str, c0: int, r0: int, c1: int, r1: int, **kw: Any) -> dict[str, Any]:
    return {"op": op, "region": {"rect": [c0, r0, c1, r1]}, **kw}


def poly(op: str, *verts: tuple[float, float], **kw: Any) -> dict[str, Any]:
    return {"op": op, "region": {"polygon": [list(v) for v in verts]}, **kw}


def cells_of(mask: np.ndarray) -> set[tuple[int, int]]:
    rows, cols = np.nonzero(mask)
    return set(zip(cols.tolist(), rows.tolist(), strict=True))


@pytest.fixture
def flat() -> Terrain:
    """20 x 30 flat terrain with two locations on opposite sides."""
    return Terrain(np.zeros((20, 30)), cell_x=5.0, cell_y=5.0,
                   locations={"west": (2, 10), "east": (27, 10)})


# -- regions ------------------------------------------------------------------------------
def test_rect_is_inclusive_and_clipped() -> None:
    m = region_mask((5, 6), Region(rect=(1, 2, 3, 3)))
    assert cells_of(m) == {(c, r) for c in (1, 2, 3) for r in (2, 3)}
    m = region_mask((5, 6), Region(rect=(-4, 3, 2, 99)))
    assert cells_of(m) == {(c, r) for c in (0, 1, 2) for r in (3, 4)}
    assert cells_of(region_mask((5, 6), Region(rect=(5, 4, 5, 4)))) == {(5, 4)}


@pytest.mark.parametrize("verts", [((0, 0), (4, 0), (0, 4)), ((0, 0), (0, 4), (4, 0))],
                         ids=["ccw", "cw"])
def test_triangle_includes_centres_on_its_edges_whatever_the_order(verts: Any) -> None:
    m = region_mask((10, 10), Region(polygon=verts))
    assert cells_of(m) == {(c, r) for c in range(5) for r in range(5) if c + r <= 4}  # 15 cells


def test_diamond_with_fractional_vertices() -> None:
    verts = ((5, 2.5), (7.5, 5), (5, 7.5), (2.5, 5))
    m = region_mask((12, 12), Region(polygon=verts))
    expected = {(c, r) for c in range(12) for r in range(12) if abs(c - 5) + abs(r - 5) <= 2}
    assert len(expected) == 13
    assert cells_of(m) == expected


def test_non_convex_polygon() -> None:
    # an L: the 7 x 3 foot along the bottom and the 3 x 7 upright on the left
    verts = ((0, 0), (6, 0), (6, 2), (2, 2), (2, 6), (0, 6))
    m = region_mask((10, 10), Region(polygon=verts))
    expected = ({(c, r) for c in range(7) for r in range(3)}
                | {(c, r) for c in range(3) for r in range(7)})
    assert len(expected) == 21 + 21 - 9
    assert cells_of(m) == expected
    assert (3, 3) not in cells_of(m)  # the notch


def test_polygon_clipped_to_the_grid() -> None:
    m = region_mask((10, 10), Region(polygon=((-2, -2), (6, -2), (-2, 6))))
    assert cells_of(m) == {(c, r) for c in range(5) for r in range(5) if c + r <= 4}


def test_rect_and_the_same_polygon_agree() -> None:
    a = region_mask((9, 9), Region(rect=(2, 1, 6, 4)))
    b = region_mask((9, 9), Region(polygon=((2, 1), (6, 1), (6, 4), (2, 4))))
    c = region_mask((9, 9), Region(polygon=((1.5, 0.5), (6.5, 0.5), (6.5, 4.5), (1.5, 4.5))))
    assert np.array_equal(a, b) and np.array_equal(a, c)


# -- ops and masks ---------------------------------------------------------------------------
def test_ops_apply_in_order_with_an_exact_changed_mask() -> None:
    z = np.arange(24, dtype=float).reshape(4, 6)
    t = Terrain(z, locations={"p": (0, 0)})
    e = apply_update(t, update(
        rect("set_z", 0, 0, 2, 1, z_m=10.0),   # 6 cells
        rect("add_z", 2, 1, 3, 2, z_m=-1.0),   # 4 cells, one overlapping the set_z
        rect("block", 5, 3, 5, 3),
        rect("block", 4, 0, 5, 0),
        rect("unblock", 4, 0, 4, 0),           # back as it was: not changed
    ))
    expected = z.copy()
    expected[0:2, 0:3] = 10.0
    expected[1:3, 2:4] -= 1.0
    np.testing.assert_array_equal(e.terrain.z, expected)
    blocked = np.zeros((4, 6), bool)
    blocked[3, 5] = blocked[0, 5] = True
    np.testing.assert_array_equal(e.terrain.blocked, blocked)
    np.testing.assert_array_equal(e.changed, (expected != z) | blocked)
    assert e.n_changed == int(((expected != z) | blocked).sum())
    assert not e.changed[0, 4]
    # the cell set to 10 and then lowered by 1
    assert e.terrain.z[1, 2] == 9.0
    assert e.terrain.version != t.version
    assert dict(e.terrain.locations) == dict(t.locations)
    assert (e.terrain.cell_x, e.terrain.cell_y, e.terrain.origin) == (
        t.cell_x, t.cell_y, t.origin)
    # the input terrain is untouched; the outputs are read-only
    np.testing.assert_array_equal(t.z, z)
    assert not t.blocked.any()
    assert not e.changed.flags.writeable and not e.terrain.z.flags.writeable


def test_set_z_to_the_same_value_and_add_zero_change_nothing() -> None:
    t = Terrain(np.full((3, 3), 4.0))
    e = apply_update(t, update(rect("set_z", 0, 0, 2, 2, z_m=4.0), rect("add_z", 0, 0, 1, 1,
                                                                        z_m=0.0)))
    assert e.terrain is t and e.terrain.version == t.version
    assert e.changed.shape == t.shape and not e.changed.any()


def test_no_op_update_keeps_the_version() -> None:
    t = Terrain(np.zeros((5, 5)), blocked=np.eye(5, dtype=bool))
    e = apply_update(t, update(rect("block", 2, 2, 2, 2), rect("unblock", 0, 1, 0, 4)))
    assert isinstance(e, TerrainEdit)
    assert e.terrain is t and not e.changed.any() and e.n_changed == 0


def test_unblock_and_patch_keep_named_locations() -> None:
    blocked = np.zeros((6, 6), bool)
    blocked[2:4, 2:4] = True
    t = Terrain(np.zeros((6, 6)), blocked=blocked, locations={"a": (0, 0), "b": (3, 3)})
    e = apply_update(t, update(rect("unblock", 2, 2, 3, 3), rect("add_z", 0, 0, 5, 5, z_m=0.5)))
    assert dict(e.terrain.locations) == {"a": (0, 0), "b": (3, 3)}
    assert not e.terrain.blocked.any()
    assert plan(e.terrain, "a", "b", options=EXACT).cells[-1] == (3, 3)


def test_blocking_a_location_keeps_it_and_plans_refuse_it(flat: Terrain) -> None:
    e = apply_update(flat, update(rect("block", 26, 9, 28, 11)))
    assert e.terrain.locations["east"] == (27, 10)
    with pytest.raises(GoalBlocked):
        plan(e.terrain, "west", "east", options=EXACT)


def test_polygon_ops(flat: Terrain) -> None:
    e = apply_update(flat, update(poly("set_z", (10, 5), (14, 5), (10, 9), z_m=2.0)))
    expected = {(c, r) for c in range(10, 15) for r in range(5, 10) if (c - 10) + (r - 5) <= 4}
    assert cells_of(e.changed) == expected
    assert set(np.unique(e.terrain.z[e.changed])) == {2.0}


# -- with the planner -----------------------------------------------------------------------
def test_a_wall_makes_the_goal_unreachable(flat: Terrain) -> None:
    before = plan(flat, "west", "east", options=EXACT)
    e = apply_update(flat, update(rect("block", 15, 0, 15, 19)))
    assert cells_of(e.changed) == {(15, r) for r in range(20)}
    assert any(c == 15 for c, _ in before.cells)
    with pytest.raises(Unreachable):
        plan(e.terrain, "west", "east", options=EXACT)


def test_a_partial_wall_is_routed_around(flat: Terrain) -> None:
    before = plan(flat, "west", "east", options=EXACT)
    e = apply_update(flat, update(rect("block", 15, 3, 16, 19)))
    after = plan(e.terrain, "west", "east", options=EXACT)
    assert after.terrain_version == e.terrain.version != before.terrain_version
    assert not any(e.terrain.blocked[r, c] for c, r in after.cells)
    assert min(r for c, r in after.cells if c in (15, 16)) < 3  # through the gap
    assert after.cost > before.cost


def test_cutting_the_demo_route(flat: Terrain) -> None:
    t = builtin_terrain("demo")
    before = plan(t, "shovel-1", "crusher")
    c, r = before.cells[len(before.cells) // 2]
    e = apply_update(t, update(rect("block", c - 2, r - 2, c + 2, r + 2)))
    assert cells_of(e.changed) <= {(cc, rr) for cc in range(c - 2, c + 3)
                                   for rr in range(r - 2, r + 3)}
    assert e.changed[r, c]
    try:
        after = plan(e.terrain, "shovel-1", "crusher")
    except Unreachable:
        return  # the block cut the only way (the ramp): refused, which is also right
    assert not any(e.terrain.blocked[rr, cc] for cc, rr in after.cells)
    assert (c, r) not in after.cells


def test_raising_a_cell_block_steeply_detours(flat: Terrain) -> None:
    # a 3-cell-wide 100 m wall is far steeper than any grade limit; the rest of the row is open
    e = apply_update(flat, update(rect("add_z", 12, 0, 14, 17, z_m=100.0)))
    after = plan(e.terrain, "west", "east", options=EXACT)
    assert all(not (12 <= c <= 14 and r <= 17) for c, r in after.cells)
    assert after.max_grade_pct <= 15.0 + 1e-9


# -- errors --------------------------------------------------------------------------------------
def test_region_entirely_off_the_grid(flat: Terrain) -> None:
    u = update(rect("block", 0, 0, 1, 1), rect("block", 40, 0, 45, 3))
    with pytest.raises(OutOfBounds) as info:
        apply_update(flat, u)
    assert "ops[1]" in info.value.message and info.value.field == "ops.1.region"
    assert to_error(info.value).code == ErrorCode.OUT_OF_BOUNDS
    assert not flat.blocked.any()  # nothing applied
    with pytest.raises(OutOfBounds, match=r"ops\[0\]: polygon"):
        apply_update(flat, update(poly("block", (-9, -9), (-2, -9), (-9, -2))))
    with pytest.raises(OutOfBounds):
        apply_update(flat, update(rect("block", -5, -5, -1, -1)))


def test_polygon_without_a_cell_centre(flat: Terrain) -> None:
    with pytest.raises(BadRequest) as info:
        apply_update(flat, update(poly("block", (3.2, 3.2), (3.8, 3.2), (3.5, 3.8))))
    assert info.value.field == "ops.0.region"
    assert "no cell centre" in info.value.message


def test_elevations_stay_finite() -> None:
    t = Terrain(np.full((2, 2), 1e308))
    with pytest.raises(BadRequest, match="non-finite") as info:
        apply_update(t, update(rect("add_z", 0, 0, 0, 0, z_m=1e308)))
    assert info.value.field == "ops.0.z_m"
    assert to_error(info.value).code == ErrorCode.BAD_REQUEST


def test_unblocking_never_opens_ground_off_the_roads_but_reopens_a_closed_road() -> None:
    """A site that forbids off-road ground: 'unblock' reopens a closure, never the off-road."""
    from planner.roads import FreeZone, Road, RoadLayer, apply_roads

    base = Terrain(np.zeros((20, 30)), cell_x=4.0, cell_y=4.0, locations={"a": (2, 10),
                                                                          "b": (27, 10)})
    layer = RoadLayer(roads=(Road("r", ((8.0, 40.0), (108.0, 40.0)), width_m=8.0),),
                      zones=(FreeZone("za", ((0.0, 30.0), (12.0, 30.0), (12.0, 50.0),
                                             (0.0, 50.0))),))
    t = apply_roads(base, layer)
    assert t.off_limits is not None and t.blocked[0, 0] and not t.blocked[10, 15]
    closed = apply_update(t, update(rect("block", 14, 8, 16, 12))).terrain
    with pytest.raises(Unreachable):
        plan(closed, "a", "b", options=PlanOptions(algorithm="exact"))
    reopened = apply_update(closed, update(rect("unblock", 0, 0, 29, 19)))
    assert np.array_equal(reopened.terrain.blocked, t.blocked)  # the road back, no more
    assert reopened.terrain.version == t.version
    assert plan(reopened.terrain, "a", "b", options=PlanOptions(algorithm="exact")).cost > 0
