"""The image stage end to end on rendered images with known ellipses, and bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from circlepose.camera_file import camera_from_dict
from circlepose.conics import conic_to_ellipse, transform_conic
from circlepose.ellipses import ImageError, find_ellipses
from circlepose.simulate import render
from tests.scenes import match, rot_x, seed_plate


def errors(found, truth):
    tc = np.array([c["ellipse_px"]["center"] for c in truth["circles"]])
    ta = np.array([c["ellipse_px"]["semi_axes"] for c in truth["circles"]])
    fc = np.array([f["center"] for f in found])
    fa = np.array([f["semi_axes"] for f in found])
    k = match(fc, tc)
    return np.linalg.norm(fc - tc[k], axis=1), fa - ta[k], k


@pytest.mark.parametrize("polarity", ["bright", "dark"])
@pytest.mark.parametrize("tilt", [0.0, 13.0, 40.0])
def test_accuracy_on_the_seed_plate(polarity, tilt):
    img, truth = seed_plate(tilt_deg=tilt, polarity=polarity, noise=1.0, blur=0.7)
    found = find_ellipses(img)
    assert len(found) == 30 and all("error" not in f for f in found)
    dc, da, k = errors(found, truth)
    assert len(set(k)) == 30
    # Measured (grey-level refinement, the default): mean centre and semi-axis errors
    # 0.0014 and 0.0011 px, no bias (benchmarks/bench_ellipses.py).
    assert dc.mean() < 0.003 and np.abs(da).mean() < 0.003 and abs(da.mean()) < 0.001
    assert all(f["polarity"] == polarity for f in found)


def test_edge_fit_alone_is_close_and_refinement_is_closer():
    img, truth = seed_plate(tilt_deg=20.0, noise=1.0)
    dc_e, da_e, _ = errors(find_ellipses(img, refine="none"), truth)
    dc_g, da_g, _ = errors(find_ellipses(img), truth)
    assert dc_e.mean() < 0.01 and np.abs(da_e).mean() < 0.01
    assert np.abs(da_g).mean() < np.abs(da_e).mean()


@pytest.mark.parametrize("refine", ["grey", "none"])
def test_reported_centre_std_matches_the_errors(refine):
    """``center_std_px`` against the true errors over 6 rendered plates (180 circles): the RMS of error / std
    is 1 within what 360 ratios know (about 4%) and the spread of scenes (measured: grey 1.02-1.08, edge
    fit 0.96-1.07; the edge fit's points taken as independent would give 2.1)."""
    z = []
    for k in range(6):
        img, truth = seed_plate(tilt_deg=8.0 * k, polarity="bright" if k % 2 else "dark", noise=1.0,
                                blur=0.6 + 0.04 * k, seed=40 + k, background=20 if k % 2 else 200,
                                foreground=200 if k % 2 else 20)
        found = find_ellipses(img, refine=refine)
        dc, _, k_true = errors(found, truth)
        tc = np.array([c["ellipse_px"]["center"] for c in truth["circles"]])
        err = np.array([f["center"] for f in found]) - tc[k_true]
        z.append(err / np.array([f["center_std_px"] for f in found]))
    rms = np.sqrt(np.mean(np.concatenate(z) ** 2))
    assert 0.85 < rms < 1.2, rms


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_dense_dots_keep_out_of_each_others_fit(polarity):
    """9 px dots 4 px apart (the seed's plate at 5 m): the grey-level band round each dot would hold its
    neighbours' edges. They are left out: semi-axes within 0.005 px on average, no bias, and the residual at
    the noise (measured: 0.0033 px, -0.0004 px; with them in: -0.061 px and residuals of 18 grey levels)."""
    bg, fg = (200, 20) if polarity == "dark" else (20, 200)
    img, truth = seed_plate(tilt_deg=20.0, polarity=polarity, noise=1.0, blur=0.7, seed=5, background=bg,
                            foreground=fg, T=(-92.5, -74.0, 5000.0))
    found = find_ellipses(img)
    assert len(found) == 30 and all("error" not in f for f in found)
    dc, da, _ = errors(found, truth)
    assert np.abs(da).mean() < 0.005 and abs(da.mean()) < 0.002 and dc.mean() < 0.006
    assert np.median([f["grey_rms"] for f in found]) < 1.3
    # And on the image plane, through a camera (its pixels mapped, its neighbours' left out the same way):
    # 0.01 px is about 1.5e-4 mm here.
    cam = camera_from_dict(truth["camera"])
    true_axes = {tuple(np.round(c["ellipse_px"]["center"], 1)): conic_to_ellipse(np.array(c["conic_image"])).semi_axes
                 for c in truth["circles"]}
    keys = np.array(list(true_axes))
    err = [conic_to_ellipse(np.array(f["conic_image"])).semi_axes
           - true_axes[tuple(keys[np.argmin(np.linalg.norm(keys - f["center"], axis=1))])]
           for f in find_ellipses(img, camera=cam)]
    assert np.abs(err).mean() < 1.5e-4 and abs(np.mean(err)) < 1e-4


def test_blurry_dots_keep_out_of_neighbours_further_away():
    """At a blur of 5 px the band and a neighbour's light reach 36 px: dots 40 px across 20 px apart still
    keep out of each other's fit (measured: 0.013 px; with only gaps under 20 px left out, -0.23 px)."""
    img, truth = seed_plate(tilt_deg=20.0, polarity="dark", noise=1.0, blur=5.0, seed=5, background=200,
                            foreground=20, T=(-92.5, -74.0, 1100.0))
    found = find_ellipses(img)
    assert len(found) == 30 and all("error" not in f for f in found)
    _, da, _ = errors(found, truth)
    assert np.abs(da).mean() < 0.03
    assert np.median([f["grey_rms"] for f in found]) < 1.3


def test_neighbours_are_the_blobs_beside_not_round():
    """A card round a dot is its background, not a neighbour whose light stays out; dots beside it are."""
    from circlepose.detect import Candidate
    from circlepose.ellipses import _neighbours

    def blob(u, v, a, b, t=0.0):
        return Candidate(label_mask=np.zeros((1, 1), bool), roi=(0, 1, 0, 1), area=np.pi * a * b,
                         centroid=np.array([u, v], float), axes=np.array([a, b], float), angle_rad=t,
                         polarity="dark", inside_level=20.0, outside_level=200.0)

    card, dot = blob(100, 100, 60, 40, 0.3), blob(100, 100, 5, 5)
    beside, far = blob(112, 100, 5, 5), blob(400, 100, 5, 5)
    found = [[tuple(o[:2]) for o in others] for others in _neighbours([card, dot, beside, far])]
    # How far "near" reaches grows with the blob (the blur it may have): the card's reaches the far dot,
    # 235 px away, within 7 of its minor semi-axes; the small dots' reach 36 px.
    assert found == [[(100, 100), (112, 100), (400, 100)], [(112, 100)], [(100, 100)], []]
    assert _neighbours([]) == []


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 40), st.sampled_from([2.0, 20.0, 300.0]), st.booleans(), st.integers(0, 2**32 - 1))
def test_neighbours_from_a_kd_tree_are_those_of_all_pairs(n, scale, card, seed):
    """Beyond `ALL_PAIRS_UP_TO` blobs the pairs to test come from a KD-tree search of each blob's reach: the same
    neighbours, in the same order, as testing every pair. Blobs from 1 to 300 px, a card round some."""
    from types import SimpleNamespace

    import circlepose.ellipses as E

    rng = np.random.default_rng(seed)
    a = np.exp(rng.uniform(0, np.log(scale), n))
    q = np.stack([rng.uniform(0, 400, n), rng.uniform(0, 300, n), a, a * rng.uniform(0.15, 1, n),
                  rng.uniform(-np.pi / 2, np.pi / 2, n)], axis=1)
    if card:
        q[0] = [200, 150, 300, 200, 0.1]
    cands = [SimpleNamespace(ellipse=row) for row in q]
    every = E._neighbours(cands)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(E, "ALL_PAIRS_UP_TO", 0)
        searched = E._neighbours(cands)
    assert len(every) == len(searched) and all(np.array_equal(x, y) for x, y in zip(every, searched))


