"""The grey-level fit on small and oblique dots: the exact blurred ellipse against the local model.

    make bench        # or: .venv/bin/python benchmarks/bench_small_dots.py

Single dots rendered head-on to 75 degrees oblique (exact area coverage,
Gaussian PSF of 0.8, 1.2 and 1.6 px, 16 bits so that no rounding shows, no
noise), 3.5 to 10 px in radius, at three subpixel positions. For each, the
largest semi-axis error (px) and the error of the tilt read from the axes,
``acos(b / a)`` (degrees), of:
- local: the grey-level model whose edge is shifted by ``s^2 / (2 rho)``
  (`refine._grey_eval`, first-order in ``s / rho``), fitted to convergence;
- default: `find_ellipses`, which goes on with the exact model
  (`refine._grey_eval_exact`) where `refine.needs_exact` says so (marked *).
Then, on one small oblique dot with noise, whether ``center_std_px`` is
honest (RMS of error / std: 1 if so), and the time of one model evaluation
of each kind on its band. Last, the edge fit (``refine="none"``, also what a
record falls back to where the grey-level fit fails) over 200 random dots,
3-30 px in radius, 0-75 degrees oblique, PSF 0.5-1.8 px, half of them with
noise: the largest semi-axis error's mean, 90th percentile and maximum, and
on the noisy dot above its semi-axes' bias and the honesty of its
``center_std_px``.
"""

from __future__ import annotations

import math
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from circlepose.ellipses import find_ellipses  # noqa: E402
from circlepose.refine import (BAND_SIGMAS, _grey_eval, _grey_eval_exact, _grey_lm, grey_band,  # noqa: E402
                               needs_exact)
from tests.scenes import oblique_dot as dot  # noqa: E402

BACKGROUND, FOREGROUND = 200 * 256.0, 30 * 256.0  # `tests.scenes.oblique_dot`'s levels


def local_fit(img, rec):
    """The local model fitted to convergence on the default's band, from its ellipse."""
    q5 = np.array([*rec["center"], *rec["semi_axes"], math.radians(rec["angle_deg"])])
    px, py, vals, q0, half, _ = grey_band(img.astype(np.float32), q5, FOREGROUND, BACKGROUND, rec["blur_px"],
                                          BAND_SIGMAS, np.zeros((0, 5)))
    q = _grey_lm(px, py, vals, q0, 100, 0.0, 65535.0, half)[0]
    return np.array([q[0], q[1], max(q[2], q[3]), min(q[2], q[3])]), (px, py, vals, q)


def tilt_deg(axes):
    return math.degrees(math.acos(min(axes[1] / axes[0], 1.0)))


def main():
    offsets = ((0.0, 0.0), (0.5, 0.25), (0.3, 0.7))
    radii, tilts = (3.5, 4.5, 6.0, 10.0), (0.0, 30.0, 45.0, 60.0, 75.0)  # (head-on, acos(b / a) is ill-conditioned)
    worst = {"local": [0.0, 0.0], "default": [0.0, 0.0]}
    for blur in (0.8, 1.2, 1.6):
        s = math.hypot(blur, 12 ** -0.5)
        print(f"\nPSF {blur} px (model blur s = {s:.2f} px): largest semi-axis error px / tilt error deg, "
              "local -> default (* exact)")
        print(f"{'tilt':>5} " + " ".join(f"{'r = ' + str(r) + ' px':>30}" for r in radii))
        for tilt in tilts:
            cells = []
            for radius in radii:
                errs = {"local": [0.0, 0.0], "default": [0.0, 0.0]}
                exact = found = False
                for off in offsets:
                    img, true = dot(radius, tilt, blur, off)
                    recs = [f for f in find_ellipses(img) if "error" not in f]
                    if len(recs) != 1:  # (a minor semi-axis of a pixel or less: under the detection's least area)
                        continue
                    rec, found = recs[0], True
                    got = {"default": np.array([*rec["center"], *rec["semi_axes"]]), "local": local_fit(img, rec)[0]}
                    exact |= bool(needs_exact(np.array([*got["default"][:4], 0, 0, 0, s]), 400))
                    for k, g in got.items():
                        errs[k][0] = max(errs[k][0], np.max(np.abs(g[2:4] - true[2:4])))
                        errs[k][1] = max(errs[k][1], abs(tilt_deg(g[2:4]) - tilt_deg(true[2:4])))
                for k in worst:  # (the tilt's only where oblique: head-on, acos(b / a) is ill-conditioned)
                    worst[k] = [max(worst[k][0], errs[k][0]), max(worst[k][1], errs[k][1] if tilt else 0.0)]
                cells.append(f"{errs['local'][0]:.3f}/{errs['local'][1]:.2f} -> {errs['default'][0]:.3f}/"
                             f"{errs['default'][1]:.2f}{'*' if exact else ' '}" if found else "not found ")
            print(f"{tilt:>5.0f} " + " ".join(f"{c:>30}" for c in cells))
    print(f"\nworst over all (the tilt's where oblique): local {worst['local'][0]:.3f} px / {worst['local'][1]:.2f} deg, "
          f"default {worst['default'][0]:.3f} px / {worst['default'][1]:.2f} deg")
    honesty_and_time()
    edge_fit_sweep()


