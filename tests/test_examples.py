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
