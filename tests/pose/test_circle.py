"""circle_pose: the seed's example, round trips against forward projection, degenerate input."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from circlepose import circle_pose, seed
from circlepose.conics import conic_to_matrix, ellipse_to_conic
from circlepose.eig3 import eig_sym3
from circlepose.forward import circle_conic
from circlepose.pose import PoseStatus
from circlepose.pose.cone import cone_matrix
from tests.geometry import EPS, azimuths, circle_scene, distances_in_radii, fields, focals, radii, tilts

# Constant of the derived error bound (see `error_bound`): the largest
# observed err / (eps * condition) over 2 10^4 random scenes (singular cases
# oversampled) was 45 for normals and 1.4 for centres.
BOUND_C = 256.0


def error_bound(conic, focal):
    """Relative error bounds (centre, normal) that the problem's condition allows.

    The coefficients carry rounding of ``eps`` relative to the cone's largest
    eigenvalue ``l1`` (forward model and solver alike), so eigenvalues move by
    ``~eps l1`` and eigenvectors by ``eps l1 / gap``. With ``l1 >= l2 > 0 > l3``:
    the distance goes as ``1/sqrt(-l3)`` (relative error ``eps l1/|l3|``); the
    axis ``e3`` has gap ``l2 - l3``; the tilt ``n_x = sqrt((l1 - l2)/(l1 - l3))``
    moves by ``eps / n_x`` but never by more than ``sqrt(eps)`` (head-on), and
    ``e1`` (gap ``l1 - l2``) enters multiplied by ``n_x``: ``eps / sqrt(gap)``.
    """
    lam = np.linalg.eigvalsh(cone_matrix(conic, focal))[::-1]
    lam = lam * np.sign(lam[1])
    l1, l2, l3 = lam / lam[0]
    tilt_term = min(1.0 / np.sqrt(max(l1 - l2, EPS)), 1.0 / np.sqrt(EPS))
    normal = 1e-9 + BOUND_C * EPS * (1.0 / (l2 - l3) + tilt_term)
    center = normal + BOUND_C * EPS / abs(l3)
    return center, normal


def check_round_trip(center, normal, radius, focal):
    conic = circle_conic(center, normal, radius, focal)
    p = circle_pose(conic, focal, radius)
    tol_c, tol_n = error_bound(conic, focal)
    errs = [(np.linalg.norm(p.normal[k] - normal), np.linalg.norm(p.center[k] - center) / np.linalg.norm(center))
            for k in range(2) if p.valid[k]]
    n_err, c_err = min(errs)
    assert n_err <= tol_n, (n_err, tol_n)
    assert c_err <= tol_c, (c_err, tol_c)
    # Both solutions image to the same conic and face the camera.
    for k in range(2):
        if p.valid[k]:
            assert np.dot(p.normal[k], p.center[k]) < 0
            assert abs(np.linalg.norm(p.normal[k]) - 1) < 1e-12
    return p


class TestSeedExample:
    """Section V-A-1: f = 1, r = 4; values as the paper prints them."""

    def test_lambdas(self):
        lam, _, _ = eig_sym3(cone_matrix(seed.PRINTED_CONIC1, 1.0)[None])
        np.testing.assert_allclose(lam[0], seed.PRINTED_LAMBDAS1, atol=6e-4)

    @pytest.mark.parametrize("conic_kind", ["printed", "exact"])
    def test_normals_and_center(self, conic_kind):
        conic = seed.PRINTED_CONIC1 if conic_kind == "printed" else circle_conic(
            seed.CENTER_CAM1, seed.NORMAL_CAM1, seed.RADIUS, seed.FOCAL)
        p = circle_pose(conic, seed.FOCAL, seed.RADIUS)
        assert p.valid.all()
        # The printed conic has 3 decimals: its pose is good to about 1e-6 / 1e-3.
        tol_n, tol_c = (2e-6, 6e-4) if conic_kind == "printed" else (1e-12, 1e-11)
        for target in seed.PRINTED_NORMALS1:
            k = np.argmax([abs(np.dot(p.normal[j], target)) for j in range(2)])
            # The paper prints V12 with 4 decimals.
            np.testing.assert_allclose(p.normal[k], target, atol=max(tol_n, 6e-5 if target[0] != -0.5 else 5e-7))
        k = np.argmax([np.dot(p.normal[j], seed.NORMAL_CAM1) for j in range(2)])
        np.testing.assert_allclose(p.center[k], seed.CENTER_CAM1, atol=tol_c)
        np.testing.assert_allclose(p.center[k], seed.PRINTED_CENTER1, atol=5e-4 + tol_c)
        # The check the paper makes: back in the world, the centre is 0 and the normal +z.
        world = seed.R_WORLD_FROM_CAM @ p.center[k] + seed.T1_WORLD_FROM_CAM
        np.testing.assert_allclose(world, 0, atol=2 * tol_c)
        np.testing.assert_allclose(seed.R_WORLD_FROM_CAM @ p.normal[k], [0, 0, 1], atol=tol_n)


@given(fields, azimuths, distances_in_radii, tilts, st.floats(0, 360), radii, focals)
def test_round_trip(field, azimuth, distance, tilt, tilt_dir, radius, focal):
    center, normal = circle_scene(field, azimuth, distance * radius, tilt, tilt_dir)
    check_round_trip(center, normal, radius, focal)


@pytest.mark.parametrize("tilt", [0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2])
@pytest.mark.parametrize("field", [0.0, 30.0])
def test_near_head_on(tilt, field):
    center, normal = circle_scene(field, 10.0, 50.0, np.degrees(tilt), 40.0)
    p = check_round_trip(center, normal, 1.0, 2.0)
    if tilt == 0.0 and field == 0.0:
        assert p.valid.tolist() == [True, False]
        np.testing.assert_allclose(p.normal[0], [0, 0, -1], atol=1e-15)
        np.testing.assert_array_equal(p.center[1], 0.0)
        # +0.0, not -0.0, which JSON would print as "-0.0"
        assert np.copysign(1.0, p.normal[0][:2]).tolist() == [1.0, 1.0]


@pytest.mark.parametrize("tilt", [89.0, 89.9, 89.99, 89.999])
def test_near_grazing(tilt):
    center, normal = circle_scene(20.0, 30.0, 20.0, tilt, 75.0)
    check_round_trip(center, normal, 1.0, 1.0)


def test_grazing_past_rounding_is_flagged_not_wrong():
    # Far and edge-on: the cone's |l3| / l1 ~ (r/D)^2 cos^2(tilt) = 1e-16 is
    # under rounding (DEGENERATE_RTOL = 16 eps): refused rather than guessed.
    center, normal = circle_scene(20.0, 30.0, 1e4, 89.9999, 75.0)
    p = circle_pose(circle_conic(center, normal, 1.0, 1.0)[None], 1.0, 1.0)
    assert p.status[0] in (PoseStatus.DEGENERATE, PoseStatus.NOT_ELLIPSE) and not p.valid.any()


def test_two_solutions_image_the_same_conic():
    center, normal = circle_scene(25.0, 100.0, 30.0, 40.0, 10.0)
    conic = circle_conic(center, normal, 2.0, 1.5)
    p = circle_pose(conic, 1.5, 2.0)
    for k in range(2):
        np.testing.assert_allclose(circle_conic(p.center[k], p.normal[k], 2.0, 1.5), conic, atol=1e-12)


def test_batch_matches_single_and_matrix_input():
    rng = np.random.default_rng(1)
    scenes = [circle_scene(rng.uniform(0, 50), rng.uniform(0, 360), rng.uniform(5, 100), rng.uniform(0, 80),
                           rng.uniform(0, 360)) for _ in range(50)]
    conics = np.array([circle_conic(c, n, 1.0, 1.0) for c, n in scenes])
    focal = rng.uniform(0.5, 3, 50)
    radius = rng.uniform(0.5, 3, 50)
    batch = circle_pose(conics * focal[:, None] ** np.array([0, 0, 0, 1, 1, 2]), focal, radius)
    for i in range(50):
        one = circle_pose(conics[i] * focal[i] ** np.array([0, 0, 0, 1, 1, 2]), focal[i], radius[i])
        np.testing.assert_array_equal(one.center, batch.center[i])
        np.testing.assert_array_equal(one.normal, batch.normal[i])
    mat = circle_pose(conic_to_matrix(conics), 1.0, 1.0)
    np.testing.assert_allclose(mat.center, circle_pose(conics, 1.0, 1.0).center, rtol=1e-13)
    np.testing.assert_allclose(batch.center / radius[:, None, None],
                               circle_pose(conics, 1.0, 1.0).center, rtol=1e-9)


def test_scale_of_conic_does_not_matter():
    conic = circle_conic(*circle_scene(20, 30, 40, 30, 50), 1.0, 1.0)
    a = circle_pose(conic, 1.0, 1.0)
    for s in (1e-200, -3.0, 1e150):
        b = circle_pose(conic * s, 1.0, 1.0)
        np.testing.assert_allclose(b.center, a.center, rtol=error_bound(conic, 1.0)[0])


BAD = {
    "hyperbola": ([1, 0, -1, 0, 0, -1], 1.0, 1.0, PoseStatus.NOT_ELLIPSE),
    "parabola": ([1, 0, 0, 0, -1, 0], 1.0, 1.0, PoseStatus.NOT_ELLIPSE),
    "imaginary": ([1, 0, 1, 0, 0, 1], 1.0, 1.0, PoseStatus.IMAGINARY),
    "point": ([1, 0, 1, 0, 0, 0], 1.0, 1.0, PoseStatus.DEGENERATE),
    "zero": ([0, 0, 0, 0, 0, 0], 1.0, 1.0, PoseStatus.DEGENERATE),
    "nan": ([1, 0, 1, np.nan, 0, -1], 1.0, 1.0, PoseStatus.NOT_FINITE),
    "inf": ([1, 0, 1, 0, np.inf, -1], 1.0, 1.0, PoseStatus.NOT_FINITE),
    "focal0": ([1, 0, 1, 0, 0, -1], 0.0, 1.0, PoseStatus.BAD_FOCAL),
    "focal_neg": ([1, 0, 1, 0, 0, -1], -1.0, 1.0, PoseStatus.BAD_FOCAL),
    "focal_nan": ([1, 0, 1, 0, 0, -1], np.nan, 1.0, PoseStatus.BAD_FOCAL),
    "radius0": ([1, 0, 1, 0, 0, -1], 1.0, 0.0, PoseStatus.BAD_RADIUS),
    "radius_neg": ([1, 0, 1, 0, 0, -1], 1.0, -2.0, PoseStatus.BAD_RADIUS),
    "radius_inf": ([1, 0, 1, 0, 0, -1], 1.0, np.inf, PoseStatus.BAD_RADIUS),
    # Beyond float64: the head-on one's inf * 0 was a NaN centre, the tilted one's inf - inf.
    "overflow_head_on": ([1, 0, 1, 0, 0, -1], 10.0, 1e308, PoseStatus.OVERFLOW),
    "overflow_tilted": ([1, 0, 1.1, 0, 0, -1], 10.0, 1e308, PoseStatus.OVERFLOW),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_single_raises(name):
    conic, f, r, _ = BAD[name]
    with pytest.raises(ValueError):
        circle_pose(conic, f, r)


def test_plane_through_lens_centre():
    # A circle whose plane contains the lens centre images as a line segment.
    center = np.array([1.0, 2.0, 10.0])
    normal = np.cross(center, [1.0, 0.0, 0.0])
    conic = circle_conic(center, normal, 1.0, 1.0)
    with pytest.raises(ValueError, match="not an ellipse|degenerate"):
        circle_pose(conic, 1.0, 1.0)


def test_bad_rows_in_batch_are_flagged_not_raised():
    good = circle_conic(*circle_scene(10, 20, 30, 40, 50), 1.0, 1.0)
    names = sorted(BAD)
    conics = np.array([good] + [BAD[n][0] for n in names] + [good], dtype=float)
    focal = np.array([1.0] + [BAD[n][1] for n in names] + [1.0])
    radius = np.array([1.0] + [BAD[n][2] for n in names] + [1.0])
    p = circle_pose(conics, focal, radius)
    assert p.status.tolist() == [0] + [int(BAD[n][3]) for n in names] + [0]
    assert p.valid[0].all() and p.valid[-1].all()
    assert not p.valid[1:-1].any()
    assert np.isfinite(p.center).all() and np.isfinite(p.normal).all()
    np.testing.assert_array_equal(p.center[1:-1], 0.0)
    assert len(p.reasons) == len(conics)


def test_bad_shapes():
    with pytest.raises(ValueError):
        circle_pose(np.zeros((3, 5)), 1.0, 1.0)
    with pytest.raises(ValueError):
        circle_pose(np.zeros((3, 6)), np.ones(4), 1.0)
    with pytest.raises(ValueError):
        circle_pose(np.array([["a"] * 6]), 1.0, 1.0)
    # numpy's own words ("inhomogeneous shape", "could not convert string"), and "2" taken as 2:
    with pytest.raises(ValueError, match="rows of unequal length"):
        circle_pose([[1, 0, 1, 0, 0, -0.01], [1, 0, 1]], 1.0, 1.0)
    for focal, radius in (("x", 1.0), (1.0, "2"), (1.0, [1.0, "a"])):
        with pytest.raises(ValueError, match=r"(focal|radius) must be a number or an array of them"):
            circle_pose([[1, 0, 1, 0, 0, -0.01]] * 2, focal, radius)
    # A batch of batches was six rows, flat (and (2, 2, 3, 3) refused): its shape was lost without a word.
    for bad in ((2, 3, 6), (3, 1, 6), (2, 2, 3, 3)):
        with pytest.raises(ValueError, match=r"must have shape \(N, 6\) or \(N, 3, 3\)"):
            circle_pose(np.ones(bad), 1.0, 1.0)


def test_ellipse_far_off_axis_in_pixel_like_units():
    # A conic given with large focal (pixel units): f = 800, ellipse 300 px off-centre.
    conic = ellipse_to_conic([300.0, -200.0], [40.0, 25.0], 30.0)
    p = circle_pose(conic, 800.0, 10.0)
    assert p.valid.all()
    for k in range(2):
        np.testing.assert_allclose(circle_conic(p.center[k], p.normal[k], 10.0, 800.0), conic, atol=1e-11)
