"""two_view_pose: the seed's example (radius unknown), general motions, bad input."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from circlepose import seed, two_view_pose
from circlepose.forward import circle_conic
from circlepose.pose import PoseStatus
from tests.geometry import circle_scene, rotate_about, tilts, unit
from tests.pose.test_circle import error_bound


def test_seed_example_printed_conics():
    p = two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, seed.FOCAL, shift=seed.SHIFT)
    assert round(float(p.radius), 3) == seed.PRINTED_RADIUS2
    # The paper prints z = 27.810 here and 27.811 in Example 1: the exact value is 27.8109.
    np.testing.assert_allclose(p.center, seed.PRINTED_CENTER2, atol=1.5e-3)
    np.testing.assert_allclose(p.normal, seed.PRINTED_NORMALS1[0], atol=2e-6)
    assert p.normal_angle_deg < 1e-3


def test_seed_example_exact():
    c2 = seed.CENTER_CAM1 - [0, 0, seed.SHIFT]
    k1 = circle_conic(seed.CENTER_CAM1, seed.NORMAL_CAM1, seed.RADIUS, 1.0)
    k2 = circle_conic(c2, seed.NORMAL_CAM1, seed.RADIUS, 1.0)
    p = two_view_pose(k1, k2, 1.0, shift=seed.SHIFT)
    np.testing.assert_allclose(p.radius, 4.0, rtol=1e-12)
    np.testing.assert_allclose(p.center, seed.CENTER_CAM1, rtol=1e-12)
    np.testing.assert_allclose(p.normal, seed.NORMAL_CAM1, atol=1e-12)
    # The same with the motion given as (R, t).
    q = two_view_pose(k1, k2, 1.0, R_cam2_from_cam1=np.eye(3), t_cam2_from_cam1=[0, 0, -seed.SHIFT])
    np.testing.assert_allclose(q.center, p.center, rtol=1e-14)


@given(st.floats(0, 40), st.floats(0, 360), st.floats(5, 200), tilts, st.floats(0, 360),
       st.floats(0.1, 10), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 15))
def test_round_trip_any_motion(field, az, dist, tilt, tdir, radius, tx, ty, tz, rot_deg):
    center1, normal1 = circle_scene(field, az, dist * radius, tilt, tdir)
    axis = unit(np.array([tx, ty, tz]) + [0.3, 0.2, 0.1])
    R = np.array([rotate_about(axis, np.radians(rot_deg), e) for e in np.eye(3)]).T
    t = 0.2 * dist * radius * np.array([tx, ty, tz])
    center2, normal2 = R @ center1 + t, R @ normal1
    if center2[2] < 2 * radius or np.linalg.norm(t) < 1e-3 * dist * radius or np.dot(normal2, center2) > -0.05 * np.linalg.norm(center2):
        return  # circle behind, edge-on to, or too close to camera 2, or no baseline
    if np.linalg.norm(np.cross(unit(R.T @ t), unit(center1))) < 1e-3:
        return  # camera 2 on the line of sight: both views have the same mirror ambiguity (module docstring)
    k1 = circle_conic(center1, normal1, radius, 1.0)
    k2 = circle_conic(center2, normal2, radius, 1.0)
    p = two_view_pose(k1, k2, 1.0, R_cam2_from_cam1=R, t_cam2_from_cam1=t)
    # Each view's own condition (see test_circle.error_bound), amplified by the
    # baseline: r comes from a difference of the two unit-radius centres.
    (c1, n1), (c2, n2) = error_bound(k1, 1.0), error_bound(k2, 1.0)
    amp = dist * radius / np.linalg.norm(t)
    tol_c, tol_n = 1e-9 + 4 * amp * max(c1, c2), 1e-9 + 4 * max(n1, n2)
    assert abs(p.radius - radius) <= tol_c * radius
    assert np.linalg.norm(p.center - center1) <= tol_c * dist * radius
    assert np.linalg.norm(p.normal - normal1) <= tol_n


def test_batch_and_bad_rows():
    c2 = seed.CENTER_CAM1 - [0, 0, seed.SHIFT]
    k1 = circle_conic(seed.CENTER_CAM1, seed.NORMAL_CAM1, seed.RADIUS, 1.0)
    k2 = circle_conic(c2, seed.NORMAL_CAM1, seed.RADIUS, 1.0)
    bad = [1, 0, -1, 0, 0, -1]
    p = two_view_pose(np.array([k1, bad, k1]), np.array([k2, k2, k2]), 1.0, shift=seed.SHIFT)
    assert p.valid.tolist() == [True, False, True]
    assert p.status[1] != 0 and np.all(p.center[1] == 0) and np.isfinite(p.center).all()


def test_a_long_motion_scales_the_pose_exactly_until_it_overflows():
    p = two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, 1.0, shift=20.0)
    far = two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, 1.0, shift=20.0 * 2.0**1000)
    assert far.radius == p.radius * 2.0**1000 and np.array_equal(far.center, p.center * 2.0**1000)
    assert np.array_equal(far.normal, p.normal)
    with pytest.raises(ValueError, match="beyond float64's range"):  # (the centre is 1.4 shifts away)
        two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, 1.0, shift=1.7e308)
    batch = two_view_pose([seed.PRINTED_CONIC1] * 2, [seed.PRINTED_CONIC2] * 2, 1.0, shift=1.7e308)
    assert not batch.valid.any() and (batch.status == PoseStatus.OVERFLOW).all()
    assert np.array_equal(batch.radius, [0, 0]) and not batch.center.any()


def test_bad_motion():
    with pytest.raises(ValueError, match="other than 0"):  # (was "no common circle ... check the direction")
        two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, 1.0, shift=0.0)
    with pytest.raises(ValueError, match="motion must not be zero"):
        two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, 1.0, R_cam2_from_cam1=np.eye(3),
                      t_cam2_from_cam1=[0, 0, 0.0])
    with pytest.raises(ValueError):
        two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, 1.0)
    with pytest.raises(ValueError, match="rotation"):
        two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, 1.0, R_cam2_from_cam1=2 * np.eye(3),
                      t_cam2_from_cam1=[0, 0, 1.0])
