"""The camera and a folded target's plate poses together, from projected points whose fold is not the file's."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from circlepose.calibration.tsai import CalibrationError, Sensor, calibrate_tsai
from circlepose.calibration.tsai_planes import refine_plate_poses
from circlepose.camera_file import camera_from_dict
from tests.calibration.test_from_image import INTRINSICS as TRUE
from tests.calibration.test_from_image import SENSOR, folded, folded_camera


def fold_scene(turn_deg, shift, noise=0.05, seed=0, roll_deg=30.0):
    """The folded target's nominal dots, their plates, the true dots (plate B turned about the fold, the y
    axis, by ``turn_deg`` and moved by ``shift``) and their pixels in a Tsai camera rolled by ``roll_deg``
    about its axis."""
    circles = folded(rows_b=4)
    world = np.array([c["center"] for c in circles])
    plate = np.array([0 if c["normal"] == [0, 0, 1] else 1 for c in circles])
    true = world.copy()
    true[plate == 1] = world[plate == 1] @ Rotation.from_euler("y", turn_deg, degrees=True).as_matrix().T + shift
    cam = camera_from_dict(folded_camera(roll_deg))
    pixels = cam.project(true) + np.random.default_rng(seed).normal(0, noise, (len(world), 2))
    return world, plate, true, pixels


@pytest.mark.parametrize("turn_deg, shift", [(8.0, [1.5, 0.0, -1.0]), (-5.0, [0.0, 0.5, 0.0]), (0.0, [0, 0, 0])])
def test_a_wrong_fold_is_fitted_and_the_camera_recovered(turn_deg, shift):
    world, plate, true, pixels = fold_scene(turn_deg, shift)
    sensor = Sensor(**SENSOR)
    nominal = calibrate_tsai(world, pixels, sensor)
    cal, fitted, (pose,) = refine_plate_poses(nominal, world, pixels, plate, sensor)
    assert cal.rms_px < 0.08  # the noise, 0.05 px per axis
    if turn_deg:  # the file's fold leaves the residuals of a wrong target (measured 2.3 and 0.44 px)
        assert nominal.rms_px > 5 * cal.rms_px
    for k, v in TRUE.items():
        assert abs(getattr(cal.camera, k) - v) < 4 * cal.std[k], k
    # The fitted plate is the true one: its centroid (the rotation's pivot) within 4 std, its turn likewise.
    assert pose.plate == 1
    assert np.all(np.abs(pose.apply(pose.centroid) - true[plate == 1].mean(axis=0)) < 4 * pose.translation_std + 1e-9)
    assert abs(np.degrees(pose.rotvec[1]) - turn_deg) < 4 * np.degrees(pose.rotvec_std[1])
    reach = np.linalg.norm(world[plate == 1] - pose.centroid, axis=1).max()
    assert np.abs(fitted - true).max() < 4 * (pose.translation_std.max() + reach * pose.rotvec_std.max())
    assert np.array_equal(fitted[plate == 0], world[plate == 0])


def test_the_standard_deviations_are_honest():
    """Over 30 noisy scenes the fitted turn's and focal length's errors over their std have RMS near 1.

    Measured at noise 0.1 px: 1.10 and 1.17. At 0.3 px the focal length's is 2.1 (1.3 with the target known):
    it comes out low by one std on average, the least determined direction's nonlinearity."""
    z = []
    for seed in range(30):
        world, plate, true, pixels = fold_scene(8.0, [1.5, 0.0, -1.0], noise=0.1, seed=seed)
        sensor = Sensor(**SENSOR)
        cal, _, (pose,) = refine_plate_poses(calibrate_tsai(world, pixels, sensor), world, pixels, plate, sensor)
        z.append([(np.degrees(pose.rotvec[1]) - 8.0) / np.degrees(pose.rotvec_std[1]),
                  (cal.camera.f - TRUE["f"]) / cal.std["f"]])
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((0.6 < rms) & (rms < 1.5)), rms


