"""A TerrainUpdate is bounded in polygon vertices: refused before any work, with the field."""

from __future__ import annotations

import json
import math

import pytest
from pydantic import ValidationError

from dispatcher.errors import to_error
from dispatcher.protocol import ErrorCode, TerrainUpdate, decode
from dispatcher.protocol.messages import MAX_POLYGON_VERTICES, MAX_UPDATE_VERTICES


def circle(n: int) -> list[list[float]]:
    return [[100 + 60 * math.cos(2 * math.pi * k / n), 100 + 60 * math.sin(2 * math.pi * k / n)]
            for k in range(n)]


def update(*polygons: list[list[float]]) -> bytes:
    return json.dumps({"update_id": "u1", "ops": [
        {"op": "block", "region": {"polygon": p}} for p in polygons]}).encode()


def test_a_polygon_up_to_the_cap_is_accepted() -> None:
    assert len(decode(TerrainUpdate, update(circle(MAX_POLYGON_VERTICES))).ops) == 1


def test_a_50000_vertex_polygon_is_a_bad_request_naming_the_field() -> None:
    with pytest.raises(ValidationError) as info:
        decode(TerrainUpdate, update(circle(50_000)))
    err = to_error(info.value)
    assert err.code == ErrorCode.BAD_REQUEST and err.field == "ops.0.region.polygon"


def test_the_vertices_of_all_polygons_together_are_capped() -> None:
    polygons = [circle(MAX_POLYGON_VERTICES)] * (MAX_UPDATE_VERTICES // MAX_POLYGON_VERTICES)
    decode(TerrainUpdate, update(*polygons))  # exactly at the cap
    with pytest.raises(ValidationError, match="split it"):
        decode(TerrainUpdate, update(*polygons, circle(3)))
