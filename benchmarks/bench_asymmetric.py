"""OpenCV's asymmetric circles grid, rendered with known truth: circlepose against OpenCV, side by side.

    .venv/bin/python benchmarks/bench_asymmetric.py [--views N] [--max-tilt DEG] [--noise LEVELS]

The grid most OpenCV users print (``acircles_pattern.png``, 4 x 11, findCirclesGrid's
``CALIB_CB_ASYMMETRIC_GRID``; target ``{"grid": {"rows": 11, "cols": 4, "pitch": 40,
"radius": 7, "asymmetric": true}}``), rendered (`circlepose.simulate`, exact area
coverage, blur 0.7 px, white noise) through a distorted OpenCV-model camera in N
views whose tilts are spread up to ``--max-tilt`` degrees, in all turns. OpenCV:
findCirclesGrid + calibrateCamera on the views it finds the grid in. circlepose:
`calibration.multiview.calibrate_images` (its own grid finder, grey-level ellipse
centres, the bundle that predicts each dot's image as the projected circle). Prints
the views used, the RMS (OpenCV's definition), each intrinsic's error from the
truth (and, for circlepose, in its reported standard deviations), and the time.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
from circlepose.calibration.multiview import calibrate_images  # noqa: E402
from circlepose.simulate import render  # noqa: E402
from circlepose.target import target_from_dict  # noqa: E402

ROWS, COLS, PITCH, RADIUS = 11, 4, 40.0, 7.0
K_TRUE = np.array([[620.0, 0, 318.0], [0, 618.0, 243.0], [0, 0, 1]])
DIST_TRUE = np.array([-0.12, 0.05, 0.001, -0.0008, 0.0])
NAMES = (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2)))


def views(n, max_tilt_deg, noise, rng):
    """``n`` rendered views: tilt axis and turn at random, tilts spread evenly up to ``max_tilt_deg``."""
    centre = [(2 * (COLS - 1) + 1) * PITCH / 4, (ROWS - 1) * PITCH / 4, 0.0]
    grid = {"grid": {"rows": ROWS, "cols": COLS, "pitch": PITCH, "radius": RADIUS, "asymmetric": True}}
    out = []
    for k in range(n):
        tilt = np.radians(max_tilt_deg) * (k + 0.5) / n
        axis = rng.uniform(0, 2 * np.pi)
        R = cv2.Rodrigues(np.array([np.cos(axis), np.sin(axis), 0.0]) * tilt)[0] @ \
            cv2.Rodrigues(np.array([0, 0, rng.uniform(-np.pi, np.pi)]))[0]
        T = np.array([rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(520, 640)]) - R @ centre
        cam = {"model": "opencv", "width": 640, "height": 480, "K": K_TRUE.tolist(), "dist": DIST_TRUE.tolist(),
               "R": R.tolist(), "T": T.tolist()}
        out.append(render({"camera": cam, "target": grid, "supersample": 4, "noise": noise, "seed": k})[0])
    return out, target_from_dict(grid)


def opencv(images):
    objp = np.array([[(2 * j + i % 2) * PITCH / 2, i * PITCH / 2, 0] for i in range(ROWS) for j in range(COLS)],
                    np.float32)
    t = time.perf_counter()
    found = [cv2.findCirclesGrid(im, (COLS, ROWS), flags=cv2.CALIB_CB_ASYMMETRIC_GRID) for im in images]
    pts = [c for ok, c in found if ok]
    rms, K, d, _, _ = cv2.calibrateCamera([objp] * len(pts), pts, (640, 480), None, None)
    return rms, K, d.ravel(), len(pts), time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--max-tilt", type=float, default=60.0)
    ap.add_argument("--noise", type=float, default=1.5)
    args = ap.parse_args()
    images, target = views(args.views, args.max_tilt, args.noise, np.random.default_rng(11))
    print(f"{args.views} rendered views of OpenCV's 4 x 11 asymmetric grid, tilts to {args.max_tilt:g} degrees, "
          f"noise {args.noise:g}; truth fx {K_TRUE[0, 0]:g} fy {K_TRUE[1, 1]:g} cx {K_TRUE[0, 2]:g} "
          f"cy {K_TRUE[1, 2]:g} k1 {DIST_TRUE[0]:g}")
    print(f"{'method':<11} {'views':>5} {'rms px':>8} " + " ".join(f"{'d' + n:>9}" for n, _ in NAMES) +
          f" {'dk1':>9} {'s':>6}")
    rms, K, d, n, t = opencv(images)
    print(f"{'opencv':<11} {n:>5} {rms:>8.4f} " + " ".join(f"{K[ij] - K_TRUE[ij]:>+9.3f}" for _, ij in NAMES) +
          f" {d[0] - DIST_TRUE[0]:>+9.5f} {t:>6.1f}")
    t = time.perf_counter()
    cal = calibrate_images(images, target, handedness="back")
    t = time.perf_counter() - t
    K, d = cal.camera.K, np.asarray(cal.camera.dist)
    print(f"{'circlepose':<11} {len(cal.used):>5} {cal.rms_px:>8.4f} " +
          " ".join(f"{K[ij] - K_TRUE[ij]:>+9.3f}" for _, ij in NAMES) + f" {d[0] - DIST_TRUE[0]:>+9.5f} {t:>6.1f}")
    print(f"{'  in std':<11} {'':>5} {'':>8} " +
          " ".join(f"{(K[ij] - K_TRUE[ij]) / cal.std[n]:>+9.2f}" for n, ij in NAMES))


if __name__ == "__main__":
    main()
