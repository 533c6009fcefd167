"""Dot-grid detection and ordering on real photographs (rct-10x10, robot_cal_tools, Apache-2.0)."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from circlepose.detect import DetectParams
from circlepose.ellipses import find_ellipses
from circlepose.grid import GridError, find_grid
from tests.shared_data import shared_path

GRID_PARAMS = DetectParams(polarity="dark", fill_tolerance=0.3, min_contrast=8)


def rct(k):
    img = cv2.imread(str(shared_path(f"rct-10x10/images/{k}.png")), cv2.IMREAD_GRAYSCALE)
    return img, find_ellipses(img, params=GRID_PARAMS, refine="none")


def test_rct_grids_are_found_and_ordered():
    found = 0
    for k in range(15):
        img, el = rct(k)
        try:
            g = find_grid(el, 10, 10, img.shape)
        except GridError:
            continue
        found += 1
        assert g.marked_origin
        ok = g.index >= 0
        # Ordering check: a homography from grid coordinates to the image explains every dot.
        xy = np.stack(np.divmod(np.arange(100), 10)[::-1], axis=1).astype(float)
        H, _ = cv2.findHomography(xy[ok], g.centers[ok])
        pred = cv2.perspectiveTransform(xy[None], H)[0]
        assert np.abs(pred[ok] - g.centers[ok]).max() < 2.0, k
        # The big dot is the origin (or, cut by the border, its corner is the empty one).
        areas = [np.prod(el[i]["semi_axes"]) for i in g.index[ok]]
        if ok[0]:
            assert np.argmax(areas) == 0
        # +z toward the camera: x cross y < 0 in image coordinates (v down).
        vx, vy = pred[1] - pred[0], pred[10] - pred[0]
        assert vx[0] * vy[1] - vx[1] * vy[0] < 0
    # Measured: 13 of the 15 photographs complete (0 and 5 lose 1-3 dots to glare and the card's edge).
    assert found >= 13


def test_rct_partial_grids_with_the_origin_in_view():
    for k in (0, 5):
        img, el = rct(k)
        with pytest.raises(GridError):
            find_grid(el, 10, 10, img.shape)
        g = find_grid(el, 10, 10, img.shape, min_fraction=0.9)
        ok = g.index >= 0
        assert ok[0] and 90 <= ok.sum() < 100
        xy = np.stack(np.divmod(np.arange(100), 10)[::-1], axis=1).astype(float)
        H, _ = cv2.findHomography(xy[ok], g.centers[ok])
        assert np.abs(cv2.perspectiveTransform(xy[None], H)[0][ok] - g.centers[ok]).max() < 2.0


def test_not_a_grid():
    rng = np.random.default_rng(0)
    el = [{"center": list(rng.uniform(0, 500, 2)), "semi_axes": [4.0, 4.0]} for _ in range(120)]
    with pytest.raises(GridError):
        find_grid(el, 10, 10, (480, 640))
    with pytest.raises(GridError, match="fewer"):
        find_grid(el[:50], 10, 10, (480, 640))


@pytest.mark.parametrize("side", ["left", "right"])
def test_laparoscope_coplanar_grid_matches_niftycal_ids(side):
    """niftycal-laparoscope (UCL, BSD-3): 7 x 10 dots, strongly oblique, interlaced (pixels twice as tall)."""
    img = cv2.imread(str(shared_path(f"niftycal-laparoscope/coplanar/{side}.png")), cv2.IMREAD_GRAYSCALE)
    el = find_ellipses(img, params=GRID_PARAMS, refine="none")
    # model.txt: ids row by row, x (7 dots) fastest; NiftyCal's frame has +z away from the camera.
    g = find_grid(el, rows=10, cols=7, image_shape=img.shape, handedness="back")
    ref = np.loadtxt(shared_path(f"niftycal-laparoscope/coplanar/{side}-points-niftycal.txt"))
    d = np.linalg.norm(g.centers[ref[:, 0].astype(int)] - ref[:, 1:], axis=1)
    # Another program's detector, not ground truth: measured median 1.1-1.4 px, max 3.6 px.
    assert np.median(d) < 2.0 and d.max() < 5.0


def test_a_double_step_beside_a_gap_is_not_the_lattice():
    """Two plates side by side, as a fold's are, their columns closing up in perspective (steps growing 8% and
    6% a column), with a gap as wide as two of the second plate's steps. At the gap's edge the gap and the
    double step beyond it repeat each other better than any dot's own steps do, and the lattice grown from
    there took every other column of both plates."""
    def columns(x0, step, growth):
        return x0 + np.concatenate([[0], np.cumsum(step * growth ** np.arange(5))])

    xa = columns(100.0, 30.0, 1.08)
    xb = columns(0.0, 28.0, 1.06)
    xb += xa[-1] + xb[2]
    a = [(x, 100 + 42.0 * r) for r in range(5) for x in xa]
    b = [(x, 100 + 42.0 * r) for r in range(4) for x in xb]
    ellipses = [{"center": list(p), "semi_axes": [8.0, 8.0]} for p in a + b]
    found = 0
    for rows, plate in ((5, a), (4, b)):  # the lattice grows from the most regular dot, on either plate
        try:
            g = find_grid(ellipses, rows, 6, (480, 640), marked=False)
        except GridError as e:
            assert "the lattice found is 6 x" in str(e)  # the other plate's, whole
            continue
        assert sorted(map(tuple, g.centers.tolist())) == sorted(plate)
        found += 1
    assert found == 1


def _view(points, tilt_deg, roll_deg, axis_deg, distance=None):
    """Pixels of plane points (N, 2) in steps, centred on the origin, seen by a pinhole camera ``distance``
    away along the optical axis (default twice their extent, or 18 steps: a small grid is seldom seen from
    closer), f 1000 px, the plane tilted ``tilt_deg`` about an in-plane axis at ``axis_deg``, the camera
    rolled ``roll_deg``."""
    distance = 2.0 * max(np.ptp(points, axis=0).max(), 9.0) if distance is None else distance
    f = 1000.0
    from scipy.spatial.transform import Rotation

    a = np.radians(axis_deg)
    R = (Rotation.from_euler("z", roll_deg, degrees=True)
         * Rotation.from_rotvec(np.radians(tilt_deg) * np.array([np.cos(a), np.sin(a), 0.0]))).as_matrix()
    X = np.c_[points, np.zeros(len(points))] @ R.T + [0.0, 0.0, distance]
    return f * X[:, :2] / X[:, 2:] + [320.0, 240.0]


@settings(max_examples=100, deadline=None)
@given(rows=st.integers(3, 8), cols=st.integers(3, 10), tilt=st.one_of(st.floats(0, 60), st.just(0.0)),
       roll=st.floats(0, 360), axis=st.one_of(st.floats(0, 180), st.sampled_from([0.0, 45.0, 90.0])),
       gap=st.one_of(st.none(), st.floats(1.6, 3.2), st.sampled_from([2.0, 3.0])))
def test_any_view_of_a_grid_is_grown_whole(rows, cols, tilt, roll, axis, gap):
    """A grid seen from any side at up to 60 degrees of tilt, alone or beside a second grid (``rows`` x 4, its
    steps 10% shorter) a gap of 1.6-3.2 steps away (a fold's other plate; pushed to gaps of whole steps, where
    a double step repeats), its dots' exact centres. Asked for either plate's shape, `find_grid` grows from
    the most regular dot, on either plate: what it returns is a plate, whole, its ids following the plate
    (neighbours in the table are neighbours on the plate), either way round; and one of the two it returns.
    (3 x 1500 examples pass. From as close as the plates' own extent, up to 60 degrees, a step can differ
    by a third from its neighbour's, the growth's tolerance, and lattices came out short or sheared.)"""
    plates = [np.array([(c, r) for r in range(rows) for c in range(cols)], float)]
    if gap is not None:
        plates.append(np.array([(cols - 1 + gap + 0.9 * c, r) for r in range(rows) for c in range(4)]))
    xy = np.concatenate(plates)
    uv = _view(xy - xy.mean(axis=0), tilt, roll, axis)
    ellipses = [{"center": p.tolist(), "semi_axes": [10.0, 10.0]} for p in uv]
    first = np.cumsum([0] + [len(p) for p in plates])
    found = 0
    for k, n_cols in enumerate([cols, 4][:len(plates)]):
        try:
            g = find_grid(ellipses, rows, n_cols, (480, 640), marked=False)
        except GridError as e:
            assert "the lattice found is" in str(e) and len(plates) == 2  # (the other plate's)
            continue
        which = [j for j in range(len(plates)) if sorted(g.index.tolist()) == list(range(first[j], first[j + 1]))]
        assert which, "not one plate's dots, whole"
        table = xy[g.index].reshape(rows, n_cols, 2)
        d = np.abs(np.r_[np.diff(table, axis=1).reshape(-1, 2), np.diff(table, axis=0).reshape(-1, 2)])
        step_x = 1.0 if which[0] == 0 else 0.9  # (plate coordinates: columns along x, rows along y)
        along_x = np.isclose(d[:, 0], step_x) & np.isclose(d[:, 1], 0)
        along_y = np.isclose(d[:, 0], 0) & np.isclose(d[:, 1], 1)
        assert np.all(along_x | along_y)
        found += 1
    assert found


def test_a_grid_seen_close_and_at_a_slant_is_not_sheared():
    """8 x 7 dots seen at 60 degrees from 10 steps away: foreshortened, a diagonal to the next row's dot a
    column over can be shorter than a column, the seed's two shortest steps are then a row and that diagonal,
    and the lattice grown in them was the grid sheared (14 x 8 with 50 dots). It is re-indexed in the basis
    where the dots fill the smallest box, and grown again in that basis' steps."""
    xy = np.array([(c, r) for r in range(8) for c in range(7)], float)
    uv = _view(xy - xy.mean(axis=0), 60.0, 0.0, 90.0, distance=10.0)
    g = find_grid([{"center": p.tolist(), "semi_axes": [10.0, 10.0]} for p in uv], 8, 7, (480, 640), marked=False)
    table = xy[g.index].reshape(8, 7, 2)
    d = np.abs(np.r_[np.diff(table, axis=1).reshape(-1, 2), np.diff(table, axis=0).reshape(-1, 2)])
    assert sorted(g.index.tolist()) == list(range(56)) and np.all(d.sum(axis=1) == 1)


