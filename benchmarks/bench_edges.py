"""Edge points on rendered circles: systematic bias and scatter, against the information bound.

    make bench        # or: .venv/bin/python benchmarks/bench_edges.py

Head-on circles of 4-40 px radius through a distortion-free camera (the image
is an exact circle), PSF sigma 0.7 px, contrast 170, noise sigma 1. Each
edge point's error is its distance to the true centre minus the true
radius, after the detector's own bias correction. The bound is the
Cramer-Rao bound of a blurred step's position from one pixel's length of
edge, ``sigma_n sqrt(2 sqrt(pi) s) / C`` with ``s`` the total blur (PSF,
pixel and the gradient filter's sigma are not in it: that one is the
detector's choice); a detector that smooths along the edge can beat it per
point at the price of correlated points.
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
from circlepose.detect import detect_blobs  # noqa: E402
from circlepose.edges import curvature_correction, gradient_edges, moment_arc_correction, moment_edges  # noqa: E402
from circlepose.fit import fit_ellipse  # noqa: E402
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from tests.scenes import head_on_circle  # noqa: E402


def main():
    C, sigma_n, psf = 170.0, 1.0, 0.7
    s_total = np.sqrt(psf**2 + 1 / 12)
    bound = sigma_n * np.sqrt(2 * np.sqrt(np.pi) * s_total) / C
    print(f"bound per point (one pixel of edge): {bound:.4f} px")
    print(f"{'radius px':>9} {'detector':<10} {'points':>7} {'bias px':>9} {'scatter px':>11} {'scatter/bound':>14}")
    for radius_px in (4, 8, 15, 25, 40):
        rng = np.random.default_rng(radius_px)
        errs = {"gradient": [], "moment": []}
        for trial in range(6):
            cu, cv = 80 + rng.uniform(-0.5, 0.5), 60 + rng.uniform(-0.5, 0.5)
            img, truth = head_on_circle(radius_px, (cu, cv), "dark", 200, 200 - C, blur=psf, noise=sigma_n, seed=trial)
            img = img.astype(np.float32)
            (cand,) = detect_blobs(img)
            v0, v1, u0, u1 = cand.roi
            e = gradient_edges(img[v0:v1, u0:u1], cand.label_mask, cand.polarity)
            pts = e.points + [u0, v0]
            fit = fit_ellipse(pts)
            pts = curvature_correction(pts, fit, e.sigma_px)
            r_true = truth["circles"][0]["ellipse_px"]["semi_axes"][0]
            errs["gradient"].append(np.hypot(pts[:, 0] - cu, pts[:, 1] - cv) - r_true)
            at = np.unique(np.rint(e.points).astype(int), axis=0)
            m = moment_edges(img[v0:v1, u0:u1], at)
            mp = m.points + [u0, v0]
            mp = moment_arc_correction(mp, fit_ellipse(mp), at + [u0, v0])
            errs["moment"].append(np.hypot(mp[:, 0] - cu, mp[:, 1] - cv) - r_true)
        for name, e_list in errs.items():
            e_all = np.concatenate(e_list)
            print(f"{radius_px:>9} {name:<10} {len(e_all):>7} {e_all.mean():>9.4f} {e_all.std():>11.4f} "
                  f"{e_all.std() / bound:>14.2f}")


if __name__ == "__main__":
    main()
