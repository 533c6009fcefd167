"""The detector's response to the exact blurred ellipse (`detector_fit`): against the blurred light itself, against
the detector on rendered dots, and the fit as its inverse."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from circlepose.conics import blur_nodes
from circlepose.detector_fit import SPACING, _gradient_at, detector_fit, detector_response


def _response(px, py, q, s):
    n = len(px)
    r, log_w, dx, dy = (np.empty(n) for _ in range(4))
    detector_response(np.asarray(px, float), np.asarray(py, float), np.asarray(q, float), s, r, log_w, dx, dy)
    return r, log_w, dx, dy


def test_the_gradient_is_the_blurred_ellipses():
    """The divergence theorem's line integral against the blurred light: an ellipse 10 x 4 px (its ends'
    radius of curvature 0.8 px, under the blur) rasterised on a grid of 1/20 px and blurred (scipy's
    gaussian_filter, sigma 1.3): the gradient within 0.3% of its peak (0.13% measured: the grid's
    interpolation), at the ends as on the sides, inside and out."""
    from scipy import ndimage

    a, b, th, s, h = 5.0, 2.0, 0.3, 1.3, 0.05
    half = a + 5 * s
    g = np.arange(-half, half + h / 2, h)
    X, Y = np.meshgrid(g, g)
    u, v = np.cos(th) * X + np.sin(th) * Y, -np.sin(th) * X + np.cos(th) * Y
    light = ndimage.gaussian_filter(((u / a) ** 2 + (v / b) ** 2 <= 1).astype(float), s / h)
    gy, gx = np.gradient(light, h)
    peak = np.hypot(gx, gy).max()
    Xn, Yn, Xp, Yp, _, _ = blur_nodes(np.array([0.0, 0.0, a, b, th]), s, SPACING)
    for t in np.radians([0.0, 20.0, 45.0, 70.0, 90.0, 200.0]):
        for out in (-1.0, 0.0, 0.7, 2.0):  # along the normal, px
            nu, nv = np.cos(t) / a, np.sin(t) / b
            k = out / np.hypot(nu, nv)
            pu, pv = a * np.cos(t) + k * nu, b * np.sin(t) + k * nv
            p = np.array([np.cos(th) * pu - np.sin(th) * pv, np.sin(th) * pu + np.cos(th) * pv])
            at = [[(p[1] + half) / h], [(p[0] + half) / h]]
            want = [ndimage.map_coordinates(c, at, order=3)[0] for c in (gx, gy)]
            got = np.array(_gradient_at(p[0], p[1], Xn, Yn, Yp, -Xp, 1 / s**2)) * (2 * np.pi / len(Xn)) / (
                2 * np.pi * s * s)
            assert np.hypot(*(got - want)) < 3e-3 * peak, (np.degrees(t), out)


@pytest.mark.parametrize("radius,tilt,blur,r_median,r_max", [
    (3.5, 0.0, 1.0, 0.002, 0.006), (6.0, 45.0, 1.6, 0.002, 0.006), (10.0, 65.0, 0.8, 0.002, 0.012),
    (20.0, 70.0, 0.6, 0.002, 0.012), (8.0, 30.0, 0.5, 0.003, 0.012),
    (4.5, 60.0, 1.2, 0.008, 0.03),  # b = 1.4 blurs: the spline's samples of a sharper peak
])
def test_the_response_is_the_detectors_on_rendered_dots(radius, tilt, blur, r_median, r_max):
    """At the true ellipse and blur (the PSF's, the pixel's and the gradient filter's, as one Gaussian), the
    predicted vertices are where the detector (`edges.gradient_edge_core`) put its points on rendered dots,
    noise-free, at two subpixel places: median 0.0003-0.002 px (0.005 where the dot is 1.4 blurs wide), and
    the widths within 0.5% (median)."""
    from circlepose.detect import DetectParams, detect_blobs
    from circlepose.edges import BAND, MIN_FRACTION, SIGMA_GRAD, gaussian_kernels, gradient_edge_core, gradient_roi
    from tests.scenes import oblique_dot

    for off in ((0.0, 0.0), (0.3, 0.7)):
        img, true = oblique_dot(radius, tilt, blur, off)
        (c,) = detect_blobs(img, DetectParams(polarity="dark"))
        gx, gy = gradient_roi(img.astype(np.float32), *c.roi, *gaussian_kernels(SIGMA_GRAD))
        pts, _, _, widths = gradient_edge_core(gx, gy, c.label_mask, 1.0, BAND, MIN_FRACTION)
        r, log_w, _, _ = _response(pts[:, 0] + c.roi[2], pts[:, 1] + c.roi[0], true, math.hypot(blur, 12**-0.5, 1))
        assert np.median(np.abs(r)) < r_median and np.abs(r).max() < r_max
        assert abs(np.median(np.log(widths) - log_w)) < 0.005


def _model_points(q, s):
    """Points and widths that the model itself gives: at the pixels nearest the ellipse, the predicted vertex
    (where it rounds back to its pixel, as the detector's does)."""
    X, Y, *_ = blur_nodes(q, s)
    pix = np.unique(np.round(np.stack([X, Y], axis=1)), axis=0)
    r, log_w, dx, dy = _response(pix[:, 0], pix[:, 1], q, s)
    keep = np.isfinite(log_w) & (np.abs(r) < 0.45)  # (at a pixel centre the residual is minus the offset)
    px, py = pix[keep, 0] - r[keep] * dx[keep], pix[keep, 1] - r[keep] * dy[keep]
    return px, py, np.exp(log_w[keep])


@settings(max_examples=40, deadline=None)
@given(a=st.floats(3.0, 25.0), ratio=st.sampled_from([1.0, 0.8, 0.5, 0.3, 0.2]) | st.floats(0.15, 1.0),
       angle=st.floats(0.0, math.pi), s=st.floats(0.9, 2.0), du=st.floats(0.0, 1.0), dv=st.floats(0.0, 1.0),
       start=st.tuples(*[st.floats(-1.0, 1.0)] * 6))
def test_the_fit_inverts_the_model(a, ratio, angle, s, du, dv, start):
    """Law: from points and widths the model gives for an ellipse and blur (thin ones included: b down to 0.15 a
    and to 1.2 blurs, about the thinnest the detection finds), `detector_fit` started 0.1 blur away in each
    parameter (and the blur 5%) finds them again, to 1e-4 px and 1e-4 of the blur, given the steps (12; the
    image stage takes `detector_fit.STEPS`); the points it moves onto the ellipse then lie on it."""
    b = max(ratio * a, 1.2 * s, 1.5)
    q = np.array([20.0 + du, 20.0 + dv, a, b, angle])
    px, py, widths = _model_points(q, s)
    if len(px) < 12:
        return
    q0 = q + 0.1 * s * np.array(start[:5]) * [1, 1, 1, 1, 1 / a]
    q_fit, s_fit, x, y, r, J, ok = detector_fit(px, py, widths, q0, s * (1 + 0.05 * start[5]), 12)
    assert ok
    assert np.abs(r).max() < 1e-4
    assert abs(s_fit / s - 1) < 1e-4
    # (the same ellipse: a swap of the axes with the angle turned a right angle is too)
    from circlepose.fit import canonical

    (qc, _), (qt, _) = canonical(q_fit, np.eye(5)), canonical(q, np.eye(5))
    assert np.abs(qc[:4] - qt[:4]).max() < 1e-4
    if qt[2] - qt[3] > 0.05:
        assert abs((qc[4] - qt[4] + math.pi / 2) % math.pi - math.pi / 2) * qt[2] < 1e-4
    ct, st_ = math.cos(q_fit[4]), math.sin(q_fit[4])
    u, v = ct * (x - q_fit[0]) + st_ * (y - q_fit[1]), -st_ * (x - q_fit[0]) + ct * (y - q_fit[1])
    assert np.abs(np.hypot(u / q_fit[2], v / q_fit[3]) - 1).max() * q_fit[3] < 1e-4


def test_too_few_or_bad_points_fail_cleanly():
    q = np.array([10.0, 10.0, 5.0, 3.0, 0.2])
    px, py, widths = _model_points(q, 1.2)
    q_fit, s_fit, _, _, _, _, ok = detector_fit(px[:4], py[:4], widths[:4], q, 1.2)
    assert not ok and np.array_equal(q_fit, q) and s_fit == 1.2
    # No finite widths: the blur stays as given and the ellipse is still found.
    q_fit, s_fit, _, _, _, _, ok = detector_fit(px, py, np.full(len(px), np.nan), q + [0.05, 0, 0.05, 0, 0], 1.2)
    assert ok and s_fit == 1.2 and np.abs(q_fit - q).max() < 1e-5
