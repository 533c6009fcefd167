"""Calibration from real photographs of a circle grid: circlepose against OpenCV, side by side.

    make bench        # or: .venv/bin/python benchmarks/bench_calibration.py

rct-10x10 (../shared/data/rct-10x10/, 15 webcam photographs of a 10 x 10 dot
grid). OpenCV: findCirclesGrid (symmetric grid) + calibrateCamera, on every
photograph it finds a grid in and on the photographs circlepose uses.
circlepose: its grid finder, subpixel grey-level ellipse centres and the
bias-corrected bundle adjustment (`calibration.multiview`). Prints the
intrinsics, the RMS (OpenCV's definition) and the images and dots used.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
from circlepose.calibration.multiview import calibrate_images  # noqa: E402
from circlepose.target import load_target  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "rct-10x10" / "images"
TARGET = Path(__file__).resolve().parents[1] / "examples" / "rct-10x10-target.json"


def opencv(images):
    obj = np.zeros((100, 3), np.float32)
    obj[:, :2] = np.stack(np.divmod(np.arange(100), 10)[::-1], axis=1) * 25.4
    op, ip, used = [], [], []
    for k, img in enumerate(images):
        ok, c = cv2.findCirclesGrid(img, (10, 10), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
        if ok:
            op.append(obj)
            ip.append(c)
            used.append(k)
    rms, K, d, _, _ = cv2.calibrateCamera(op, ip, images[0].shape[::-1], None, None)
    return rms, K, d.ravel(), used


def row(name, rms, K, d, n_img, n_dots, t):
    print(f"{name:<34} {rms:>8.4f} {K[0, 0]:>8.2f} {K[1, 1]:>8.2f} {K[0, 2]:>7.2f} {K[1, 2]:>7.2f} "
          f"{d[0]:>8.4f} {d[1]:>8.4f} {n_img:>4} {n_dots:>5} {t:>7.2f}")


def main():
    if not DATA.exists():
        print(f"(data not found at {DATA})")
        return
    images = [cv2.imread(str(DATA / f"{k}.png"), cv2.IMREAD_GRAYSCALE) for k in range(15)]
    print(f"{'method':<34} {'rms px':>8} {'fx':>8} {'fy':>8} {'cx':>7} {'cy':>7} {'k1':>8} {'k2':>8} {'imgs':>4} "
          f"{'dots':>5} {'s':>7}")
    t = time.perf_counter()
    rms, K, d, used = opencv(images)
    row("OpenCV findCirclesGrid+calibrate", rms, K, d, len(used), 100 * len(used), time.perf_counter() - t)
    t = time.perf_counter()
    cal = calibrate_images(images, load_target(TARGET))
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    rms2, K2, d2, used2 = opencv([images[k] for k in cal.used])
    row("OpenCV, circlepose's images", rms2, K2, d2, len(used2), 100 * len(used2), time.perf_counter() - t)
    row("circlepose calibrate images", cal.rms_px, cal.camera.K, cal.camera.dist, len(cal.used), cal.n_dots, t_ours)
    print(f"skipped by circlepose: {cal.skipped}")


if __name__ == "__main__":
    main()
