"""Target files: the grid form and the circles form, and back; bad files refused."""

import json
import os

import numpy as np
import pytest

from circlepose.target import TargetError, as_target, grid_shape, load_target, target_from_dict

from tests.scenes import halcon_descr
from tests.shared_data import shared_path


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


def test_halcons_plate_description(tmp_path):
    p = tmp_path / "caltab.descr"
    p.write_text(halcon_descr(rows=7, cols=9, mark_dist=0.015))
    t = load_target(p)
    assert len(t) == 63 and grid_shape(t) == (7, 9, False)
    np.testing.assert_array_equal(t.ids, np.arange(63))
    # Row by row from the top, x to the right, y down, in metres, as the file has them.
    np.testing.assert_allclose(t.center[0], [-0.06, -0.045, 0.0])
    np.testing.assert_allclose(t.center[10], [-0.045, -0.03, 0.0])
    np.testing.assert_allclose(t.radius, 0.00375)
    np.testing.assert_array_equal(t.normal, np.tile([0.0, 0.0, 1.0], (63, 1)))
    # Known by its first line whatever its name.
    q = tmp_path / "plate.txt"
    q.write_text(p.read_text())
    np.testing.assert_array_equal(load_target(q).center, t.center)


@pytest.mark.parametrize("edit,msg", [
    (lambda s: s.replace("r 7\n", "r 6\n"), "49 marks, but the plate has 6 rows x 7 columns"),
    (lambda s: s.replace("z 0\n", "z 0.002\n"), "line 13: the plate's z offset 0.002 is not taken"),
    (lambda s: s + "0.1 0.1 -0.003\n", "a mark's radius must be > 0"),
    (lambda s: s + "0.1 nan 0.003\n", "'0.1 nan 0.003' is not a plate description's line"),
    (lambda s: s + "0.1 0.1\n", "'0.1 0.1' is not a plate description's line"),
    (lambda s: s + "h 0.1 0.1 0.003\n", "'h 0.1 0.1 0.003' is not"),
    (lambda s: s.replace("c 7\n", "c seven\n"), "line 10: 'c seven' is not"),
    (lambda s: s[:s.index("# calibration marks")], "no calibration marks"),
])
def test_bad_plate_descriptions(tmp_path, edit, msg):
    p = tmp_path / "caltab.descr"
    p.write_text(edit(halcon_descr()))
    with pytest.raises(TargetError, match=f"target file {p}: (line [0-9]+: )?{msg}"):
        load_target(p)


def test_a_target_file_in_yaml(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("grid:\n  rows: 2\n  cols: 3\n  pitch: 10\n  radius: 2\n")
    np.testing.assert_array_equal(load_target(p).center,
                                  target_from_dict({"grid": {"rows": 2, "cols": 3, "pitch": 10, "radius": 2}}).center)
    p.write_text("grid: [rows: 2\n")
    with pytest.raises(TargetError, match="not valid JSON or YAML"):
        load_target(p)


def test_robot_cal_tools_target_says_what_it_lacks():
    """rct's own target.yaml has the grid but no dot radius: it was "not valid JSON"."""
    with pytest.raises(TargetError, match=r"robot_cal_tools target \(10 x 10 dots 0.0254 apart\) gives no dot "
                                          r"radius.*\"pitch\": 0.0254, \"radius\": R"):
        load_target(shared_path("rct-10x10/target.yaml"))
