import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from circlepose.detect import (DetectParams, _component_boxes, _local_threshold, _median, _pool, _threshold_masks,
                              detect_blobs)
from tests.scenes import seed_plate


@pytest.mark.parametrize("shape", [(480, 640), (301, 517)])
def test_threshold_masks_are_opencvs_resize_and_comparisons(shape):
    """The one-pass masks against OpenCV's linear resize of the coarse mid-level and spread and its
    comparisons, bit for bit."""
    img, _ = seed_plate(tilt_deg=25.0, noise=1.0)
    img = np.ascontiguousarray(img[:shape[0], :shape[1]])
    mid, spread = _local_threshold(img, 97, 12.0)
    dark, bright = _threshold_masks(img, mid, spread, 12.0, True, True)
    H, W = img.shape
    thr = cv2.resize(mid, (W, H), interpolation=cv2.INTER_LINEAR)
    ok = cv2.compare(cv2.resize(spread, (W, H), interpolation=cv2.INTER_LINEAR), 12.0, cv2.CMP_GE)
    f = img.astype(np.float32)
    np.testing.assert_array_equal(dark, cv2.bitwise_and(cv2.compare(f, thr, cv2.CMP_LT), ok))
    np.testing.assert_array_equal(bright, cv2.bitwise_and(cv2.compare(f, thr, cv2.CMP_GT), ok))
    only_dark, none = _threshold_masks(img, mid, spread, 12.0, True, False)
    np.testing.assert_array_equal(only_dark, dark)
    assert none.size == 0
    assert dark.any() and not (dark & bright).any()


def test_component_boxes_are_opencvs_statistics():
    rng = np.random.default_rng(3)
    mask = ((rng.random((200, 333)) < 0.3) * 255).astype(np.uint8)  # many small components, some 32-px gaps
    mask[:, 100:140] = 0
    mask[20:60, 150:300] = 255  # and runs over many blocks of 32, to the row's end and from its start
    mask[70:90, 200:] = 255
    mask[100:110, :90] = 255
    y, x = np.mgrid[:200, :333]
    mask[(x - 250) ** 2 + (y - 150) ** 2 < 40**2] = 255
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    np.testing.assert_array_equal(_component_boxes(labels, mask, n)[1:], stats[1:])


def test_unknown_polarity_is_refused():
    with pytest.raises(ValueError, match="polarity must be"):
        DetectParams(polarity="both")


@pytest.mark.parametrize("bad,msg", [({"min_area": -1}, "min_area must be a number >= 0"),
                                     ({"min_area": 50, "max_area": 10}, "max_area must be a number >= min_area"),
                                     ({"min_contrast": float("nan")}, "min_contrast"),
                                     ({"min_axis_ratio": 2}, "in \\[0, 1\\]"), ({"window": 1}, "window must be"),
                                     ({"window": 31.5}, "an integer"), ({"margin": -2}, "margin"),
                                     ({"fill_tolerance": "x"}, "fill_tolerance")])
