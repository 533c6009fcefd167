"""Target files: the grid form and the circles form, and back; bad files refused."""

import json
import os

import numpy as np
import pytest

from circlepose.target import TargetError, as_target, grid_shape, load_target, target_from_dict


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
    ({"circles": [{"id": "a", "center": [0, 0, 0], "radius": 1}]}, "circle 0: 'id' must be an integer >= 0, got 'a'"),
    ({"circles": [{"id": 2.7, "center": [0, 0, 0], "radius": 1}]}, "'id' must be an integer"),
    ({"circles": [{"id": True, "center": [0, 0, 0], "radius": 1}]}, "'id' must be an integer"),
    # (A negative id is the matching's "no circle": circle -1 came out an outlier.)
    ({"circles": [{"id": -1, "center": [0, 0, 0], "radius": 1}]}, "'id' must be an integer >= 0, got -1"),
    ({"circles": [{"center": [0, float("nan"), 0], "radius": 1}]}, "'center' must be 3 finite numbers"),
    ({"circles": [{"center": [0, 0, 0], "radius": 1, "normal": [0, 0, 0]}]}, "'normal' must not be zero"),
    ({"grid": {"rows": 2, "cols": 3, "pitch": 1, "radius": 0.7}}, "circles overlap"),
    # 10^10 circles asked numpy for 75 GB.
    ({"grid": {"rows": 100000, "cols": 100000, "pitch": 1, "radius": 0.2}}, "more than the 1,000,000"),
    # Misspelt keys were ignored: the grid stayed at the origin, symmetric; the circle faced +z.
    ({"grid": {"rows": 2, "cols": 3, "pitch": 10, "radius": 2, "orgin": [5, 5, 0]}},
     "grid: unknown key 'orgin' \\(did you mean 'origin'\\?\\)"),
    ({"grid": {"rows": 2, "cols": 3, "pitch": 10, "radius": 2, "asymetric": True}}, "did you mean 'asymmetric'"),
    ({"circles": [{"center": [0, 0, 0], "radius": 1, "normall": [1, 0, 0]}]}, "circle 0: unknown key 'normall'"),
    ({"circles": [{"center": [0, 0, 0], "radius": 1}], "units": "mm"}, "unknown key 'units'"),
])
def test_bad_targets(d, msg):
    with pytest.raises(TargetError, match=msg):
        target_from_dict(d)


def test_keys_starting_with_an_underscore_are_notes():
    noted = target_from_dict({"_units": "mm", "grid": {"rows": 2, "cols": 3, "pitch": 10, "radius": 2, "_by": "me"}})
    np.testing.assert_array_equal(noted.center, target_from_dict({"grid": {"rows": 2, "cols": 3, "pitch": 10,
                                                                           "radius": 2}}).center)


def test_ids_as_given():
    t = target_from_dict({"circles": [{"id": 7, "center": [0, 0, 0], "radius": 1},
                                      {"id": 3.0, "center": [5, 0, 0], "radius": 1},
                                      {"center": [9, 0, 0], "radius": 1}]})
    assert t.ids.tolist() == [7, 3, 2]  # (absent: the circle's place in the list)


def test_opencvs_asymmetric_grid():
    """OpenCV's object points for CALIB_CB_ASYMMETRIC_GRID: ((2 j + i % 2) squareSize, i squareSize, 0), pitch
    (a row's step) twice squareSize."""
    t = target_from_dict({"grid": {"rows": 11, "cols": 4, "pitch": 40.0, "radius": 7.0, "asymmetric": True}})
    want = [[(2 * j + i % 2) * 20.0, i * 20.0, 0.0] for i in range(11) for j in range(4)]
    np.testing.assert_array_equal(t.center, want)
    assert grid_shape(t) == (11, 4, True)
    with pytest.raises(TargetError, match="overlap"):  # neighbours 40 / sqrt 2 = 28.3 apart
        target_from_dict({"grid": {"rows": 11, "cols": 4, "pitch": 40.0, "radius": 14.5, "asymmetric": True}})


def test_grid_shape_of_files_in_any_form():
    rct = load_target(os.path.join(os.path.dirname(__file__), "..", "examples", "rct-10x10-target.json"))
    assert grid_shape(rct) == (10, 10, False)  # a circles list, its origin dot twice the others
    assert grid_shape(target_from_dict({"grid": {"rows": 3, "cols": 7, "pitch": 2.5, "radius": 0.5,
                                                 "origin": [-4, 9, 0]}})) == (3, 7, False)
    whole = target_from_dict({"grid": {"rows": 3, "cols": 4, "pitch": 2, "radius": 0.5}})
    one_gone = target_from_dict({"circles": whole.to_dict()["circles"][1:]})
    with pytest.raises(TargetError, match="no grid"):
        grid_shape(one_gone)


def test_grid_shape_reads_a_files_decimals():
    # Written out with a step of 0.1 (0.30000000000000004 beside 0.3): the places, not the floats, count.
    circles = [{"id": 3 * i + j, "center": [j * 0.1, i * 0.1 + (1e-15 if (i + j) % 2 else 0), 0], "radius": 0.02}
               for i in range(4) for j in range(3)]
    assert grid_shape(target_from_dict({"circles": circles})) == (4, 3, False)


def test_as_target_takes_a_target_its_dict_or_its_path(tmp_path):
    d = {"grid": {"rows": 2, "cols": 3, "pitch": 10, "radius": 2}}
    t = target_from_dict(d)
    assert as_target(t) is t
    p = tmp_path / "t.json"
    p.write_text(json.dumps(d))
    for given in (d, p, str(p)):
        np.testing.assert_array_equal(as_target(given).center, t.center)
    with pytest.raises(TypeError, match="target must be"):
        as_target(3)