def _asymmetric_views(rows, cols, n):
    """``n`` rendered views of OpenCV's asymmetric grid (`target`), the second ones turned a quarter, with
    their truths."""
    from circlepose.simulate import render

    grid = {"grid": {"rows": rows, "cols": cols, "pitch": 40.0, "radius": 7.0, "asymmetric": True}}
    middle = [(2 * cols - 1) * 10.0, (rows - 1) * 10.0, 0.0]
    rng = np.random.default_rng(rows)
    views = []
    for k in range(n):
        R = cv2.Rodrigues(rng.normal(0, 0.35, 3) + [0, 0, (k % 2) * np.pi / 2])[0]
        T = np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(520, 650)]) - R @ middle
        cam = {"model": "opencv", "width": 640, "height": 480, "K": [[620.0, 0, 318], [0, 618, 243], [0, 0, 1]],
               "dist": [-0.12, 0.05, 0.001, -0.0008, 0], "R": R.tolist(), "T": T.tolist()}
        views.append(render({"camera": cam, "target": grid, "supersample": 4, "noise": 1.5, "seed": k}))
    return views


def _ids_right(g, truth):
    true = {c["id"]: c["projected_center_px"] for c in truth["circles"]}
    return sum(np.linalg.norm(g.centers[i] - true[i]) < 1.5 for i in np.flatnonzero(g.index >= 0))


