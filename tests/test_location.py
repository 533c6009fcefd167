"""`locate` end to end on rendered images with known poses; the command line's contract and errors."""

import csv
import io
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from circlepose.camera_file import camera_from_dict
from circlepose.cli import main
from circlepose.location import locate, to_csv
from circlepose.simulate import render
from circlepose.target import load_target, target_from_dict
from tests.scenes import HALCON_SEED_LIKE, WASHER_CAMERA, halcon_cam_par, halcon_descr, rot_x, seed_plate, washer


def world_errors(res, truth, key="circles"):
    tc = np.array([c["center_world"] for c in truth[key]])
    fc = np.array([c["center_world"] for c in res[key]])
    k = np.argmin(np.linalg.norm(fc[:, None] - tc[None], axis=2), axis=1)
    return np.linalg.norm(fc - tc[k], axis=1), k


@pytest.mark.parametrize("polarity", ["bright", "dark"])
def test_coplanar_plate_with_distortion_and_sx(polarity):
    img, truth = seed_plate(kappa1=4e-4, sx=1.02, polarity=polarity, noise=1.0, blur=0.6)
    cam = camera_from_dict(truth["camera"])
    res = locate(img, cam, 12.5, coplanar=True)
    assert len(res["circles"]) == 30 and all(c["chosen"] is not None for c in res["circles"])
    dc, k = world_errors(res, truth)
    tn = np.array([truth["circles"][i]["normal_world"] for i in k])
    nw = np.array([c["normal_world"] for c in res["circles"]])
    ang = np.degrees(np.arccos(np.clip(np.sum(nw * tn, axis=1), -1, 1)))
    # Measured: 0.03 mm and 0.023 degrees on average at 864 mm.
    assert dc.mean() < 0.06 and ang.mean() < 0.04
    np.testing.assert_allclose(res["plane"]["normal_world"], [0, 0, -1], atol=1e-3)