def test_distortion_and_camera_give_the_image_plane_conic():
    img, truth = seed_plate(kappa1=4e-4, sx=1.02)
    cam = camera_from_dict(truth["camera"])
    found = find_ellipses(img, camera=cam)
    assert len(found) == 30
    for f in found:
        e = conic_to_ellipse(np.array(f["conic_image"]))
        best = min(truth["circles"], key=lambda c: np.linalg.norm(
            conic_to_ellipse(np.array(c["conic_image"])).center - e.center))
        et = conic_to_ellipse(np.array(best["conic_image"]))
        # Image-plane mm: 0.01 px is ~1.5e-4 mm here.
        assert np.linalg.norm(e.center - et.center) < 3e-4
        assert np.abs(e.semi_axes - et.semi_axes).max() < 3e-4
    assert find_ellipses(img, camera=truth["camera"]) == found  # (the camera file's dict is taken too)


@pytest.mark.parametrize("model", ["tsai", "opencv"])
@pytest.mark.parametrize("settings", [{}, {"refine": "none"}, {"edges": "moment"}])
def test_a_camera_without_distortion_takes_the_pixel_fit_as_the_ideal_one(model, settings):
    # Its ideal pixels are its pixels: no second fit, and the same ellipses as through the undistortion with
    # a distortion too small to move anything (1e-18 px at the frame's corner), within the fits' stopping
    # tolerance, 1/20 std: that fit starts where the pixels' ended, which took a step unevaluated
    # (`fit.settled`), and so did its covariance (measured: 0.018 std apart, the std 1.7%; the edge fit
    # alone, 0.02 std).
    opencv = {"camera": {"model": "opencv", "width": 640, "height": 480, "R": rot_x(13.0), "T": [-92.5, -74.0, 1200.0],
                         "K": [[1000.0, 0, 320.0], [0, 1000.0, 240.0], [0, 0, 1]], "dist": [0, 0, 0, 0]}}
    img, truth = seed_plate(**({} if model == "tsai" else opencv))
    plain = camera_from_dict(truth["camera"])
    tiny = camera_from_dict({**truth["camera"],
                             **({"kappa1": 1e-20} if model == "tsai" else {"dist": [1e-20, 0, 0, 0]})})
    assert plain.distortion_free and not tiny.distortion_free
    found, through, alone = (find_ellipses(img, camera=c, **settings) for c in (plain, tiny, None))
    assert len(found) == len(through) == len(alone) == 30
    for f, t, a in zip(found, through, alone):
        # The pixel record is the one without a camera, through the undistortion too.
        assert {k: f[k] for k in a} == a and {k: t[k] for k in a} == a
        e, et = f["ellipse_ideal"], t["ellipse_ideal"]
        assert e["center"] == f["center"] and e["semi_axes"] == f["semi_axes"]
        std = np.sqrt(np.diag(et["cov"]))
        np.testing.assert_allclose(np.sqrt(np.diag(e["cov"])), std, rtol=0.01 if settings else 0.03)
        apart = np.abs(np.subtract([*e["center"], *e["semi_axes"]], [*et["center"], *et["semi_axes"]])) / std[:4]
        assert apart.max() < (0.02 if settings else 0.05)
        if settings:
            np.testing.assert_allclose(f["conic_image"], t["conic_image"], rtol=1e-5, atol=1e-12)
        else:  # the same tolerance on the image plane
            ei, ti = (conic_to_ellipse(np.array(r["conic_image"])) for r in (f, t))
            scale = ti.semi_axes.mean() / np.mean(et["semi_axes"])  # image-plane units a pixel
            assert (np.abs(np.r_[ei.center - ti.center, ei.semi_axes - ti.semi_axes]) / (scale * std[:4])).max() < 0.05


