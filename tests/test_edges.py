import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from circlepose.edges import gaussian_kernels, image_gradient, unique_pixels


@pytest.mark.parametrize("roi", [(100, 173, 200, 269), (0, 40, 0, 50), (440, 480, 600, 640), (10, 30, 10, 30),
                                 (0, 480, 0, 640)])
def test_gradient_is_opencvs_separable_filter(roi):
    """The written-out gradient against OpenCV's sepFilter2D on the whole frame (border replicated), cropped:
    the ROI's filter sees the real pixels beyond it."""
    rng = np.random.default_rng(0)
    img = (rng.random((480, 640)) * 200).astype(np.uint8)
    g0, g1 = gaussian_kernels(1.0)
    f = img.astype(np.float32)
    ref_x = cv2.sepFilter2D(f, cv2.CV_32F, g1, g0, borderType=cv2.BORDER_REPLICATE)
    ref_y = cv2.sepFilter2D(f, cv2.CV_32F, g0, g1, borderType=cv2.BORDER_REPLICATE)
    v0, v1, u0, u1 = roi
    gx, gy = image_gradient(img, roi=roi)
    assert gx.shape == gy.shape == (v1 - v0, u1 - u0)
    # float32 sums in another order: rounding only (the values reach ~150)
    np.testing.assert_allclose(gx, ref_x[v0:v1, u0:u1], atol=1e-4, rtol=0)
    np.testing.assert_allclose(gy, ref_y[v0:v1, u0:u1], atol=1e-4, rtol=0)


@pytest.mark.parametrize("x0", [20.3, 20.0, 19.75])
def test_moment_edges_on_a_straight_step(x0):
    """Tabatabai-Mitchell on a vertical step at ``x0``, pixels covering it by area: the step's two-level model
    does not hold for the pixel astride it, so the edges miss by up to 0.13 px (measured), except where the
    window is symmetric about the step; the normal points from dark to bright."""
    from circlepose.edges import moment_edges

    cover = np.clip(np.arange(40.0) + 0.5 - x0, 0, 1)
    e = moment_edges(np.tile(50 + 150 * cover, (30, 1)), [[20, 15], [19, 18], [21, 10]])
    assert np.abs(e.points[:, 0] - x0).max() < 0.15 and np.array_equal(e.points[:, 1], [15, 18, 10])
    if x0 == 20.0:
        assert abs(e.points[0, 0] - x0) < 1e-12
    np.testing.assert_allclose(e.direction, [[1, 0]] * 3, atol=1e-12)
    np.testing.assert_allclose(e.magnitude, 150, rtol=0.12)


def test_moment_edges_in_a_flat_window():
    """No edge (a flat window, as beyond a clipped border): the pixel itself, no normal, no contrast."""
    from circlepose.edges import moment_edges

    e = moment_edges(np.full((20, 20), 7.0), [[5, 5], [25, 3]])
    assert np.array_equal(e.points, [[5, 5], [25, 3]])
    assert not e.direction.any() and not e.magnitude.any()


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)), max_size=40),
       st.floats(0.01, 30.0), st.integers(0, 3))
def test_unique_pixels_is_numpys_unique_rows(points, spread, copies):
    # Clustered (many points to one pixel, pushed to half-integers, where rint rounds to even) or spread out.
    p = np.array(points, dtype=float).reshape(-1, 2)
    p = np.concatenate([p, *[np.round(p * 2 / spread) / 2 for _ in range(copies)]]) if len(p) else p
    expected = np.unique(np.rint(p).astype(int), axis=0) if len(p) else np.zeros((0, 2), int)
    got = unique_pixels(p)
    assert got.shape == expected.shape and (got == expected).all()


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.integers(0, 5), st.sampled_from(["noise", "ellipse", "full", "empty"]),
       st.floats(0.0, 1.0), st.booleans(), st.integers(0, 2**32 - 1))
