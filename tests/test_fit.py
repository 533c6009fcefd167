"""Ellipse fitting: exact on exact points, arcs, statistics against the KCR bound, outliers, failures."""

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from circlepose.fit import (_residuals_jacobian, algebraic_start, correlated_covariance, covariance, fit_ellipse,
                            fit_ellipses, nearest_foot, taubin_conic)
from circlepose.conics import conic_to_ellipse


def ellipse_points(xc, yc, a, b, th, t):
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return np.stack([a * np.cos(t), b * np.sin(t)], axis=1) @ R.T + [xc, yc]


@given(st.floats(-500, 500), st.floats(-500, 500), st.floats(3, 200), st.floats(0.2, 1.0), st.floats(0, np.pi),
       st.floats(np.pi / 2, 2 * np.pi), st.floats(0, 2 * np.pi))
def test_exact_points_exact_fit(xc, yc, a, ratio, th, arc, t0):
    b = a * ratio
    p = ellipse_points(xc, yc, a, b, th, t0 + np.linspace(0, arc, 50))
    fit = fit_ellipse(p)
    assert fit
    np.testing.assert_allclose(fit.center, [xc, yc], atol=1e-6 * a)
    np.testing.assert_allclose(fit.semi_axes, [a, b], rtol=1e-6)
    assert fit.rms < 1e-6 * a


@given(st.floats(5, 80), st.one_of(st.floats(0.3, 1.0), st.floats(0.98, 1.0)), st.floats(0, np.pi),
       st.floats(0.02, 0.3), st.integers(0, 2**32 - 1))
def test_settled_steps_stop_within_the_tolerance(a, ratio, th, sigma, seed):
    """Steps taken without evaluating the model (`fit.settled`) leave the fit within 1/20 of a standard
    deviation of the converged minimum, near circles (where the angle bends) included. The noise stays
    under a tenth of the smallest radius of curvature, where each point's nearest foot is unique (beyond
    it, near the evolute, the reference's own cold-started feet may pick another branch)."""
    from scipy.optimize import least_squares

    assume(sigma < 0.1 * a * ratio**2)
    rng = np.random.default_rng(seed)
    p = ellipse_points(50.0, -20.0, a, a * ratio, th, np.linspace(0, 2 * np.pi, 120, endpoint=False))
    p += rng.normal(0, sigma, p.shape)
    start = np.array([50.3, -20.2, a * 1.01 + 0.3, a * ratio * 0.99, th + 0.05])  # a blob's moments are this far off
    fit = fit_ellipse(p, initial=start)
    assert fit
    ref = least_squares(lambda q: _residuals_jacobian(p, q)[0], fit.params, method="lm", xtol=1e-15, ftol=1e-15)
    q_ref = ref.x.copy()
    if q_ref[2] < q_ref[3]:
        q_ref[2], q_ref[3], q_ref[4] = q_ref[3], q_ref[2], q_ref[4] + np.pi / 2
    std = np.sqrt(np.diag(fit.cov))[:4]
    err = np.abs(np.r_[fit.center, fit.semi_axes] - q_ref[:4]) / std
    assert err.max() <= 0.05, err


def test_taubin_is_close_and_centred():
    p = ellipse_points(1000.0, 2000.0, 30, 20, 0.4, np.linspace(0, 2 * np.pi, 30, endpoint=False))
    e = conic_to_ellipse(taubin_conic(p))
    np.testing.assert_allclose(e.center, [1000, 2000], atol=1e-8)


@given(st.sampled_from([1e-3, 1.0, 1e3]), st.sampled_from([0.0, 1e4, 1e6]), st.floats(3, 200),
       st.one_of(st.floats(0.05, 1.0), st.floats(0.999, 1.0), st.just(1.0)), st.floats(0, np.pi),
       st.floats(np.pi / 2, 2 * np.pi))
