"""The files in examples/ do what the README says they do."""

import json

import numpy as np

from circlepose.cli import main

EXAMPLES = "examples"


def test_the_seed_plate_scene_renders_and_is_located(tmp_path, capsys):
    image = tmp_path / "plate.png"
    assert main(["simulate", f"{EXAMPLES}/seed-plate-scene.json", "--out", str(image)]) == 0
    truth = json.loads((tmp_path / "plate.truth.json").read_text())
    capsys.readouterr()
    assert main(["locate", str(image), "--camera", f"{EXAMPLES}/seed-camera.json",
                 "--target", f"{EXAMPLES}/seed-plate-target.json", "--overlay", str(tmp_path / "found.png")]) == 0
    found = json.loads(capsys.readouterr().out)
    assert found["target_pose"]["matched"] == 30
    by_id = {c["id"]: c for c in found["circles"]}
    # The camera file's world is the target's: each hole where the layout has it, facing the camera.
    err = [np.linalg.norm(np.subtract(by_id[c["id"]]["center_world"], c["center_world"])) for c in truth["circles"]]
    assert max(err) < 0.1  # measured 0.073 mm
    for c in truth["circles"]:
        assert np.dot(by_id[c["id"]]["normal_world"], c["normal_world"]) > np.cos(np.radians(0.2))
    assert (tmp_path / "found.png").stat().st_size > 1000


def test_the_readme_recipe_from_your_own_edge_points():
    # README, "Your own edge points": pixels -> undistorted image plane -> fit -> both poses. The edge points
    # are a known circle's rim projected through the paper's distorted camera, with 0.05 px of noise.
    import circlepose
    from circlepose.forward import circle_rim

    cam = circlepose.load_camera(f"{EXAMPLES}/seed-camera.json")
    center_w, normal_w = np.array([74.0, 37.0, 0.0]), np.array([0.0, 0.0, 1.0])
    rim_w = circle_rim(center_w, normal_w, 12.5, 200)[0]
    edge_uv = cam.project(rim_w) + np.random.default_rng(0).normal(0, 0.05, (200, 2))

    fit = circlepose.fit.fit_ellipse(cam.pixel_to_image(edge_uv))
    pose = circlepose.circle_pose(fit.conic, cam.focal, radius=12.5)
    centers_w = [cam.camera_to_world(c) for c in pose.center]
    k = int(np.argmax([abs(np.dot(cam.R.T @ n, normal_w)) for n in pose.normal]))
    assert np.linalg.norm(centers_w[k] - center_w) < 0.1
    assert abs(np.dot(cam.R.T @ pose.normal[k], normal_w)) > np.cos(np.radians(0.5))


def test_the_washer_scene_renders_and_its_two_edges_choose_its_pose(tmp_path, capsys):
    image = tmp_path / "washer.png"
    assert main(["simulate", f"{EXAMPLES}/washer-scene.json", "--out", str(image)]) == 0
    truth = json.loads((tmp_path / "washer.truth.json").read_text())["circles"][0]
    capsys.readouterr()
    assert main(["locate", str(image), "--camera", f"{EXAMPLES}/seed-camera.json",
                 "--target", f"{EXAMPLES}/washer-target.json"]) == 0
    found = json.loads(capsys.readouterr().out)
    assert sorted(c["id"] for c in found["circles"]) == [0, 1] and "warning" not in found
    for c in found["circles"]:  # measured 0.034 mm and 0.003 degrees at worst
        assert np.linalg.norm(np.subtract(c["center_world"], truth["center_world"])) < 0.1
        assert np.dot(c["normal_world"], truth["normal_world"]) > np.cos(np.radians(0.05))
