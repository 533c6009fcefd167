"""Renderer: covered area and centroid equal the exact ellipse's; truth is consistent; scenes validated."""

import json

import numpy as np
import pytest

from circlepose.conics import conic_to_ellipse
from circlepose.simulate import SceneError, render, simulate
from tests.scenes import seed_plate


def test_area_and_centroid_are_exact():
    # No blur, no noise, no distortion, 16-bit: the image is the coverage itself.
    img, truth = seed_plate(noise=0.0, blur=0.0, bit_depth=16, background=0, foreground=65535, polarity="bright")
    cov = img.astype(float) / 65535
    for c in truth["circles"]:
        e = c["ellipse_px"]
        (u, v), (a, b) = e["center"], e["semi_axes"]
        r = int(a) + 3
        ui, vi = int(round(u)), int(round(v))
        patch = cov[vi - r:vi + r + 1, ui - r:ui + r + 1]
        vv, uu = np.mgrid[vi - r:vi + r + 1, ui - r:ui + r + 1]
        area = patch.sum()
        assert abs(area - np.pi * a * b) < 2e-3 * np.pi * a * b
        # The centroid of an ellipse's area is its centre (quantisation: 1/65535 a pixel).
        assert abs((patch * uu).sum() / area - u) < 2e-3 and abs((patch * vv).sum() / area - v) < 2e-3


def test_truth_is_consistent():
    _, truth = seed_plate(kappa1=4e-4, sx=1.02)
    assert len(truth["circles"]) == 30
    for c in truth["circles"]:
        assert np.dot(c["normal_cam"], c["center_cam"]) < 0
        np.testing.assert_allclose(np.linalg.norm(c["normal_cam"]), 1)
        # The image-plane conic passes through the projections of points on the circle.
        e = conic_to_ellipse(np.array(c["conic_px"]))
        assert np.isfinite(e.center).all()
    ids = [c["id"] for c in truth["circles"]]
    assert ids == list(range(30))


def test_spheres_and_bits():
    scene = {"camera": {"model": "opencv", "width": 200, "height": 150, "K": [[300, 0, 99.5], [0, 300, 74.5], [0, 0, 1]],
                        "dist": [0.05, 0, 0, 0, 0]},
             "spheres": [{"center": [5, -3, 200], "radius": 20}], "bit_depth": 16, "noise": 0, "blur_px": 0.5}
    img, truth = render(scene)
    assert img.dtype == np.uint16 and len(truth["spheres"]) == 1
    assert img.max() > 40000 or img.min() < 5000  # foreground differs from background


SMALL_CAMERA = {"model": "opencv", "width": 10, "height": 10, "K": [[10, 0, 5], [0, 10, 5], [0, 0, 1]], "dist": [0] * 5}
GRID = {"grid": {"rows": 2, "cols": 2, "pitch": 10, "radius": 3}}