def test_bad_limits_are_refused(bad, msg):
    with pytest.raises(ValueError, match=msg):
        DetectParams(**bad)


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_auto_finds_what_each_polarity_finds(polarity):
    """Both masks come from one pass: "auto" must give each polarity's blobs exactly as asking for it alone."""
    bg, fg = (200, 30) if polarity == "dark" else (30, 200)
    img, truth = seed_plate(tilt_deg=10.0, noise=1.0, polarity=polarity, background=bg, foreground=fg)
    alone = detect_blobs(img, DetectParams(polarity=polarity))
    auto = [c for c in detect_blobs(img, DetectParams(polarity="auto")) if c.polarity == polarity]
    assert len(alone) == len(auto) == len(truth["circles"]) == 30
    for a, b in zip(alone, auto):
        assert a.roi == b.roi and np.array_equal(a.label_mask, b.label_mask) and a.inside_level == b.inside_level
        assert a.label_mask.shape == (a.roi[1] - a.roi[0], a.roi[3] - a.roi[2]) and a.label_mask.any()


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_a_dot_nearly_as_wide_as_the_frame_is_found_whole(polarity):
    """A dot 450 px across in a 480 px frame (a pupil or a rim in close-up) is wider than the threshold's
    window (97 px): inside, where the window sees no contrast, the wider fallback's threshold holds, so it
    comes out whole, not as a ring (before: nothing found)."""
    from circlepose.ellipses import find_ellipses

    bg, fg = (200, 20) if polarity == "dark" else (20, 200)
    img, truth = seed_plate(tilt_deg=20.0, polarity=polarity, noise=1.0, blur=0.7, seed=1, background=bg,
                            foreground=fg, T=(0.0, 0.0, 100.6),
                            target={"grid": {"rows": 1, "cols": 1, "pitch": 37.0, "radius": 12.5}})
    cands = detect_blobs(img, DetectParams(polarity=polarity))
    true = truth["circles"][0]["ellipse_px"]
    assert len(cands) == 1 and cands[0].area > 0.99 * np.pi * np.prod(true["semi_axes"])
    (found,) = find_ellipses(img, polarity=polarity)
    assert np.abs(np.subtract(found["center"], true["center"])).max() < 0.005
    assert np.abs(np.subtract(found["semi_axes"], true["semi_axes"])).max() < 0.005


@given(st.sampled_from([256, 65536]), st.integers(1, 900), st.sampled_from([2, 10, 256, 65536]), st.booleans(),
       st.integers(0, 2**32 - 1))
def test_the_counting_median_is_numpys(levels, n, spread, saturated, seed):
    x = np.random.default_rng(seed).integers(0, min(spread, levels), size=n).astype(float)
    if saturated:
        x[::2] = levels - 1
    assert _median(x, levels) == np.median(x)
    assert np.isnan(_median(x[:0], levels))


@given(st.integers(1, 200), st.integers(1, 200), st.integers(1, 20), st.sampled_from([np.uint8, np.uint16, np.float32]),
       st.integers(0, 2**32 - 1))
def test_pooling_is_opencvs_subsampled_filters(H, W, f, dtype, seed):
    img = (np.random.default_rng(seed).random((H, W)) * 250).astype(dtype)
    hi, lo = _pool(img, f)
    k = np.ones((f, f), np.uint8)
    assert hi.dtype == img.dtype
    np.testing.assert_array_equal(hi, cv2.dilate(img, k)[::f, ::f])
    np.testing.assert_array_equal(lo, cv2.erode(img, k)[::f, ::f])


def test_a_ring_is_a_blob_with_its_hole_and_a_card_with_one_dot_is_not():
    def blobs(draw):
        img = np.full((240, 320), 30, np.uint8)
        draw(img)
        found = detect_blobs(cv2.GaussianBlur(img, (0, 0), 0.8))
        return sorted((c.polarity, *np.round(c.axes).tolist()) for c in found)

    def ring(img):
        cv2.circle(img, (160, 120), 60, 200, -1)
        cv2.circle(img, (160, 120), 40, 30, -1)

    def card(img):  # filled, a card's rectangle passes the fill test (3 / pi): it is not a ring
        cv2.rectangle(img, (60, 50), (260, 190), 200, -1)
        cv2.circle(img, (160, 120), 40, 30, -1)

    def two_holes(img):
        cv2.circle(img, (160, 120), 60, 200, -1)
        cv2.circle(img, (140, 120), 12, 30, -1)
        cv2.circle(img, (180, 120), 12, 30, -1)

    def specked(img):  # two specks of dust in the band: they were two more holes, so no ring
        ring(img)
        img[120, 210:212] = 30
        img[70:72, 160] = 30

    assert blobs(ring) == [("bright", 60, 60), ("dark", 40, 40)]
    assert blobs(specked) == [("bright", 60, 60), ("dark", 40, 40)]
    assert blobs(card) == [("dark", 40, 40)]
    assert blobs(two_holes) == [("dark", 12, 12), ("dark", 12, 12)]
