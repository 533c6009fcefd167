"""Multi-view calibration: real photographs (rct-10x10) within loose bounds, and the CLI."""

import functools
import json

import cv2
import numpy as np
import pytest

from circlepose.calibration.multiview import (aligned, calibrate_images, deformed, ellipse_centre_bias, grid_extent,
                                             shaped_bundle)
from circlepose.cli import main
from circlepose.target import load_target
from tests.shared_data import shared_path

TARGET = "examples/rct-10x10-target.json"


def test_ellipse_centre_bias_is_zero_head_on_and_grows_obliquely():
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    dist = np.zeros(5)
    centres = np.array([[0.0, 0, 0], [100.0, 50, 0]])
    radii = np.array([10.0, 10.0])
    head_on = ellipse_centre_bias(K, dist, np.zeros(3), np.array([0.0, 0, 500]), centres[:1], radii[:1])
    assert np.abs(head_on).max() < 1e-9
    oblique = ellipse_centre_bias(K, dist, np.array([0.9, 0.0, 0.0]), np.array([0.0, 0, 500]), centres, radii)
    assert np.abs(oblique).max() > 0.05


def test_rct_photographs():
    imgs = [cv2.imread(str(shared_path(f"rct-10x10/images/{k}.png")), cv2.IMREAD_GRAYSCALE) for k in range(15)]
    cal = calibrate_images(imgs, load_target(TARGET), gamma="fit")
    assert len(cal.used) == 15 and cal.n_dots >= 1490
    # The webcam's tone curve, from the dots' known size: measured 1.93 +- 0.10 (sRGB is about 2.2; each photograph
    # alone gives 1.6-3.6).
    assert 1.6 < cal.camera.gamma < 2.3 and 0.02 < cal.std["gamma"] < 0.25
    # Measured: rms 0.179 px; fx 542.6, fy 543.8, centre (319.9, 227.2); OpenCV's findCirclesGrid +
    # calibrateCamera on the same photographs: 0.186 px, fx 542.4, fy 543.5, centre (320.5, 226.1).
    assert cal.rms_px < 0.25
    K = cal.camera.K
    assert abs(K[0, 0] / 542.4 - 1) < 0.03 and abs(K[1, 1] / 543.5 - 1) < 0.03
    assert abs(K[0, 2] - 320.5) < 8 and abs(K[1, 2] - 226.1) < 8
    assert all(s > 0 for s in cal.std.values())
    # The photographs' errors are shared within each one: the intrinsics scatter over the images left out (the
    # jackknife) 4.7-13x more than the formal deviations say (benchmarks/bench_calibration.py: between two disjoint
    # sets of 7 photographs they differ by 6.0 formal deviations RMS, by 0.63 of the jackknife's).
    for k in ("fx", "fy", "cx", "cy", "k1", "k2"):
        assert cal.std_jackknife[k] > 3 * cal.std_formal[k], k
        assert cal.std[k] == max(cal.std_formal[k], cal.std_jackknife[k])
    assert cal.warnings == []


def test_what_the_deviations_do_not_show_is_said(capsys):
    """rct photographs 1-3 face the camera within a few degrees of each other: their calibration (as
    OpenCV's, fx 1512) trades the focal length for the distortion terms, fx 1761 +- 141 px (formal) for the
    542 of all fifteen, and nothing was said. Photographs 0, 4, 5 turn by 23 degrees and fix it (506 +- 17)."""
    imgs = {k: cv2.imread(str(shared_path(f"rct-10x10/images/{k}.png")), cv2.IMREAD_GRAYSCALE) for k in range(7)}
    weak = calibrate_images([imgs[k] for k in (1, 2, 3)], load_target(TARGET))
    assert abs(weak.camera.K[0, 0] / 542.5 - 1) > 0.5 > 0.1 > weak.std["fx"] / weak.camera.K[0, 0]  # (the defect)
    assert len(weak.warnings) == 2 and "poorly fixed" in weak.warnings[0] and "formal" in weak.warnings[1]
    fixed = calibrate_images([imgs[k] for k in (0, 4, 5)], load_target(TARGET))
    assert abs(fixed.camera.K[0, 0] / 542.5 - 1) < 0.1
    assert len(fixed.warnings) == 1 and "the deviations are the formal ones" in fixed.warnings[0]
    assert fixed.to_dict()["warnings"] == fixed.warnings
    six = calibrate_images([imgs[k] for k in range(1, 7)], load_target(TARGET))  # (the jackknife's)
    assert six.warnings == [] and "warnings" not in six.to_dict()


