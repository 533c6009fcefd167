"""The ellipse fit on arcs against the KCR bound: centre RMS and bias over noisy trials.

    make bench        # or: .venv/bin/python benchmarks/bench_fit.py [--trials N]

A 30 x 20 px ellipse, 150 points on arcs of 90, 120 and 180 degrees starting at
three places, isotropic point noise of 0.1 and 0.2 px. The KCR bound is the
first-order covariance of the geometric fit, ``sigma^2 (J^T J)^-1``. The
last column is a reference for the maximum-likelihood estimate itself: each
trial's lower minimum of the fit and of a fit started at the true ellipse
(not an estimator: it knows the truth), which shows how much of the excess
over the bound is the estimate's own, not the search's. The column before it,
the worst 1% of trials' share of the centre's mean squared error, shows where
the excess lies: errors with the bound's Gaussian spread would give 5.6% (as
round as a circle: the chi-square tail of two degrees of freedom past its 99th
percentile) to 8.5% (all along one direction, as a short arc's centre nearly
is: one degree of freedom), and the 180-degree arcs give 7.5-9%. On 90-degree
arcs at 0.2 px it is 20-25% (1000 trials): a few fits run to far larger
ellipses, which such an arc's curvature barely rules out, and the RMS over
1000 trials moves by up to a fifth of the bound with the noise's seed (1.17
and 1.37 at the 45-degree start).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
from circlepose.fit import _residuals_jacobian, fit_ellipse  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000)
    args = ap.parse_args()
    a, b, th, n = 30.0, 20.0, 0.3, 150
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    print(f"{'arc deg':>7} {'noise px':>8} {'start deg':>9} {'rms / KCR':>10} {'bias / KCR':>11} {'worst 1%':>9}"
          f" {'ML ref / KCR':>13}")
    for arc in (90, 120, 180):
        for sigma in (0.1, 0.2):
            rng = np.random.default_rng(arc + int(100 * sigma))
            for t0 in (0.0, 45.0, 90.0):
                t = np.radians(np.linspace(t0, t0 + arc, n))
                truth = np.stack([a * np.cos(t), b * np.sin(t)], axis=1) @ R.T + [100, 50]
                _, J = _residuals_jacobian(truth, np.array([100, 50, a, b, th]))
                cov = sigma**2 * np.linalg.inv(J.T @ J)
                kcr = np.sqrt(cov[0, 0] + cov[1, 1])
                err, ref = [], []
                for _ in range(args.trials):
                    p = truth + rng.normal(0, sigma, truth.shape)
                    fits = [fit_ellipse(p), fit_ellipse(p, initial=[100, 50, a, b, th])]
                    err.append(fits[0].center - [100, 50])
                    ref.append(min(fits, key=lambda f: np.sum(_residuals_jacobian(p, f.params)[0] ** 2)).center
                               - [100, 50])
                err, ref = np.array(err), np.array(ref)
                rms, rms_ref = (np.sqrt(np.mean(np.sum(e**2, axis=1))) for e in (err, ref))
                sq = np.sort(np.sum(err**2, axis=1))
                worst = sq[len(sq) - max(len(sq) // 100, 1):].sum() / sq.sum()
                print(f"{arc:>7} {sigma:>8.1f} {t0:>9.0f} {rms / kcr:>10.3f} {np.linalg.norm(err.mean(axis=0)) / kcr:>11.3f}"
                      f" {worst:>9.1%} {rms_ref / kcr:>13.3f}")


if __name__ == "__main__":
    main()