def test_the_edge_zone_is_its_definition(h, w, band, kind, fill, fortran, seed):
    """`edges._zone` (separable OR and AND over padded bytes) against its definition, window by window:
    within ``band`` (Chebyshev) of both a mask pixel and a non-mask pixel of the ROI. Masks of noise, of an
    ellipse (the image stage's), full and empty; bands wider than the ROI; column-major masks."""
    from circlepose.edges import _zone

    rng = np.random.default_rng(seed)
    if kind == "noise":
        mask = rng.random((h, w)) < fill
    elif kind == "ellipse":
        y, x = np.mgrid[0:h, 0:w]
        mask = (x - fill * w) ** 2 / rng.uniform(0.5, 300) + (y - rng.uniform(0, h)) ** 2 / rng.uniform(0.5, 300) < 1
    else:
        mask = np.full((h, w), kind == "full")
    if fortran:
        mask = np.asfortranarray(mask)
    expected = np.zeros((h, w), bool)
    for v in range(h):
        for u in range(w):
            window = mask[max(v - band, 0):v + band + 1, max(u - band, 0):u + band + 1]
            expected[v, u] = window.any() and not window.all()
    got = _zone(mask, band)
    assert got.dtype == np.bool_ and got.shape == (h, w) and np.array_equal(got, expected)


def _step(theta, offset, s, size=60, dark=40.0, contrast=160.0):
    """A straight edge through the image's middle, normal ``(cos theta, sin theta)`` (dark to bright) and
    ``offset`` px along it, blurred by a Gaussian of ``s`` (point-sampled: the gradient of a Gaussian profile,
    which the log-parabola fits exactly); the dark side is the blob."""
    n = np.array([np.cos(theta), np.sin(theta)])
    y, x = np.mgrid[0:size, 0:size].astype(float)
    t = (x - size / 2) * n[0] + (y - size / 2) * n[1] - offset
    from scipy.special import ndtr

    return (dark + contrast * ndtr(t / s)).astype(np.float32), t < 0, n


# Angles pushed to the axes and diagonals, offsets to pixel centres and half-pixels: where ties and
# rounding decide which pixels are maxima.
ANGLES = st.one_of(st.sampled_from([0.0, 0.5, 1.0, 1.5]).map(lambda k: k * np.pi), st.floats(0, 2 * np.pi))
OFFSETS = st.one_of(st.sampled_from([0.0, 0.5, -0.5]), st.floats(-1, 1))


@settings(max_examples=150, deadline=None)
@given(ANGLES, OFFSETS, st.floats(0.7, 1.5))
def test_gradient_edges_on_a_straight_step(theta, offset, s):
    """Every edge point on the step's line within 0.005 px (the issue's bias limit; 0.003 measured, s >= 0.7),
    at least one a pixel of its length, the direction its normal, the blur the profile's and the
    gradient filter's in quadrature within 1%."""
    from circlepose.edges import SIGMA_GRAD, gradient_edges

    img, mask, n = _step(theta, offset, s)
    e = gradient_edges(img, mask, "dark")
    inner = np.all((e.points > 8) & (e.points < 52), axis=1)  # clear of the ROI's replicated border
    p = e.points[inner]
    assert len(p) >= 40  # the line's length in the inner square is 44 px or more
    np.testing.assert_array_less(np.abs((p - 30) @ n - offset), 0.005)
    np.testing.assert_allclose(e.direction[inner] @ n, 1, atol=1e-6)
    assert abs(e.sigma_px / np.hypot(s, SIGMA_GRAD) - 1) < 0.01
    # The wrong polarity's gradient points inward (the half-plane "blob" is no blob at the ROI's corners).
    wrong = gradient_edges(img, mask, "bright").points
    assert not np.any(np.all((wrong > 8) & (wrong < 52), axis=1))