def test_a_fold_along_an_image_axis_is_said_to_be_weak():
    """Sturm and Maybank's critical configuration: with the aspect ratio (``sx``) unknown, plates whose common
    line is parallel to an image axis leave the turn about it and ``sx f`` nearly one unknown. Measured: the
    turn's std 4.7 degrees with the fold along the image's y axis, 0.13 with the camera rolled by 30 degrees."""
    sd = {}
    for roll in (0.0, 30.0):
        world, plate, true, pixels = fold_scene(8.0, [1.5, 0.0, -1.0], roll_deg=roll)
        sensor = Sensor(**SENSOR)
        cal, _, (pose,) = refine_plate_poses(calibrate_tsai(world, pixels, sensor), world, pixels, plate, sensor)
        assert abs(np.degrees(pose.rotvec[1]) - 8.0) < 4 * np.degrees(pose.rotvec_std[1])
        sd[roll] = np.degrees(pose.rotvec_std[1]), cal.std["sx"]
    assert sd[0.0][0] > 10 * sd[30.0][0] and sd[0.0][1] > 5 * sd[30.0][1]


def test_a_plate_that_cannot_be_fitted_is_refused():
    world, plate, _, pixels = fold_scene(0.0, [0, 0, 0])
    sensor = Sensor(**SENSOR)
    cal = calibrate_tsai(world, pixels, sensor)
    with pytest.raises(CalibrationError, match="two plates"):
        refine_plate_poses(cal, world, pixels, np.zeros(len(world), int), sensor)
    with pytest.raises(CalibrationError, match="reference plate 2 has no dots"):
        refine_plate_poses(cal, world, pixels, plate, sensor, reference=2)
    line = plate.copy()
    line[:] = 0
    line[np.flatnonzero(plate == 1)[:5]] = 1  # five dots of one row of plate B: on a line
    with pytest.raises(CalibrationError, match="off a line"):
        refine_plate_poses(cal, world, pixels, line, sensor)


@settings(max_examples=25, deadline=None)
@given(turn=st.one_of(st.floats(-15, 15), st.sampled_from([0.0, 1e-3, -1e-3])),
       roll=st.one_of(st.floats(0, 90), st.sampled_from([0.0, 0.5, 89.5, 90.0])))
def test_noise_free_folds_are_recovered_exactly(turn, roll):
    """Any fold within 15 degrees of the file's, any roll of the camera, the samplers pushed to the file's own
    fold and to folds along an image axis (roll 0 or 90: critical,
    `test_a_fold_along_an_image_axis_is_said_to_be_weak`):
    without noise the fit is exact, and where the fold runs along an image axis the geometry still comes back
    (the critical direction is flat, not singular)."""
    world, plate, true, pixels = fold_scene(turn, [0.5, -0.3, 0.2], noise=0.0, roll_deg=roll)
    sensor = Sensor(**SENSOR)
    cal, fitted, (pose,) = refine_plate_poses(calibrate_tsai(world, pixels, sensor), world, pixels, plate, sensor)
    assert cal.rms_px < 1e-5
    assert np.isfinite(pose.rotvec).all() and np.isfinite(pose.translation).all()
    assert np.abs(fitted - true).max() < 1e-3  # mm
    assert abs(cal.camera.f - TRUE["f"]) < 1e-3


def test_an_infinite_std_is_null_in_json():
    """A singular fit's standard deviations are infinite; JSON has no infinity (the command line's output must
    parse anywhere)."""
    import dataclasses
    import json

    world, plate, _, pixels = fold_scene(8.0, [1.5, 0.0, -1.0])
    sensor = Sensor(**SENSOR)
    cal, _, (pose,) = refine_plate_poses(calibrate_tsai(world, pixels, sensor), world, pixels, plate, sensor)
    pose = dataclasses.replace(pose, rotvec_std=np.array([np.inf, 0.1, 0.1]))
    cal = dataclasses.replace(cal, std={**cal.std, "f": np.inf})
    out = json.loads(json.dumps({"cal": cal.to_dict(), "plate": pose.to_dict()}, allow_nan=False))
    assert out["cal"]["std"]["f"] is None and out["cal"]["std"]["Cx"] > 0
    assert out["plate"]["rotvec_std_deg"][0] is None and out["plate"]["rotvec_std_deg"][1] > 0