@functools.lru_cache(maxsize=1)
def _rct_shaped():
    imgs = [cv2.imread(str(shared_path(f"rct-10x10/images/{k}.png")), cv2.IMREAD_GRAYSCALE) for k in range(15)]
    return calibrate_images(imgs, load_target(TARGET), target_shape=("shear", "warp"))


def test_rct_printed_skew_and_bow():
    """The rct card's columns lean and it bows: measured shear 0.0049 (0.28 degrees; OpenCV's centres give
    0.0050), bow 0.47 and 0.66 mm at the middle (OpenCV's: 0.48, 0.66), the RMS 0.178 -> 0.150 px, fx 542.5 ->
    528.3 (OpenCV's centres: 527.9)."""
    cal = _rct_shaped()
    shape = cal.target_shape
    assert 0.003 < abs(shape["target_shear"]) < 0.0065 and cal.rms_px < 0.156
    assert 0.3 < abs(shape["target_warp_x"]) < 0.65 and 0.45 < abs(shape["target_warp_y"]) < 0.85
    assert 520 < cal.camera.K[0, 0] < 535 and abs(cal.camera.K[1, 2] - 226.1) < 8
    # The shape, too, varies more over the photographs than the formal deviations say: measured 6.0x (shear),
    # 3.3x and 2.5x (bow); two disjoint sets of 7 photographs differ by 3.5 formal deviations of the shear RMS.
    for k in shape:
        assert cal.std_jackknife[k] > 2 * cal.std_formal[k] and cal.std[k] == cal.std_jackknife[k], k


def test_cli_calibrate_images(tmp_path, capsys):
    paths = [str(shared_path(f"rct-10x10/images/{k}.png")) for k in (3, 6, 7, 8, 9)]
    out = tmp_path / "cam.json"
    assert main(["calibrate", "images", *paths, "--target", TARGET, "--out", str(out),
                 "--overlay", str(tmp_path / "ov")]) == 0
    cam = json.loads(out.read_text())
    assert cam["model"] == "opencv" and cam["rms_px"] < 0.3 and len(cam["images_used"]) == 5
    assert main(["calibrate", "images", *paths, "--target", TARGET, "--out", str(tmp_path / "cam2.json"),
                 "--threads", "2"]) == 0
    cam2 = json.loads((tmp_path / "cam2.json").read_text())
    np.testing.assert_allclose(cam2["K"], cam["K"], rtol=1e-9)
    assert cam2["rms_px"] == pytest.approx(cam["rms_px"], rel=1e-9)
    pictures = sorted(p.name for p in (tmp_path / "ov").iterdir())
    assert pictures == [f"{k}.overlay.png" for k in (3, 6, 7, 8, 9)]
    assert cv2.imread(str(tmp_path / "ov" / "3.overlay.png")).shape == (480, 640, 3)
    assert main(["calibrate", "images", *paths, "--target", TARGET, "--out", str(out), "--target-shear",
                 "--rational", "--target-out", str(tmp_path / "t.json")]) == 0
    cam = json.loads(out.read_text())
    assert len(cam["dist"]) == 8 and "k6" in cam["std"] and abs(cam["target_shear"]) < 0.02
    fitted, specified = load_target(tmp_path / "t.json"), load_target(TARGET)
    np.testing.assert_allclose(fitted.center[:, 0], specified.center[:, 0] + cam["target_shear"] * specified.center[:, 1])
    assert np.array_equal(fitted.ids, specified.ids) and np.array_equal(fitted.radius, specified.radius)
    assert main(["calibrate", "images", *paths, "--target", TARGET, "--target-out", str(tmp_path / "t2.json")]) == 2
    assert "--target-out writes the target's fitted shape" in capsys.readouterr().err  # (it wrote T.json's copy)
    assert main(["calibrate", "images", paths[0], "--target", str(tmp_path / "none.json")]) == 2
    assert "cannot read target" in capsys.readouterr().err