def edge_fit_sweep():
    """`find_ellipses(refine="none")` on random dots (`ellipses._refit_shifted`: on those under a few blurs
    across, `detector_fit`)."""
    rng = np.random.default_rng(7)
    errs = {0: [], 1: []}
    for k in range(200):
        radius, tilt, blur = rng.uniform(3, 30), rng.uniform(0, 75), rng.uniform(0.5, 1.8)
        img, true = dot(radius, tilt, blur, tuple(rng.uniform(0, 1, 2)), noise=256.0 * (k % 2), seed=k)
        recs = [f for f in find_ellipses(img, refine="none") if "error" not in f]
        if len(recs) == 1:
            errs[k % 2].append(np.abs(np.array(recs[0]["semi_axes"]) - true[2:4]).max())
    print("\nedge fit (refine=\"none\"), 200 random dots 3-30 px, 0-75 degrees, PSF 0.5-1.8 px: largest semi-axis "
          "error px")
    for noisy, e in errs.items():
        e = np.array(e)
        print(f"{'noise 1/170 of the contrast' if noisy else 'noise-free':<28} {len(e):>4} dots  mean {e.mean():.4f}  "
              f"90% {np.percentile(e, 90):.4f}  max {e.max():.4f}")
    print(f"noisy 4.5 px dot as above, edge fit: {noisy_dot(refine='none')}")


# The RMS of error / std over n renders has a standard error of 1 / sqrt(2 n): 4% here (60 renders, 9%, read
# 1.16 / 1.19 on this dot where 300 read 1.01 / 1.06).
NOISY_RENDERS = 300


def noisy_dot(**kw):
    """A 4.5 px dot 60 degrees oblique, PSF 1.2 px, noise 1 grey level at contrast 170 (in 8-bit units),
    `NOISY_RENDERS` renders through `find_ellipses(**kw)`: its semi-axes' bias and the honesty of its
    ``center_std_px``."""
    z, errs = [], []
    for k in range(NOISY_RENDERS):
        img, true = dot(4.5, 60.0, 1.2, ((k * 0.137) % 1.0, (k * 0.291) % 1.0), noise=256.0, seed=k)
        (rec,) = [f for f in find_ellipses(img, **kw) if "error" not in f]
        z.append((np.array(rec["center"]) - true[:2]) / np.array(rec["center_std_px"]))
        errs.append(np.array(rec["semi_axes"]) - true[2:4])
    z, errs = np.array(z), np.array(errs)
    return (f"semi-axes bias {errs.mean(axis=0).round(4).tolist()} px (std {errs.std(axis=0).round(4).tolist()}); "
            f"centre error / center_std_px RMS {np.sqrt(np.mean(z ** 2, axis=0)).round(2).tolist()} "
            f"(+- {1 / math.sqrt(2 * len(z)):.2f})")


def honesty_and_time():
    """`noisy_dot`'s grey-level fit, and the time of one model evaluation of each kind on its band."""
    print(f"\nnoisy 4.5 px dot, 60 degrees, PSF 1.2 px, noise 1/170 of the contrast, {NOISY_RENDERS} renders: "
          f"{noisy_dot()}")
    img, _ = dot(4.5, 60.0, 1.2, (0.3, 0.7))
    (rec,) = [f for f in find_ellipses(img) if "error" not in f]
    _, (px, py, vals, q) = local_fit(img, rec)
    n = len(px)
    r, J, fc, fs = np.empty(n), np.empty((8, n)), np.empty(n), np.empty(n)
    t = {}
    for name, f in (("local", lambda: _grey_eval(px, py, vals, q, fc, fs, True, r, J, fc, fs, 0.0, 65535.0)),
                    ("exact", lambda: _grey_eval_exact(px, py, vals, q, r, J, 0.0, 65535.0))):
        f()
        best = math.inf
        for _ in range(200):
            t0 = time.perf_counter()
            f()
            best = min(best, time.perf_counter() - t0)
        t[name] = best
    print(f"one model evaluation on its {n} pixels: local {1e6 * t['local']:.1f} us, exact {1e6 * t['exact']:.1f} us "
          f"({t['exact'] / t['local']:.1f}x)")


if __name__ == "__main__":
    main()
