"""The bundle adjustment with each dot free: OpenCV's release-object method where both run, the truth on
synthetic views (some dots missing), the deviations' honesty, nearly head-on views (`multiview.released_bundle`'s
starts)."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from circlepose.calibration.dot_bundle import MIN_VIEWS, dot_bundle
from circlepose.calibration.multiview import aligned, released_bundle

K_TRUE = np.array([[540.0, 0, 322], [0, 545, 238], [0, 0, 1]])
DIST_TRUE = np.array([-0.1, 0.05, 0.001, -0.001, 0.0])
SIZE = (640, 480)
ROWS, COLS, PITCH = 6, 7, 20.0
GRID = np.array([(x * PITCH, y * PITCH, 0.0) for y in range(ROWS) for x in range(COLS)])
FIXED = COLS - 1  # the first row's last dot, as `multiview` holds it


def _views(n_views, seed, noise=0.0, offsets=0.4):
    """A card whose dots are off the grid by up to ``offsets`` in each axis, its images from ``n_views``
    poses tilted 0.2-0.6 rad, with white ``noise`` (px): ``(card, rvecs, tvecs, points)``."""
    rng = np.random.default_rng(seed)
    card = GRID + rng.uniform(-offsets, offsets, GRID.shape)
    mid = GRID.mean(axis=0)
    rvecs, tvecs, points = [], [], []
    for k in range(n_views):
        axis = np.array([np.cos(k * 2.4), np.sin(k * 2.4), 0.1 * rng.normal()])
        rvec = (0.2 + 0.4 * (k % 3) / 2) * axis / np.linalg.norm(axis)
        tvec = np.array([0, 0, 260.0]) - cv2.Rodrigues(rvec)[0] @ mid
        p = cv2.projectPoints(card, rvec, tvec, K_TRUE, DIST_TRUE)[0].reshape(-1, 2)
        rvecs.append(rvec)
        tvecs.append(tvec)
        points.append(p + rng.normal(0, noise, p.shape))
    return card, rvecs, tvecs, points


def _flat_start(rows, points):
    """OpenCV's flat-card calibration: one of `multiview.released_bundle`'s starts."""
    _, K, d, rvecs, tvecs = cv2.calibrateCamera([GRID[r].astype(np.float32) for r in rows],
                                                [p.astype(np.float32) for p in points], SIZE, None, None)
    return K, d, rvecs, tvecs


def test_the_same_minimum_as_opencvs_release_object_method():
    """On views that show every dot, OpenCV's ``calibrateCameraRO`` (the same gauge) and `dot_bundle` reach
    the same camera, card and formal deviations: within a thousandth of the deviations (measured: 5e-5 at
    most, where `dot_bundle` stops; the card within 2e-5 mm)."""
    _, _, _, points = _views(6, seed=1, noise=0.05)
    points = [p.astype(np.float32).astype(np.float64) for p in points]  # what OpenCV sees
    rows = [np.arange(len(GRID))] * len(points)
    rms, K, d, _, _, card, std, *_ = cv2.calibrateCameraROExtended(
        [GRID.astype(np.float32)] * len(points), [p.astype(np.float32) for p in points], SIZE, FIXED, None, None)
    b = dot_bundle(rows, points, *_flat_start(rows, points), GRID, range(5), FIXED)
    assert b.rms_px == pytest.approx(rms, rel=1e-6)
    ours = np.r_[b.K[[0, 1, 0, 1], [0, 1, 2, 2]], b.dist[:5]]
    theirs = np.r_[K[[0, 1, 0, 1], [0, 1, 2, 2]], d.ravel()[:5]]
    assert np.all(np.abs(ours - theirs) < 1e-3 * std.ravel()[:9])
    np.testing.assert_allclose(b.card, card.reshape(-1, 3), atol=1e-3)
    np.testing.assert_allclose(b.std_intrinsics[:9], std.ravel()[:9], rtol=1e-3)


def test_the_truth_from_views_with_dots_missing():
    """Without noise, from views that each miss some dots (which OpenCV's method refuses): the camera exactly
    and the card up to the similarity the gauge leaves; a dot fewer than `MIN_VIEWS` views show stays put,
    its images left out."""
    card, _, _, points = _views(8, seed=2)
    rng = np.random.default_rng(3)
    rows = [np.sort(rng.choice(len(GRID), len(GRID) - 6, replace=False)) for _ in points]
    rare = 20
    rows = [r[r != rare] if k else np.union1d(r, [rare]) for k, r in enumerate(rows)]  # in one view only
    points = [p[r] for p, r in zip(points, rows)]
    b = dot_bundle(rows, points, *_flat_start(rows, points), GRID, range(5), FIXED)
    assert b.rms_px < 1e-6 and b.per_view_rms_px.max() < 1e-6 and b.left_out == 1
    np.testing.assert_allclose(b.K, K_TRUE, atol=1e-6)
    np.testing.assert_allclose(b.dist[:5], DIST_TRUE, atol=1e-7)
    seen = np.ones(len(GRID), bool)
    seen[rare] = False
    np.testing.assert_allclose(aligned(b.card[seen], card[seen]), card[seen], atol=1e-6)
    assert not b.free[rare].any() and np.array_equal(b.card[rare], GRID[rare])
    assert b.free.sum() == 3 * (len(GRID) - 3) - 1  # the gauge: two dots and a depth held


def test_formal_deviations_are_honest_for_white_noise():
    """Over 60 noisy sets of 12 views (0.1 px), the intrinsics' errors over their formal deviations have an
    RMS near 1 (measured over 150 sets: 0.99-1.14; flat card and flat fit 0.90-1.02; from 6 views 1.04-1.32,
    where each dot's 3 unknowns have 12 coordinates: the first-order deviations fall short), and the card
    comes back to about 0.1 mm after the similarity."""
    z, card_err = [], []
    for seed in range(60):
        card, _, _, points = _views(12, seed=10 + seed, noise=0.1)
        rows = [np.arange(len(GRID))] * len(points)
        b = dot_bundle(rows, points, *_flat_start(rows, points), GRID, range(5), FIXED)
        z.append((b.K[[0, 1, 0, 1], [0, 1, 2, 2]] - K_TRUE[[0, 1, 0, 1], [0, 1, 2, 2]]) / b.std_intrinsics[:4])
        card_err.append(np.sqrt(np.mean(np.sum((aligned(b.card, card) - card) ** 2, axis=1))))
    rms_z = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms_z > 0.7) & (rms_z < 1.4)), rms_z
    assert np.median(card_err) < 0.2


def test_bad_input():
    _, _, _, points = _views(3, seed=4)
    rows = [np.arange(len(GRID))] * 3
    start = _flat_start(rows, points)
    with pytest.raises(ValueError, match="fixed dot"):
        dot_bundle(rows, points, *start, GRID, range(5), 0)
    with pytest.raises(ValueError, match="one image point per dot"):
        dot_bundle(rows, [p[:-1] for p in points], *start, GRID, range(5), FIXED)
    with pytest.raises(ValueError, match="do not fix the camera"):  # one view: the card could be anything
        dot_bundle(rows[:1] * 2, points[:1] * 2, start[0], start[1], start[2][:1] * 2, start[3][:1] * 2, GRID,
                   range(5), FIXED)


def test_held_principal_point():
    """``intrinsics=(0, 1)`` holds cx, cy where the start has them: the truth's when started there (then
    the rest is the truth, without noise), and with no deviation."""
    card, _, _, points = _views(6, seed=5)
    rows = [np.arange(len(GRID))] * len(points)
    K, d, rvecs, tvecs = _flat_start(rows, points)
    K[:2, 2] = K_TRUE[:2, 2]
    b = dot_bundle(rows, points, K, d, rvecs, tvecs, GRID, range(5), FIXED, intrinsics=(0, 1))
    assert b.rms_px < 1e-6 and np.array_equal(b.K[:2, 2], K_TRUE[:2, 2]) and np.all(b.std_intrinsics[2:4] == 0)
    np.testing.assert_allclose(b.K, K_TRUE, atol=1e-6)


def _tilted_views(log_tilt, n_views, seed):
    """A card whose dots are off the grid by up to 0.4 mm, seen from ``n_views`` poses tilted 0.5-1 times
    ``10^log_tilt`` rad about random axes in its plane, 0.05 px of noise: ``(rvecs, tvecs, points)``."""
    rng = np.random.default_rng(seed)
    card = GRID + rng.uniform(-0.4, 0.4, GRID.shape)
    rvecs, tvecs, points = [], [], []
    for _ in range(n_views):
        turn = rng.uniform(0, 2 * np.pi)
        rvec = 10**log_tilt * rng.uniform(0.5, 1.0) * np.array([np.cos(turn), np.sin(turn), 0.0])
        tvec = np.array([0, 0, 260.0]) - cv2.Rodrigues(rvec)[0] @ GRID.mean(axis=0)
        p = cv2.projectPoints(card, rvec, tvec, K_TRUE, DIST_TRUE)[0].reshape(-1, 2)
        rvecs.append(rvec)
        tvecs.append(tvec)
        points.append(p + rng.normal(0, 0.05, p.shape))
    return rvecs, tvecs, points


def _variances_above(rms, lower, n_views):
    """How far the squared residuals at ``rms`` lie above those at ``lower`` (``dot_bundle``'s, from which the
    degrees of freedom), in variances per degree of freedom."""
    m = n_views * len(GRID)
    dof = 2 * m - (9 + 6 * n_views) - int(lower.free.sum())
    return (rms**2 - lower.rms_px**2) * dof / lower.rms_px**2


@settings(max_examples=30, deadline=None)
@given(st.floats(-2.5, -0.2), st.integers(3, 12), st.integers(0, 2**31))
def test_nearly_head_on_views_are_refused_or_at_a_minimum(log_tilt, n_views, seed):
    """`multiview.released_bundle` (what ``calibrate images --target-dots`` runs) on views tilted 10^-2.5 to
    0.6 rad (head-on, where a free card's depths and the focal length trade off, is the singular case): a
    clear refusal (``ValueError``, among them not converged), or nothing NaN and a minimum, which a restart
    from it lowers by under 1e-3 variances.

    Not always the lowest (`test_the_two_starts`), nor within a few formal deviations of the truth: they
    are first-order, and at 0.18 rad from 5 views (fx +- 22 px) the minimum lay 6 of them away;
    `multiview.calibrate_images`' jackknife sees that spread. Where the views fix fx worse still there is
    no one minimum to ask for: at 0.1 rad from 3 views (fx +- 35 px) two starts reach minima 70 px apart
    in cy, 2.5 variances apart."""
    rvecs, tvecs, points = _tilted_views(log_tilt, n_views, seed)
    rows = [np.arange(len(GRID))] * n_views
    try:
        card, _, (rms, K, d, rvecs, tvecs, std, std_poses, _), _ = released_bundle(rows, points, SIZE, 0, GRID,
                                                                                   FIXED)
    except (ValueError, cv2.error):
        return
    assert np.all(np.isfinite(K)) and np.all(np.isfinite(card)) and np.isfinite(rms)
    assert not np.isnan(std).any() and not np.isnan(std_poses).any()
    again = dot_bundle(rows, points, K, d, rvecs, tvecs, card, range(5), FIXED)
    assert _variances_above(rms, again, n_views) < 1e-3


@pytest.mark.parametrize("log_tilt, n_views, seed, lowest", [(-0.6215061972697866, 11, 1179130161, True),
                                                             (-0.36301409076135327, 5, 873196945, True),
                                                             (-0.3315855354912056, 5, 1764248067, False)])
def test_the_two_starts(log_tilt, n_views, seed, lowest):
    """Views that fix fx to 0.5-0.7% (0.2-0.5 rad of tilt), where the flat card's start alone (its distortion
    fitted to the card's bends) ends 3.6-6.7 variances above the minimum that a start at the true camera
    reaches: with the release-object method's own start too (`multiview.released_bundle`), that minimum in
    two of the three sets found among 49 random ones; in the third, OpenCV's release-object fit ends where
    circlepose's does."""
    rvecs, tvecs, points = _tilted_views(log_tilt, n_views, seed)
    rows = [np.arange(len(GRID))] * n_views
    from_truth = dot_bundle(rows, points, K_TRUE, DIST_TRUE, rvecs, tvecs, GRID, range(5), FIXED)
    flat_only = dot_bundle(rows, points, *_flat_start(rows, points), GRID, range(5), FIXED)
    assert _variances_above(flat_only.rms_px, from_truth, n_views) > 3
    _, _, (rms, K, *_), _ = released_bundle(rows, points, SIZE, 0, GRID, FIXED)
    if lowest:
        assert _variances_above(rms, from_truth, n_views) < 1e-3
    else:
        rms_ro, K_ro, *_ = cv2.calibrateCameraRO([GRID.astype(np.float32)] * n_views,
                                                 [p.astype(np.float32) for p in points], SIZE, FIXED, None, None)
        assert rms == pytest.approx(rms_ro, rel=1e-4) and np.allclose(K, K_ro, atol=0.05)
