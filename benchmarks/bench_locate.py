"""Per-circle pose accuracy on the seed's plate with the true camera, beside the accuracy the image allows.

    make bench        # or: .venv/bin/python benchmarks/bench_locate.py [--plates N]

The seed's set-up (25 mm holes on a 37 mm pitch at 864 mm, 25 mm lens, sx =
1.02, radial distortion), rendered with blur 0.6 px, contrast 190 and noise
1 grey level, both polarities; `circlepose.locate --coplanar` with the true
camera. Prints the mean normal error and mean centre error against the
truth, beside what each fit's own covariance predicts (`normal_std_deg`,
`center_std`): the measured RMS should match the predicted one, and the
predicted mean is the information the image holds. Then the time per frame
(best of 3, one thread) of the image stage with the camera, of `locate
--coplanar` and of `locate --target` (the plate's 6 x 5 grid), in the same run;
the same for `locate --target` on the 15 rct photographs (../shared/data).
Then `locate --target` on big grids (10 x 12 to 30 x 40 dots, 1920 x 1200,
tilted 25 degrees): its time, the peak of the memory numpy holds during it
(tracemalloc), and how many detected dots got their true ids.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from circlepose.camera_file import camera_from_dict  # noqa: E402
from circlepose.ellipses import find_ellipses  # noqa: E402
from circlepose.location import locate  # noqa: E402
from circlepose.target import load_target, target_from_dict  # noqa: E402
from tests.scenes import seed_plate  # noqa: E402
from tests.shared_data import find_shared  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plates", type=int, default=12)
    args = ap.parse_args()
    ang, pred, cerr, cpred = [], [], [], []
    times = {"image stage, with the camera": [], "locate --coplanar": [], "locate --target": []}
    for k in range(args.plates):
        pol = "bright" if k % 2 else "dark"
        bg, fg = (20, 210) if pol == "bright" else (210, 20)
        img, truth = seed_plate(kappa1=4e-4, sx=1.02, polarity=pol, noise=1.0, blur=0.6, seed=20 + k,
                                background=bg, foreground=fg)
        cam = camera_from_dict(truth["camera"])
        res = locate(img, cam, 12.5, coplanar=True)
        grid = target_from_dict({"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}})
        for name, run in zip(times, (lambda: find_ellipses(img, camera=cam, polarity=pol),
                                     lambda: locate(img, cam, 12.5, coplanar=True, polarity=pol),
                                     lambda: locate(img, cam, None, target=grid, polarity=pol))):
            times[name].append(_best(run))
        true_c = np.array([c["center_cam"] for c in truth["circles"]])
        true_n = np.array([c["normal_cam"] for c in truth["circles"]])
        for c in res["circles"]:
            s = c["solutions"][c["chosen"]]
            i = np.argmin(np.linalg.norm(true_c - s["center"], axis=1))
            ang.append(np.degrees(np.arccos(min(1.0, abs(np.dot(s["normal"], true_n[i]))))))
            pred.append(s["normal_std_deg"])
            cerr.append(np.array(s["center"]) - true_c[i])
            cpred.append(s["center_std"])
    ang, pred, cerr, cpred = map(np.array, (ang, pred, cerr, cpred))
    rms_pred = np.sqrt(np.mean(pred**2))
    print(f"{len(ang)} circles on {args.plates} plates at 864 mm, true camera")
    print(f"normal: mean error {ang.mean():.4f} deg, RMS {np.sqrt(np.mean(ang**2)):.4f} deg; "
          f"predicted RMS {rms_pred:.4f} deg (mean {rms_pred * np.sqrt(np.pi) / 2:.4f} deg)")
    print(f"centre: mean error {np.linalg.norm(cerr, axis=1).mean():.4f} mm; RMS x, y, z "
          f"{np.sqrt(np.mean(cerr**2, axis=0)).round(4).tolist()} mm, predicted "
          f"{np.sqrt(np.mean(cpred**2, axis=0)).round(4).tolist()} mm")
    t0 = statistics.median(times["image stage, with the camera"])
    print(f"{'time per frame (median of plates)':<36} {'ms':>8} {'vs image stage':>15}")
    for name, ts in times.items():
        print(f"{name:<36} {statistics.median(ts):8.2f} {statistics.median(ts) / t0:14.2f}x")
    real_photographs()
    big_grids()


def real_photographs():
    """`locate --target` on the 15 rct photographs (10 x 10 dots, 9 px across, clutter), with the camera that
    `calibrate images` gives them (tests/test_location.py's), beside the image stage alone."""
    import glob

    import cv2

    from tests.test_location import RCT_CAMERA

    data = find_shared("rct-10x10/images")
    paths = sorted(glob.glob(os.path.join(data, "*.png")))
    if not paths:
        print(f"\n(no rct photographs at {data}: skipped)")
        return
    cam = camera_from_dict(RCT_CAMERA)
    target = load_target(os.path.join(os.path.dirname(__file__), "..", "examples", "rct-10x10-target.json"))
    times = {"image stage, with the camera": [], "locate --target": []}
    for p in paths:
        img = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
        times["image stage, with the camera"].append(_best(lambda: find_ellipses(img, camera=cam)))
        times["locate --target"].append(_best(lambda: locate(img, cam, None, target=target)))
    t0 = statistics.median(times["image stage, with the camera"])
    print(f"\n{f'rct photographs ({len(paths)}), median':<36} {'ms':>8} {'vs image stage':>15}")
    for name, ts in times.items():
        print(f"{name:<36} {statistics.median(ts):8.2f} {statistics.median(ts) / t0:14.2f}x")


def big_grids():
    """`locate --target` on grids of 120 to 1200 dots (`location.SAMPLE_CIRCLES`: the pose hypotheses of a target
    of more circles than that are scored first on a sample of them)."""
    import tracemalloc

    import cv2

    from circlepose.simulate import render

    print(f"\n{'locate --target, big grid':<26} {'s':>6} {'peak MB':>8} {'ids right':>10}")
    for rows, cols in ((10, 12), (20, 25), (30, 40)):
        pitch, f, W, H = 10.0, 1400.0, 1920, 1200
        R = cv2.Rodrigues(np.array([0.35, -0.25, 0.1]))[0]
        T = np.array([0, 0, f * max(rows, cols) * pitch / (0.8 * W)]) - R @ [(cols - 1) * pitch / 2,
                                                                             (rows - 1) * pitch / 2, 0]
        cam = {"model": "opencv", "width": W, "height": H, "K": [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]],
               "dist": [0] * 5, "R": R.tolist(), "T": T.tolist()}
        grid = {"grid": {"rows": rows, "cols": cols, "pitch": pitch, "radius": 3.0}}
        img, truth = render({"camera": cam, "target": grid, "supersample": 4})
        camera, target = camera_from_dict(cam), target_from_dict(grid)
        seconds = _best(lambda: locate(img, camera, None, target=target), repeat=1) / 1e3
        tracemalloc.start()
        res = locate(img, camera, None, target=target)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        true = {c["id"]: c["ellipse_px"]["center"] for c in truth["circles"]}
        right = sum(c["id"] is not None and np.linalg.norm(np.subtract(c["ellipse"]["center"], true[c["id"]])) < 0.5
                    for c in res["circles"])
        name, found = f"{rows} x {cols} ({len(true)} in view)", f"{right}/{len(res['circles'])}"
        print(f"{name:<26} {seconds:6.2f} {peak:8.0f} {found:>10}")


def _best(run, repeat=3):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        run()
        ts.append(time.perf_counter() - t)
    return min(ts) * 1e3


if __name__ == "__main__":
    main()