@pytest.mark.parametrize("radius,tilt,blur", [(4.5, 60.0, 1.2), (6.0, 50.0, 1.0), (10.0, 65.0, 1.5)])
def test_where_the_grey_level_fit_fails_the_ideal_fallback_is_the_pixel_one(radius, tilt, blur):
    """Oblique dots whose black core clips (the grey-level fit refuses them, `refine.EXTRAPOLATED`), through a
    camera whose distortion moves nothing: the ellipse in ideal pixels is the pixel record's edge fit, whose
    points `detector_fit` corrected, within 0.005 px (0.003 measured: the points refitted, not the detector's
    fit redone; with the disc's shift redone on the raw points, as before, 0.010-0.026)."""
    from tests.scenes import oblique_dot

    img, _ = oblique_dot(radius, tilt, blur, (0.3, 0.2), foreground=-30000.0)
    size = img.shape[0]
    cam = camera_from_dict({"model": "opencv", "width": size, "height": size, "dist": [1e-20, 0, 0, 0, 0],
                            "K": [[1000.0, 0, size / 2 - 0.3], [0, 1000.0, size / 2 - 0.2], [0, 0, 1]]})
    (f,) = [f for f in find_ellipses(img, camera=cam) if "error" not in f]
    assert "far past where the camera clipped" in f["warning"]
    e = f["ellipse_ideal"]
    assert np.abs(np.subtract([*f["center"], *f["semi_axes"]], [*e["center"], *e["semi_axes"]])).max() < 0.005


