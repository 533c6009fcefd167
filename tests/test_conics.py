"""conics: conversions, classification, transformation."""

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from circlepose.conics import (ConicKind, classify_conic, conic_to_ellipse, conic_to_ellipse_params, conic_to_matrix,
                               ellipse_to_conic, matrix_to_conic, normalize_conic, transform_conic)


@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(0.1, 50), st.floats(0.01, 1.0), st.floats(0, 179.99))
def test_ellipse_round_trip(x0, y0, a, ratio, angle):
    b = a * ratio
    conic = ellipse_to_conic([x0, y0], [a, b], angle)
    e = conic_to_ellipse(conic)
    # Coefficients of an uncentred conic hold the small axis only to about
    # eps (extent / b)^2 (a / b) relative: the representation's own condition
    # (F cancels to a^2 b^2 from a^2 y0^2; A C - B^2/4 to a^2 b^2 from a^4).
    cond = ((1 + abs(x0) + abs(y0) + a) / b) ** 2 * (a / b)
    rtol = 1e-10 + 64 * np.finfo(float).eps * cond
    assume(rtol < 1e-4)  # past that the coefficients no longer hold an ellipse (classified degenerate)
    np.testing.assert_allclose(e.center, [x0, y0], atol=rtol * (1 + abs(x0) + abs(y0) + a))
    np.testing.assert_allclose(e.semi_axes, [a, b], rtol=rtol)
    if ratio < 0.999:
        d = abs((e.angle_deg - angle + 90) % 180 - 90)
        assert d < 1e-6 / (1 - ratio) + np.degrees(rtol) / (1 - ratio)
    # Points on the ellipse satisfy the conic.
    t = np.linspace(0, 2 * np.pi, 7)
    c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
    x = x0 + a * np.cos(t) * c - b * np.sin(t) * s
    y = y0 + a * np.cos(t) * s + b * np.sin(t) * c
    A, B, C, D, E, F = conic
    scale = np.abs(conic).max() * (1 + abs(x0) + abs(y0) + a) ** 2
    assert np.abs(A * x * x + B * x * y + C * y * y + D * x + E * y + F).max() < 1e-10 * scale


@given(st.floats(-2e5, 2e5), st.floats(-2e5, 2e5), st.floats(1.0, 50), st.floats(0.1, 1.0), st.floats(0, 179.99))
def test_a_small_ellipse_far_from_the_origin_is_one(x0, y0, a, ratio, angle):
    """A dot in a big image's pixel coordinates (10^4-10^5 px out): its conic holds it to eps (d / b)^2, and
    it is a real ellipse with that geometry; the rank test on the uncentred matrix called it degenerate."""
    b = a * ratio
    cond = ((1 + abs(x0) + abs(y0) + a) / b) ** 2 * (a / b)
    assume(64 * np.finfo(float).eps * cond < 1e-6)
    conic = ellipse_to_conic([x0, y0], [a, b], angle)
    assert classify_conic(conic) == ConicKind.REAL_ELLIPSE
    e = conic_to_ellipse(conic)
    rtol = 1e-12 + 64 * np.finfo(float).eps * cond
    np.testing.assert_allclose(e.center, [x0, y0], atol=rtol * (1 + abs(x0) + abs(y0) + a))
    np.testing.assert_allclose(e.semi_axes, [a, b], rtol=rtol)


@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(0.1, 50), st.floats(0.01, 1.0), st.floats(0, 179.99))
def test_the_compiled_reading_of_one_conic_is_conic_to_ellipses(x0, y0, a, ratio, angle):
    """`conic_to_ellipse_params` (compiled, for one conic) reads an ellipse as `conic_to_ellipse` does, from the
    same elementwise terms: the same centre and semi-axes, the same axis modulo 180 degrees."""
    conic = ellipse_to_conic([x0, y0], [a, a * ratio], angle)
    e, q = conic_to_ellipse(conic), conic_to_ellipse_params(*conic)
    assume(np.isfinite(e.center).all())  # (beyond the coefficients' precision, `classify_conic` says degenerate)
    # (`conic_to_ellipse` normalises again, an ulp's change, which the reading grows as the round trip's condition)
    cond = ((1 + abs(x0) + abs(y0) + a) / (a * ratio)) ** 2 / ratio
    tol = 64 * np.finfo(float).eps * cond
    np.testing.assert_allclose(q[:2], e.center, rtol=0, atol=tol * (1 + abs(x0) + abs(y0) + a))
    np.testing.assert_allclose(q[2:4], e.semi_axes, rtol=tol)
    if ratio < 0.999:
        assert abs(np.sin(q[4] - np.radians(e.angle_deg))) < 1e-12 + tol / (1 - ratio)