def test_cli_calibrate_images_skips_an_unreadable_photograph(tmp_path, capsys):
    """A batch never dies on one bad item: the unreadable file is skipped (and said, and the exit code is 2),
    the others calibrate as they do alone; with none readable, one error line."""
    paths = [str(shared_path(f"rct-10x10/images/{k}.png")) for k in (3, 6, 7)]
    bad = tmp_path / "bad.png"
    bad.write_text("not an image")
    assert main(["calibrate", "images", *paths, "--target", TARGET, "--out", str(tmp_path / "alone.json")]) == 0
    assert main(["calibrate", "images", paths[0], str(bad), *paths[1:], "--target", TARGET,
                 "--out", str(tmp_path / "cam.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()  # (and, with 3 images, that the deviations are formal)
    assert [e for e in err if not e.startswith("circlepose: warning: with 3 images")] == [
        f"circlepose: error: cannot read image {bad}: not an image file or corrupt"]
    cam, alone = (json.loads((tmp_path / f"{name}.json").read_text()) for name in ("cam", "alone"))
    assert cam["images_used"] == paths and list(cam["images_skipped"]) == [str(bad)]
    assert cam["K"] == alone["K"] and cam["rms_px"] == alone["rms_px"]
    assert main(["calibrate", "images", str(bad), str(bad), "--target", TARGET]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_cli_calibrate_images_skips_a_blank_frame_and_says_why_too_few(tmp_path, capsys):
    """A constant frame (a lens cap, a dropped frame) is skipped like one without the grid, not the batch's end
    (it was: "image is constant"); too few photographs left is one line naming each skipped file and why."""
    paths = [str(shared_path(f"rct-10x10/images/{k}.png")) for k in (3, 6, 7)]
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 200, np.uint8))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320), np.uint8))
    assert main(["calibrate", "images", *paths, "--target", TARGET, "--out", str(tmp_path / "alone.json")]) == 0
    capsys.readouterr()
    assert main(["calibrate", "images", paths[0], str(blank), *paths[1:], "--target", TARGET,
                 "--out", str(tmp_path / "cam.json")]) == 0
    # (With --out, the camera file was the only place that said so.)
    assert f"circlepose: warning: {blank} left out: image is constant" in capsys.readouterr().err
    cam, alone = (json.loads((tmp_path / f"{name}.json").read_text()) for name in ("cam", "alone"))
    assert cam["images_skipped"] == {str(blank): "image is constant: nothing to detect"}
    assert cam["K"] == alone["K"] and cam["rms_px"] == alone["rms_px"]
    capsys.readouterr()
    assert main(["calibrate", "images", paths[0], str(blank), str(small), paths[1], "--target", TARGET]) == 2
    assert capsys.readouterr().err == (
        "circlepose: error: calibration needs at least 3 images in which the whole grid is found, got 2 (skipped: "
        f"{blank}: image is constant: nothing to detect; {small}: image is 320 x 240, the first image 640 x 480)\n")


def test_a_camera_the_views_without_one_cannot_fix_has_no_std(monkeypatch):
    """Where a calibration that leaves out one photograph fails, the jackknife cannot say how well the
    others fix the camera: ``std`` is None (null in the camera file), never a number."""
    import circlepose.calibration.multiview as mv

    bundle, calls = mv._bundle, []

    def refusing_one_leave_out(objects, points, size, flags, guess=None):
        calls.append(guess is not None)
        if guess is not None and calls.count(True) == 2:
            raise cv2.error("as for views that do not fix the camera")
        return bundle(objects, points, size, flags, guess)

    monkeypatch.setattr(mv, "_bundle", refusing_one_leave_out)
    imgs = [cv2.imread(str(shared_path(f"rct-10x10/images/{k}.png")), cv2.IMREAD_GRAYSCALE) for k in (3, 6, 7, 8, 9)]
    cal = calibrate_images(imgs, load_target(TARGET), passes=1)
    assert all(v is None for v in cal.std.values()) and all(v is None for v in cal.std_jackknife.values())
    assert all(v > 0 for v in cal.std_formal.values())
    json.dumps(cal.to_dict(), allow_nan=False)