def test_a_tie_between_two_pixels_gives_one_point_between_them():
    """An axis-aligned edge halfway between pixel centres: the two pixels astride it have the same
    magnitude, and the spline's sample at the other one differs from it by rounding only. One of them is
    the maximum (the rule's ``>=`` on one side, ``>`` on the other), and the peak is halfway; rounding
    once left neither."""
    from circlepose.edges import gradient_edges

    for theta in (0.0, np.pi / 2, np.pi, 1.5 * np.pi):
        for s in (0.65, 0.8, 1.2):
            img, mask, n = _step(theta, 0.5, s)
            e = gradient_edges(img, mask, "dark")
            inner = np.all((e.points > 8) & (e.points < 52), axis=1)
            np.testing.assert_allclose((e.points[inner] - 30) @ n, 0.5, atol=1e-6)  # (a float32 image)
            along = np.rint(e.points[inner] @ [-n[1], n[0]])
            assert len(along) == 43 and len(np.unique(along)) == 43  # one point a row (or column)


def _head_on(radius, polarity, seed, blur=0.7):
    """`tests.scenes.head_on_circle` of either polarity at a random subpixel centre, noise-free: the float
    image, the centre and the true radius in pixels."""
    from tests.scenes import head_on_circle

    rng = np.random.default_rng(seed)
    cu, cv = 80 + rng.uniform(-0.5, 0.5), 60 + rng.uniform(-0.5, 0.5)
    levels = (200, 30) if polarity == "dark" else (30, 200)
    img, truth = head_on_circle(radius, (cu, cv), polarity, *levels, blur=blur)
    return img.astype(np.float32), (cu, cv), truth["circles"][0]["ellipse_px"]["semi_axes"][0]


@pytest.mark.parametrize("polarity", ["dark", "bright"])
@pytest.mark.parametrize("radius", [8, 15, 40])
def test_the_curvature_shift_and_its_correction(radius, polarity):
    """On a rendered circle (exact area coverage, PSF 0.7 px), the gradient maxima lie ``sigma^2 / (2 rho)``
    inside the edge whatever the polarity (within 15% of it; 1.4% measured), and `curvature_correction`
    brings them back to within 0.002 px on average (0.0007 measured at 8 px, 0.0001 from 15 px on; the
    first-order shift left 0.0026 at 8 px); the blur estimate is the PSF's, the pixel's and the filter's
    in quadrature within 1%."""
    from circlepose.detect import detect_blobs
    from circlepose.edges import SIGMA_GRAD, curvature_correction, gradient_edges
    from circlepose.fit import fit_ellipse

    img, (cu, cv), r_true = _head_on(radius, polarity, radius)
    (cand,) = detect_blobs(img)
    v0, v1, u0, u1 = cand.roi
    e = gradient_edges(img[v0:v1, u0:u1], cand.label_mask, cand.polarity)
    pts = e.points + [u0, v0]
    raw = np.hypot(pts[:, 0] - cu, pts[:, 1] - cv) - r_true
    shift = e.sigma_px**2 / (2 * r_true)
    assert abs(raw.mean() + shift) < 0.15 * shift
    fixed = curvature_correction(pts, fit_ellipse(pts), e.sigma_px)
    assert abs(np.mean(np.hypot(fixed[:, 0] - cu, fixed[:, 1] - cv) - r_true)) < 0.002
    assert abs(e.sigma_px / np.hypot(np.hypot(0.7, 12**-0.5), SIGMA_GRAD) - 1) < 0.01
    assert len(gradient_edges(img[v0:v1, u0:u1], cand.label_mask,
                              "bright" if polarity == "dark" else "dark").points) == 0


def test_only_the_blobs_own_boundary_gives_points():
    """A neighbour 4 px beyond the blob's band: its edge, though inside the ROI, gives no point; every point
    is on the blob's own circle."""
    from circlepose.edges import BAND, gradient_edges
    from scipy.ndimage import gaussian_filter

    y, x = np.mgrid[0:80, 0:120].astype(float)
    a = np.hypot(x - 40, y - 40) < 15
    b = np.hypot(x - 40 - 15 - BAND - 4 - 10, y - 40) < 10
    img = gaussian_filter(np.where(a | b, 30.0, 200.0), 0.8).astype(np.float32)
    e = gradient_edges(img, a, "dark")
    r = np.hypot(e.points[:, 0] - 40, e.points[:, 1] - 40)  # (a digital disc's edge: 14.5-15 px)
    assert len(r) > 80 and np.all(np.abs(r - 15) < 1)


