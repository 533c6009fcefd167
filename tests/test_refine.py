"""The grey-level fit: clipped (saturated) backgrounds and crushed blacks."""

import numpy as np
import pytest

from circlepose.ellipses import find_ellipses
from tests.scenes import match, seed_plate


def _axis_errors(found, truth):
    tc = np.array([c["ellipse_px"]["center"] for c in truth["circles"]])
    ta = np.array([c["ellipse_px"]["semi_axes"] for c in truth["circles"]])
    fc = np.array([f["center"] for f in found])
    k = match(fc, tc)
    return np.array([f["semi_axes"] for f in found]) - ta[k], np.linalg.norm(fc - tc[k], axis=1)


def test_a_clipped_background_constrains_only_from_below():
    # The light background would be 320 grey levels: the 8-bit image clips it at 255.
    img, truth = seed_plate(polarity="dark", noise=1.0, blur=0.8, seed=2, background=320, foreground=40, tilt_deg=30)
    assert img.dtype == np.uint8 and (img == 255).mean() > 0.5
    da, dc = _axis_errors(find_ellipses(img, polarity="dark"), truth)
    # Measured: mean |semi-axis error| 0.0045 px, centre 0.0011 px over three such frames.
    assert np.abs(da).mean() < 0.015 and dc.mean() < 0.005
    # As floats the clipping is unknown and the fitted edge moves by a quarter pixel.
    da_float, _ = _axis_errors(find_ellipses(img.astype(np.float32), polarity="dark"), truth)
    assert da_float.mean() < -0.1


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_crushed_blacks_constrain_only_from_above(polarity):
    # The dark side's light would be -60 grey levels: the 8-bit image clips it at 0 (a dark dot's
    # interior, or a bright dot's background).
    levels = {"background": 200, "foreground": -60} if polarity == "dark" else {"background": -60, "foreground": 200}
    img, truth = seed_plate(polarity=polarity, tilt_deg=20, **levels)
    assert (img == 0).mean() > 0.01
    da, dc = _axis_errors(find_ellipses(img, polarity=polarity), truth)
    # Measured: semi-axis bias 0.0021 (dark) and -0.0015 px (bright); 0.24 px if the clip is not modelled.
    assert abs(da.mean()) < 0.006 and dc.mean() < 0.005
    da_float, _ = _axis_errors(find_ellipses(img.astype(np.float32), polarity=polarity), truth)
    assert abs(da_float.mean()) > 0.1