def _dot_offsets(amplitude, seed=5):
    """Each of the rct target's 100 dots moved off its grid by up to ``amplitude`` along each axis."""
    return np.random.default_rng(seed).uniform(-amplitude, amplitude, (100, 3))


@functools.lru_cache(maxsize=4)  # several tests calibrate the same rendered views
def _rendered_views(n=5, gamma=1.0, dist=None, shape=(0.0, 0.0, 0.0), offsets=0.0):
    from circlepose.simulate import render

    target = json.load(open(TARGET))
    centers = np.array([c["center"] for c in target["circles"]])
    # A printer's skew and a card's bow move the dots' centres (their shapes and normals by under 0.5%: left as
    # they were); so do `_dot_offsets` of up to ``offsets``, each dot's own.
    for c, moved in zip(target["circles"], deformed(centers, shape, grid_extent(centers)) + _dot_offsets(offsets)):
        c["center"] = moved.tolist()
    rng = np.random.default_rng(0)
    images = []
    for k in range(n):
        R = cv2.Rodrigues(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2)]))[0]
        T = np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(450, 600)]) - R @ [114.3, 114.3, 0]
        cam = {"model": "opencv", "width": 640, "height": 480, "K": RENDER_K, "dist": list(dist or RENDER_DIST), "R": R.tolist(),
               "T": T.tolist()}
        img, _ = render({"camera": cam, "target": target, "polarity": "dark", "background": 200, "foreground": 30,
                         "blur_px": 0.7, "noise": 1.0, "seed": k, "gamma": gamma})
        images.append(img)
    return tuple(images)


RENDER_K, RENDER_DIST = [[540.0, 0, 322.0], [0, 545.0, 238.0], [0, 0, 1]], [0.08, -0.2, 0.001, -0.0005, 0.05]


def test_rendered_views_recover_the_camera_within_its_uncertainty():
    cal = calibrate_images(_rendered_views(), load_target(TARGET))
    assert cal.used == list(range(5)) and cal.rms_px < 0.01  # measured 0.003 px with 8 views
    est = {"fx": cal.camera.K[0, 0], "fy": cal.camera.K[1, 1], "cx": cal.camera.K[0, 2], "cy": cal.camera.K[1, 2],
           "k1": cal.camera.dist[0], "k2": cal.camera.dist[1]}
    true = {"fx": 540.0, "fy": 545.0, "cx": 322.0, "cy": 238.0, "k1": 0.08, "k2": -0.2}
    for name in est:
        assert abs(est[name] - true[name]) < 4 * cal.std[name], name
    assert cal.camera.gamma == 1.0 and "gamma" not in cal.to_dict()


def test_images_may_be_paths_and_the_target_its_file(tmp_path):
    """Paths were "image must be numeric" for every image, a generator a TypeError, the target file's dict an
    AttributeError; a handedness of 'left' was taken as 'back', and passes=0 an UnboundLocalError."""
    views = _rendered_views(4)
    paths = []
    for k, img in enumerate(views):
        paths.append(str(tmp_path / f"{k}.png"))
        cv2.imwrite(paths[-1], img)
    by_arrays = calibrate_images(views, load_target(TARGET))
    cal = calibrate_images(iter(paths[:2] + [str(tmp_path / "gone.png")] + paths[2:]), json.load(open(TARGET)))
    assert cal.used == [0, 1, 3, 4] and "no such file" in cal.skipped[2]
    np.testing.assert_array_equal(cal.camera.K, by_arrays.camera.K)
    np.testing.assert_array_equal(calibrate_images(views, TARGET, target_shape="shear").camera.K,
                                  calibrate_images(views, TARGET, target_shape=["shear"]).camera.K)  # (not s, h, ...)
    for bad, msg in (({"handedness": "left"}, "handedness must be"), ({"passes": 0}, "passes must be"),
                     ({"gamma": -1}, "gamma must be a finite number > 0 or 'fit'"), ({"gamma": "abc"}, "gamma")):
        with pytest.raises(ValueError, match=msg):
            calibrate_images(views, TARGET, **bad)
    with pytest.raises(TypeError, match="target must be"):
        calibrate_images(views, [1, 2])