def test_the_algebraic_start_is_exact_on_exact_points(scale, offset, a, ratio, th, arc):
    """Any conic through exact points is the ellipse, at any scale, far from the origin, circles and
    slivers included; the angle is the major axis's (a circle's is no parameter)."""
    a *= scale
    p = ellipse_points(10 * scale + offset, -20 * scale + offset, a, a * ratio, th, 0.3 + np.linspace(0, arc, 40))
    q = algebraic_start(p[:, 0].copy(), p[:, 1].copy())
    tol = 1e-8 + 1e-13 * offset / (a * ratio**2)  # (the points' rounding, offset eps, grown on an arc)
    np.testing.assert_allclose(q[:4], [10 * scale + offset, -20 * scale + offset, a, a * ratio], rtol=0,
                               atol=tol * a)
    if ratio < 0.99:
        assert abs(np.sin(q[4] - th)) < 1e-6 / (1 - ratio)


def test_the_algebraic_start_of_no_ellipse_is_nan():
    x = np.linspace(0, 10, 20)
    hyperbola = np.r_[x, -x], np.r_[np.sqrt(1 + x**2), -np.sqrt(1 + x**2)]
    for px, py in ((x, 2 * x + 1), hyperbola, (np.ones(20), np.ones(20)), (x[:4], x[:4] ** 2)):
        assert np.isnan(algebraic_start(np.asarray(px, float), np.asarray(py, float))).all()


@pytest.mark.parametrize("arc_deg", [180, 360])
def test_noisy_fit_reaches_the_kcr_bound(arc_deg):
    rng = np.random.default_rng(0)
    a, b, th, sigma, n = 40.0, 25.0, 0.3, 0.2, 100
    t = np.linspace(0, np.radians(arc_deg), n)
    truth = ellipse_points(100, 50, a, b, th, t)
    _, J = _residuals_jacobian(truth, np.array([100, 50, a, b, th]))
    kcr = np.sqrt(np.diag(sigma**2 * np.linalg.inv(J.T @ J)))
    errs, sds = [], []
    for _ in range(300):
        fit = fit_ellipse(truth + rng.normal(0, sigma, truth.shape))
        errs.append(np.r_[fit.center - [100, 50], fit.semi_axes - [a, b]])
        sds.append(np.sqrt(np.diag(fit.cov))[:4])
    rms = np.sqrt(np.mean(np.square(errs), axis=0))
    # Within 15% of the bound (300 trials: the RMS itself is known to ~4%), and the reported sds agree.
    assert np.all(rms <= 1.15 * kcr[:4]), (rms, kcr)
    np.testing.assert_allclose(np.mean(sds, axis=0), kcr[:4], rtol=0.1)


@pytest.mark.parametrize("a, b, arc_deg", [(40.0, 25.0, 360), (9.0, 6.0, 360), (40.0, 25.0, 120)])
def test_correlated_points_get_the_covariance_of_their_correlation(a, b, arc_deg):
    """Noise along the normal, correlated along the curve as white noise smoothed by a Gaussian of 1.2 px
    (as edge points from a filtered image are): the fits' spread matches `correlated_covariance`, while
    the independent-point covariance is about 2x small; a vanishing correlation gives that one back."""
    rng = np.random.default_rng(3)
    ell, th, sigma = 1.2, 0.3, 0.05
    t = np.linspace(0, np.radians(arc_deg), int(1.3 * a * np.radians(arc_deg)), endpoint=arc_deg < 360)
    truth = ellipse_points(100, 50, a, b, th, t)
    q = np.array([100, 50, a, b, th])
    d, J = _residuals_jacobian(truth, q)
    normal = -J[:, :2]  # d(distance)/d(centre) is minus the outward normal
    D2 = np.sum((truth[:, None] - truth[None]) ** 2, axis=2)
    L = np.linalg.cholesky(np.exp(-D2 / (4 * ell**2)) + 1e-9 * np.eye(len(t)))
    errs, sd_corr, sd_white = [], [], []
    for _ in range(300):
        p = truth + (sigma * L @ rng.normal(size=len(t)))[:, None] * normal
        fit = fit_ellipse(p, initial=q, correlation_px=ell)
        white = fit_ellipse(p, initial=q)
        errs.append(fit.params[:4] - q[:4])
        sd_corr.append(np.sqrt(np.diag(fit.cov)[:4]))
        sd_white.append(np.sqrt(np.diag(white.cov)[:4]))
    rms = np.sqrt(np.mean(np.square(errs), axis=0))
    # 300 trials know the RMS to about 4%.
    np.testing.assert_allclose(np.mean(sd_corr, axis=0), rms, rtol=0.15)
    assert np.all(np.mean(sd_white, axis=0) < 0.7 * rms)
    px, py = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
    # (The same up to the Jacobian's point: fit_ellipse's is from before its last step, taken unevaluated.)
    scale = np.sqrt(np.outer(np.diag(white.cov), np.diag(white.cov)))
    np.testing.assert_allclose(correlated_covariance(px, py, white.params, white.residuals, white.weights, 1e-4)
                               / scale, white.cov / scale, atol=0.02)


