"""cell_of_point: a wire Point's cell on a terrain, with the field named in errors."""

from __future__ import annotations

import numpy as np
import pytest

from dispatcher.points import cell_of_point
from dispatcher.protocol import Point
from dispatcher.site import Site, builtin_site
from planner.errors import OutOfBounds, UnknownLocation
from planner.terrain import Terrain


@pytest.fixture(scope="module")
def demo() -> Site:
    return builtin_site("demo")


def test_cell_of_point(demo: Site) -> None:
    t = demo.terrain
    assert cell_of_point(t, Point(location="crusher"), field="goal") == t.locations["crusher"]
    assert cell_of_point(t, Point(cell=(3, 4)), field="start") == (3, 4)
    x, y, _ = t.world(10, 20)
    near = Point(x=x + 0.4 * t.cell_x, y=y - 0.4 * t.cell_y)
    assert cell_of_point(t, near, field="start") == (10, 20)
    with pytest.raises(UnknownLocation) as unknown:
        cell_of_point(t, Point(location="nowhere"), field="goal")
    assert unknown.value.field == "goal"
    with pytest.raises(OutOfBounds) as off:
        cell_of_point(t, Point(cell=(t.cols, 0)), field="start")
    assert off.value.field == "start"
    with pytest.raises(OutOfBounds):
        cell_of_point(t, Point(x=-1e4, y=0.0), field="start")
    other = Terrain(np.zeros((2, 2)), locations={"crusher": (1, 1)})
    assert cell_of_point(other, Point(location="crusher"), field="goal") == (1, 1)
