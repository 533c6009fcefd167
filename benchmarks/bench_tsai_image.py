"""Tsai's calibration from one image (the seed's procedure) on the laparoscope's real images, beside OpenCV.

    make bench        # or: .venv/bin/python benchmarks/bench_tsai_image.py

niftycal-laparoscope (../shared/data/niftycal-laparoscope/, 1920 x 540
interlaced: dy = 2 dx): a flat plate (coplanar/) and a folded card
(noncoplanar/, the file's fold at 90 degrees), each seen by both cameras of
a stereo laparoscope. circlepose: `calibrate_tsai_image` (its dots, its
labelling, the ellipse-centre correction), on the folded card with the
file's fold and with the plates' poses fitted (``fit_plates``). OpenCV:
``calibrateCamera`` on the same bias-corrected centres and ids, one view,
started from circlepose's camera; on the folded card with the file's 3-D
points, and with each plate as a view of its own (the fold free, as
``fit_plates``). Both with one radial term (Tsai's) and OpenCV's with five.
Prints the RMS (OpenCV's definition), fx, fy, cx, cy and the dots used, then
the folded card's fitted fold in both images (the same card: the two should
agree).
"""

from __future__ import annotations

import os
import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from circlepose.calibration.from_image import calibrate_tsai_image  # noqa: E402
from circlepose.calibration.tsai import Sensor  # noqa: E402
from circlepose.target import target_from_dict  # noqa: E402
from tests.shared_data import find_shared  # noqa: E402

DATA = find_shared("niftycal-laparoscope")
SENSOR = Sensor(width=1920, height=540, dx=0.003, dy=0.006, Ncx=1920, Nfx=1920)
ONE_TERM = cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST


def target(kind):
    m = np.loadtxt(DATA / kind / ("model.txt" if kind == "coplanar" else "model-1.txt"))
    normal = (lambda i: [0, 0, 1]) if kind == "coplanar" else (lambda i: [0, 0, 1] if i < 70 else [1, 0, 0])
    return m, target_from_dict({"circles": [{"id": int(i), "center": [x, y, z], "radius": 1.0, "normal": normal(i)}
                                            for i, x, y, z in m]})


def intrinsics(cam):
    """A Tsai camera's pinhole matrix: fx = f sx / dx', fy = f / dy."""
    dpx = SENSOR.dx * SENSOR.Ncx / SENSOR.Nfx
    return np.array([[cam.f * cam.sx / dpx, 0, cam.Cx], [0, cam.f / SENSOR.dy, cam.Cy], [0, 0, 1.0]])


def opencv(views, K0, flags):
    obj = [np.asarray(o, np.float32) for o, _ in views]
    img = [np.asarray(p, np.float32) for _, p in views]
    rms, K, *_ = cv2.calibrateCamera(obj, img, (SENSOR.width, SENSOR.height), K0.copy(), None,
                                     flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS)
    return rms, K


def row(case, method, rms, K, n):
    print(f"{case:<18} {method:<34} {rms:>7.3f} {K[0, 0]:>8.1f} {K[1, 1]:>8.1f} {K[0, 2]:>7.1f} {K[1, 2]:>6.1f} {n:>5}")


def plate_views(world, pixels, ids):
    """Each plate of the folded card in its own 2-D coordinates (z = 0): plate A (z = 0) as (x, y), plate B
    (x = 40) as (z, y)."""
    a, b = ids < 70, ids >= 70
    return [(np.c_[world[a, :2], np.zeros(a.sum())], pixels[a]),
            (np.c_[world[b, 2], world[b, 1], np.zeros(b.sum())], pixels[b])]


def main():
    print(f"{'image':<18} {'method':<34} {'rms px':>7} {'fx':>8} {'fy':>8} {'cx':>7} {'cy':>6} {'dots':>5}")
    folds = {}
    for kind in ("coplanar", "noncoplanar"):
        m, tgt = target(kind)
        for side in ("left", "right"):
            case = f"{kind}/{side}"
            img = cv2.imread(str(DATA / kind / f"{side}.png"), cv2.IMREAD_GRAYSCALE)
            res = calibrate_tsai_image(img, tgt, SENSOR)
            world = m[:, 1:][np.searchsorted(m[:, 0], res.ids)]
            K0 = intrinsics(res.calibration.camera)
            n = len(res.ids)
            row(case, "circlepose Tsai" + (", the file's fold" if kind != "coplanar" else ""),
                res.calibration.rms_px, K0, n)
            if kind == "noncoplanar":
                fit = calibrate_tsai_image(img, tgt, SENSOR, fit_plates=True)
                row(case, "circlepose Tsai, plates fitted", fit.calibration.rms_px,
                    intrinsics(fit.calibration.camera), n)
                (pose,) = fit.plates
                folds[side] = pose
            for flags, name in ((ONE_TERM, "1 term"), (0, "5 terms")):
                rms, K = opencv([(world, res.pixels)], K0, flags)
                row(case, f"opencv, {name}" + (", the file's fold" if kind != "coplanar" else ""), rms, K, n)
                if kind == "noncoplanar":
                    rms, K = opencv(plate_views(world, res.pixels, res.ids), K0, flags)
                    row(case, f"opencv, {name}, plates as views", rms, K, n)
    print("\nthe folded card's plate B, fitted: the angle between the plates' normals (the file's: 90), its rotation "
          "about its centre (degrees) and translation (mm), +- 1 std")
    for side, p in folds.items():
        rv, rs = np.degrees(p.rotvec), np.degrees(p.rotvec_std)
        print(f"{side:<6} normals {p.to_dict()['angle_to_reference_deg']:6.2f} apart; turn {np.linalg.norm(rv):5.1f}, "
              "rotvec " + " ".join(f"{a:6.2f} +- {s:4.2f}" for a, s in zip(rv, rs))
              + "; t " + " ".join(f"{a:6.2f} +- {s:4.2f}" for a, s in zip(p.translation, p.translation_std)))


if __name__ == "__main__":
    main()