def test_opencvs_whole_distortion_model_gives_the_image_plane_conic():
    """Through OpenCV's rational, thin-prism and tilted-sensor terms, which move the ellipses up to 3.4 px:
    the image-plane conics within 0.003 px (measured: 0.0013 mean, 0.003 at most, in ideal pixels)."""
    dist = [-0.5, 0.3, 0.002, -0.001, 0.1, 0.05, -0.02, 0.01, 0.002, -0.001, 0.0015, 0.0005, 0.01, -0.015]
    img, truth = seed_plate(camera={"model": "opencv", "width": 640, "height": 480, "dist": dist,
                                    "K": [[1818.0, 0.0, 321.0], [0.0, 1863.0, 238.0], [0.0, 0.0, 1.0]],
                                    "R": rot_x(30.0), "T": [-92.5, -74.0, 864.0]})
    cam = camera_from_dict(truth["camera"])
    found = find_ellipses(img, camera=cam)
    assert len(found) == 30
    true = [conic_to_ellipse(transform_conic(np.array(c["conic_image"]), cam.K)) for c in truth["circles"]]
    err, moved = [], []
    for f in found:
        e = conic_to_ellipse(transform_conic(np.array(f["conic_image"]), cam.K))
        np.testing.assert_allclose(e.center, f["ellipse_ideal"]["center"], atol=1e-9)
        t = min(true, key=lambda t: np.linalg.norm(t.center - e.center))
        err.append([*(e.center - t.center), *(e.semi_axes - t.semi_axes)])
        moved.append(np.linalg.norm(e.center - f["center"]))
    assert max(moved) > 3.0
    assert np.abs(err).mean() < 0.003 and np.abs(err).max() < 0.01


def test_border_blobs_left_out_unless_asked():
    from circlepose.detect import DetectParams

    img, truth = seed_plate(T=[-152.0, -74.0, 864.0])  # the plate runs off the left edge
    cut = [c for c in truth["circles"] if c["touches_border"]]
    assert cut
    found = find_ellipses(img)
    assert len(found) == 30 - len(cut)
    more = find_ellipses(img, params=DetectParams(include_border=True))
    assert len(more) > len(found)
    # The cut circles' arcs give their whole ellipses (the blob check lets a cut blob's bigger fit pass).
    centres = np.array([f["center"] for f in more if "center" in f])
    for c in cut:
        assert np.linalg.norm(centres - c["ellipse_px"]["center"], axis=1).min() < 0.1  # measured 0.023 at most


def test_float_images_in_the_unit_range():
    img, _ = seed_plate(tilt_deg=13.0)
    ref = find_ellipses(img)
    unit = find_ellipses(img / 255.0)  # scikit-image's float convention: the same dots, the same geometry
    assert len(ref) == len(unit) == 30
    np.testing.assert_allclose([f["center"] for f in unit], [f["center"] for f in ref], atol=1e-5)
    np.testing.assert_allclose([f["semi_axes"] for f in unit], [f["semi_axes"] for f in ref], atol=1e-5)


@pytest.mark.parametrize("size,radius", [((640, 480), 120), ((1920, 1080), 300)])
def test_big_circles_are_found(size, radius):
    # No default area limit (a fixed 40000 px once dropped these silently).
    W, H = size
    scene = {"camera": {"model": "opencv", "width": W, "height": H, "K": [[300, 0, (W - 1) / 2], [0, 300, (H - 1) / 2],
                                                                          [0, 0, 1]], "dist": [0] * 5},
             "target": {"circles": [{"center": [0, 0, 100], "radius": radius / 3}]}, "supersample": 4,
             "psf_oversample": 1}
    img, _ = render(scene)
    (e,) = find_ellipses(img)
    np.testing.assert_allclose(e["semi_axes"], [radius, radius], atol=0.01)


def test_no_circles_gives_an_empty_list():
    rng = np.random.default_rng(0)
    img = (100 + rng.normal(0, 1, (120, 160))).astype(np.uint8)
    assert find_ellipses(img) == []