def test_the_disc_shift_is_the_blurred_discs_gradient_maximum():
    """`edges.disc_shift` at the radius of the maxima themselves against a blurred disc's gradient maximum
    found by brute force along a radius; and its first-order limit ``s^2 / (2 rho)`` far from the centre
    of curvature."""
    from scipy.special import i1e

    from circlepose.edges import DISC_V_MAX, disc_shift

    for R in (2.0, 2.5, 3.0, 5.0, 12.0):  # s = 1
        r = np.linspace(0.2 * R, R + 1, 200001)
        peak = r[np.argmax(np.exp(-0.5 * (r - R) ** 2) * i1e(R * r))]  # (i1e: I1 scaled by exp(-R r))
        if 1.0 / peak <= DISC_V_MAX:
            assert abs(disc_shift(1.0, peak) - (R - peak)) < 2e-5, R
    assert abs(disc_shift(0.1, 1000.0) / (0.01 / 2000.0) - 1) < 1e-6
    # Beyond the table the ratio to the first order is held: the shift still grows as 1 / rho.
    assert disc_shift(1.0, 1.0) == pytest.approx(disc_shift(1.0, 1.0 / DISC_V_MAX) / DISC_V_MAX, rel=1e-12)


@pytest.mark.parametrize("psf", [0.5, 1.1])
@pytest.mark.parametrize("radius", [3, 4, 6])
def test_small_circles_edge_fit(radius, psf):
    """The image stage's edge fit (``refine="none"``) of circles a few pixels in radius: within 0.015 px of
    the true radius (0.010 at most, measured; with the first-order shift and the straight edge's width,
    0.02-0.15 px large), the blur within 2%."""
    from circlepose.ellipses import find_ellipses

    img, (cu, cv), r_true = _head_on(radius, "dark", radius, blur=psf)
    (f,) = find_ellipses(img, refine="none")
    assert abs(np.mean(f["semi_axes"]) - r_true) < 0.015
    assert np.hypot(f["center"][0] - cu, f["center"][1] - cv) < 0.005
    assert abs(f["blur_px"] / np.hypot(psf, 12**-0.5) - 1) < 0.02


@pytest.mark.parametrize("radius,tilt,blur,tol", [
    (6.0, 45.0, 1.2, 0.004), (6.0, 45.0, 1.6, 0.004), (10.0, 60.0, 0.8, 0.004), (10.0, 60.0, 1.6, 0.004),
    (4.5, 60.0, 1.2, 0.012), (3.5, 40.0, 1.2, 0.012), (5.0, 65.0, 1.0, 0.012),  # under two blurs wide
])
def test_oblique_dots_edge_fit(radius, tilt, blur, tol):
    """The edge fit (``refine="none"``) of dots oblique enough that their ends curve within a few blurs
    (`ellipses._refit_shifted` goes on with `detector_fit`), noise-free, at two subpixel places: the semi-axes
    within 0.004 px (0.0025 measured; the disc's shift left 0.015-0.048), and within 0.012 on dots under two
    blurs wide (0.010 measured; the exact shift with the widths' blur, as before, 0.03-0.12); the blur within
    2% (0.9% measured; it was 6-15% low on those)."""
    from circlepose.ellipses import find_ellipses
    from tests.scenes import oblique_dot

    for off in ((0.0, 0.0), (0.5, 0.25)):
        img, true = oblique_dot(radius, tilt, blur, off)
        (f,) = [f for f in find_ellipses(img, refine="none") if "error" not in f]
        assert np.abs(np.array(f["semi_axes"]) - true[2:4]).max() < tol
        assert np.hypot(*(np.array(f["center"]) - true[:2])) < tol
        assert abs(f["blur_px"] / np.hypot(blur, 12**-0.5) - 1) < 0.02
