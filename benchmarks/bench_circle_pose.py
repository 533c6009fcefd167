"""Throughput and accuracy of circle_pose, side by side with numpy's batched eigh and pye3d.

    make bench                       # or: .venv/bin/python benchmarks/bench_circle_pose.py [--sizes ...]

Problems come from a seeded generator (random circles in front of the camera,
10% near head-on, 10% near grazing). Each method runs on the same conics, in
the same process, pinned to one thread; we report the median of repeats,
throughput in conics per second, the ratio to circlepose, and the worst
error against the ground truth (centre relative, normal absolute).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
from circlepose import circle_pose  # noqa: E402
from circlepose.forward import circle_conic  # noqa: E402
from circlepose.pose.cone import cone_matrix  # noqa: E402


def make_problems(n, seed=0):
    """Centres, normals and image-plane conics (f = 1, r = 1) of n random circles."""
    rng = np.random.default_rng(seed)
    field = np.radians(rng.uniform(0, 50, n))
    az = rng.uniform(0, 2 * np.pi, n)
    ray = np.stack([np.sin(field) * np.cos(az), np.sin(field) * np.sin(az), np.cos(field)], axis=1)
    center = ray * 10 ** rng.uniform(np.log10(5), 3, n)[:, None]
    tilt = np.radians(rng.uniform(0, 80, n))
    k = rng.random(n)
    tilt = np.where(k < 0.1, np.radians(10 ** rng.uniform(-8, -1, n)), tilt)
    tilt = np.where(k > 0.9, np.radians(89.9 - 10 ** rng.uniform(-3, 0.5, n)), tilt)
    perp = np.cross(ray, rng.normal(size=(n, 3)))
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    other = np.cross(ray, perp)
    normal = -ray * np.cos(tilt)[:, None] + other * np.sin(tilt)[:, None]
    return center, normal, circle_conic(center, normal, 1.0, 1.0)


def circle_pose_eigh(conics, focal, radius):
    """The same closed form with numpy's batched LAPACK eigh: the usual numpy approach."""
    Q = cone_matrix(conics, focal)
    Q = Q * np.sign(Q[:, 0, 0] + Q[:, 1, 1])[:, None, None]
    lam, V = np.linalg.eigh(Q)  # ascending: l3 < 0 < l2 <= l1
    l3, l2, l1 = lam[:, 0], lam[:, 1], lam[:, 2]
    e3, e1 = V[:, :, 0], V[:, :, 2]
    e3 = e3 * np.sign(e3[:, 2:3])
    g = l1 - l3
    nx = np.sqrt(np.maximum(l1 - l2, 0) / g)[:, None]
    nz = np.sqrt((l2 - l3) / g)[:, None]
    k = (radius / np.sqrt(-l1 * l3))[:, None]
    centers = np.stack([k * (l3[:, None] * s * nx * e1 + l1[:, None] * nz * e3) for s in (1, -1)], axis=1)
    normals = np.stack([-(s * nx * e1 + nz * e3) for s in (1, -1)], axis=1)
    return centers, normals


def pye3d_solver():
    try:
        from pye3d.geometry.primitives import Ellipse
        from pye3d.geometry.projections import unproject_ellipse
    except ImportError:
        return None
    from circlepose.conics import conic_to_ellipse

    def run(conics, focal, radius):
        e = conic_to_ellipse(conics)
        out = []
        for c, (a, b), t in zip(e.center, e.semi_axes, np.radians(e.angle_deg)):
            out.append(unproject_ellipse(Ellipse(c, b, a, t), focal, radius))
        return out

    return run


def worst_errors(center, normal, centers, normals):
    dn = np.stack([np.linalg.norm(normals[:, k] - normal, axis=1) for k in range(2)], axis=1)
    k = np.argmin(dn, axis=1)
    rows = np.arange(len(center))
    c_err = np.linalg.norm(centers[rows, k] - center, axis=1) / np.linalg.norm(center, axis=1)
    return float(np.max(dn[rows, k])), float(np.max(c_err)), float(np.median(c_err))


def timeit(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10**3, 10**4, 10**5, 10**6])
    ap.add_argument("--pye3d-max", type=int, default=10**4, help="largest batch given to the per-conic pye3d")
    args = ap.parse_args()
    circle_pose(make_problems(10)[2], 1.0, 1.0)  # compile (or load the cache) outside the timings
    pye3d = pye3d_solver()
    print(f"{'N':>8} {'method':<26} {'median s':>10} {'conics/s':>12} {'vs circlepose':>14} "
          f"{'max |dn|':>10} {'max dc/c':>10} {'med dc/c':>10}")
    for n in args.sizes:
        center, normal, conics = make_problems(n)
        reps = max(3, min(50, 10**6 // n))
        t_ours = timeit(lambda: circle_pose(conics, 1.0, 1.0), reps)
        p = circle_pose(conics, 1.0, 1.0)
        rows = [("circlepose.circle_pose", t_ours, worst_errors(center, normal, p.center, p.normal))]
        t_eigh = timeit(lambda: circle_pose_eigh(conics, 1.0, 1.0), max(3, reps // 5))
        rows.append(("numpy batched eigh", t_eigh, worst_errors(center, normal, *circle_pose_eigh(conics, 1.0, 1.0))))
        if pye3d is not None and n <= args.pye3d_max:
            rows.append(("pye3d unproject_ellipse", timeit(lambda: pye3d(conics, 1.0, 1.0), 3), None))
        for name, t, err in rows:
            e = "" if err is None else f"{err[0]:>10.1e} {err[1]:>10.1e} {err[2]:>10.1e}"
            print(f"{n:>8} {name:<26} {t:>10.4g} {n / t:>12.3e} {t / t_ours:>13.1f}x {e}")
    if pye3d is None:
        print("(pye3d not installed: pip install pye3d to add it)")


if __name__ == "__main__":
    main()