@pytest.mark.parametrize("image,msg", [(np.zeros((0, 5)), "empty"), (np.full((20, 20), 7, np.uint8), "constant"),
                                       (np.zeros((4, 4, 3)), r"2-D.*colour image: convert it first"),
                                       (np.zeros((4, 4, 2)), r"2-D \(grey levels\), got shape \(4, 4, 2\)$"),
                                       (np.array([["a", "b"]]), "numeric"),
                                       (np.array([[0.0, np.nan], [1.0, 0.5]]), "non-finite"),
                                       (np.array([[0.0, 1e39], [1.0, 0.5]]), "float32's range")])
def test_bad_images(image, msg):
    with pytest.raises(ImageError, match=msg):
        find_ellipses(image)


def test_an_image_may_be_its_files_path(tmp_path):
    import cv2

    from circlepose.location import locate

    img, truth = seed_plate(noise=1.0)
    cv2.imwrite(str(tmp_path / "plate.png"), img)
    assert find_ellipses(str(tmp_path / "plate.png")) == find_ellipses(tmp_path / "plate.png") == find_ellipses(img)
    assert locate(tmp_path / "plate.png", truth["camera"], 12.5) == locate(img, truth["camera"], 12.5)
    with pytest.raises(ImageError, match="no such file"):  # (was "image must be numeric, got dtype <U")
        find_ellipses(str(tmp_path / "nope.png"))