def test_robust_fit_ignores_outliers():
    rng = np.random.default_rng(1)
    p = ellipse_points(0, 0, 30, 20, 0.2, np.linspace(0, 2 * np.pi, 120, endpoint=False)) + rng.normal(0, 0.05, (120, 2))
    p[::10] += rng.normal(0, 5, (12, 2))
    plain, robust = fit_ellipse(p), fit_ellipse(p, robust=True)
    assert np.linalg.norm(robust.center) < 0.05 < np.linalg.norm(plain.center) + 0.05
    assert np.abs(robust.semi_axes - [30, 20]).max() < 0.05
    assert robust.weights.min() < 0.5


def test_the_angle_is_in_0_180():
    """An axis-aligned ellipse's angle, -1e-17 rad say, was taken mod pi to pi itself: 180.0 degrees."""
    t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    for dy in (0.0, 1e-13, -1e-13):
        fit = fit_ellipse(np.c_[10 + 5 * np.cos(t), 20 + 3 * np.sin(t) + dy * np.cos(t)])
        assert 0.0 <= fit.angle_deg < 180.0 and 0.0 <= fit.params[4] < np.pi
        assert min(fit.angle_deg, 180 - fit.angle_deg) < 1e-9


@given(st.floats(-500, 500), st.floats(3, 100), st.one_of(st.floats(0.2, 1.0), st.floats(0.99, 1.0)),
       st.floats(0, np.pi), st.floats(0.0, 0.35), st.floats(0.3, 3.0), st.integers(0, 2**32 - 1))
def test_robust_fit_of_exact_points_among_gross_outliers_is_exact(xc, a, ratio, th, frac, spread, seed):
    """Up to 35% of the points anywhere within ``spread`` semi-axes of the centre: Taubin's fit of all the points
    is then pulled off (often to a hyperbola, and the robust fit said "not an ellipse"), and Huber's weights,
    which never reach 0, let the rest pull a right start off (to a = 2e9)."""
    rng = np.random.default_rng(seed)
    p = ellipse_points(xc, -xc / 3, a, a * ratio, th, rng.uniform(0, 2 * np.pi, 60))
    k = int(frac * 60)
    p[:k] = [xc, -xc / 3] + rng.uniform(-spread * a, spread * a, (k, 2))
    fit = fit_ellipse(p, robust=True)
    assert fit, fit.reason
    np.testing.assert_allclose(fit.center, [xc, -xc / 3], atol=1e-6 * a)
    np.testing.assert_allclose(fit.semi_axes, [a, a * ratio], rtol=1e-6)