@pytest.mark.parametrize("gamma", [1.0, 2.2])
def test_rendered_views_give_their_gamma(gamma):
    # Measured: 1.0007 +- 0.0007 on linear views, 2.2003 +- 0.001 on sRGB-like ones.
    cal = calibrate_images(_rendered_views(3, gamma=gamma), load_target(TARGET), gamma="fit")
    assert abs(cal.camera.gamma - gamma) < max(4 * cal.std["gamma"], 0.01), (cal.camera.gamma, cal.std["gamma"])
    assert cal.to_dict().get("gamma", 1.0) == cal.camera.gamma


def test_rendered_tilted_sensor():
    """A tilted sensor (OpenCV's 14-term model), rendered: ``distortion=("tilted",)`` recovers the tilt and the
    camera within their uncertainty; the plain model cannot follow it."""
    tilt = [0.012, -0.018]  # radians: 0.7 and 1.0 degrees
    views = _rendered_views(6, dist=(*RENDER_DIST, *[0.0] * 7, *tilt))
    cal = calibrate_images(views, load_target(TARGET), distortion=("tilted",))
    plain = calibrate_images(views, load_target(TARGET))
    assert cal.camera.dist.size == 14 and cal.rms_px < 0.01 and plain.rms_px > 2 * cal.rms_px
    est = dict(zip(["fx", "fy", "cx", "cy", "tau_x", "tau_y"], [*cal.camera.K[[0, 1, 0, 1], [0, 1, 2, 2]],
                                                                 *cal.camera.dist[12:]]))
    true = dict(zip(["fx", "fy", "cx", "cy", "tau_x", "tau_y"], [540.0, 545.0, 322.0, 238.0, *tilt]))
    for name in est:
        assert abs(est[name] - true[name]) < 4 * cal.std[name], (name, est[name], cal.std[name])
    assert set(cal.std) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "tau_x", "tau_y"}
    # White noise alone: the jackknife over the 6 views agrees with the formal deviations to within what 6
    # samples allow (measured 0.4-2.4x here, 1.1-2.6x with 8 views and the plain model).
    assert set(cal.std_jackknife) == set(cal.std_formal) == set(cal.std)
    for name in cal.std_formal:
        assert 0.25 < cal.std_jackknife[name] / cal.std_formal[name] < 4, (name, cal.std_jackknife, cal.std_formal)
    with pytest.raises(ValueError, match="unknown distortion terms"):
        calibrate_images(views, load_target(TARGET), distortion=("fisheye",))


def test_rendered_target_shear():
    """A skewed print (columns leaning by 0.34 degrees), rendered: ``target_shape=("shear",)`` recovers the skew within its
    uncertainty and the camera with it; on the true square grid it finds none."""
    views = _rendered_views(5, shape=(0.006, 0.0, 0.0))
    cal = calibrate_images(views, load_target(TARGET), target_shape=("shear",))
    plain = calibrate_images(views, load_target(TARGET))
    shear = cal.target_shape["target_shear"]
    assert abs(shear - 0.006) < 4 * cal.std["target_shear"] and cal.std["target_shear"] < 2e-4
    assert cal.rms_px < 0.01 and plain.rms_px > 3 * cal.rms_px
    assert abs(cal.camera.K[0, 0] - 540.0) < 4 * cal.std["fx"] and cal.to_dict()["target_shear"] == shear
    square = calibrate_images(_rendered_views(5), load_target(TARGET), target_shape=("shear",))
    assert abs(square.target_shape["target_shear"]) < 4 * square.std["target_shear"]
    # White noise alone: the jackknife's deviation of the skew agrees with the formal one within what 5 views allow.
    assert 0.25 < cal.std_jackknife["target_shear"] / cal.std_formal["target_shear"] < 4


