"""Target files: the grid form and the circles form, and back."""

import numpy as np

from circlepose.target import target_from_dict


def test_grid_to_circles_and_back():
    grid = target_from_dict({"grid": {"rows": 3, "cols": 4, "pitch": 10.0, "radius": 2.5, "origin": [1, 2, 0]}})
    assert len(grid) == 12 and np.allclose(grid.center[5], [11.0, 12.0, 0.0])  # ids row by row, x along columns
    again = target_from_dict(grid.to_dict())
    for name in ("ids", "center", "normal", "radius"):
        np.testing.assert_array_equal(getattr(again, name), getattr(grid, name))