def test_the_compiled_reading_of_no_ellipse_is_nan():
    for conic in ([1, 0, -1, 0, 0, -1], [1, 0, 1, 0, 0, 1], [1, 2, 1, 3, 4, 5], [1, 0, 1, 0, 0, 0]):
        assert np.isnan(conic_to_ellipse_params(*map(float, conic))).all(), conic


def test_matrix_round_trip_and_batch():
    rng = np.random.default_rng(0)
    c = rng.normal(size=(4, 3, 6))
    M = conic_to_matrix(c)
    assert M.shape == (4, 3, 3, 3)
    np.testing.assert_allclose(M, np.swapaxes(M, -1, -2))
    np.testing.assert_allclose(matrix_to_conic(M), c, rtol=1e-15)


def test_normalize():
    c = np.array([[-2.0, 0, -2, 0, 0, 2], [0, 0, 0, 0, 0, 0]])
    n = normalize_conic(c)
    np.testing.assert_allclose(np.linalg.norm(n[0]), 1)
    assert n[0, 0] > 0
    np.testing.assert_array_equal(n[1], 0)


@pytest.mark.parametrize("coeffs,kind", [
    ([1, 0, 1, 0, 0, -1], ConicKind.REAL_ELLIPSE),
    ([-1, 0, -2, 0, 0, 1], ConicKind.REAL_ELLIPSE),
    ([1, 0, 1, 0, 0, 1], ConicKind.IMAGINARY_ELLIPSE),
    ([1, 0, -1, 0, 0, -1], ConicKind.HYPERBOLA),
    ([1, 0, 0, 0, -1, 0], ConicKind.PARABOLA),
    ([1, 0, -1, 0, 0, 0], ConicKind.DEGENERATE),  # line pair
    ([1, 0, 0, 0, 0, 0], ConicKind.DEGENERATE),  # double line
    ([1, 0, 1, 0, 0, 0], ConicKind.DEGENERATE),  # point
    ([1, 0, 1, np.nan, 0, -1], ConicKind.NOT_FINITE),
])
def test_classify(coeffs, kind):
    assert classify_conic(coeffs) == kind
    assert classify_conic(np.array([coeffs] * 2)).tolist() == [kind] * 2


def test_non_ellipse_geometry_is_nan():
    e = conic_to_ellipse([[1, 0, -1, 0, 0, -1], [1, 0, 1, 0, 0, -4]])
    assert np.isnan(e.center[0]).all()
    np.testing.assert_allclose(e.semi_axes[1], [2, 2])
    assert e.angle_deg[1] == 0


def test_transform_keeps_points_on_conic():
    rng = np.random.default_rng(3)
    conic = ellipse_to_conic([3.0, -2.0], [5.0, 2.0], 30.0)
    H = np.array([[2.0, 0.1, 5.0], [0.0, 1.5, -3.0], [0.001, 0.002, 1.0]])
    new = transform_conic(conic, H)
    t = rng.uniform(0, 2 * np.pi, 20)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    p = np.stack([3 + 5 * np.cos(t) * c - 2 * np.sin(t) * s, -2 + 5 * np.cos(t) * s + 2 * np.sin(t) * c, np.ones(20)])
    q = H @ p
    q = q[:2] / q[2]
    M = conic_to_matrix(new)
    qh = np.vstack([q, np.ones(20)])
    assert np.abs(np.einsum("in,ij,jn->n", qh, M, qh)).max() < 1e-12
    with pytest.raises(ValueError, match="singular"):  # (numpy's bare LinAlgError "Singular matrix")
        transform_conic(conic, np.diag([1.0, 1.0, 0.0]))


def test_bad_shape():
    with pytest.raises(ValueError):
        conic_to_matrix(np.zeros(5))
    with pytest.raises(ValueError):
        matrix_to_conic(np.zeros((2, 2)))
    for f in (classify_conic, conic_to_ellipse):  # (was "not enough values to unpack")
        with pytest.raises(ValueError, match=r"must have shape \(\.\.\., 6\) or \(\.\.\., 3, 3\), got \(5,\)"):
            f([1, 0, 1, 0, 0])


def test_matrices_as_well_as_coefficients():
    c = ellipse_to_conic([[3, -1], [10, 4]], [[5, 2], [1, 0.5]], [30, 100])
    assert classify_conic(conic_to_matrix(c)).tolist() == classify_conic(c).tolist() == [ConicKind.REAL_ELLIPSE] * 2
    for a, b in zip(conic_to_ellipse(conic_to_matrix(c)), conic_to_ellipse(c)):
        np.testing.assert_array_equal(a, b)