def test_shape_jackknife_steps_like_full_refits():
    """The jackknife of the shape takes one Newton step of each left-out profile from the full fit: on the
    rct photographs its deviations are within 10% of those of the full refits of the shape (measured: 0.5%
    below for the skew, 1-5% for the bow). (Rendered views leave too small a spread, 3e-6 in the skew, for
    the refits' own convergence not to blur it.)"""
    cal = _rct_shaped()
    size, extent = (640, 480), grid_extent(load_target(TARGET).center)
    objs, pts = cal.object_points, cal.image_points
    names = ("target_shear", "target_warp_x", "target_warp_y")
    start = np.array([cal.target_shape[k] for k in names])
    full = np.array([shaped_bundle([o for j, o in enumerate(objs) if j != i], [p for j, p in enumerate(pts) if j != i],
                                   size, 0, ("shear", "warp"), extent, start=start)[0] for i in range(len(objs))])
    full_std = np.sqrt((len(full) - 1) / len(full) * np.sum((full - full.mean(axis=0)) ** 2, axis=0))
    for k, name in enumerate(names):
        assert abs(cal.std_jackknife[name] / full_std[k] - 1) < 0.1, (name, cal.std_jackknife[name], full_std[k])


def test_rendered_target_warp():
    """A skewed print on a bowed card (0.5 and 0.8 mm at the middle), rendered: ``target_shape=("shear", "warp")``
    recovers the shape and the camera within their uncertainty (measured: all within 1.4 sigma), where the flat
    model is 58 times off."""
    truth = (0.004, 0.5, -0.8)
    views = _rendered_views(5, shape=truth)
    # The rendered target's +z points away from the camera ("back"); the grid's other labelling, mirrored
    # across its diagonal, calibrates the same camera, with the bow in its own axes.
    cal = calibrate_images(views, load_target(TARGET), target_shape=("shear", "warp"), handedness="back")
    plain = calibrate_images(views, load_target(TARGET))
    for name, value in zip(("target_shear", "target_warp_x", "target_warp_y"), truth):
        assert abs(cal.target_shape[name] - value) < 4 * cal.std[name], (name, cal.target_shape[name], cal.std[name])
        assert 0.25 < cal.std_jackknife[name] / cal.std_formal[name] < 4, name
    assert abs(cal.camera.K[0, 0] - 540.0) < 4 * cal.std["fx"] and abs(cal.camera.K[1, 2] - 238.0) < 4 * cal.std["cy"]
    assert cal.rms_px < 0.01 and plain.rms_px > 10 * cal.rms_px
    with pytest.raises(ValueError, match="unknown target shape terms"):
        calibrate_images(views, load_target(TARGET), target_shape=("bend",))


def test_aligned_undoes_a_similarity():
    rng = np.random.default_rng(0)
    points = rng.normal(0, 50, (30, 3))
    R = cv2.Rodrigues(np.array([0.3, -1.2, 2.0]))[0]
    moved = 0.7 * points @ R.T + [10.0, -3.0, 400.0]
    np.testing.assert_allclose(aligned(moved, points), points, atol=1e-9)
    mirrored = points * [1, 1, -1]  # a reflection is not a similarity: the best rotation leaves a residual
    assert np.abs(aligned(mirrored, points) - points).max() > 1


def _card_error(card, truth):
    """The RMS distance of a fitted card's dots from the truth's, after the similarity that its gauge leaves."""
    return np.sqrt(np.mean(np.sum((aligned(card, truth) - truth) ** 2, axis=1)))


def _assert_rendered_camera(K, std):
    """`_rendered_views`' camera (`RENDER_K`) found within 4 of the reported deviations ``std``."""
    for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
        assert abs(K[i, j] - RENDER_K[i][j]) < 4 * std[name], name


