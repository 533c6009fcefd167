"""Target files: the grid form and the circles form, and back; bad files refused."""

import numpy as np
import pytest

from circlepose.target import TargetError, target_from_dict


def test_grid_to_circles_and_back():
    grid = target_from_dict({"grid": {"rows": 3, "cols": 4, "pitch": 10.0, "radius": 2.5, "origin": [1, 2, 0]}})
    assert len(grid) == 12 and np.allclose(grid.center[5], [11.0, 12.0, 0.0])  # ids row by row, x along columns
    again = target_from_dict(grid.to_dict())
    for name in ("ids", "center", "normal", "radius"):
        np.testing.assert_array_equal(getattr(again, name), getattr(grid, name))


@pytest.mark.parametrize("d,msg", [
    ({"circles": [{"id": 0, "center": [0, 0, 0], "radius": 1}, {"id": 0, "center": [5, 0, 0], "radius": 1}]},
     "ids must be unique"),
    # An id that is no integer was cut (2.7 -> 2) or raised a bare ValueError ("a").
    ({"circles": [{"id": "a", "center": [0, 0, 0], "radius": 1}]}, "circle 0: 'id' must be an integer, got 'a'"),
    ({"circles": [{"id": 2.7, "center": [0, 0, 0], "radius": 1}]}, "'id' must be an integer"),
    ({"circles": [{"id": True, "center": [0, 0, 0], "radius": 1}]}, "'id' must be an integer"),
    ({"circles": [{"center": [0, float("nan"), 0], "radius": 1}]}, "'center' must be 3 finite numbers"),
    ({"circles": [{"center": [0, 0, 0], "radius": 1, "normal": [0, 0, 0]}]}, "'normal' must not be zero"),
    ({"grid": {"rows": 2, "cols": 3, "pitch": 1, "radius": 0.7}}, "circles overlap"),
    # 10^10 circles asked numpy for 75 GB.
    ({"grid": {"rows": 100000, "cols": 100000, "pitch": 1, "radius": 0.2}}, "more than the 1,000,000"),
])
def test_bad_targets(d, msg):
    with pytest.raises(TargetError, match=msg):
        target_from_dict(d)


def test_ids_as_given():
    t = target_from_dict({"circles": [{"id": 7, "center": [0, 0, 0], "radius": 1},
                                      {"id": 3.0, "center": [5, 0, 0], "radius": 1},
                                      {"center": [9, 0, 0], "radius": 1}]})
    assert t.ids.tolist() == [7, 3, 2]  # (absent: the circle's place in the list)