def test_reading_images_in_threads_leaves_opencvs_logging_as_it_was(tmp_path):
    """`ellipses.read_image` silences OpenCV's decoder logs while it reads (a broken file gives one error line,
    `tests/test_cli.py`), and many threads reading at once, broken files among them, put its level back."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    from circlepose.ellipses import read_image

    good, bad = tmp_path / "good.png", tmp_path / "bad.png"
    cv2.imwrite(str(good), np.full((20, 30), 128, np.uint8))
    bad.write_bytes(b"\x89PNG\r\n\x1a\nrubbish")

    def read(k):
        try:
            return read_image(good if k % 2 else bad).shape
        except ImageError as e:
            return str(e)

    level = cv2.utils.logging.getLogLevel()
    try:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_WARNING)
        with ThreadPoolExecutor(8) as pool:
            out = list(pool.map(read, range(400)))
        assert cv2.utils.logging.getLogLevel() == cv2.utils.logging.LOG_LEVEL_WARNING
    finally:
        cv2.utils.logging.setLogLevel(level)
    assert out[1::2] == [(20, 30)] * 200 and all("corrupt" in m for m in out[::2])


def test_a_one_channel_image_is_its_grey_levels():
    img, _ = seed_plate(noise=1.0)
    assert find_ellipses(img[..., None]) == find_ellipses(img)  # (was "must be 2-D")


def test_the_calls_polarity_goes_into_the_params():
    """A call with both took the params' "auto": asked for dark dots, it gave the plate's bright holes."""
    from circlepose.detect import DetectParams

    img, _ = seed_plate(noise=1.0)  # bright holes
    assert find_ellipses(img, polarity="dark", params=DetectParams(min_area=20)) == []
    bright = find_ellipses(img, polarity="bright", params=DetectParams(min_area=20))
    assert len(bright) == 30 and bright == find_ellipses(img, params=DetectParams(min_area=20))
    with pytest.raises(ValueError, match="disagree"):
        find_ellipses(img, polarity="dark", params=DetectParams(polarity="bright"))


def _assert_same_records(a, b):
    """The same records: keys, strings and counts equal, numbers within 1e-9 relative (the BLAS inside may
    round a sum otherwise on another thread)."""
    assert type(a) is type(b) or {type(a), type(b)} <= {int, float}
    if isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _assert_same_records(a[k], b[k])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same_records(x, y)
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-300, nan_ok=True)
    else:
        assert a == b


@pytest.mark.parametrize("settings", [{}, {"refine": "none"}, {"edges": "moment"}, {"camera": True}])
def test_threads_give_the_same_records(settings):
    img, truth = seed_plate(tilt_deg=30.0, noise=1.0)
    if settings.get("camera"):
        settings = {"camera": camera_from_dict(truth["camera"])}
    one = find_ellipses(img, **settings)
    assert len(one) == 30
    for threads in (2, 0, np.int64(3)):  # 0: one per core
        _assert_same_records(find_ellipses(img, threads=threads, **settings), one)


@pytest.mark.parametrize("threads", [-1, 1.5, True, "2"])
def test_bad_threads(threads):
    with pytest.raises(ValueError, match="threads must be an integer >= 0"):
        find_ellipses(np.eye(20, dtype=np.uint8), threads=threads)


def test_bad_polarity():
    with pytest.raises(ValueError, match="polarity must be"):
        find_ellipses(np.eye(20, dtype=np.uint8), polarity="darkest")


@pytest.mark.parametrize("polarity,gamma", [("dark", 2.2), ("bright", 2.2), ("dark", 1.6), ("bright", 2.8)])
def test_gamma_encoded_images_are_fitted_in_light(polarity, gamma):
    # An sRGB-like camera (gamma 2.2): the encoded half-level is a quarter of the light's range, so a dark dot's
    # fitted edge sits ~0.8 sigma inside (a bright one's outside) unless the levels are decoded first.
    light = (230, 5) if polarity == "dark" else (5, 230)
    img, truth = seed_plate(tilt_deg=30.0, polarity=polarity, gamma=gamma, background=light[0], foreground=light[1])
    dc, da, _ = errors(find_ellipses(img, polarity=polarity, gamma=gamma), truth)
    assert len(dc) == 30 and dc.mean() < 0.004 and abs(da.mean()) < 0.003  # measured 0.0009, bias 0.0002 px
    _, raw, _ = errors(find_ellipses(img, polarity=polarity), truth)
    assert (raw.mean() < -0.1) if polarity == "dark" else (raw.mean() > 0.1)  # measured -0.40 px (dark, 2.2)
    cam = camera_from_dict(truth["camera"])  # the renderer's camera carries the gamma it stored the image with
    assert cam.gamma == gamma
    linear_cam = camera_from_dict({**truth["camera"], "gamma": 1.0})
    np.testing.assert_allclose([f["semi_axes"] for f in find_ellipses(img, camera=cam, polarity=polarity)],
                               [f["semi_axes"] for f in find_ellipses(img, camera=linear_cam, polarity=polarity,
                                                                      gamma=gamma)], atol=1e-9)


@pytest.mark.parametrize("image,gamma,msg", [(np.linspace(0, 2, 400).reshape(20, 20), 2.2, r"\[0, 1\]"),
                                             (np.eye(20, dtype=np.uint8), -1.0, "positive"),
                                             (np.eye(20, dtype=np.int16) - 1, 2.2, "below 0")])
def test_bad_gamma(image, gamma, msg):
    with pytest.raises(ImageError, match=msg):
        find_ellipses(image, gamma=gamma)


@pytest.mark.parametrize("offset", [-1000, -50, 1000])
def test_a_signed_image_below_0_is_fitted_as_its_levels_say(offset):
    # A signed image's 0 is no camera's black where levels go below it (a difference of images): taken as a
    # clip, it failed every dark dot's grey-level fit. Levels are relative, so the records are the offset's.
    img, _ = seed_plate(tilt_deg=20.0, noise=1.0)
    want = find_ellipses(img)
    got = find_ellipses(img.astype(np.int32) + offset)
    assert len(got) == len(want) == 30 and all(g["grey_rms"] is not None and "warning" not in g for g in got)
    np.testing.assert_allclose([g["center"] for g in got], [w["center"] for w in want], atol=1e-7)


def test_moment_edges_the_seeds_detector():
    img, truth = seed_plate(tilt_deg=13.0, noise=1.0)
    dc, da, _ = errors(find_ellipses(img, refine="none", edges="moment"), truth)
    # Measured: 0.0025 px centres, semi-axes biased -0.008 px (the step model ignores the blur).
    assert dc.mean() < 0.006 and np.abs(da).mean() < 0.02


def test_real_photographs_dot_counts():
    """rct-10x10 (robot_cal_tools, Apache-2.0): 100 dark dots per photograph, 8-20 px across."""
    import cv2

    from tests.shared_data import shared_path

    for k in range(15):
        img = cv2.imread(str(shared_path(f"rct-10x10/images/{k}.png")), cv2.IMREAD_GRAYSCALE)
        found = [f for f in find_ellipses(img, polarity="dark", refine="none") if "error" not in f]
        # The card's text and the carpet add a few blobs; grid finding (issue 6) sorts them out.
        assert 90 <= len(found) <= 110, (k, len(found))
        small = np.median([f["semi_axes"][0] for f in found])
        assert 3 < small < 10


def test_no_grey_level_fit_on_an_edge_fit_unlike_its_blob():
    """The grey-level fit starts from the edge fit, and one unlike the blob is refused: its band (clutter's
    few edge points fit ellipses hundreds of pixels across) cost two thirds of the image stage on rct image 6,
    and once turned a 3 x 2 px smudge into a 7 x 2 px "ellipse" 3 px away."""
    import cv2

    from circlepose.detect import DetectParams, detect_blobs
    from circlepose.edges import SIGMA_GRAD, gaussian_kernels
    from circlepose.ellipses import _gradient_chain, _like_the_blob, _neighbours
    from tests.shared_data import shared_path

    img = cv2.imread(str(shared_path("rct-10x10/images/6.png")), cv2.IMREAD_GRAYSCALE)
    cands = detect_blobs(img, DetectParams())
    light, unlike, fitted = img.astype(np.float32), 0, 0
    for cand, others in zip(cands, _neighbours(cands)):
        sign = 1.0 if cand.polarity == "dark" else -1.0
        args = (light, cand.roi, *gaussian_kernels(SIGMA_GRAD), cand.label_mask, sign, cand.ellipse,
                cand.inside_level, cand.outside_level, False)
        status, q_edge = _gradient_chain(*args, False, 0.0, 255.0, others)[:2]
        grey = _gradient_chain(*args, True, 0.0, 255.0, others)[8]
        if status == 0 and not _like_the_blob(q_edge, cand.ellipse):
            unlike += 1
            assert np.isnan(grey).all()
        fitted += np.isfinite(grey).all()
    assert unlike >= 2 and fitted >= 95


def test_real_photographs_give_no_absurd_ellipses():
    """Clutter's few edge points once fitted ellipses 6e9 px across (rct image 0): now reported as failures."""
    import cv2

    from tests.shared_data import shared_path

    for k in (0, 5, 6):
        img = cv2.imread(str(shared_path(f"rct-10x10/images/{k}.png")), cv2.IMREAD_GRAYSCALE)
        found = find_ellipses(img)
        fitted = [f for f in found if "center" in f]
        assert len(fitted) >= 90 and any("do not close an ellipse" in f.get("error", "") for f in found)
        for f in fitted:
            assert f["semi_axes"][0] < 60 and 0 <= f["center"][0] < 640 and 0 <= f["center"][1] < 480, f