def test_rendered_card_with_each_dot_off_its_grid(tmp_path, capsys):
    """Every dot off the file's grid by up to 0.4 mm, in the card's plane and out of it, rendered: ``calibrate
    images --target-dots`` puts each dot where it is (after the similarity that the release-object method's
    gauge leaves free; measured 0.004 mm RMS), writes that card (``--target-out``) and finds the camera within
    its uncertainty (measured: within 0.5 std, the jackknife's, which refits the card; within 1.2 formal ones;
    with the card held still, the principal point's std came out 6x too small), where the flat card leaves an
    RMS 130 times larger (0.335 px against 0.0026). With the skew or the bow too, one error line."""
    paths = []
    for k, view in enumerate(_rendered_views(5, offsets=0.4)):
        paths.append(str(tmp_path / f"{k}.png"))
        cv2.imwrite(paths[-1], view)
    args = ["calibrate", "images", *paths, "--target", TARGET, "--handedness", "back", "--target-dots"]
    assert main([*args, "--target-out", str(tmp_path / "card.json"), "--out", str(tmp_path / "cam.json"),
                 "--overlay", str(tmp_path / "overlays")]) == 0
    picture = cv2.imread(str(tmp_path / "overlays" / "card.png"))
    assert picture is not None and picture.shape[1] == 640 and picture.min() < 100  # drawn, not blank
    cam = json.loads((tmp_path / "cam.json").read_text())
    card = load_target(str(tmp_path / "card.json"))
    truth = load_target(TARGET).center + _dot_offsets(0.4)
    assert np.array_equal(card.ids, load_target(TARGET).ids)
    assert _card_error(card.center, truth) < 0.03
    _assert_rendered_camera(np.array(cam["K"]), cam["std"])
    plain = calibrate_images(_rendered_views(5, offsets=0.4), load_target(TARGET), handedness="back")
    assert cam["rms_px"] < 0.01 and plain.rms_px > 10 * cam["rms_px"] and cam["target_dots_moved"] > 0.3
    capsys.readouterr()
    assert main([*args, "--target-warp"]) == 2
    assert capsys.readouterr().err == ("circlepose: error: the target's dots fitted one by one already hold its "
                                       "skew and bow: 'dots' goes alone\n")


def test_each_dot_fitted_from_views_with_dots_hidden():
    """Four dots hidden in each of three of five views (painted over with the card's white), so that only
    two views show every dot (OpenCV's release-object method needs three that do): every view is used,
    the card still comes back to hundredths of a mm and the camera within its uncertainty (measured: the
    card 0.007 mm, 0.004 with every dot seen; the camera within 0.5 std, 1.2 formal ones)."""
    from circlepose.ellipses import find_ellipses

    views = [v.copy() for v in _rendered_views(5, offsets=0.4)]
    for view in views[1:4]:
        el = [e for e in find_ellipses(view, polarity="dark") if "center" in e and e["semi_axes"][0] < 12]
        c = np.array([e["center"] for e in el])
        for k in np.argsort(np.linalg.norm(c - c.mean(axis=0), axis=1))[:4]:
            cv2.circle(view, tuple(int(round(x)) for x in c[k]), int(2 * el[k]["semi_axes"][0]), 200, -1)
    target = load_target(TARGET)
    cal = calibrate_images(views, target, handedness="back", target_shape=("dots",))
    assert cal.used == list(range(5)) and cal.n_dots == 5 * len(target) - 12
    assert _card_error(cal.fitted_target(target).center, target.center + _dot_offsets(0.4)) < 0.03
    _assert_rendered_camera(cal.camera.K, cal.std)


def test_dots_that_one_view_alone_shows_are_said_and_not_counted():
    """The same four dots hidden in four of five views: the one view that shows them cannot place them, so
    they stay where the file puts them, out of the fit; the log says so and the count of dots used leaves
    their images out."""
    from circlepose.ellipses import find_ellipses

    views = [v.copy() for v in _rendered_views(5)]
    for view in views[1:]:  # the four dots nearest each view's middle, the same four in each (asserted below)
        el = [e for e in find_ellipses(view, polarity="dark") if "center" in e and e["semi_axes"][0] < 12]
        c = np.array([e["center"] for e in el])
        for k in np.argsort(np.linalg.norm(c - c.mean(axis=0), axis=1))[:4]:
            cv2.circle(view, tuple(int(round(x)) for x in c[k]), int(2 * el[k]["semi_axes"][0]), 200, -1)
    target = load_target(TARGET)
    lines = []
    cal = calibrate_images(views, target, handedness="back", target_shape=("dots",), log=lines.append)
    assert cal.used == list(range(5))
    assert any("4 dots seen in one photograph only" in line for line in lines)
    assert cal.n_dots == 5 * len(target) - 4 * 4 - 4
    _assert_rendered_camera(cal.camera.K, cal.std)