def test_plate_through_a_halcon_camera_file(tmp_path, capsys):
    # The seed's plate through HALCON's division model (barrel: 4.5%, 19 px, at the frame's corners), its camera
    # given as HALCON writes it: the poses are as good as through Tsai's (test_coplanar_plate_with_distortion_and_sx).
    import cv2

    cam = tmp_path / "campar.dat"
    cam.write_text(halcon_cam_par())
    camera = {"model": "halcon_division", "width": 640, "height": 480,
              **{k: HALCON_SEED_LIKE[k] for k in ("Focus", "Kappa", "Sx", "Sy", "Cx", "Cy")},
              "R": rot_x(13.0), "T": [-92.5, -74.0, 864.0]}
    img, truth = seed_plate(camera=camera, noise=1.0, blur=0.6)
    p = tmp_path / "plate.png"
    cv2.imwrite(str(p), img)
    assert main(["locate", str(p), "--camera", str(cam), "--radius", "12.5", "--coplanar"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert len(res["circles"]) == 30 and all(c["chosen"] is not None for c in res["circles"])
    # (The camera file has no pose: the world frame is the camera's.)
    fc = np.array([c["solutions"][c["chosen"]]["center"] for c in res["circles"]])
    tc = np.array([c["center_cam"] for c in truth["circles"]])
    k = np.argmin(np.linalg.norm(fc[:, None] - tc[None], axis=2), axis=1)
    nc = np.array([c["solutions"][c["chosen"]]["normal"] for c in res["circles"]])
    tn = np.array([truth["circles"][i]["normal_cam"] for i in k])
    ang = np.degrees(np.arccos(np.clip(np.sum(nc * tn, axis=1), -1, 1)))
    dc = np.linalg.norm(fc - tc[k], axis=1)
    assert dc.mean() < 0.06 and ang.mean() < 0.04, (dc.mean(), ang.mean())  # measured 0.034 mm, 0.022 deg


def test_without_constraint_both_solutions_and_none_chosen():
    img, truth = seed_plate(tilt_deg=30.0)
    cam = camera_from_dict(truth["camera"])
    res = locate(img, cam, 12.5)
    for c in res["circles"]:
        assert c["chosen"] is None and c["center_world"] is None and len(c["solutions"]) == 2
    # One of each circle's two solutions is the truth.
    tn = np.array([c["normal_cam"] for c in truth["circles"]])
    for c in res["circles"]:
        best = max(np.max(np.array([s["normal"] for s in c["solutions"]]) @ tn.T, axis=1))
        assert best > np.cos(np.radians(0.2))


def test_partly_occluded_plate():
    img, truth = seed_plate(T=[-152.0, -74.0, 864.0])
    cam = camera_from_dict(truth["camera"])
    res = locate(img, cam, 12.5, coplanar=True)
    cut = sum(c["touches_border"] for c in truth["circles"])
    assert len(res["circles"]) == 30 - cut and all(c["chosen"] is not None for c in res["circles"])
    dc, _ = world_errors(res, truth)
    assert dc.mean() < 0.15


def test_coplanar_with_one_circle_chooses_nothing_and_says_why():
    """A single circle's two solutions tie: --coplanar chose the first (here the wrong one) and said nothing.
    Two circles already fix their plane."""
    for n in (1, 2):
        circles = [{"id": i, "center": [40.0 * i, 0.0, 0.0], "radius": 12.5} for i in range(n)]
        img, truth = seed_plate(target={"circles": circles})
        res = locate(img, camera_from_dict(truth["camera"]), 12.5, coplanar=True)
        assert len(res["circles"]) == n
        if n == 1:
            assert "two planes fit" in res["warning"] and "plane" not in res
            assert res["circles"][0]["chosen"] is None and "outlier" not in res["circles"][0]
        else:
            assert "warning" not in res
            _, k = world_errors(res, truth)
            for c, j in zip(res["circles"], k):  # each circle its right solution (the other is 20 degrees off)
                assert np.degrees(np.arccos(np.dot(c["normal_world"], truth["circles"][j]["normal_world"]))) < 2
            wrong = [s for s in res["circles"][0]["solutions"] if s["normal"] != res["circles"][0]["solutions"][
                res["circles"][0]["chosen"]]["normal"]]
            assert wrong and np.dot(wrong[0]["normal"], res["plane"]["normal"]) < np.cos(np.radians(10))


@pytest.mark.parametrize("kw,msg", [
    ({"sphere": True, "coplanar": True}, "sphere=True does not combine"),
    ({"sphere": True, "target": {"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}}}, "sphere=True"),
    ({"shift": 5.0}, "second and shift go together"), ({"second": "img"}, "second and shift go together"),
    ({"second": "img", "shift": 0.0}, "shift must be a finite number other than 0"),
    ({"second": "img", "shift": 5.0, "coplanar": True}, "second does not combine"),
    ({"second": "img", "shift": 5.0}, "radius does not combine with second"),  # (it was ignored)
    ({"target": {"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}}, "coplanar": True},
     "target does not combine with coplanar"),  # (coplanar was ignored)
    ({"target": {"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}}, "radius": -1.0}, "radius must be"),
])
def test_options_that_do_not_combine_are_refused(kw, msg):
    # Each was taken, the one ignored (sphere=True kept no plane, coplanar gave way to the second view).
    img, truth = seed_plate()
    kw = {"radius": 12.5, **{k: img if v == "img" else v for k, v in kw.items()}}
    with pytest.raises(ValueError, match=msg):
        locate(img, truth["camera"], **kw)


def test_the_target_may_be_its_files_dict():
    img, truth = seed_plate()
    grid = {"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}}
    cam = camera_from_dict(truth["camera"])
    assert locate(img, cam, target=grid) == locate(img, cam, target=target_from_dict(grid))


def test_with_a_target_the_radius_sizes_only_the_circles_it_does_not_have():
    """The call's radius sized the layout's hypotheses: a diameter given for the radius matched no circle."""
    circles = [{"id": i, "center": [37.0 * (i % 6), 37.0 * (i // 6), 0.0], "radius": 12.5} for i in range(29)]
    img, truth = seed_plate(target={"circles": circles + [{"id": 29, "center": [185.0, 148.0, 0.0], "radius": 9.0}]})
    cam = camera_from_dict(truth["camera"])
    alone = locate(img, cam, target={"circles": circles})
    res = locate(img, cam, 25.0, target={"circles": circles})
    assert res["target_pose"]["matched"] == alone["target_pose"]["matched"] == 29
    assert [c["id"] for c in res["circles"]] == [c["id"] for c in alone["circles"]]
    stray, = [c for c in res["circles"] if c["id"] is None]
    stray_alone, = [c for c in alone["circles"] if c["id"] is None]
    # the circle the layout lacks is sized by the call's radius (poses scale with it)
    np.testing.assert_allclose(np.array(stray["solutions"][0]["center"]) / 25.0,
                               np.array(stray_alone["solutions"][0]["center"]) / 12.5, rtol=1e-12)
    true_stray = next(c for c in truth["circles"] if c["radius"] == 9.0)
    for r, want in ((9.0, 0.5), (12.5, 30.0)):  # the true radius puts it where it is
        s = locate(img, cam, r, target={"circles": circles})
        c, = [c for c in s["circles"] if c["id"] is None]
        err = min(np.linalg.norm(np.subtract(x["center"], true_stray["center_cam"])) for x in c["solutions"])
        assert (err < want) if r == 9.0 else (err > 10.0), (r, err)


@given(st.integers(0, 2**32 - 1), st.floats(1e-3, 1e3))
def test_a_point_triples_pose_is_the_motion_between_congruent_triples(seed, scale):
    """`location._triple_pose` (compiled) recovers the rigid motion between congruent point triples, of any
    size and placement, and is NaN for a triple with no plane."""
    from scipy.spatial.transform import Rotation

    from circlepose.location import _triple_pose

    rng = np.random.default_rng(seed)
    src = rng.normal(size=(8, 3, 3)) * scale + rng.normal(size=(8, 1, 3)) * 10 * scale
    R = Rotation.random(8, random_state=seed).as_matrix()
    t = rng.normal(size=(8, 3)) * 10 * scale
    dst = np.einsum("mij,mkj->mki", R, src) + t[:, None]
    src[0, 2] = src[0, 0]  # (p2 on p0: no plane)
    R_got, t_got = _triple_pose(src, dst)
    assert np.isnan(R_got[0]).all()
    np.testing.assert_allclose(R_got[1:], R[1:], atol=1e-7)
    np.testing.assert_allclose(t_got[1:], t[1:], atol=1e-6 * scale * 100)


def test_a_target_that_matches_nothing_says_so():
    img, truth = seed_plate()
    res = locate(img, camera_from_dict(truth["camera"]), target=target_from_dict(
        {"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 4.0}}))  # (the plate's dots are 12.5)
    assert "target_pose" not in res and "matches none of the circles" in res["warning"]
    assert len(res["circles"]) == 30 and all(c["outlier"] for c in res["circles"])


def test_coplanar_outliers_are_reported_not_forced():
    circles = [{"id": i, "center": [37.0 * (i % 6), 37.0 * (i // 6), 0.0], "radius": 12.5} for i in range(30)]
    circles[7]["center"][2] = 15.0  # off the plane
    a = np.radians(35)
    circles[20]["normal"] = [np.sin(a), 0.0, np.cos(a)]  # tilted
    img, truth = seed_plate(target={"circles": circles})
    cam = camera_from_dict(truth["camera"])
    res = locate(img, cam, 12.5, coplanar=True)
    assert len(res["circles"]) == 30
    flagged = [c for c in res["circles"] if c.get("outlier")]
    assert len(flagged) == 2
    # The flagged ones are the two odd circles (by their image position).
    odd = [np.array(truth["circles"][i]["ellipse_px"]["center"]) for i in (7, 20)]
    for c in flagged:
        assert min(np.linalg.norm(np.array(c["ellipse"]["center"]) - o) for o in odd) < 1.0
        assert c["chosen"] is None and c["center_world"] is None


@pytest.mark.parametrize("tilt", [0.0, 40.0, 65.0, 70.0])
def test_a_folded_target_is_labelled_at_steep_views(tilt):
    """Two halves of a 6 x 5 grid at 30 degrees to each other. At 65 degrees and beyond, the image foreshortens
    the grid so that wrong poses put two target circles on one detected circle: counted once each, they do not
    outscore the right pose (which they did, labelling 1 dot in 28 right; at 60 degrees, also with the
    hypotheses' poses from `_kabsch` of their non-congruent triples)."""
    circles = [{"id": i, "center": [37.0 * (i % 6), 37.0 * (i // 6), 0.0 if i % 6 < 3 else 22.2 * (i % 6 - 2.5)],
                "radius": 12.5, **({"normal": [-0.5, 0.0, math.sqrt(0.75)]} if i % 6 >= 3 else {})} for i in range(30)]
    img, truth = seed_plate(tilt_deg=tilt, kappa1=4e-4, target={"circles": circles})
    res = locate(img, camera_from_dict(truth["camera"]), target=target_from_dict({"circles": circles}))
    true = {c["id"]: c["center_world"] for c in truth["circles"]}
    assert len(res["circles"]) >= 27 and res["target_pose"]["matched"] == len(res["circles"])
    for c in res["circles"]:
        assert np.linalg.norm(np.subtract(c["center_world"], true[c["id"]])) < 1.0


@pytest.mark.parametrize("tilt", [0.0, 25.0])
def test_known_target_layout_ids_and_pose(tmp_path, capsys, tilt):
    img, truth = seed_plate(kappa1=4e-4, sx=1.02, tilt_deg=tilt)
    p, cam = _files(tmp_path, img, truth)
    tfile = tmp_path / "target.json"
    tfile.write_text(json.dumps({"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}}))
    assert main(["locate", p, "--camera", cam, "--target", str(tfile)]) == 0
    res = json.loads(capsys.readouterr().out)
    by_id = {c["id"]: c for c in res["circles"]}
    assert sorted(by_id) == list(range(30))
    z = []  # each chosen normal's error over its reported std (with --target there was none)
    for c in truth["circles"]:
        assert np.linalg.norm(np.array(by_id[c["id"]]["center_world"]) - c["center_world"]) < 0.5
        sol = by_id[c["id"]]["solutions"][by_id[c["id"]]["chosen"]]
        z.append(np.degrees(np.arccos(min(np.dot(sol["normal"], c["normal_cam"]), 1.0))) / sol["normal_std_deg"])
    assert 0.7 < np.sqrt(np.mean(np.square(z))) < 1.4  # measured 1.05 and 1.03
    tp = res["target_pose"]
    assert tp["matched"] == 30
    # The world frame is the target's here: its pose in the world is the identity.
    np.testing.assert_allclose(tp["R_world_from_target"], np.eye(3), atol=1e-3)
    np.testing.assert_allclose(tp["t_world_from_target"], 0, atol=0.1)
    # The CSV's id is the target's too (it gave each circle's place in the list), its chosen row the same pose.
    assert main(["locate", p, "--camera", cam, "--target", str(tfile), "--format", "csv"]) == 0
    rows = [dict(zip(lines[0].split(","), r.split(","))) for lines in [capsys.readouterr().out.splitlines()]
            for r in lines[1:]]
    chosen = {int(r["id"]): r for r in rows if r["chosen"] == "1"}
    assert sorted(chosen) == list(range(30))
    for i, r in chosen.items():
        np.testing.assert_allclose([float(r[k]) for k in ("xw", "yw", "zw")], by_id[i]["center_world"], atol=1e-9)
        assert res["circles"][int(r["circle"])]["id"] == i
    assert {r["outlier"] for r in rows} == {"0"}


def test_halcons_plate_by_its_description_file(tmp_path, capsys):
    """A HALCON plate (gen_caltab's 7 x 7 marks, 12.5 mm apart, a description file in metres) seen 30 degrees
    off at 0.45 m: every mark's id and centre, and the plate's pose in metres."""
    descr = tmp_path / "caltab.descr"
    descr.write_text(halcon_descr())
    cam = {"model": "tsai", "width": 640, "height": 480, "f": 25.0, "kappa1": 0.0, "sx": 1.0, "Cx": 321.0,
           "Cy": 238.0, "dx": 0.017255, "dy": 0.013415, "Ncx": 510, "Nfx": 640, "R": rot_x(30.0), "T": [0, 0, 0.45]}
    img, truth = render({"camera": cam, "target": load_target(descr).to_dict(), "polarity": "dark", "noise": 1.0,
                         "background": 210, "foreground": 25, "blur_px": 0.7, "seed": 3})
    p, cam_file = _files(tmp_path, img, truth)
    # HALCON's plate frame has +z into the plate: locate's default handedness.
    assert main(["locate", p, "--camera", cam_file, "--target", str(descr)]) == 0
    res = json.loads(capsys.readouterr().out)
    tp = res["target_pose"]
    # A square grid's quarter turns about its centre fit it as well: the ids are one of those four labellings,
    # the one the pose gives.
    assert tp["matched"] == 49 and tp["ids_ambiguous"]
    R, t = np.array(tp["R_world_from_target"]), np.array(tp["t_world_from_target"])
    turn = R.T  # (the world frame is the plate's)
    assert any(np.allclose(turn, np.linalg.matrix_power([[0, -1, 0], [1, 0, 0], [0, 0, 1]], k), atol=1e-4)
               for k in range(4))
    np.testing.assert_allclose(t, 0, atol=1e-4)
    marks = load_target(descr).center
    truth_world = np.array([c["center_world"] for c in truth["circles"]])
    assert sorted(c["id"] for c in res["circles"]) == list(range(49))
    for c in res["circles"]:
        assert np.linalg.norm(R @ marks[c["id"]] + t - c["center_world"]) < 1e-3  # measured 0.19 mm
        assert np.min(np.linalg.norm(truth_world - c["center_world"], axis=1)) < 1e-3


def test_spheres():
    cam = {"model": "tsai", "width": 640, "height": 480, "f": 25.0, "kappa1": 3e-4, "sx": 1.02, "Cx": 321.0,
           "Cy": 238.0, "dx": 0.017255, "dy": 0.013415, "Ncx": 510, "Nfx": 640}
    spheres = [{"center": [x, y, z], "radius": 20.0} for x, y, z in
               [(-100, -40, 800), (80, 50, 700), (120, -80, 900), (-60, 50, 800), (0, 0, 600)]]
    img, truth = render({"camera": cam, "spheres": spheres, "polarity": "bright", "noise": 1.0, "blur_px": 0.6})
    res = locate(img, camera_from_dict(cam), 20.0, sphere=True)
    assert len(res["spheres"]) == 5
    dc, _ = world_errors(res, truth, "spheres")
    assert dc.max() < 0.2  # measured: 0.02 mm mean, 0.05 mm max at 600-900 mm


def test_two_views_unknown_radius():
    H = 50.0
    img1, truth = seed_plate(noise=1.0, T=[-92.5, -74.0, 864.0])
    img2, _ = seed_plate(noise=1.0, seed=7, T=[-92.5, -74.0, 864.0 - H])
    cam = camera_from_dict(truth["camera"])
    res = locate(img1, cam, None, second=img2, shift=H)
    radii = np.array([c["radius"] for c in res["circles"]])
    assert len(radii) == 30
    # Measured: about 0.02 mm mean error (0.04 max) on 12.5 mm.
    assert np.abs(radii - 12.5).mean() < 0.05
    # The scale of the whole solution is the radius's: depth errs by dr / r of the distance.
    dc, k = world_errors(res, truth)
    dist = np.array([np.linalg.norm(truth["circles"][i]["center_cam"]) for i in k])
    assert np.all(dc <= np.abs(radii / 12.5 - 1) * dist * 1.2 + 0.3)


def _files(tmp_path, img, truth):
    import cv2

    p = tmp_path / "img.png"
    cv2.imwrite(str(p), img)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps(truth["camera"]))
    return str(p), str(cam)


def test_cli_locate_json_csv_overlay(tmp_path, capsys):
    img, truth = seed_plate(kappa1=4e-4, sx=1.02)
    p, cam = _files(tmp_path, img, truth)
    ov = tmp_path / "overlay.png"
    assert main(["locate", p, "--camera", cam, "--radius", "12.5", "--coplanar", "--overlay", str(ov)]) == 0
    out = json.loads(capsys.readouterr().out)
    c = out["circles"][0]
    assert {"ellipse", "conic_px", "edge_points", "fit_rms_px", "solutions", "chosen", "center_world",
            "normal_world"} <= set(c)
    assert ov.exists() and ov.stat().st_size > 1000
    assert main(["locate", p, "--camera", cam, "--radius", "12.5", "--format", "csv"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("id,u,v,a,b") and len(lines) == 1 + 60
    tfile = tmp_path / "t.json"
    tfile.write_text(json.dumps({"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 4.0}}))
    assert main(["locate", p, "--camera", cam, "--target", str(tfile), "--format", "csv"]) == 0
    out, err = capsys.readouterr()  # (the CSV has no place for the result's warning)
    assert err.startswith("circlepose: warning: ") and "matches none of the circles" in err
    rows = list(csv.DictReader(io.StringIO(out)))
    assert len(rows) == 60 and {r["outlier"] for r in rows} == {"1"} and {r["id"] for r in rows} == {""}


def test_the_overlay_draws_the_targets_axes(tmp_path):
    """As cv2.drawFrameAxes does: x red, y green, z blue, from the target's origin, a tenth of its distance."""
    import cv2

    from circlepose.location import overlay

    img, truth = seed_plate(tilt_deg=25.0)
    cam = camera_from_dict(truth["camera"])
    res = locate(img, cam, target={"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}})
    overlay(img, cam, res, tmp_path / "o.png")
    drawn = cv2.imread(str(tmp_path / "o.png"))
    R, t = np.array(res["target_pose"]["R_cam_from_target"]), np.array(res["target_pose"]["t_cam_from_target"])
    for axis, bgr in enumerate(((0, 0, 255), (0, 200, 0), (255, 0, 0))):
        mid = t + 0.05 * np.linalg.norm(t) * R[:, axis]
        u, v = np.rint(cam.image_to_pixel(cam.focal * mid[:2] / mid[2])).astype(int)
        np.testing.assert_allclose(drawn[v, u], bgr, atol=40)


def test_csv_notes_say_each_circles_error_and_warning():
    from circlepose.location import to_csv

    img, truth = seed_plate()
    res = locate(img, camera_from_dict(truth["camera"]), radius=12.5)
    res["circles"][0]["warning"] = "w0"
    res["circles"][1].update(solutions=[], chosen=None, error="e1", warning="w1")
    rows = list(csv.DictReader(io.StringIO(to_csv(res))))
    notes = {int(r["circle"]): r["note"] for r in rows}
    assert notes[0] == "w0" and notes[1] == "e1; w1" and set(notes.values()) == {"w0", "e1; w1", ""}
    assert sum(r["circle"] == "1" for r in rows) == 1  # (no solutions: one empty row)


def test_cli_locate_decodes_the_camera_files_gamma(tmp_path, capsys):
    # The truth's camera carries the renderer's gamma: the dots come out at their depth; taken as linear
    # (--gamma 1) the dark dots look small, so they come out too far.
    img, truth = seed_plate(gamma=2.2, background=230, foreground=5)
    p, cam = _files(tmp_path, img, truth)
    z_true = np.median([c["center_cam"][2] for c in truth["circles"]])
    depth = {}
    for extra in ([], ["--gamma", "1"]):
        assert main(["locate", p, "--camera", cam, "--radius", "12.5", "--coplanar", *extra]) == 0
        out = json.loads(capsys.readouterr().out)["circles"]
        depth[len(extra)] = np.median([c["solutions"][c["chosen"]]["center"][2] for c in out]) / z_true
    assert abs(depth[0] - 1) < 2e-4 and depth[2] > 1.01, depth  # measured 1.00001 and 1.016


def test_cli_no_circles(tmp_path, capsys):
    import cv2

    rng = np.random.default_rng(0)
    p = tmp_path / "flat.png"
    cv2.imwrite(str(p), (100 + rng.normal(0, 1, (480, 640))).astype(np.uint8))
    _, truth = seed_plate()
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps(truth["camera"]))
    assert main(["locate", str(p), "--camera", str(cam), "--radius", "5"]) == 0
    assert json.loads(capsys.readouterr().out)["circles"] == []


@pytest.mark.parametrize("case,msg", [
    ("radius0", "radius must be"), ("no_radius", "give --radius"), ("missing_image", "no such file"),
    ("corrupt_image", "corrupt"), ("missing_camera", "cannot read camera file"), ("bad_camera", "camera file"),
    ("shift_alone", "--shift goes with"), ("wrong_size", "camera file says"),
    ("second_coplanar", "--second does not combine with --coplanar"),
    ("second_radius", "--radius does not combine with --second"),
    ("target_coplanar", "--target does not combine with --second, --sphere or --coplanar"),
    ("handedness_alone", "--handedness goes with --target"),
])
def test_cli_locate_errors(tmp_path, capsys, case, msg):
    img, truth = seed_plate()
    p, cam = _files(tmp_path, img, truth)
    args = ["locate", p, "--camera", cam, "--radius", "12.5"]
    if case == "radius0":
        args[-1] = "0"
    elif case == "no_radius":
        args = args[:-2]
    elif case == "missing_image":
        args[1] = str(tmp_path / "nope.png")
    elif case == "corrupt_image":
        (tmp_path / "bad.png").write_bytes(b"\x89PNG garbage")
        args[1] = str(tmp_path / "bad.png")
    elif case == "missing_camera":
        args[3] = str(tmp_path / "nope.json")
    elif case == "bad_camera":
        (tmp_path / "c.json").write_text('{"model": "opencv", "K": [1, 2]}')
        args[3] = str(tmp_path / "c.json")
    elif case == "shift_alone":
        args += ["--shift", "10"]
    elif case == "second_coplanar":
        args += ["--second", p, "--shift", "10", "--coplanar"]
    elif case == "target_coplanar":  # (--coplanar was ignored)
        (tmp_path / "t.json").write_text(json.dumps({"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}}))
        args += ["--target", str(tmp_path / "t.json"), "--coplanar"]
    elif case == "handedness_alone":  # (it was ignored)
        args += ["--handedness", "front"]
    elif case == "second_radius":  # (the radius was ignored)
        args += ["--second", p, "--shift", "10"]
    elif case == "wrong_size":
        d = dict(truth["camera"], width=320)
        (tmp_path / "c.json").write_text(json.dumps(d))
        args[3] = str(tmp_path / "c.json")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("radius", [None, 0.0, -3, float("nan"), "12.5"])
@pytest.mark.parametrize("sphere", [False, True])
def test_a_call_without_a_radius_is_refused_not_every_circle(radius, sphere):
    # Each circle's record used to carry the call's error (spheres a null centre, with no reason).
    img, truth = seed_plate()
    with pytest.raises(ValueError, match="radius must be a finite number > 0"):
        locate(img, camera_from_dict(truth["camera"]), radius, sphere=sphere)


def test_the_camera_may_be_its_files_dict_and_none_is_refused():
    # Without a camera no ellipse has an image-plane conic: locate returned no circles and said nothing.
    img, truth = seed_plate()
    by_dict = locate(img, truth["camera"], 12.5, coplanar=True)
    assert len(by_dict["circles"]) == 30
    assert by_dict == locate(img, camera_from_dict(truth["camera"]), 12.5, coplanar=True)
    with pytest.raises(TypeError, match="locate needs the camera"):
        locate(img, None, 12.5)
    from circlepose.detect import DetectParams

    assert locate(img, truth["camera"], 12.5, params=DetectParams(min_area=1e6)) == {"circles": []}


def test_an_image_not_the_cameras_size_is_refused():
    # A crop or a resize moves the principal point: the camera's calibration no longer holds for it.
    img, truth = seed_plate()
    with pytest.raises(ValueError, match="image is 600 x 480 but the camera is 640 x 480"):
        locate(img[:, :600], camera_from_dict(truth["camera"]), 12.5)


# circlepose calibrate images on the 15 rct photographs (flat target, gamma 1), and its pose of image 6.
RCT_CAMERA = {"model": "opencv", "width": 640, "height": 480,
              "K": [[542.5228, 0.0, 319.8603], [0.0, 543.7687, 227.1515], [0.0, 0.0, 1.0]],
              "dist": [0.071314, -0.171900, 0.0099199, -0.0023582, 0.402474]}
RCT_IMAGE_6 = {"normal": [0.047502, 0.690248, -0.722012], "t": [-68.164, -105.007, 870.144]}


def test_known_target_on_a_real_photograph(tmp_path, capsys):
    """rct image 6, 45 degrees oblique, 9 px dots, clutter: every dot matched to its id (the big one is id 0) in
    the image, where each dot's own depth is a few percent off, and the target's pose agrees with the
    calibration's (measured: plane within 0.1 degree, origin within 1.5 mm). Took 55 s and matched 2 dots when
    the hypotheses were scored and grown in 3-D."""
    from tests.shared_data import shared_path

    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps(RCT_CAMERA))
    image = str(shared_path("rct-10x10/images/6.png"))
    assert main(["locate", image, "--camera", str(cam), "--target", "examples/rct-10x10-target.json"]) == 0
    res = json.loads(capsys.readouterr().out)
    tp = res["target_pose"]
    matched = [c for c in res["circles"] if c["id"] is not None]
    assert tp["matched"] == len(matched) >= 97 and not tp["ids_ambiguous"]
    assert len({c["id"] for c in matched}) == len(matched)
    size = {c["id"]: c["ellipse"]["semi_axes"][0] for c in matched}
    assert size[0] > 1.7 * np.median(list(size.values()))  # the origin dot, twice the others' diameter
    normal = np.array(tp["R_cam_from_target"])[:, 2]
    # By default locate's target faces away from the camera, calibrate's (handedness "front") toward it.
    assert np.degrees(np.arccos(min(-normal @ RCT_IMAGE_6["normal"], 1.0))) < 0.5
    assert np.linalg.norm(np.array(tp["t_cam_from_target"]) - RCT_IMAGE_6["t"]) < 5.0
    assert main(["locate", image, "--camera", str(cam), "--target", "examples/rct-10x10-target.json",
                 "--handedness", "front"]) == 0
    front = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(np.array(front["target_pose"]["R_cam_from_target"]) @ [0, 0, 1], RCT_IMAGE_6["normal"],
                               atol=2e-3)
    # The same dots, mirrored across the grid's diagonal: id 10 y is id 1 x.
    ids = {tuple(np.round(c["ellipse"]["center"])): c["id"] for c in matched}
    for c in front["circles"]:
        key = tuple(np.round(c["ellipse"]["center"]))
        if c["id"] is not None and ids.get(key) is not None:
            assert ids[key] == 10 * (c["id"] % 10) + c["id"] // 10


# calibrate images' poses of rct photographs 6 and 10 (rvec, tvec), 44 and 25 degrees oblique.
RCT_POSES = {6: ([-2.3782, 0.0179, -0.0585], [-68.2, -105.0, 870.1]),
             10: ([3.0541, -0.001, 0.6829], [137.8, 187.8, 875.5])}


@pytest.mark.parametrize("photograph", sorted(RCT_POSES))
def test_each_dots_normal_on_a_replica_of_a_webcam_photograph(photograph):
    """Each dot's pose alone (no constraint) on a rendered replica of an oblique rct photograph: its camera, pose
    and dots 7-9 px across, the card clipped white, white noise of 3 levels. The normals are within a degree
    of the truth on average (measured: 0.36 and 0.38 degrees; the real photographs' normals scatter 5.0 and
    3.8 degrees about their mean, `benchmarks/bench_calibration.py`), and ``normal_std_deg`` predicts their
    spread (RMS error over RMS std, measured: 1.12 and 1.18)."""
    import cv2

    rvec, tvec = RCT_POSES[photograph]
    camera = {**RCT_CAMERA, "R": cv2.Rodrigues(np.array(rvec))[0].tolist(), "T": tvec}
    with open("examples/rct-10x10-target.json") as f:
        target = json.load(f)
    img, truth = render({"camera": camera, "target": target, "polarity": "dark", "background": 290,
                         "foreground": 13, "blur_px": 0.8, "noise": 3.0, "seed": photograph})
    res = locate(img, camera_from_dict(camera), 6.35, polarity="dark")
    projected = np.array([c["projected_center_px"] for c in truth["circles"]])
    errors, stds = [], []
    for c in res["circles"]:
        d = np.linalg.norm(projected - c["ellipse"]["center"], axis=1)
        assert d.min() < 1.0  # (nothing but the target's dots)
        true_normal = truth["circles"][np.argmin(d)]["normal_cam"]
        best = max(c["solutions"], key=lambda s: np.dot(s["normal"], true_normal))
        errors.append(np.degrees(np.arccos(min(np.dot(best["normal"], true_normal), 1.0))))
        stds.append(best["normal_std_deg"])
    assert len(errors) == 100
    assert np.mean(errors) < 0.7
    assert 0.8 < np.sqrt(np.mean(np.square(errors)) / np.mean(np.square(stds))) < 1.5


@given(n=st.integers(0, 40), spread=st.sampled_from([0.0, 1e-9, 0.01, 1.0, 30.0]),
       reach_scale=st.sampled_from([0.0, 1e-6, 0.05, 1.0, 100.0]), seed=st.integers(0, 2**31))
@settings(max_examples=150)
def test_the_grid_lookup_is_the_nearest_neighbour(n, spread, reach_scale, seed):
    """`_nearest_within` (the target search's lookup) against scipy's KD-tree: the nearest point wherever it is
    within the reach, none elsewhere; coincident points, zero reach, queries far off or NaN."""
    from scipy.spatial import cKDTree

    from circlepose.location import _nearest_within

    rng = np.random.default_rng(seed)
    pts = rng.normal(0, spread, (n, 2)) + rng.choice([0.0, 5.0])
    q = np.concatenate([rng.normal(0, max(spread, 1e-3) * 2, (60, 2)), [[np.nan, 0.0], [1e12, -1e12]]])
    reach = rng.uniform(0, 1, len(q)) * reach_scale
    d, k = _nearest_within(pts, q, reach)
    if n == 0:
        assert np.isinf(d).all() and (k == 0).all()
        return
    dd, kk = cKDTree(pts).query(np.nan_to_num(q, nan=1e300))
    within = dd < reach
    assert np.array_equal(np.isfinite(d), within) and np.all(k[~within] == n)
    np.testing.assert_allclose(d[within], dd[within], rtol=1e-12)
    # The same distance (ties between coincident points may pick either).
    np.testing.assert_allclose(np.linalg.norm(pts[k[within]] - q[within], axis=1), dd[within], rtol=1e-12)


@given(m=st.integers(1, 30), k=st.integers(1, 25), n=st.integers(0, 40), spread=st.sampled_from([1e-4, 0.05, 0.3]),
       sizes=st.booleans(), seed=st.integers(0, 2**31))
@settings(max_examples=100, deadline=None)
def test_pose_scores_count_each_detected_circle_once(m, k, n, spread, sizes, seed):
    """`_score_poses` against a brute-force count: per pose, the target circles whose projection's nearest ray
    lies within a quarter spacing over its depth and within 30% of its angular size, each ray counted once;
    -1 for a pose with a circle behind the camera. Rays clustered, poses some of them behind."""
    import cv2

    from circlepose.location import SIZE_TOL, _score_poses

    rng = np.random.default_rng(seed)
    X = rng.uniform(-100, 100, (k, 3)) * [1, 1, rng.choice([0.0, 0.3])]
    radius = rng.uniform(5, 15, k)
    R = np.array([cv2.Rodrigues(rng.normal(0, 0.6, 3))[0] for _ in range(m)])
    t = np.c_[rng.normal(0, 30, (m, 2)), rng.choice([-50.0, 150.0, 400.0, 800.0], m)]
    spacing = rng.uniform(10, 60, m)
    rays = rng.normal(0, spread, (n, 2)) + rng.choice([0.0, spread], (n, 1))
    size = rng.uniform(0.005, 0.1, n) if sizes else np.zeros(0)
    got = _score_poses(R, t, spacing, X, radius, rays, size)
    for h in range(m):
        p = X @ R[h].T + t[h]
        if not np.all(p[:, 2] > 0):
            assert got[h] == -1
            continue
        counted = set()
        for c in range(k):
            if n == 0:
                break
            d = np.linalg.norm(rays - p[c, :2] / p[c, 2], axis=1)
            i = int(np.argmin(d))
            ok = d[i] < 0.25 * spacing[h] / p[c, 2]
            if sizes:
                ok &= 1 / SIZE_TOL < size[i] * p[c, 2] / radius[c] < SIZE_TOL
            if ok:
                counted.add(i)
        assert got[h] == len(counted), (h, got[h], counted)


def test_the_target_pose_fit_reaches_its_minimum():
    """`location._pnp` (cv2.solvePnP on the circles' directions) lands on the least-squares minimum of its cost,
    scipy's to 1e-5 mm: on the rays themselves solvePnP stopped 0.46 mm short at 864 mm."""
    import cv2
    from scipy.optimize import least_squares

    from circlepose.location import _pnp

    rng = np.random.default_rng(1)
    X = np.array([[37.0 * c, 37.0 * r, 0.0] for r in range(5) for c in range(6)])
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    t = np.array([-92.5, -74.0, 864.0])
    p = X @ R.T + t
    rays = p[:, :2] / p[:, 2:] + rng.normal(0, 1e-4, (len(X), 2))

    def resid(q):
        p = X @ cv2.Rodrigues(q[:3])[0].T + q[3:]
        return (p[:, :2] / p[:, 2:] - rays).ravel()

    start_R, start_t = cv2.Rodrigues(np.array([0.32, -0.17, 0.12]))[0], t + [3.0, -2.0, 20.0]
    best = least_squares(resid, np.r_[cv2.Rodrigues(R)[0].ravel(), t], method="lm", xtol=1e-15, ftol=1e-15)
    R_fit, t_fit = _pnp(X, rays, start_R, start_t)
    assert np.abs(t_fit - best.x[3:]).max() < 1e-5
    assert np.linalg.norm(cv2.Rodrigues(R_fit @ cv2.Rodrigues(best.x[:3])[0].T)[0]) < 1e-8


def test_a_big_grid_is_labelled_from_a_sample_of_its_circles():
    """A target of more circles than `location.SAMPLE_CIRCLES`: each pose hypothesis is scored first on a sample
    spread over the target, then the best in full (all in full, 30 x 40 dots took 32 s and 9.7 GB;
    `benchmarks/bench_locate.py`). On a periodic grid a hypothesis shifted by a step differs from the right
    one only at the grid's edges, which a sample round the hypothesis' pair does not see: every id right."""
    import cv2

    from circlepose.location import SAMPLE_CIRCLES

    rows, cols, pitch = 12, 14, 10.0
    R = cv2.Rodrigues(np.array([0.35, -0.25, 0.1]))[0]
    T = np.array([0, 0, 160.0]) - R @ [(cols - 1) * pitch / 2, (rows - 1) * pitch / 2, 0]
    cam = {"model": "opencv", "width": 800, "height": 600, "K": [[700.0, 0, 400], [0, 700.0, 300], [0, 0, 1]],
           "dist": [0] * 5, "R": R.tolist(), "T": T.tolist()}
    grid = {"grid": {"rows": rows, "cols": cols, "pitch": pitch, "radius": 3.0}}
    img, truth = render({"camera": cam, "target": grid, "supersample": 4})
    res = locate(img, camera_from_dict(cam), None, target=target_from_dict(grid))
    true = {c["id"]: c["ellipse_px"]["center"] for c in truth["circles"]}
    assert len(true) > SAMPLE_CIRCLES and len(res["circles"]) >= 0.9 * len(true)
    for c in res["circles"]:
        assert c["id"] is not None and np.linalg.norm(np.subtract(c["ellipse"]["center"], true[c["id"]])) < 0.5


def test_a_target_too_small_to_match_is_refused_and_too_few_circles_said(tmp_path, capsys):
    # Both said "the target's layout matches none of the circles: check its pitch and radii" (the command
    # line, a traceback once the library refused it).
    img, truth = seed_plate()
    cam = camera_from_dict(truth["camera"])
    pair = {"circles": [{"id": 0, "center": [0, 0, 0], "radius": 12.5},
                        {"id": 1, "center": [37, 0, 0], "radius": 12.5}]}
    for t, msg in ((pair, "matched by 3 or more of its circles, or by 2 or more about one centre .this one has 2 "
                          "circles apart"),
                   ({"circles": pair["circles"][:1]}, "this one has 1 circle apart"),
                   ({"circles": [pair["circles"][0], {**pair["circles"][0], "id": 1}]}, "radii of their own"),
                   ({"circles": [pair["circles"][0], {"id": 1, "center": [0, 0, 0], "radius": 6, "normal": [0, 1, 0]}]},
                    "must share the normal")):
        with pytest.raises(ValueError, match=msg):
            locate(img, cam, target=t)
    p, cam_file = _files(tmp_path, img, truth)
    (tmp_path / "pair.json").write_text(json.dumps(pair))
    assert main(["locate", p, "--camera", cam_file, "--target", str(tmp_path / "pair.json")]) == 2
    assert capsys.readouterr().err.startswith(f"circlepose: error: {tmp_path / 'pair.json'}: a target is matched by 3")
    grid = {"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}}
    crop = locate(img[:150, :250], camera_from_dict({**truth["camera"], "width": 250, "height": 150}), target=grid)
    assert len(crop["circles"]) == 2
    assert crop["warning"] == "2 circles found: the target's layout is matched by 3 or more"


def _washer(R_world_from_target, T, radii=(40.0, 30.0), noise=1.0, seed=1):
    """`scenes.washer`, its camera and the truth of its outer edge."""
    img, truth = washer(R_world_from_target, T, radii, noise, np.random.default_rng(seed))
    return img, camera_from_dict(WASHER_CAMERA), truth["circles"][0]


def test_a_washers_two_edges_choose_its_pose(tmp_path, capsys):
    # Concentric circles' false solutions do not share a centre: 2 mm apart here, their errors 0.01 mm.
    from tests.scenes import rot_x

    img, cam, truth = _washer(rot_x(35.0), [3.0, -2.0, 300.0])
    washer = {"circles": [{"id": 7, "center": [0, 0, 0], "radius": 40.0},
                          {"id": 8, "center": [0, 0, 0], "radius": 30.0}]}
    res = locate(img, cam, target=washer)
    assert "warning" not in res and sorted(c["id"] for c in res["circles"]) == [7, 8]
    for c in res["circles"]:
        assert np.linalg.norm(np.subtract(c["center_world"], truth["center_world"])) < 0.05  # measured 0.014
        assert np.dot(c["normal_world"], truth["normal_world"]) > np.cos(np.radians(0.1))
        assert c["solutions"][c["chosen"]]["normal"] == c["normal_world"]  # (the camera is the world)
    tp = res["target_pose"]
    np.testing.assert_allclose(tp["t_cam_from_target"], truth["center_cam"], atol=0.05)
    # The target's +z faces away from the camera (handedness "back"); its turn about it is not known.
    assert np.dot(np.array(tp["R_cam_from_target"])[:, 2], truth["normal_cam"]) < -np.cos(np.radians(0.1))
    assert tp["turn_about_normal"] is None and tp["matched"] == 2
    # A layout with a third edge that is not in the image: the two found take the radii that fit them.
    three = {"circles": [{"id": k, "center": [0, 0, 0], "radius": r} for k, r in enumerate((50.0, 40.0, 30.0))]}
    assert sorted(c["id"] for c in locate(img, cam, target=three)["circles"]) == [1, 2]
    # Radii in another ratio put the two centres at depths apart: no circle of the layout is found.
    wrong = locate(img, cam, target={"circles": [{**washer["circles"][0]}, {**washer["circles"][1], "radius": 35.0}]})
    assert "check the radii" in wrong["warning"] and all(c["outlier"] for c in wrong["circles"])
    # From the command line, with its CSV.
    p, cam_file = tmp_path / "w.png", tmp_path / "cam.json"
    import cv2

    cv2.imwrite(str(p), np.clip(np.rint(img), 0, 255).astype(np.uint8))
    cam_file.write_text(json.dumps(cam.to_dict()))
    (tmp_path / "washer.json").write_text(json.dumps(washer))
    capsys.readouterr()
    assert main(["locate", str(p), "--camera", str(cam_file), "--target", str(tmp_path / "washer.json"),
                 "--format", "csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert sorted((r["id"], r["chosen"], r["outlier"]) for r in rows) == [("7", "0", "0"), ("7", "1", "0"),
                                                                          ("8", "0", "0"), ("8", "1", "0")]
    assert sum(r["chosen"] == "1" for r in rows) == 2


def test_several_washers_in_one_image_each_get_their_pose():
    """Three washers on a table: the target is one washer, and each copy in view is matched (only the best one
    was: the others' circles came out outliers)."""
    cam = {"model": "opencv", "width": 640, "height": 480, "K": [[800, 0, 320], [0, 800, 240], [0, 0, 1]],
           "dist": [0] * 5}
    circles = []
    for k, (x, y) in enumerate([(-110, 0), (0, 30), (110, -10)]):
        circles += [{"id": 2 * k, "center": [x, y, 0], "radius": 40.0},
                    {"id": 2 * k + 1, "center": [x, y, 0], "radius": 30.0}]
    img, truth = render({"camera": cam, "target": {"circles": circles}, "noise": 1.0, "blur_px": 0.7,
                         "target_pose": {"R": rot_x(35.0), "T": [0, 0, 500.0]}, "polarity": "bright",
                         "background": 20, "foreground": 200})
    washer = {"circles": [{"id": 0, "center": [0, 0, 0], "radius": 40.0},
                          {"id": 1, "center": [0, 0, 0], "radius": 30.0}]}
    res = locate(img, camera_from_dict(cam), target=washer)
    assert "warning" not in res and len(res["target_poses"]) == 3 and res["target_pose"] == res["target_poses"][0]
    truth_by_id = {c["id"]: c for c in truth["circles"]}
    seen = set()
    for c in res["circles"]:
        # Each circle's copy and id: the rendered washer whose centre its pose gives.
        copy = min(range(3), key=lambda k: np.linalg.norm(np.subtract(truth_by_id[2 * k]["center_world"],
                                                                      c["center_world"])))
        t = truth_by_id[2 * copy + c["id"]]
        assert np.linalg.norm(np.subtract(c["center_world"], t["center_world"])) < 0.1  # measured 0.03
        assert np.dot(c["normal_world"], t["normal_world"]) > np.cos(np.radians(0.2))
        pose = res["target_poses"][c["instance"]]
        np.testing.assert_allclose(pose["t_cam_from_target"], t["center_cam"], atol=0.1)
        seen.add((c["instance"], c["id"]))
    assert seen == {(k, i) for k in range(3) for i in range(2)}
    rows = list(csv.DictReader(io.StringIO(to_csv(res))))
    assert sorted({(r["instance"], r["id"]) for r in rows if r["chosen"] == "1"}) == sorted(
        (str(k), str(i)) for k, i in seen)


def test_a_washer_whose_views_do_not_tell_is_left_unchosen_not_guessed():
    # Nearly head-on at 1000 mm the two poses fit alike; turned 20 degrees at 1500 mm they do not.
    from tests.scenes import rot_x

    washer = {"circles": [{"id": 0, "center": [0, 0, 0], "radius": 40.0},
                          {"id": 1, "center": [0, 0, 0], "radius": 30.0}]}
    img, cam, truth = _washer(rot_x(5.0), [3.0, -2.0, 1000.0])
    res = locate(img, cam, target=washer)
    assert "no solution is chosen" in res["warning"] and "target_pose" not in res
    assert sorted(c["id"] for c in res["circles"]) == [0, 1] and all(c["chosen"] is None for c in res["circles"])
    img, cam, truth = _washer(rot_x(20.0), [3.0, -2.0, 1500.0])
    res = locate(img, cam, target=washer)
    for c in res["circles"]:
        assert np.dot(c["normal_world"], truth["normal_world"]) > np.cos(np.radians(1.0))
