"""Why each dot's normal on the rct photographs scatters by 4 degrees: what their pixels hold at the edges.

    .venv/bin/python benchmarks/bench_edge_noise.py

A single dot's normal rests on its ellipse's shape, which its edge pixels
fix. The grey-level fit (`refine`) models each pixel near the edge as a
blurred step plus white noise. This measures how far the rct photographs
(../shared/data/rct-10x10/) are from that, dot by dot, from the fit's own
residuals:
- their RMS by distance from the fitted edge, in blur sigmas, relative to
  the dot's contrast: flat (3-5 sigmas outside) and at the edge (within 1.5);
- the share of the edge residuals' variance that a profile of (distance,
  edge direction) explains, less what as many bins explain by chance: a
  profile the model misses (an unmodelled PSF, sharpening, a box pixel)
  would show here and could be modelled; random errors cannot;
- the edge RMS in each colour channel, before the conversion to grey;
- the same on a rendered replica of each photograph (its calibrated camera
  and pose, white noise at the photograph's flat level), where the model holds.

What it shows (see the closing lines): on the photographs the edge residuals
are several times the flat noise, no smaller in any one channel, and a profile
explains almost none of them; on the replica they equal the flat noise. The
per-dot normals follow the edge's noise, not the flat's: benchmarks/bench_calibration.py's
last tables give 4.2 degrees on the photographs, and 0.5 and 1.5 degrees on the
replica at white noise 3 and 10 levels.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from circlepose.calibration.multiview import calibrate_images  # noqa: E402
from circlepose.ellipses import find_ellipses  # noqa: E402
from circlepose.fit import _residuals_jacobian  # noqa: E402
from circlepose.refine import (BAND_SIGMAS, _band_box, _image_band, _reaching, clip_levels,  # noqa: E402
                               grey_solve, neighbour_reach)
from circlepose.simulate import render  # noqa: E402
from circlepose.target import load_target  # noqa: E402
from tests.shared_data import find_shared  # noqa: E402

DATA = find_shared("rct-10x10/images")
TARGET = Path(__file__).resolve().parents[1] / "examples" / "rct-10x10-target.json"
EDGE, FLAT = 1.5, (3.0, 5.0)  # blur sigmas from the edge: "at the edge", "flat"
D_BIN, DIRECTIONS = 0.25, 12  # the profile's bins: sigmas of distance, edge directions round the circle


def residuals(img, found):
    """Each small dot's grey-level fit again, as the image stage makes it (`refine.grey_fit_image`), with its
    pixels: rows ``(distance / sigma, residual / contrast, edge direction rad, residual levels)`` per dot."""
    good = [f for f in found if "error" not in f and "warning" not in f and f["grey_rms"] is not None]
    a = np.array([f["semi_axes"][0] for f in good])
    good = [f for f, ai in zip(good, a) if ai < 1.4 * np.median(a)]  # (not the big origin dot)
    q_all = np.array([[*f["center"], *f["semi_axes"], math.radians(f["angle_deg"])] for f in good])
    lo, hi = clip_levels(img)
    light = img.astype(np.float32)
    rows = []
    for k, f in enumerate(good):
        q5 = q_all[k]
        box, half, s0, status = _band_box(q5, *img.shape, f["blur_px"], BAND_SIGMAS)
        others = _reaching(np.delete(q_all, k, axis=0), q5, half, s0)
        px, py, vals = _image_band(light, box, q5, half, others, neighbour_reach(s0))
        outside, inside = np.percentile(vals, 95), np.percentile(vals, 5)  # (dark dots)
        q0 = np.array([*q5, outside, inside - outside, s0])
        q, _, r, status = grey_solve(px, py, vals, q0, lo, hi, half)
        if status:
            continue
        d, J = _residuals_jacobian(np.c_[px, py], q[:5])
        normal = np.arctan2(-J[:, 1], -J[:, 0])  # dd/d(xc, yc) = -n
        rows.append(np.c_[d / q[7], r / abs(q[6]), normal, r])
    return rows


def figures(rows):
    """``(dots, flat RMS levels, edge RMS levels, edge RMS / contrast, the profile's share)``."""
    A = np.concatenate(rows)
    flat = (A[:, 0] > FLAT[0]) & (A[:, 0] < FLAT[1])
    edge = np.abs(A[:, 0]) < EDGE
    e = A[edge]
    key = (np.floor(e[:, 0] / D_BIN) * DIRECTIONS + np.floor((e[:, 2] + math.pi) / (2 * math.pi) * DIRECTIONS))
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    means = np.bincount(inverse, e[:, 1]) / counts
    share = 1 - np.var(e[:, 1] - means[inverse]) / np.var(e[:, 1]) - len(counts) / len(e)
    rms = lambda x: math.sqrt(np.mean(x ** 2))  # noqa: E731
    return len(rows), rms(A[flat, 3]), rms(e[:, 3]), rms(e[:, 1]), share


def main():
    if not DATA.exists():
        print(f"(data not found at {DATA})")
        return
    colour = [cv2.imread(str(DATA / f"{k}.png")) for k in range(15)]
    grey = [cv2.cvtColor(c, cv2.COLOR_BGR2GRAY) for c in colour]
    cal = calibrate_images(grey, load_target(TARGET))
    target = json.loads(TARGET.read_text())
    print("grey-level fit residuals of each photograph's small dots (levels of 255; edge: within "
          f"{EDGE:g} blur sigmas, flat: {FLAT[0]:g}-{FLAT[1]:g} outside; profile: share of the edge variance "
          "a (distance, direction) profile explains, less chance)")
    print(f"{'photo':>5} {'dots':>5} {'flat':>6} {'edge':>6} {'edge/C':>7} {'profile':>8} {'B':>6} {'G':>6} {'R':>6}"
          f" {'replica flat':>12} {'edge':>6} {'profile':>8}")
    totals = []
    for k, pose in zip(cal.used, cal.poses):
        found = find_ellipses(grey[k], polarity="dark")
        n, flat, edge, rel, share = figures(residuals(grey[k], found))
        channels = [figures(residuals(colour[k][..., c], found))[2] for c in range(3)]
        R = cv2.Rodrigues(np.array(pose["rvec"]))[0]
        cam = {**cal.camera.to_dict(), "R": R.tolist(), "T": np.ravel(pose["tvec"]).tolist()}
        blur = np.median([f["blur_px"] for f in found if f.get("blur_px")])
        rendered = render({"camera": cam, "target": target, "polarity": "dark", "background": 250,
                           "foreground": 13, "blur_px": math.sqrt(max(blur ** 2 - 1 / 12, 0.01)), "noise": flat,
                           "seed": k, "psf_oversample": 2, "supersample": 8})[0]
        _, r_flat, r_edge, _, r_share = figures(residuals(rendered, find_ellipses(rendered, polarity="dark")))
        totals.append((edge / flat, r_edge / r_flat, share, r_share))
        print(f"{k:>5} {n:>5} {flat:>6.2f} {edge:>6.2f} {rel:>7.3f} {share:>8.3f} {channels[0]:>6.2f} "
              f"{channels[1]:>6.2f} {channels[2]:>6.2f} {r_flat:>12.2f} {r_edge:>6.2f} {r_share:>8.3f}")
    t = np.median(totals, axis=0)
    print(f"\nmedian over the photographs: edge RMS / flat RMS {t[0]:.1f} (replica {t[1]:.2f}); the profile explains "
          f"{100 * t[2]:.1f}% of the edge variance (replica {100 * t[3]:.1f}%).")


if __name__ == "__main__":
    main()