def test_a_plain_grid_seen_close_is_not_taken_for_a_marked_one():
    """A grid without a marked origin, seen from 115 mm across its 110 x 80 mm: the dots nearest the camera
    have 2.2-2.8x the median area, which find_grid's sizes alone take for the rct target's big dot (and then
    refused the view: "the big dot is not at a corner"). The target file says there is none."""
    from circlepose.simulate import render
    from circlepose.target import target_from_dict

    rows, cols, pitch = 9, 12, 10.0
    grid = {"grid": {"rows": rows, "cols": cols, "pitch": pitch, "radius": 3.0}}
    images = []
    for rvec in [(0.6, 0.0, 0.05), (-0.6, 0.0, -0.05), (0.0, 0.6, 0.1), (0.0, -0.6, 0.0)]:
        R = cv2.Rodrigues(np.array(rvec))[0]
        T = np.array([0, 0, 115.0]) - R @ [(cols - 1) * pitch / 2, (rows - 1) * pitch / 2, 0]
        cam = {"model": "opencv", "width": 640, "height": 480, "K": [[450.0, 0, 322.0], [0, 450.0, 238.0], [0, 0, 1]],
               "dist": [0.0] * 5, "R": R.tolist(), "T": T.tolist()}
        images.append(render({"camera": cam, "target": grid, "supersample": 4, "noise": 1.0})[0])
    cal = calibrate_images(images, target_from_dict(grid))
    assert cal.used == [0, 1, 2, 3] and cal.rms_px < 0.01  # measured 0.0025 px
    np.testing.assert_allclose(cal.camera.K[[0, 1, 0, 1], [0, 1, 2, 2]], [450, 450, 322, 238], atol=0.1)


def test_opencvs_asymmetric_grid_calibrates():
    """OpenCV's 4 x 11 asymmetric circles grid (its acircles_pattern), rendered in 6 views through a distorted
    camera: the camera within 4 of its deviations, at a fraction of the RMS of OpenCV's findCirclesGrid +
    calibrateCamera on the same images (whose ellipse centres are not the circles' projected centres)."""
    from circlepose.simulate import render
    from circlepose.target import target_from_dict

    grid = {"grid": {"rows": 11, "cols": 4, "pitch": 40.0, "radius": 7.0, "asymmetric": True}}
    K, dist = [[620.0, 0, 318], [0, 618, 243], [0, 0, 1]], [-0.12, 0.05, 0.001, -0.0008, 0]
    rng = np.random.default_rng(11)
    images = []
    for k in range(6):
        R = cv2.Rodrigues(rng.normal(0, 0.35, 3) + [0, 0, (k % 2) * np.pi / 2])[0]
        T = np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(520, 650)]) - R @ [70.0, 100.0, 0]
        cam = {"model": "opencv", "width": 640, "height": 480, "K": K, "dist": dist, "R": R.tolist(), "T": T.tolist()}
        images.append(render({"camera": cam, "target": grid, "supersample": 4, "noise": 1.5, "seed": k})[0])
    cal = calibrate_images(images, target_from_dict(grid), handedness="back")
    assert cal.used == list(range(6)) and cal.rms_px < 0.02
    for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
        assert abs(cal.camera.K[i, j] - K[i][j]) < 4 * cal.std[name], name
    objp = np.array([[(2 * j + i % 2) * 20.0, i * 20.0, 0] for i in range(11) for j in range(4)], np.float32)
    found = [cv2.findCirclesGrid(im, (4, 11), flags=cv2.CALIB_CB_ASYMMETRIC_GRID) for im in images]
    assert all(ok for ok, _ in found)
    rms_cv = cv2.calibrateCamera([objp] * 6, [c for _, c in found], (640, 480), None, None)[0]
    assert cal.rms_px < 0.7 * rms_cv  # measured 0.0041 against 0.0110 px on 8 such views


def test_views_at_one_attitude_are_refused():
    """Three copies of one photograph (or a camera that only moved sideways): Zhang's constraints coincide and
    the pinhole is not fixed. The distortion terms still pull the fit to some minimum, with a small formal
    deviation: on three copies of a view of OpenCV's asymmetric grid fx came out 241 +- 0.2 px for a true 620,
    and nothing was said (of this card's view, 540.8 +- 1.3 for 540, by luck)."""
    view = _rendered_views()[0]
    with pytest.raises(ValueError, match="one attitude"):
        calibrate_images([view] * 3, load_target(TARGET))