@pytest.mark.parametrize("scene,msg", [
    ({}, "camera"), ({"camera": {"model": "x"}}, "unknown camera model"), ({"camera": "missing.json"}, "cannot read"),
    ({"bit_depth": 12}, "bit_depth"), ({"gamma": -2}, "gamma"),
    # Each of these rendered something (a sphere of radius -5, nothing at blur NaN) or raised a traceback.
    ({"blur_px": float("nan")}, "'blur_px' must be a number >= 0, got nan"), ({"noise": -1}, "'noise'"),
    ({"background": "white"}, "'background' must be a number"), ({"poisson_gain": 0}, "'poisson_gain'"),
    ({"supersample": "x"}, "'supersample' must be an integer >= 1"), ({"psf_oversample": 2.5}, "'psf_oversample'"),
    ({"seed": "abc"}, "'seed' must be an integer"),
    ({"spheres": {"center": [0, 0, 50]}}, "'spheres' must be a list"),
    ({"spheres": [{"radius": 5}]}, "sphere 0 must be"),
    ({"spheres": [{"center": [0, 0, 50], "radius": -5}]}, "sphere 0's 'radius' must be a number > 0"),
    ({"spheres": [{"center": [0, "z", 50], "radius": 5}]}, "sphere 0's 'center' must be 3 finite numbers"),
    ({"target": GRID, "target_pose": {"R": [[1, 2], [3, 4]]}}, "target_pose 'R' must be 3 x 3"),
    ({"target": GRID, "target_pose": {"R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}}, "not a rotation"),
    ({"target": GRID, "target_pose": {"T": "x"}}, "target_pose 'T' must be 3 finite numbers"),
    ({"target": GRID, "target_pose": [0, 0, 1]}, "'target_pose' must be"),
    # A misspelt key was ignored: the image had the default noise.
    ({"noize": 3}, "unknown key 'noize' \\(did you mean 'noise'\\?\\)"),
    ({"target": GRID, "target_pose": {"t": [0, 0, 500]}}, "target_pose: unknown key 't' \\(did you mean 'T'\\?\\)"),
    ({"spheres": [{"center": [0, 0, 50], "radius": 5, "colour": 30}]}, "sphere 0: unknown key 'colour'"),
    # Refused before numpy's allocation failed (a traceback), or the machine ran out of memory.
    ({"camera": {**SMALL_CAMERA, "width": 100000, "height": 100000}}, "needs about 3.58e\\+03 GiB"),
])
def test_bad_scenes(scene, msg):
    if "camera" not in scene and scene:
        scene = {"camera": SMALL_CAMERA, **scene}
    with pytest.raises(SceneError, match=msg):
        render(scene)


def test_supersamples_are_tested_in_batches_with_the_same_image(monkeypatch):
    # All at once, a supersample of 1000 took 50 GB (the process was killed); the batches change no pixel.
    import circlepose.simulate as simulate

    scene = {"camera": SMALL_CAMERA, "target": {"circles": [{"id": 0, "center": [0, 0, 100], "radius": 10}]},
             "spheres": [{"center": [5, 0, 60], "radius": 2}], "noise": 0.0, "bit_depth": 16}
    whole, truth = render(scene)
    monkeypatch.setattr(simulate, "SAMPLES_AT_ONCE", 16 * 16 * 7)  # 7 pixels a batch
    batched, truth2 = render(scene)
    assert np.array_equal(batched, whole) and truth2 == truth and (whole != whole[0, 0]).any()


def test_the_camera_and_target_may_be_objects():
    from circlepose.camera_file import camera_from_dict
    from circlepose.target import target_from_dict

    scene = {"camera": {**SMALL_CAMERA, "width": 40, "height": 40, "K": [[40, 0, 20], [0, 40, 20], [0, 0, 1]]},
             "target": {"circles": [{"id": 7, "center": [0, 0, 100], "radius": 10}]}}
    img, truth = render(scene)
    again, truth2 = render({**scene, "camera": camera_from_dict(scene["camera"]),
                            "target": target_from_dict(scene["target"])})
    assert np.array_equal(img, again) and truth2 == truth


def test_notes_are_ignored_and_what_is_not_in_view_is_said(tmp_path):
    cam = {**SMALL_CAMERA, "width": 40, "height": 40, "K": [[40, 0, 20], [0, 40, 20], [0, 0, 1]]}
    scene = {"camera": cam, "_note": "keys with '_' are notes", "target": {"circles": [
        {"id": 7, "center": [0, 0, 100], "radius": 10}, {"id": 8, "center": [0, 0, -100], "radius": 10},
        {"id": 9, "center": [900, 0, 100], "radius": 10}, {"id": 10, "center": [0, 0, 100], "radius": 10,
                                                           "normal": [1, 0, 0]}]},
             "spheres": [{"center": [0, 0, 1], "radius": 5}, {"center": [5, 5, 100], "radius": 3}]}
    _, truth = render(scene)
    assert [c["id"] for c in truth["circles"]] == [7] and [s["id"] for s in truth["spheres"]] == [1]
    assert truth["not_in_view"] == {"circles": [8, 9, 10], "spheres": [0]}  # (behind, aside, edge-on; round the lens)
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scene))
    assert simulate(path, tmp_path / "s.png")["not_in_view"] == truth["not_in_view"]


def test_gamma_encodes_the_light():
    scene = {"camera": {"model": "opencv", "width": 40, "height": 30, "K": [[100, 0, 19.5], [0, 100, 14.5], [0, 0, 1]],
                        "dist": [0] * 5}, "background": 64, "noise": 0}
    flat, _ = render(scene)
    srgb, truth = render({**scene, "gamma": 2.0})
    assert flat.max() == 64 and srgb.max() == round(255 * (64 / 255) ** 0.5) and truth["gamma"] == 2.0
    assert truth["camera"]["gamma"] == 2.0  # the camera that stored it; a camera file's own gamma is the default
    again, _ = render({**scene, "camera": truth["camera"]})
    assert np.array_equal(again, srgb)


def test_simulate_writes_image_and_truth(tmp_path):
    import cv2

    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"camera": {"model": "opencv", "width": 120, "height": 90,
                                            "K": [[200, 0, 59.5], [0, 200, 44.5], [0, 0, 1]], "dist": [0] * 5},
                                 "target": {"circles": [{"center": [0, 0, 100], "radius": 10}]}}))
    out = simulate(scene, tmp_path / "img.png")
    assert cv2.imread(out["image"], cv2.IMREAD_UNCHANGED).shape == (90, 120)
    truth = json.loads(open(out["truth"]).read())
    assert truth["circles"][0]["radius"] == 10


