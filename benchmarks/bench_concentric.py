"""How often a washer's two edges choose its pose, and never wrongly: rendered washers, random poses.

    .venv/bin/python benchmarks/bench_concentric.py [--trials N] [--seed S]

A bright ring of 40 and 30 mm radius (rendered exactly: `simulate`'s nested
circles alternate; blur 0.7 px, noise 1 grey level) 250, 500 or 1000 mm from a
320 x 240 camera of focal length 400 px, turned 2-70 degrees from head-on
about a random direction, off the axis by up to a tenth of its distance;
located with a concentric target (`circlepose.locate`, `pose/concentric.py`).
Per distance: chosen and right (the normal within 2 degrees), chosen and
wrong, left unchosen (the warning), not found; the chosen ones' worst normal
error, and the time per image.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from circlepose import camera_from_dict, locate  # noqa: E402
from tests.scenes import WASHER_CAMERA, rot_x, washer  # noqa: E402

WASHER = {"circles": [{"id": 0, "center": [0, 0, 0], "radius": 40.0}, {"id": 1, "center": [0, 0, 0], "radius": 30.0}]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=400)
    ap.add_argument("--seed", type=int, default=2)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    camera = camera_from_dict(WASHER_CAMERA)
    tally, worst, seconds = {}, {}, []
    for _ in range(args.trials):
        dist, tilt, spin = float(rng.choice([250, 500, 1000])), rng.uniform(2, 70), np.radians(rng.uniform(0, 360))
        Rz = np.array([[np.cos(spin), -np.sin(spin), 0], [np.sin(spin), np.cos(spin), 0], [0, 0, 1]])
        pose = {"R": (Rz @ np.array(rot_x(tilt))).tolist(),
                "T": [rng.uniform(-0.1, 0.1) * dist, rng.uniform(-0.08, 0.08) * dist, dist]}
        img, truth = washer(pose["R"], pose["T"], rng=rng, supersample=8)
        t = time.perf_counter()
        res = locate(img, camera, target=WASHER)
        seconds.append(time.perf_counter() - t)
        n_true = np.array(truth["circles"][0]["normal_cam"])
        got = [c for c in res["circles"] if c["id"] is not None]
        if len(got) != 2:
            key = "not found"
        elif got[0]["chosen"] is None:
            key = "unchosen"
        else:
            err = max(np.degrees(np.arccos(min(1.0, np.dot(c["normal_world"], n_true)))) for c in got)
            key = "right" if err < 2 else "WRONG"
            if key == "right":
                worst[dist] = max(worst.get(dist, 0.0), err)
        tally[dist, key] = tally.get((dist, key), 0) + 1
    print(f"{args.trials} washers (40 / 30 mm), noise 1 grey level; {1e3 * np.median(seconds):.1f} ms an image")
    print(f"{'distance mm':>11} {'right':>6} {'WRONG':>6} {'unchosen':>9} {'not found':>10} {'worst right deg':>16}")
    for dist in (250.0, 500.0, 1000.0):
        print(f"{dist:>11.0f} " + " ".join(f"{tally.get((dist, k), 0):>{w}}" for k, w in
                                            (("right", 6), ("WRONG", 6), ("unchosen", 9), ("not found", 10)))
              + f" {worst.get(dist, float('nan')):>16.3f}")


if __name__ == "__main__":
    main()
