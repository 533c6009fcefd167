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
