"""Concentric circles' shared pose (`pose.concentric`) against forward-projected circles."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from circlepose.forward import circle_conic
from circlepose.pose import circle_pose
from circlepose.pose.concentric import concentric_choice
from tests.geometry import circle_scene


def _solutions(center, normal, radii, focal=1.0):
    p = circle_pose(np.array([circle_conic(center, normal, r, focal) for r in radii]), focal, 1.0)
    truth = [int(np.argmax([abs(p.normal[i, j] @ normal) if p.valid[i, j] else -1 for j in range(2)]))
             for i in range(len(radii))]
    return p, truth


def test_a_washer_close_up_is_chosen_and_far_off_is_not():
    # 40 and 30 mm radius, 35 degrees: the false solutions' centres 2 mm apart at 300 mm, 0.2 at 3000.
    n = np.array([0.0, np.sin(np.radians(35)), -np.cos(np.radians(35))])
    std_c, std_n = np.full((2, 2, 3), 0.05 / 40), np.full((2, 2), 0.05)  # 0.05 mm, 0.05 degrees
    p, truth = _solutions(np.array([30.0, -20.0, 300.0]), n, [40.0, 30.0])
    choice, chi2, runner_up = concentric_choice(p.center, p.normal, p.valid, std_c, std_n, [40.0, 30.0])
    assert choice == truth and chi2 < 1e-12 and runner_up > 100
    # At 3000 mm the false centres are 0.22 mm apart, their normals 0.004 degrees: within such a view's errors.
    p, truth = _solutions(np.array([30.0, -20.0, 3000.0]), n, [40.0, 30.0])
    assert concentric_choice(p.center, p.normal, p.valid, std_c * 10, std_n * 4, [40.0, 30.0])[0] is None


def test_deviations_that_understate_the_errors_widen_the_margin():
    # Noisy solutions whose deviations are 10x too small: chi2 per degree of freedom ~ 100, so the margin too.
    n = np.array([0.0, np.sin(np.radians(35)), -np.cos(np.radians(35))])
    p, truth = _solutions(np.array([30.0, -20.0, 1000.0]), n, [40.0, 30.0])
    rng = np.random.default_rng(0)
    centers = p.center + rng.normal(0, 0.3 / 40, p.center.shape)  # 0.3 mm
    normals = p.normal + rng.normal(0, np.radians(0.03), p.normal.shape)
    normals /= np.linalg.norm(normals, axis=2, keepdims=True)
    honest = concentric_choice(centers, normals, p.valid, np.full((2, 2, 3), 0.3 / 40), np.full((2, 2), 0.03),
                               [40.0, 30.0])
    optimistic = concentric_choice(centers, normals, p.valid, np.full((2, 2, 3), 0.03 / 40), np.full((2, 2), 0.003),
                                   [40.0, 30.0])
    assert optimistic[1] > 50 * honest[1] and optimistic[0] in (None, truth)


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 30), st.floats(0, 360), st.sampled_from([100.0, 300.0, 1000.0, 1e4]),
       st.one_of(st.floats(0, 5), st.floats(5, 85), st.floats(85, 89.9)), st.floats(0, 360),
       st.lists(st.floats(0.2, 0.95), min_size=1, max_size=3, unique=True))
def test_exact_circles_are_never_given_the_false_pose(field, azimuth, distance, tilt, tilt_dir, ratios):
    # From head-on to grazing, near and far: with exact conics the true combination has chi2 0, so a choice,
    # where the margin allows one, is the truth.
    center, normal = circle_scene(field, azimuth, distance, tilt, tilt_dir)
    radii = [40.0] + [40.0 * f for f in sorted(ratios, reverse=True)]
    p, truth = _solutions(center, normal, radii)
    if not p.valid.any(axis=1).all():
        return
    k = len(radii)
    choice, _, _ = concentric_choice(p.center, p.normal, p.valid, np.full((k, 2, 3), 1e-3 / 40),
                                     np.full((k, 2), 1e-3), radii)
    if choice is not None:
        for i in range(k):  # (head-on, the two solutions are one: either is the truth)
            assert abs(p.normal[i, choice[i]] @ normal) > np.cos(np.radians(0.01)) or choice[i] == truth[i]