def test_a_circle_reaching_behind_the_lens_plane_is_drawn_and_its_truth_is_json(tmp_path):
    # A floor ring of 200 mm under the camera, its plane y = 50: one centred 40 mm behind the camera, one 100 mm
    # in front. Both reach in front of the lens into view; their images are hyperbolas' branches, whose near
    # edge is where the disc's far rim (z = 160, 300) images: v = Cy + f y / z.
    cam = {"model": "opencv", "width": 320, "height": 240, "K": [[300, 0, 160], [0, 300, 120], [0, 0, 1]],
           "dist": [0, 0, 0, 0, 0]}
    floor = {"R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "T": [0, 50, 0]}
    for z, v_edge in ((-40.0, 120 + 300 * 50 / 160), (100.0, 120 + 300 * 50 / 300)):
        scene = {"camera": cam, "target": {"circles": [{"id": 0, "center": [0, z, 0], "radius": 200}]},
                 "target_pose": floor, "noise": 0, "blur_px": 0}
        json.dump(scene, open(tmp_path / "s.json", "w"))
        out = simulate(tmp_path / "s.json", tmp_path / "s.png")
        assert out["circles"] == 1 and "not_in_view" not in out  # (the first was left out, as not in view)
        with open(tmp_path / "s.truth.json") as fh:
            truth = json.load(fh, parse_constant=lambda c: pytest.fail(f"{c} in the truth"))
        c = truth["circles"][0]
        assert c["ellipse_px"] is None and (c["projected_center_px"] is None) == (z < 0)
        img, _ = render(scene)
        covered = (img[0, 160] - img[:, 160].astype(float)) / (img[0, 160] - float(img[-1, 160]))
        assert abs((img.shape[0] - 0.5 - covered.sum()) - v_edge) < 0.02  # the middle column's edge


def test_nested_circles_alternate_as_a_ring_markers_bands_do():
    # Three circles about one centre, head-on: a disc, a ring of background, a dot. The image's light is their
    # areas' alternating sum, to the supersampling's precision; circles side by side stay each a disc.
    cam = {"model": "opencv", "width": 200, "height": 200, "K": [[500, 0, 99.5], [0, 500, 99.5], [0, 0, 1]],
           "dist": [0] * 5}
    marker = [{"id": k, "center": [0, 0, 0], "radius": r} for k, r in enumerate((30.0, 20.0, 10.0))]
    scene = {"camera": cam, "target": {"circles": marker}, "target_pose": {"T": [0, 0, 250]}, "noise": 0,
             "blur_px": 0.5, "bit_depth": 16, "polarity": "bright", "background": 0, "foreground": 65535}
    img, truth = render(scene)
    scale = (500 / 250) ** 2
    np.testing.assert_allclose(img.sum() / 65535, np.pi * scale * (30 ** 2 - 20 ** 2 + 10 ** 2), rtol=2e-4)
    assert img[100, 100] > 65000 and img[100, 100 + 30] < 500 and img[100, 100 + 50] > 65000  # dot, gap, disc
    assert [c["id"] for c in truth["circles"]] == [0, 1, 2]
    apart = {**scene, "target": {"circles": [{"id": 0, "center": [-20, 0, 0], "radius": 8.0},
                                             {"id": 1, "center": [20, 0, 0], "radius": 4.0}]}}
    img, _ = render(apart)
    np.testing.assert_allclose(img.sum() / 65535, np.pi * scale * (8 ** 2 + 4 ** 2), rtol=2e-4)


def test_levels_beyond_the_bit_depth_are_counted(tmp_path):
    """A foreground of 300 in 8 bits was clipped to 255 without a word."""
    cam = {**SMALL_CAMERA, "width": 40, "height": 40, "K": [[40, 0, 20], [0, 40, 20], [0, 0, 1]]}
    scene = {"camera": cam, "target": {"circles": [{"center": [0, 0, 100], "radius": 30}]}, "noise": 0.0,
             "background": 20, "foreground": 300, "bit_depth": 8}
    img, truth = render(scene)
    assert img.max() == 255 and truth["clipped_pixels"] == np.count_nonzero(img == 255) > 100
    path = tmp_path / "s.json"
    path.write_text(json.dumps(scene))
    assert simulate(path, tmp_path / "s.png")["clipped_pixels"] == truth["clipped_pixels"]
    # In 16 bits nothing clips, and nothing is said.
    path.write_text(json.dumps({**scene, "bit_depth": 16}))
    assert "clipped_pixels" not in simulate(path, tmp_path / "s.png")