def test_real_photographs_with_a_camera_never_raise():
    """A fit that degenerates on clutter is reported, not raised (rct-10x10 image 9 once raised)."""
    import cv2

    from circlepose.camera import OpenCVCamera
    from tests.shared_data import shared_path

    cam = OpenCVCamera(width=640, height=480, K=[[545.2, 0, 321.9], [0, 546.1, 226.3], [0, 0, 1]],
                       dist=[0.068, -0.169, 0.0083, -0.0019, 0.40])
    for k in (8, 9, 10):
        img = cv2.imread(str(shared_path(f"rct-10x10/images/{k}.png")), cv2.IMREAD_GRAYSCALE)
        found = find_ellipses(img, camera=cam, polarity="dark")
        assert sum("conic_image" in f for f in found) >= 90


def test_clutter_whose_grey_levels_misfit_is_said():
    """rct image 13: bright gaps in the card's print and the carpet pass as blobs; one's grey-level fit ends
    with an RMS residual of 0.57 of its contrast (the dots': 0.04), and its record has a warning (three
    others' fits leave their band, and their records say so: `test_refine`); no dot has one."""
    import cv2

    from circlepose.ellipses import MISFIT_RMS
    from tests.shared_data import shared_path

    found = [f for f in find_ellipses(cv2.imread(str(shared_path("rct-10x10/images/13.png")), cv2.IMREAD_GRAYSCALE))
             if "error" not in f]
    misfit = [f for f in found if f["grey_rms"] is not None and f["grey_rms"] > MISFIT_RMS * f["contrast"]]
    assert len(misfit) >= 1 and all("misfit" in f.get("warning", "") for f in misfit)
    assert all("warning" in f for f in found if f["grey_rms"] is None)
    dots = [f for f in found if f["polarity"] == "dark" and f["semi_axes"][1] > 3]
    assert len(dots) >= 95 and not any("warning" in f for f in dots)