def test_robust_fit_among_gross_outliers_at_the_noise_level():
    """With 0.1 px of noise and 0-40% outliers within 3 semi-axes: the centre's error stays at the noise's
    scale, sigma / sqrt(n) (measured over 100 fits each: median 1.9-2.5 of it, the worst 8.6; the plain fit
    without outliers 1.75). Before, one fit in ten survived 10% of outliers."""
    rng = np.random.default_rng(5)
    for frac in (0.0, 0.2, 0.4):
        errs = []
        for _ in range(40):
            a = rng.uniform(5, 40)
            c = rng.uniform(-100, 100, 2)
            p = ellipse_points(*c, a, a * rng.uniform(0.3, 1), rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi, 80))
            p += rng.normal(0, 0.1, p.shape)
            k = int(frac * 80)
            p[:k] = c + rng.uniform(-3 * a, 3 * a, (k, 2))
            fit = fit_ellipse(p, robust=True)
            assert fit, fit.reason
            errs.append(np.hypot(*(fit.center - c)) / (0.1 / np.sqrt(80)))
        assert np.median(errs) < 3.5 and max(errs) < 12, (frac, np.median(errs), max(errs))
    assert [bool(f) for f in fit_ellipses([p, p], robust=True)] == [True, True]


def _sampled_distance(u, v, a, b, n=20001):
    """The least distance from ``(u, v)`` to 20001 points of ``(a cos t, b sin t)``: no point of the ellipse is
    nearer than the true distance, which is within half the samples' spacing (1.6e-3 at a = 10) of this."""
    t = np.linspace(0, 2 * np.pi, n)
    return np.hypot(a * np.cos(t) - u, b * np.sin(t) - v).min()


# Points pushed toward the singular cases: on and near the axes (down to subnormal offsets), at the centre,
# inside the evolute of eccentric ellipses, near circles.
_coordinate = st.one_of(st.floats(-3, 3), st.sampled_from([0.0, 1e-12, -1e-12, 1e-7, 5e-324]), st.floats(-1e-3, 1e-3))


@given(st.floats(0.5, 30), st.one_of(st.floats(0.05, 1.0), st.floats(0.999, 1.0), st.just(1.0)), st.booleans(),
       _coordinate, _coordinate)
def test_nearest_foot_is_the_nearest_point(a, ratio, swap, u, v):
    """For any point, a foot where the offset is normal to the ellipse and no nearer point among dense
    samples: inside the evolute of an eccentric ellipse Newton's method on the angle alone found other
    normals' feet, up to 18 px further."""
    b = a * ratio
    a, b = (b, a) if swap else (a, b)
    u, v = u * max(a, b), v * max(a, b)
    c, s = nearest_foot(u, v, a, b)
    assert abs(c * c + s * s - 1) < 1e-12
    du, dv = u - a * c, v - b * s
    assert abs(-du * a * s + dv * b * c) <= 1e-9 * max(a, b) ** 2  # the offset is normal to the tangent
    assert np.hypot(du, dv) <= _sampled_distance(u, v, a, b) + 1e-12 * max(a, b)


