"""Tsai's calibration from one image of a dot target: rendered folded targets with known cameras, real laparoscope images."""

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from circlepose.calibration.from_image import calibrate_tsai_image, plane_lattices
from circlepose.calibration.tsai import CalibrationError, Sensor
from circlepose.cli import main
from circlepose.simulate import render
from circlepose.target import target_from_dict
from tests.shared_data import shared_path

SENSOR = {"width": 640, "height": 480, "dx": 0.017255, "dy": 0.013415, "Ncx": 510, "Nfx": 640}


def folded(rows_b=5, rows=5, cols=6, pitch=20.0, radius=5.0):
    """Two plates meeting at 90 degrees along the y axis: A in z = 0, B in x = 0."""
    a = [{"center": [pitch * (cols - c), pitch * r, 0.0], "normal": [0, 0, 1]} for r in range(rows) for c in range(cols)]
    b = [{"center": [0.0, pitch * r, pitch * (cols - c)], "normal": [1, 0, 0]} for r in range(rows_b) for c in range(cols)]
    return [{"id": i, "radius": radius, **d} for i, d in enumerate(a + b)]


def look_at(P, Q):
    z = (Q - P) / np.linalg.norm(Q - P)
    x = np.cross([0, 1.0, 0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ P


INTRINSICS = {"f": 16.0, "kappa1": 5e-4, "sx": 1.02, "Cx": 318.0, "Cy": 243.0}  # the folded card's camera


def folded_camera(roll_deg=0.0):
    """The camera file of the Tsai camera that sees the folded card, rolled ``roll_deg`` about its axis."""
    R, T = look_at(np.array([420.0, 40.0, 420.0]), np.array([60.0, 40.0, 60.0]))
    roll = Rotation.from_euler("z", roll_deg, degrees=True).as_matrix()
    return {"model": "tsai", **INTRINSICS, **SENSOR, "R": (roll @ R).tolist(), "T": (roll @ T).tolist()}


def render_folded(circles, seed=3, roll_deg=0.0):
    cam = folded_camera(roll_deg)
    return render({"camera": cam, "target": {"circles": circles}, "polarity": "dark", "background": 200,
                   "foreground": 30, "blur_px": 0.7, "noise": 1.0, "seed": seed})


def test_plane_lattices_of_a_folded_target():
    lat = plane_lattices(target_from_dict({"circles": folded(rows_b=4)}))
    assert sorted(t.shape for _, t in lat) == [(4, 6), (5, 6)]
    with pytest.raises(CalibrationError, match="not a full rectangular grid"):
        plane_lattices(target_from_dict({"circles": folded()[:-1]}))


@pytest.mark.parametrize("rows_b", [5, 4])
def test_folded_target_recovers_the_camera(rows_b):
    circles = folded(rows_b=rows_b)
    img, truth = render_folded(circles)
    res = calibrate_tsai_image(img, target_from_dict({"circles": circles}), Sensor(**SENSOR))
    cal, true = res.calibration, truth["camera"]
    assert res.calibration.method == "noncoplanar" and len(res.ids) == len(circles)
    assert cal.rms_px < 0.01  # measured 0.0023 px
    for k in ("f", "kappa1", "sx", "Cx", "Cy"):
        assert abs(getattr(cal.camera, k) - true[k]) < 4 * cal.std[k], k
    assert not res.fold_suspect and res.plates_fitted_rms_px <= cal.rms_px  # folded as its file says
    if rows_b == 4:  # unequal plates: one labelling fits, and it is the truth
        assert res.runner_up_ratio > 10
        uv = cal.camera.project(np.array([c["center"] for c in circles])[res.ids])
        assert np.abs(uv - res.pixels).max() < 0.05
    else:  # equal plates folded: swapping them fits as well, and it is said
        assert res.runner_up_ratio < 1.001


def test_cli_calibrate_tsai_from_an_image(tmp_path, capsys):
    circles = folded(rows_b=4)
    img, _ = render_folded(circles)
    cv2.imwrite(str(tmp_path / "fold.png"), img)
    (tmp_path / "t.json").write_text(json.dumps({"circles": circles}))
    (tmp_path / "s.json").write_text(json.dumps(SENSOR))
    args = ["calibrate", "tsai", "--image", str(tmp_path / "fold.png"), "--target", str(tmp_path / "t.json"),
            "--sensor", str(tmp_path / "s.json")]
    assert main(args) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["rms_px"] < 0.01 and len(out["dots"]) == len(circles) and out["ids_ambiguous"] is False
    assert "warning" not in cap.err  # folded as its file says
    assert "gamma" not in out
    assert main(args + ["--gamma", "2.2"]) == 0  # the camera file says how its images are to be decoded
    assert json.loads(capsys.readouterr().out)["gamma"] == 2.2
    assert main(args + ["--fit-plates"]) == 0  # the file's fold is the truth here: the correction is within its std
    (plate,) = json.loads(capsys.readouterr().out)["plates"]
    assert plate["normal_nominal"] == [1.0, 0.0, 0.0] and np.allclose(plate["normal"], [1, 0, 0], atol=0.05)
    assert plate["angle_to_reference_nominal_deg"] == 90.0
    assert abs(plate["angle_to_reference_deg"] - 90.0) < 4 * max(plate["rotvec_std_deg"])
    assert all(abs(r) < 4 * s for r, s in zip(plate["rotvec_deg"], plate["rotvec_std_deg"]))
    flat = [{**c, "center": [c["center"][0], c["center"][1], 0.0], "normal": [0, 0, 1]} for c in circles[:30]]
    (tmp_path / "flat.json").write_text(json.dumps({"circles": flat}))
    assert main(args[:5] + [str(tmp_path / "flat.json")] + args[6:] + ["--fit-plates"]) == 2
    assert "two plates" in capsys.readouterr().err
    for extra in (["--fit-plates"], ["--gamma", "2.2"]):  # (--gamma was ignored)
        assert main(["calibrate", "tsai", "p.txt", "--sensor", str(tmp_path / "s.json"), *extra]) == 2
        assert "need --image" in capsys.readouterr().err
    assert main(args + ["--overlay", str(tmp_path / "fold.overlay.png")]) == 0  # the dots, ids, residuals
    drawn = cv2.imread(str(tmp_path / "fold.overlay.png"))
    assert drawn.shape == (*img.shape, 3) and (np.abs(drawn.astype(int) - img[..., None]).max(axis=2) > 60).sum() > 1000
    capsys.readouterr()
    assert main(args + ["--overlay", str(tmp_path / "no" / "such" / "dir.png")]) == 2
    assert "no folder" in capsys.readouterr().err  # (refused before the work; it was said after it)
    refolded, _, _, _ = render_refolded(6.0)  # a card folded otherwise than its file says: the CLI says so
    cv2.imwrite(str(tmp_path / "refolded.png"), refolded)
    assert main([*args[:3], str(tmp_path / "refolded.png"), *args[4:]]) == 0
    assert "--fit-plates" in capsys.readouterr().err
    assert main(args[:4] + args[6:]) == 2  # --image without --target
    assert "--target" in capsys.readouterr().err
    assert main(["calibrate", "tsai", "--sensor", str(tmp_path / "s.json")]) == 2
    (tmp_path / "bad.json").write_text(json.dumps({"circles": circles[:-1]}))  # a plate with a dot short
    capsys.readouterr()
    assert main(args[:5] + [str(tmp_path / "bad.json")] + args[6:]) == 2
    err = capsys.readouterr().err
    assert "not a full rectangular grid" in err and len(err.strip().splitlines()) == 1


def test_real_flat_plate_laparoscope():
    """niftycal-laparoscope coplanar/left.png (BSD-3): 10 x 7 dots on a plate, interlaced (dy = 2 dx)."""
    img = cv2.imread(str(shared_path("niftycal-laparoscope/coplanar/left.png")), cv2.IMREAD_GRAYSCALE)
    m = np.loadtxt(shared_path("niftycal-laparoscope/coplanar/model.txt"))
    target = target_from_dict({"circles": [{"id": int(i), "center": [x, y, z], "radius": 1.0} for i, x, y, z in m]})
    sensor = Sensor(width=1920, height=540, dx=0.003, dy=0.006, Ncx=1920, Nfx=1920)
    res = calibrate_tsai_image(img, target, sensor)
    # Measured: rms 0.46 px, f 5.0 mm, centre (914, 257); a flat grid turned 180 degrees fits as well.
    assert res.calibration.rms_px < 0.8 and len(res.ids) == 70
    assert 600 < res.calibration.camera.Cx < 1300 and 150 < res.calibration.camera.Cy < 400
    assert res.runner_up_ratio < 1.001


def laparoscope_fold(side):
    """niftycal-laparoscope noncoplanar/SIDE.png, its folded card as model-1.txt has it (90 degrees; plate
    normals per plate), and the interlaced sensor (dy = 2 dx)."""
    img = cv2.imread(str(shared_path(f"niftycal-laparoscope/noncoplanar/{side}.png")), cv2.IMREAD_GRAYSCALE)
    m = np.loadtxt(shared_path("niftycal-laparoscope/noncoplanar/model-1.txt"))
    circles = [{"id": int(i), "center": [x, y, z], "radius": 1.0, "normal": [0, 0, 1] if i < 70 else [1, 0, 0]}
               for i, x, y, z in m]
    return img, circles, Sensor(width=1920, height=540, dx=0.003, dy=0.006, Ncx=1920, Nfx=1920)


@pytest.mark.parametrize("side", ["left", "right"])
def test_real_folded_target_dots_are_found_as_two_lattices(side):
    """niftycal-laparoscope noncoplanar/*.png: 2 x 70 dots on a folded card; measured: 139 found on the left
    image (one dot merges with the card's dark edge), 138 on the right."""
    img, circles, sensor = laparoscope_fold(side)
    res = calibrate_tsai_image(img, target_from_dict({"circles": circles}), sensor)
    assert len(res.ids) >= 138
    ref = np.loadtxt(shared_path(f"niftycal-laparoscope/noncoplanar/{side}-points-niftycal.txt"))
    ref[:, 2] /= 2  # NiftyCal's rows are doubled
    # Every dot found is one of NiftyCal's (its detector, not ground truth): measured median 0.3-0.4 px; on the
    # right image NiftyCal's id 96 lies 4.6 px from the middle of the dot it marks.
    d = np.linalg.norm(res.pixels[:, None] - ref[None, :, 1:], axis=2)
    assert np.median(d.min(axis=1)) < 1.0 and d.min(axis=1).max() < 6.0
    # The ordering: each dot's id is the id NiftyCal gave the dot nearest it (measured: all of them, both
    # images), or, the card's two plates being alike, its mirror image's across the fold (row r, column c of
    # one plate is row r, column 9 - c of the other: the left image fits both ways).
    theirs = ref[d.argmin(axis=1), 0].astype(int)
    j = res.ids % 70
    mirrored = (res.ids < 70) * 70 + 10 * (j // 10) + 9 - j % 10
    assert np.array_equal(theirs, res.ids) or np.array_equal(theirs, mirrored)


def test_flat_square_grid_is_calibrated_and_its_symmetry_said():
    grid = [{"id": 6 * r + c, "center": [15.0 * c, 15.0 * r, 0.0], "radius": 4.0} for r in range(6) for c in range(6)]
    R = cv2.Rodrigues(np.array([0.5, -0.3, 0.2]))[0]
    T = np.array([0.0, 0.0, 420.0]) - R @ [37.5, 37.5, 0]
    cam = {"model": "tsai", "f": 16.0, "kappa1": 5e-4, "sx": 1.02, "Cx": 318.0, "Cy": 243.0, **SENSOR,
           "R": R.tolist(), "T": T.tolist()}
    img, _ = render({"camera": cam, "target": {"circles": grid}, "polarity": "dark", "background": 200,
                     "foreground": 30, "blur_px": 0.7, "noise": 1.0, "seed": 1})
    res = calibrate_tsai_image(img, target_from_dict({"circles": grid}), Sensor(**SENSOR, sx=1.02))
    cal = res.calibration
    assert cal.method == "coplanar" and len(res.ids) == 36 and cal.rms_px < 0.01
    assert abs(cal.camera.f - 16.0) < 4 * cal.std["f"] and abs(cal.camera.kappa1 - 5e-4) < 4 * cal.std["kappa1"]
    # A square grid fits as well turned by 90 degrees: the ids are not fixed by the image.
    assert res.runner_up_ratio < 1.001


def render_refolded(turn_deg):
    """The folded card (`folded`, plates of 5 and 4 rows) with plate B turned ``turn_deg`` about the fold and
    moved 1 mm, seen by the camera of `render_folded` rolled 30 degrees; returns the image, the file's
    circles, the true ones and the camera."""
    nominal = folded(rows_b=4)
    turn = Rotation.from_euler("y", turn_deg, degrees=True).as_matrix()
    true = [{**c, "center": (turn @ c["center"] + [1.0, 0, 0]).tolist(), "normal": (turn @ c["normal"]).tolist()}
            if c["normal"] == [1, 0, 0] else c for c in nominal]
    img, _ = render_folded(true, roll_deg=30.0)
    return img, nominal, true, folded_camera(30.0)


@pytest.mark.parametrize("turn_deg", [-6.0, 6.0])
def test_a_fold_unlike_the_files_is_fitted_from_the_image(turn_deg):
    """A rendered folded card opened (closed) 6 degrees from the file's, plate B moved 1 mm (the camera rolled 30
    degrees: a fold along an image axis is Sturm and Maybank's critical case, `tests/calibration/test_tsai_planes.py`).
    Closed, the gap at the fold is two of plate B's steps wide, which once grew a lattice of every other column
    (`tests/test_grid.py`)."""
    img, nominal, true, cam = render_refolded(turn_deg)
    target = target_from_dict({"circles": nominal})
    plain = calibrate_tsai_image(img, target, Sensor(**SENSOR))
    assert plain.fold_suspect
    res = calibrate_tsai_image(img, target, Sensor(**SENSOR), fit_plates=True)
    cal = res.calibration
    # Measured: 0.47 and 1.75 px with the file's fold, 0.0024 and 0.0025 px with the plates fitted.
    assert plain.calibration.rms_px > 0.3 and cal.rms_px < 0.01 and len(res.ids) == len(nominal)
    for k in ("f", "kappa1", "sx", "Cx", "Cy"):
        assert abs(getattr(cal.camera, k) - cam[k]) < 4 * cal.std[k], k
    (pose,) = res.plates
    assert abs(np.degrees(pose.rotvec[1]) - turn_deg) < 4 * np.degrees(pose.rotvec_std[1]) < 0.1
    truth = np.array([c["center"] for c in true])[res.ids]
    assert np.abs(res.world - truth).max() < 0.05  # mm, on a 100 mm target


def test_a_fold_far_from_the_files_is_fitted_from_one_plate():
    """Closed 25 degrees from the file's, the card leaves no camera in front of every dot with the file's fold
    (Tsai's linear stage puts some behind it): each labelling starts from the reference plate alone, and of
    those that fit alike (the other plate's pose being free, any labelling of it fits, moved) the one that
    moves the plate least is the truth."""
    img, nominal, true, cam = render_refolded(25.0)
    target = target_from_dict({"circles": nominal})
    with pytest.raises(CalibrationError, match="--fit-plates"):
        calibrate_tsai_image(img, target, Sensor(**SENSOR))
    res = calibrate_tsai_image(img, target, Sensor(**SENSOR), fit_plates=True)
    (pose,) = res.plates
    assert res.calibration.rms_px < 0.01 and len(res.ids) == len(nominal)  # measured 0.0028 px
    assert abs(np.degrees(pose.rotvec[1]) - 25.0) < 4 * np.degrees(pose.rotvec_std[1])
    truth = np.array([c["center"] for c in true])[res.ids]
    assert np.abs(res.world - truth).max() < 0.05  # mm; measured 0.014


@pytest.mark.parametrize("side", ["left", "right"])
def test_the_laparoscopes_fold_is_not_the_files(side):
    """niftycal-laparoscope noncoplanar/: model-1.txt folds the card at 90 degrees; fitted, the second plate is
    turned 23-25 degrees from that, alike in both images of the stereo pair, which see the same card."""
    img, circles, sensor = laparoscope_fold(side)
    plain = calibrate_tsai_image(img, target_from_dict({"circles": circles}), sensor)
    assert plain.fold_suspect and plain.calibration.rms_px > 3 * plain.plates_fitted_rms_px  # and the CLI says so
    res = calibrate_tsai_image(img, target_from_dict({"circles": circles}), sensor, fit_plates=True)
    assert abs(res.calibration.rms_px - plain.plates_fitted_rms_px) < 0.05  # (the centres' shift with the fit)
    # Measured: 7.3 and 7.7 px with the file's fold; 2.00 and 2.02 px fitted; turned 25.5 and 23.7 degrees
    # (std 5.7 and 3.4: the fold runs down the image, near the critical case), mostly about the fold.
    assert res.calibration.rms_px < 2.5
    (pose,) = res.plates
    turn = np.linalg.norm(pose.rotvec)
    assert 21.0 < np.degrees(turn) < 26.0 and abs(pose.rotvec[1]) > 0.9 * turn
    # The plates' normals 115.2 and 113.0 degrees apart (the file's 90): the two images agree to 2.2 degrees
    # (the left's turn has a std of 5.6).
    fold = pose.to_dict()
    assert fold["angle_to_reference_nominal_deg"] == 90.0 and 112.0 < fold["angle_to_reference_deg"] < 116.0