def test_a_misfitting_edge_is_said_not_hidden(tmp_path):
    """Dots with a glow inside their edge (a wide second blur, as the laparoscope's against their clipped
    background): the grey-level model's single Gaussian misfits, its centre leaves the edge fit's, and the
    record says so; the same dots without the glow have no warning (measured: none of 300 bench circles)."""
    W, H = 320, 160
    cam = {"model": "opencv", "width": W, "height": H, "K": [[400, 0, (W - 1) / 2], [0, 400, (H - 1) / 2], [0, 0, 1]],
           "dist": [0] * 5}
    circles = [{"center": [x, 0, 100], "radius": 5} for x in (-20, 0, 20)]
    img, _ = render({"camera": cam, "target": {"circles": circles}, "blur_px": 0.7, "noise": 1.0, "seed": 3,
                     "background": 200, "foreground": 40})
    assert not any("warning" in f for f in find_ellipses(img))
    # The glow: a tenth of the contrast spread 8 px, off-centre in each dot (as a lens's veiling glare is).
    import cv2

    dark = (img < 120).astype(np.float32)
    glow = cv2.GaussianBlur(dark, (0, 0), 8.0)
    glow = np.roll(glow, 6, axis=1)
    lit = np.clip(img.astype(np.float32) + 60.0 * glow * dark, 0, 255).astype(np.uint8)
    found, edge = find_ellipses(lit), find_ellipses(lit, refine="none")
    # Measured: the grey-level centres 0.19 px off, 7 std; the edge fit's within 0.02 px.
    assert len(found) == 3 and all("understates the error" in f.get("warning", "") for f in found)
    true_u = np.sort([f["center"][0] for f in find_ellipses(img)])
    assert np.all(np.abs(np.sort([f["center"][0] for f in found]) - true_u) > 0.1)
    assert np.all(np.abs(np.sort([f["center"][0] for f in edge]) - true_u) < 0.05)
    # The overlay draws them magenta, the clean ones green.
    from circlepose.ellipses import overlay

    for image, warned in ((lit, True), (img, False)):
        path = tmp_path / "found.png"
        overlay(image, find_ellipses(image), path)
        drawn = cv2.imread(str(path)).astype(int)
        magenta = (drawn[..., 0] > 200) & (drawn[..., 2] > 200) & (drawn[..., 1] < 80)
        green = (drawn[..., 1] > 150) & (drawn[..., 0] < 100) & (drawn[..., 2] < 100)
        assert (magenta.sum() > 100, green.sum() > 100) == (warned, not warned)


@pytest.mark.parametrize("polarity", ["bright", "dark"])
@pytest.mark.parametrize("width", [6.0, 20.0])
def test_a_rims_ring_gives_both_its_ellipses(polarity, width):
    # A ring (a washer, a pipe's end) on a plane turned 35 degrees: its outer edge was no blob (the ring's
    # pixels fill a third of their moments ellipse), so only the hole was found. Rendered exactly (the
    # target's nested circles alternate), then 1 grey level of noise.
    cam = {"model": "opencv", "width": 320, "height": 240, "K": [[400, 0, 160], [0, 400, 120], [0, 0, 1]],
           "dist": [0] * 5}
    ring, truth = render({"camera": cam, "target": {"circles": [{"id": 0, "center": [0, 0, 0], "radius": 40.0},
                                                                {"id": 1, "center": [0, 0, 0], "radius": 40.0 - width}]},
                          "target_pose": {"R": rot_x(35.0), "T": [3.0, -2.0, 300.0]}, "noise": 0, "blur_px": 0.7,
                          "bit_depth": 16, "polarity": "bright", "background": 0, "foreground": 65535})
    bg, fg = (20.0, 190.0) if polarity == "bright" else (190.0, 20.0)
    img = bg + (fg - bg) * ring / 65535.0 + np.random.default_rng(1).normal(0, 1.0, ring.shape)
    found = find_ellipses(img)
    assert len(found) == 2 and all("error" not in f and "warning" not in f for f in found)
    for f, t, pol in zip(sorted(found, key=lambda f: -f["semi_axes"][0]), truth["circles"],
                         (polarity, "dark" if polarity == "bright" else "bright")):
        assert f["polarity"] == pol
        assert np.hypot(*np.subtract(f["center"], t["ellipse_px"]["center"])) < 0.01
        np.testing.assert_allclose(f["semi_axes"], t["ellipse_px"]["semi_axes"], atol=0.01)