def test_residuals_inside_an_eccentric_ellipse_are_the_nearest_distances():
    """Every point of a grid over a 20 x 6 px ellipse, turned (the fits' residuals): the signed distance to
    the nearest point, outside positive."""
    a, b = 10.0, 3.0
    u, v = np.meshgrid(np.linspace(-15, 15, 61), np.linspace(-8, 8, 41))
    p = np.stack([u.ravel(), v.ravel()], axis=1)
    d, J = _residuals_jacobian(p @ np.array([[0.8, 0.6], [-0.6, 0.8]]) + [40, 30], [40, 30, a, b, np.arctan2(0.6, 0.8)])
    ref = np.array([_sampled_distance(x, y, a, b) for x, y in p])
    inside = (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 < 1
    assert np.all(np.abs(d) <= ref + 1e-12) and np.all(np.abs(d) >= ref - 2e-3)
    off = np.abs(d) > 1e-9  # (not on the ellipse)
    assert np.all(np.sign(d[off]) == np.where(inside[off], -1, 1))
    assert np.isfinite(J).all()


def test_robust_fit_with_outliers_inside_an_eccentric_ellipse():
    """A fifth of the points deep inside a 40 x 4-12 px ellipse, near its major axis (a hole's far wall, a
    glint): their residuals, which decide their weights, are the nearest distances, so the fit keeps to the
    rim (measured: centre within 0.07 px in 300 trials; with other normals' feet, 90% within 0.32 px and
    the worst 0.97 px off)."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(40):
        a, b, th = 20.0, rng.uniform(2, 6), rng.uniform(0, np.pi)
        p = ellipse_points(0, 0, a, b, 0.0, rng.uniform(0, 2 * np.pi, 120)) + rng.normal(0, 0.05, (120, 2))
        p[:24] = np.stack([rng.uniform(-15, 15, 24), rng.uniform(-0.5, 0.5, 24)], axis=1)
        p = p @ np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]]) + [100, 50]
        f = fit_ellipse(p, robust=True)
        worst = max(worst, np.hypot(*(f.center - [100, 50])))
    assert worst < 0.12


def test_batched_fits_are_the_single_fits():
    """`fit_ellipses` (Taubin's starts in one batch) gives each set's `fit_ellipse`, including a set with a
    non-finite point and one on a line; `taubin_conic` batched gives each set's conic."""
    rng = np.random.default_rng(3)
    sets = np.array([ellipse_points(*rng.uniform(-300, 300, 2), *rng.uniform(2, 60, 2), rng.uniform(0, np.pi),
                                    rng.uniform(0, 1) + np.linspace(0, rng.uniform(2, 2 * np.pi), 40))
                     + rng.normal(0, 0.05, (40, 2)) for _ in range(20)])
    sets[4, 7] = np.nan
    sets[9] = np.stack([np.arange(40.0), 2 * np.arange(40.0)], axis=1)
    batched = fit_ellipses(sets)
    for got, want in zip(batched, (fit_ellipse(p) for p in sets)):
        assert bool(got) == bool(want) and got.reason == want.reason and got.n_points == want.n_points
        if want:
            np.testing.assert_allclose(got.params, want.params, rtol=1e-9, atol=1e-9)
    assert not batched[9] and batched[4].n_points == 39
    conics = taubin_conic(np.delete(sets, [4, 9], axis=0))
    for c, p in zip(conics, np.delete(sets, [4, 9], axis=0)):
        one = taubin_conic(p)
        assert min(np.abs(c - one).max(), np.abs(c + one).max()) < 1e-12
    assert np.isnan(taubin_conic(sets[[9]])).all()
    with pytest.raises(ValueError):
        fit_ellipses(sets[0])


@given(st.sampled_from([2, 3, 5, 8]), st.integers(0, 6), st.floats(0, 12), st.integers(0, 2**32 - 1))
def test_covariance_is_the_inverse_in_any_units(m, extra, spread, seed):
    """`covariance` against numpy's inverse of the matrix scaled to a unit diagonal (which has the scaled
    condition's error, not the units'), over parameters whose scales span up to e^12."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(m + extra, m)) * np.exp(rng.uniform(-spread / 2, spread / 2, size=m))
    H = X.T @ X
    d = 1 / np.sqrt(np.diag(H))
    Hs = H * np.outer(d, d)
    cond = np.linalg.cond(Hs)
    assume(cond < 1e10)
    C = covariance(H, 2.5)
    scale = np.sqrt(np.outer(np.diag(C), np.diag(C)))
    np.testing.assert_array_less(np.abs(C - 2.5 * np.linalg.inv(Hs) * np.outer(d, d)) / scale, 1e-14 * cond)
    np.testing.assert_array_equal(C, C.T)


def test_covariance_of_a_singular_matrix_is_inf():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(20, 4))
    for bad in (X[:, :1] + X[:, 1:2], 1e-9 * X[:, :1] + X[:, 1:2], np.zeros((20, 1))):  # dependent, nearly, none
        Xb = np.hstack([X, bad])
        assert np.isinf(covariance(Xb.T @ Xb, 1.0)).all()
    assert np.isinf(covariance(np.full((5, 5), np.nan), 1.0)).all()
    assert np.isfinite(covariance(X.T @ X, 1.0)).all()


def test_failures_are_falsy_with_a_reason():
    assert not fit_ellipse(np.zeros((3, 2)))
    line = np.stack([np.arange(10.0), 2 * np.arange(10.0)], axis=1)
    f = fit_ellipse(line)
    assert not f and f.reason
    with pytest.raises(ValueError):
        fit_ellipse(np.zeros((5, 3)))
    t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    few = fit_ellipse(np.repeat(ellipse_points(10, 20, 5, 3, 0.0, t[:3]), 10, axis=0))
    assert not few and few.reason == "need at least 6 distinct points, got 3"  # (it was a fit, to nothing)
    with pytest.raises(ValueError, match="initial must be 5 finite numbers"):  # (a LinAlgError about infs)
        fit_ellipse(ellipse_points(10, 20, 5, 3, 0.0, t), initial=[1, 2])


@given(st.sampled_from([1e-150, 1e-8, 1.0, 1e8, 1e150]), st.sampled_from([0.0, 1e4, 1e8, 1e12]),
       st.floats(0, np.pi), st.sampled_from([90, 180, 360]))
def test_the_fit_holds_at_any_scale_and_far_from_the_origin(scale, offset, th, arc_deg):
    """A 5 x 3 ellipse 1e8 from the origin was "not an ellipse": Taubin's start was read off its conic's
    coefficients in the points' coordinates, which hold it to eps (1e8 / 3)^2, not in the normalised ones."""
    assume(offset <= 1e10 * scale)  # (beyond, float64 points no longer draw an ellipse)
    t = np.radians(np.linspace(0, arc_deg, 60, endpoint=arc_deg < 360))
    truth = np.array([10 * scale + offset, 20 * scale + offset, 5 * scale, 3 * scale])
    f = fit_ellipse(ellipse_points(*truth[:2], *truth[2:], th, t))
    # The points themselves hold the ellipse to eps (offset / 3 scale) of its size.
    tol = 1e-9 + 1e-15 * offset / scale
    assert f and np.abs(f.params[:4] - truth).max() <= tol * 5 * scale, (f.reason, f.params, truth)


@pytest.mark.parametrize("arc_deg,sigma", [(120, 0.1), (120, 0.2), (180, 0.1), (180, 0.2)])
def test_arcs_centre_rms_at_the_kcr_bound(arc_deg, sigma):
    """Arcs of 120-180 degrees: centre RMS within 1.1x the KCR bound (400 trials know the RMS to ~4%).

    Measured over ellipses 30-60 px with 100-200 points: 0.94-1.06x; on 90 degree
    arcs 1.04-1.11x at 0.1 px and 1.17-1.29x at 0.2 px (`benchmarks/bench_fit.py`), where the problem is
    no longer linear enough for the maximum-likelihood estimate to reach the first-order bound.
    """
    rng = np.random.default_rng(arc_deg + int(100 * sigma))
    a, b, th, n = 30.0, 20.0, 0.3, 150
    truth = ellipse_points(100, 50, a, b, th, np.linspace(0, np.radians(arc_deg), n))
    _, J = _residuals_jacobian(truth, np.array([100, 50, a, b, th]))
    cov = sigma**2 * np.linalg.inv(J.T @ J)
    kcr = np.sqrt(cov[0, 0] + cov[1, 1])
    err = [fit_ellipse(truth + rng.normal(0, sigma, truth.shape)).center - [100, 50] for _ in range(400)]
    rms = np.sqrt(np.mean(np.sum(np.square(err), axis=1)))
    assert rms <= 1.1 * kcr, (rms / kcr)


def _cost(p, q):
    return float(np.sum(_residuals_jacobian(p, q)[0] ** 2))


def test_short_arcs_find_the_lowest_minimum():
    """On a 90-degree arc at 0.2 px the objective has several local minima: the fit must find the lowest
    one it can be shown, i.e. no lower than where a fit started at the true ellipse ends.

    Without the valley search 44 of these 200 trials stop in a higher minimum
    (by more than 1% of the noise variance).
    """
    rng = np.random.default_rng(7)
    a, b, th, n, sigma = 30.0, 20.0, 0.3, 150, 0.2
    q_true = np.array([100, 50, a, b, th])
    truth = ellipse_points(100, 50, a, b, th, np.radians(np.linspace(90, 180, n)))
    higher = 0
    for _ in range(200):
        p = truth + rng.normal(0, sigma, truth.shape)
        fit, ref = fit_ellipse(p), fit_ellipse(p, initial=q_true)
        assert fit
        higher += _cost(p, fit.params) > _cost(p, ref.params) + 0.01 * sigma**2
    assert higher <= 10, higher  # 44 without the search


def test_full_ellipses_do_not_search_the_valley():
    """The search is for ill-determined fits only: a full noisy ellipse's centre std is far below the trigger."""
    from circlepose.fit import VALLEY

    rng = np.random.default_rng(8)
    p = ellipse_points(100, 50, 30, 20, 0.3, np.linspace(0, 2 * np.pi, 150, endpoint=False))
    fit = fit_ellipse(p + rng.normal(0, 0.5, p.shape))
    assert np.sqrt(fit.cov[0, 0] + fit.cov[1, 1]) < 0.5 * VALLEY * fit.semi_axes[1]


def test_noisy_points_all_round_do_not_search_the_valley():
    """A small dot's few, noisy edge points (the rct photographs' clutter) can put the centre's std beyond the
    trigger; with no gap round the ellipse (`fit.VALLEY_GAP`) there is no arc's valley: the fit is the plain
    Levenberg-Marquardt one. An arc's points (and a robust fit's, less its outliers) leave the gap."""
    from circlepose.fit import VALLEY, VALLEY_GAP, _lm, _widest_gap, fit_core

    rng = np.random.default_rng(9)
    q0 = np.array([50.0, 40.0, 4.0, 2.5, 0.4])
    p = ellipse_points(*q0, np.sort(rng.uniform(0, 2 * np.pi, 20))) + rng.normal(0, 0.4, (20, 2))
    px, py = p[:, 0].copy(), p[:, 1].copy()
    q, cov, _, _ = fit_core(px, py, q0, False, 50)
    assert np.sqrt(cov[0, 0] + cov[1, 1]) > VALLEY * q[3]  # the trigger is passed ...
    assert _widest_gap(px, py, np.ones(20), q) < VALLEY_GAP  # ... but nothing is missing round it
    q_plain = _lm(px, py, q0.copy(), False, 50)[0]
    assert np.allclose(q[:2], q_plain[:2], rtol=0, atol=1e-12)
    arc = ellipse_points(*q0, np.linspace(0, np.radians(230), 20))
    assert _widest_gap(arc[:, 0].copy(), arc[:, 1].copy(), np.ones(20), q0) == pytest.approx(np.radians(130))
    w = np.ones(20)
    w[::4] = 0.0  # (the first point gone: the gap grows by a step)
    gap = _widest_gap(arc[:, 0].copy(), arc[:, 1].copy(), w, q0)
    assert gap == pytest.approx(np.radians(360 - 230 * 18 / 19))


def test_undetermined_fits_do_not_search_the_valley():
    """Points that leave the centre's std beyond the ellipse's own size (a sliver of clutter, a few tens of
    degrees of arc) fix no ellipse a search could find: the fit is the plain one (searching, it walked 200 px
    to a lower minimum 7 times the size)."""
    from circlepose.fit import _lm, fit_core

    rng = np.random.default_rng(10)
    q0 = np.array([100.0, 50.0, 30.0, 20.0, 0.3])
    p = ellipse_points(*q0, np.radians(np.linspace(80, 120, 30))) + rng.normal(0, 0.3, (30, 2))
    px, py = p[:, 0].copy(), p[:, 1].copy()
    q, cov, _, _ = fit_core(px, py, q0, False, 50)
    assert np.sqrt(cov[0, 0] + cov[1, 1]) > max(q[2], q[3])
    assert np.allclose(q[:2], _lm(px, py, q0.copy(), False, 50)[0][:2], rtol=0, atol=1e-12)
