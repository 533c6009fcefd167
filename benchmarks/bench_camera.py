"""Undistortion of 10^6 points (both models) and a 300-point Tsai calibration.

    make bench        # or: .venv/bin/python benchmarks/bench_camera.py

Reports the median of repeats and the round-trip error, and for the
calibration the real reference set's result (`../shared/data/`).
"""

from __future__ import annotations

import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from circlepose.calibration.tsai import Sensor, calibrate_tsai, read_willson_points  # noqa: E402
from circlepose.camera import OpenCVCamera, TsaiCamera  # noqa: E402
from tests.shared_data import find_shared  # noqa: E402


def median_time(fn, repeats=5):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main():
    rng = np.random.default_rng(0)
    uv = rng.uniform([-0.5, -0.5], [639.5, 479.5], (10**6, 2))
    tsai = TsaiCamera(width=640, height=480, f=25.0, kappa1=4e-4, sx=1.02, Cx=321.3, Cy=238.7, dx=0.017255,
                      dy=0.013415, Ncx=510, Nfx=640)
    ocv = OpenCVCamera(K=[[600.0, 0, 320.0], [0, 610.0, 240.0], [0, 0, 1]], dist=[-0.3, 0.12, 0.001, -0.0005, -0.02])
    print(f"{'operation (10^6 points)':<44} {'median s':>9} {'M points/s':>11} {'max round trip px':>18}")
    for name, cam in (("tsai", tsai), ("opencv", ocv)):
        t_in, xy = median_time(lambda: cam.pixel_to_image(uv))
        t_out, back = median_time(lambda: cam.image_to_pixel(xy))
        err = np.abs(back - uv).max()
        print(f"{name + ' pixel -> undistorted image plane':<44} {t_in:>9.4f} {1e-6 * len(uv) / t_in:>11.2f} {err:>18.1e}")
        print(f"{name + ' image plane -> pixel':<44} {t_out:>9.4f} {1e-6 * len(uv) / t_out:>11.2f}")
    try:
        import cv2

        K, d = ocv.K, ocv.dist
        t_cv, und = median_time(lambda: cv2.undistortPoints(uv.reshape(-1, 1, 2), K, d).reshape(-1, 2))
        err = np.abs(ocv.image_to_pixel(und) - uv).max()
        print(f"{'OpenCV undistortPoints (for comparison)':<44} {t_cv:>9.4f} {1e-6 * len(uv) / t_cv:>11.2f} {err:>18.1e}")
    except ImportError:
        print("(OpenCV not installed: pip install opencv-python-headless to compare undistortPoints)")

    data = find_shared("tsai-noncoplanar-reference/data.txt")
    if data.exists():
        world, pixels = read_willson_points(data)
        sensor = Sensor(width=576, height=576, dx=0.023, dy=0.023, Ncx=576, Nfx=576, Cx=258.0, Cy=204.0)
        t, cal = median_time(lambda: calibrate_tsai(world, pixels, sensor), 7)
        c = cal.camera
        print(f"\nTsai non-coplanar calibration, {len(world)} points (Willson's reference set): median {t * 1e3:.1f} ms")
        print(f"  f = {c.f:.4f} mm, kappa1 = {c.kappa1:.4e} /mm^2, sx = {c.sx:.5f}, centre = ({c.Cx:.2f}, {c.Cy:.2f}) px, "
              f"rms = {cal.rms_px:.4f} px")
    else:
        print(f"(reference data not found at {data})")


if __name__ == "__main__":
    main()
