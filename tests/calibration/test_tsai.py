"""Tsai calibration: exact recovery, honest standard deviations, the real reference set, bad input."""

import numpy as np
import pytest

from circlepose.calibration.tsai import CalibrationError, Sensor, calibrate_tsai, read_willson_points
from circlepose.camera import TsaiCamera
from tests.shared_data import shared_path

SENSOR = Sensor(width=640, height=480, dx=0.017255, dy=0.013415, Ncx=510, Nfx=640, Cx=319.5, Cy=239.5, sx=1.0)


def look_at(center_world, target, roll):
    z = target - center_world
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    R = np.stack([c * x + s * y, -s * x + c * y, z])
    return R, -R @ center_world


def scene(rng, coplanar, n_side=8, sx=None):
    """A random camera looking at a grid on one plane (coplanar) or three planes."""
    pitch = 20.0
    g = np.arange(n_side) * pitch
    xx, yy = np.meshgrid(g, g)
    planes = [0.0] if coplanar else [0.0, 40.0, 80.0]
    world = np.concatenate([np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], 1) for z in planes])
    target = world.mean(axis=0)
    D = rng.uniform(500, 1500)
    tilt = np.radians(rng.uniform(25, 50))  # Tsai's coplanar method needs an oblique view
    az = rng.uniform(0, 2 * np.pi)
    C = target + D * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
    R, T = look_at(C, target, rng.uniform(-0.5, 0.5))
    half_mm = SENSOR.dy * SENSOR.height / 2
    f = 0.65 * half_mm * D / (g[-1] * 0.75)
    cam = TsaiCamera(width=640, height=480, f=f, kappa1=rng.uniform(-1e-3, 1e-3) * (10 / half_mm) ** 2 / 10,
                     sx=SENSOR.sx if coplanar else (sx or rng.uniform(0.95, 1.05)),
                     Cx=319.5 + rng.uniform(-8, 8), Cy=239.5 + rng.uniform(-8, 8), dx=SENSOR.dx, dy=SENSOR.dy,
                     Ncx=SENSOR.Ncx, Nfx=SENSOR.Nfx, R=R, T=T)
    pixels = cam.project(world)
    assert np.isfinite(pixels).all()
    assert (pixels > 0).all() and (pixels[:, 0] < 640).all() and (pixels[:, 1] < 480).all()
    return cam, world, pixels


def params(cam):
    return {"f": cam.f, "kappa1": cam.kappa1, "sx": cam.sx, "Cx": cam.Cx, "Cy": cam.Cy,
            "Tx": cam.T[0], "Ty": cam.T[1], "Tz": cam.T[2]}