def test_opencvs_asymmetric_grid_is_ordered_as_opencv_lays_it_out():
    """OpenCV's 4 x 11 (an odd number of rows: the handedness tells the layout from its mirror image), seen
    turned and tilted; every id on its dot, and the mirror's labelling where the handedness is the other."""
    for img, truth in _asymmetric_views(11, 4, 4):
        el = find_ellipses(img, params=GRID_PARAMS)
        g = find_grid(el, 11, 4, img.shape, handedness="back", asymmetric=True)  # the target's +z from the camera
        assert (g.index >= 0).all() and _ids_right(g, truth) == 44
        mirror = find_grid(el, 11, 4, img.shape, handedness="front", asymmetric=True)
        assert _ids_right(mirror, truth) == 4  # rows i and 10 - i swapped: only the middle row's ids stay
        with pytest.raises(GridError, match="does not fill an asymmetric 4 x 9 grid's 8 x 9"):
            find_grid(el, 9, 4, img.shape, asymmetric=True)


def test_an_asymmetric_grid_of_even_rows_takes_its_origin_from_the_hint():
    """With an even number of rows a half turn keeps the layout: the origin is the corner nearest the hint."""
    for img, truth in _asymmetric_views(6, 5, 2):
        el = find_ellipses(img, params=GRID_PARAMS)
        at = {c["id"]: np.array(c["projected_center_px"]) for c in truth["circles"]}
        g = find_grid(el, 6, 5, img.shape, origin_hint=at[0] + [3.0, -2.0], asymmetric=True)
        assert _ids_right(g, truth) == 30
        turned = find_grid(el, 6, 5, img.shape, origin_hint=at[29], asymmetric=True)
        np.testing.assert_array_equal(turned.index, g.index[::-1])  # (id k and id 29 - k swap places)
