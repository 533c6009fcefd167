import cv2
import numpy as np
import pytest

from circlepose.edges import gaussian_kernels, image_gradient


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