@pytest.mark.parametrize("coplanar", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_noise_free_recovery(coplanar, seed):
    rng = np.random.default_rng(seed)
    true, world, pixels = scene(rng, coplanar)
    cal = calibrate_tsai(world, pixels, SENSOR)
    assert cal.method == ("coplanar" if coplanar else "noncoplanar")
    got, want = params(cal.camera), params(true)
    for k in want:
        scale = {"kappa1": abs(want["kappa1"]) + 1e-9, "Tx": np.linalg.norm(true.T), "Ty": np.linalg.norm(true.T)}
        assert abs(got[k] - want[k]) <= 1e-6 * scale.get(k, abs(want[k])), (k, got[k], want[k])
    np.testing.assert_allclose(cal.camera.R, true.R, atol=1e-6)
    assert cal.rms_px < 1e-6


@pytest.mark.parametrize("coplanar", [False, True])
def test_standard_deviations_cover_the_truth(coplanar):
    """3-sigma intervals hold the true value in >= 95% of 200 noisy trials, per parameter.

    The single-plane case sees the image centre weakly: with few points and
    more noise it has distant minima (centre 150 px off, lower cost than the
    truth) that no linearised sigma covers; 100 points at 0.1 px keep it in one.
    """
    rng = np.random.default_rng(100 + coplanar)
    trials = 200
    hits = {}
    n_side, noise = (10, 0.1) if coplanar else (6, 0.2)
    for _ in range(trials):
        true, world, pixels = scene(rng, coplanar, n_side=n_side)
        noisy = pixels + rng.normal(0, noise, pixels.shape)
        cal = calibrate_tsai(world, noisy, SENSOR)
        got, want = params(cal.camera), params(true)
        for k, sd in cal.std.items():
            if k in want:
                hits.setdefault(k, []).append(abs(got[k] - want[k]) <= 3 * sd)
    for k, h in hits.items():
        assert len(h) == trials
        assert np.mean(h) >= 0.95, (k, np.mean(h))
    assert ("sx" in hits) == (not coplanar)


def test_reference_data_set():
    """Willson's non-coplanar test set (NiftyCal redistribution, BSD-3)."""
    world, pixels = read_willson_points(shared_path("tsai-noncoplanar-reference/data.txt"))
    sensor = Sensor(width=576, height=576, dx=0.023, dy=0.023, Ncx=576, Nfx=576, Cx=258.0, Cy=204.0)
    cal = calibrate_tsai(world, pixels, sensor)
    cam = cal.camera
    assert len(world) == 300 and cal.method == "noncoplanar"
    assert abs(cam.f - 70.0) < 1.0
    assert abs(cam.kappa1 - -6e-4) < 0.5e-4
    assert abs(cam.Cx - 262) < 2 and abs(cam.Cy - 212) < 2
    assert cal.rms_px < 0.1
    assert cal.stage_rms_px["linear"] > cal.stage_rms_px["f_kappa1_Tz"] >= cal.stage_rms_px["full"]


BAD = {
    "too few": (np.zeros((5, 3)), np.zeros((5, 2)), "at least 8"),
    "nan": (np.full((10, 3), np.nan), np.zeros((10, 2)), "finite"),
    "collinear": (np.stack([np.arange(10.0)] * 3, 1), np.random.default_rng(0).uniform(0, 100, (10, 2)), "collinear"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_input(name):
    world, pixels, msg = BAD[name]
    with pytest.raises(CalibrationError, match=msg):
        calibrate_tsai(world, pixels, SENSOR)


def test_coplanar_points_with_noncoplanar_method_suggest_coplanar():
    _, world, pixels = scene(np.random.default_rng(3), True)
    with pytest.raises(CalibrationError, match="use the coplanar method"):
        calibrate_tsai(world, pixels, SENSOR, method="noncoplanar")


def test_coplanar_plane_must_be_z_const():
    _, world, pixels = scene(np.random.default_rng(3), True)
    tilted = world[:, [0, 2, 1]]
    with pytest.raises(CalibrationError, match="zw = const"):
        calibrate_tsai(tilted, pixels, SENSOR, method="coplanar")


def test_points_behind_camera():
    true, world, pixels = scene(np.random.default_rng(4), False)
    # Mirror the pixels through the centre: the radial alignment then puts the target behind.
    bad = pixels.copy()
    bad[: len(bad) // 2] = 2 * np.array([319.5, 239.5]) - bad[: len(bad) // 2]
    with pytest.raises(CalibrationError, match="behind|in front|degenerate|correspondences"):
        calibrate_tsai(world, bad, SENSOR)


def test_read_willson_points_errors(tmp_path):
    p = tmp_path / "pts.txt"
    p.write_text("1 2 3 4\n")
    with pytest.raises(CalibrationError, match="line 1"):
        read_willson_points(p)
    with pytest.raises(CalibrationError, match="cannot read"):
        read_willson_points(tmp_path / "nope.txt")
    p.write_text("# xw yw zw Xf Yf\n\n1 2 3 4 5\n1 2 3 nan 5\n")
    with pytest.raises(CalibrationError, match="line 4: not a finite number"):  # (was said without its line)
        read_willson_points(p)


def test_single_view_coplanar_from_a_real_image():
    """Tsai's coplanar method on the laparoscope's plate image (niftycal-laparoscope, BSD-3), the seed's procedure."""
    import cv2

    from circlepose.calibration.multiview import GRID_PARAMS
    from circlepose.ellipses import find_ellipses
    from circlepose.grid import find_grid

    img = cv2.imread(str(shared_path("niftycal-laparoscope/coplanar/left.png")), cv2.IMREAD_GRAYSCALE)
    g = find_grid(find_ellipses(img, params=GRID_PARAMS), rows=10, cols=7, image_shape=img.shape, handedness="back")
    world = np.loadtxt(shared_path("niftycal-laparoscope/coplanar/model.txt"))[:, 1:]
    # Interlaced fields: a pixel is twice as tall as wide (the element size itself is a nominal 3 um).
    sensor = Sensor(width=1920, height=540, dx=0.003, dy=0.006, Ncx=1920, Nfx=1920)
    cal = calibrate_tsai(world, g.centers, sensor, method="coplanar")
    # Measured: rms 0.44 px, f 5.0 mm (1665 px across), centre (913, 258).
    assert cal.rms_px < 0.8
    assert 600 < cal.camera.Cx < 1300 and 150 < cal.camera.Cy < 400
    assert cal.stage_rms_px["linear"] > cal.stage_rms_px["full"]


def test_read_willson_points_takes_a_spreadsheets_csv(tmp_path):
    # Commas were "expected 5 numbers, got 1"; Excel's byte-order mark was "not a number".
    world, pixels = read_willson_points(shared_path("tsai-noncoplanar-reference/data.txt"))
    rows = np.hstack([world, pixels])
    for sep, bom in ((",", "\ufeff"), (";", ""), (", ", "")):
        p = tmp_path / "pts.csv"
        p.write_text(bom + "\n".join(sep.join(repr(float(x)) for x in r) for r in rows) + "\n", encoding="utf-8")
        w, px = read_willson_points(p)
        np.testing.assert_array_equal(w, world)
        np.testing.assert_array_equal(px, pixels)
