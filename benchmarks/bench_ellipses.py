"""Accuracy and speed of the image stage against OpenCV and scikit-image on rendered images.

    make bench        # or: .venv/bin/python benchmarks/bench_ellipses.py [--frames N]

Rendered 640 x 480 frames of the seed's plate (30 circles, 25-60 px across,
both polarities, tilts 0-50 degrees) with PSF sigma 0.6-0.8 px, contrast
150-190 grey levels and noise sigma 1, no lens distortion so that the true
pixel ellipses are exact. For each method: mean |centre error|, mean
|semi-axis error| and mean signed semi-axis error (bias), in pixels, and the
median time per frame on one thread, and the ratio to OpenCV's in the same
run. Then whether each circle's reported ``center_std_px`` is honest (the
RMS of error / std: 1 if so), the default's time by stage and with the
scene's camera (`circlepose locate`'s path) and with it distorted (Tsai's
model and OpenCV's), on every core (``threads=0``: the one-core figures are
the goal's; this one is what a user with more cores gets), and on the same
frames padded to 4x the area (the same circles: only the per-frame detection
should grow). Last, the real photographs of ../shared/data (rct-10x10,
niftycal-laparoscope): median time a frame on one thread and on every core,
beside OpenCV's pipeline on the same images.
Methods:
- circlepose.find_ellipses (detection + subpixel edges + fit);
- OpenCV: Otsu threshold, findContours, fitEllipse (pixel-level contours);
- scikit-image (if installed): find_contours at the mid grey level, EllipseModel.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from circlepose._threads import thread_count  # noqa: E402
from circlepose.camera_file import camera_from_dict  # noqa: E402
from circlepose.detect import DetectParams, detect_blobs  # noqa: E402
from circlepose.ellipses import find_ellipses, read_image  # noqa: E402
from tests.scenes import match, seed_plate  # noqa: E402
from tests.shared_data import find_shared  # noqa: E402

cv2.setNumThreads(1)


def opencv_pipeline(img, polarity):
    _, bw = cv2.threshold(img, 0, 255, (cv2.THRESH_BINARY if polarity == "bright" else cv2.THRESH_BINARY_INV)
                          + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(bw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in contours:
        if len(c) >= 20:
            (u, v), (w, h), ang = cv2.fitEllipse(c)
            out.append(((u, v), sorted((w / 2, h / 2), reverse=True)))
    return out


def skimage_pipeline(img, level):
    from skimage.measure import EllipseModel, find_contours

    out = []
    for c in find_contours(img.astype(float), level):
        if len(c) < 20 or np.linalg.norm(c[0] - c[-1]) > 1:
            continue
        if hasattr(EllipseModel, "from_estimate"):  # scikit-image >= 0.26
            m = EllipseModel.from_estimate(c[:, ::-1])
            if m:
                out.append((tuple(m.center), sorted(m.axis_lengths, reverse=True)))
        else:
            m = EllipseModel()
            if m.estimate(c[:, ::-1]):
                xc, yc, a, b, _ = m.params
                out.append(((xc, yc), sorted((a, b), reverse=True)))
    return out


def errors(found, truth):
    if not found:
        return None
    tc = np.array([c["ellipse_px"]["center"] for c in truth["circles"]])
    ta = np.array([c["ellipse_px"]["semi_axes"] for c in truth["circles"]])
    fc = np.array([f[0] for f in found])
    fa = np.array([f[1] for f in found])
    k = match(fc, tc)
    near = np.linalg.norm(fc - tc[k], axis=1) < 2.0
    return np.linalg.norm(fc - tc[k], axis=1)[near], (fa - ta[k])[near].ravel()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    methods = {"circlepose": [], "circlepose-edges": [], "circlepose-moment": [], "opencv": [], "skimage": []}
    times = {k: [] for k in methods}
    try:
        import skimage  # noqa: F401
    except ImportError:
        del methods["skimage"], times["skimage"]
    frames, truths = [], []
    for i in range(args.frames):
        pol = "bright" if i % 2 else "dark"
        contrast = rng.uniform(150, 190)
        bg, fg = (20, 20 + contrast) if pol == "bright" else (20 + contrast, 20)
        img, truth = seed_plate(tilt_deg=rng.uniform(0, 50), polarity=pol, blur=rng.uniform(0.6, 0.8), noise=1.0,
                                seed=i, background=bg, foreground=fg, T=(-92.5, -74.0, rng.uniform(500, 1000)))
        frames.append((img, pol))
        truths.append(truth)
        runs = {"circlepose": lambda: [(f["center"], f["semi_axes"]) for f in find_ellipses(img, polarity=pol)],
                "circlepose-edges": lambda: [(f["center"], f["semi_axes"]) for f in find_ellipses(img, polarity=pol, refine="none")],
                "circlepose-moment": lambda: [(f["center"], f["semi_axes"]) for f in
                                              find_ellipses(img, polarity=pol, refine="none", edges="moment")],
                "opencv": lambda: opencv_pipeline(img, pol),
                "skimage": lambda: skimage_pipeline(img, 0.5 * (bg + fg))}
        for name in methods:
            ts = []
            for _ in range(3):
                t = time.perf_counter()
                found = runs[name]()
                ts.append(time.perf_counter() - t)
            times[name].append(min(ts))
            methods[name].append(errors(found, truth))
    print(f"{args.frames} frames, 30 circles each, 640 x 480")
    print(f"{'method':<12} {'circles':>8} {'mean |dc| px':>13} {'mean |da| px':>13} {'mean da px':>11} {'ms/frame':>9} "
          f"{'vs opencv':>10}")
    t_cv = statistics.median(times["opencv"])
    for name, errs in methods.items():
        errs = [e for e in errs if e is not None]
        dc = np.concatenate([e[0] for e in errs])
        da = np.concatenate([e[1] for e in errs])
        t = statistics.median(times[name])
        print(f"{name:<12} {len(dc):>8} {dc.mean():>13.4f} {np.abs(da).mean():>13.4f} {da.mean():>11.4f} "
              f"{1e3 * t:>9.2f} {t / t_cv:>9.1f}x")
    std_honesty(frames, truths)
    stage_times(frames, [t["camera"] for t in truths])
    photograph_times()


def std_honesty(frames, truths):
    """Whether ``center_std_px`` is honest: the RMS of (error / std) over the frames' circles, 1 if so."""
    print(f"\n{'center_std_px honesty':<22} {'RMS error / std (x, y)':>24}")
    for name, kw in (("default", {}), ("edge fit only", {"refine": "none"})):
        z = []
        for (img, pol), truth in zip(frames, truths):
            found = [f for f in find_ellipses(img, polarity=pol, **kw) if "error" not in f]
            tc = np.array([c["ellipse_px"]["center"] for c in truth["circles"]])
            fc = np.array([f["center"] for f in found])
            err = fc - tc[match(fc, tc)]
            near = np.linalg.norm(err, axis=1) < 2.0
            z.append(err[near] / np.array([f["center_std_px"] for f in found])[near])
        rms = np.sqrt(np.mean(np.concatenate(z) ** 2, axis=0))
        print(f"{name:<22} {rms[0]:>12.2f} {rms[1]:>11.2f}")


def _best(f, repeats=5):
    f()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return min(ts)


def stage_times(frames, cameras):
    """The default pipeline's time by stage; with the scene's camera (`circlepose locate`'s path), which has no
    distortion, so that its ideal pixels are the pixels; with the same camera given a distortion (the fit
    again on the undistorted image plane; only its time is measured), Tsai's (closed-form undistortion) and
    OpenCV's (Newton per pixel); and its growth with the frame's area. The ratios are to OpenCV's pipeline
    timed in the same loop, frame by frame beside the rest, not minutes before: this machine's speed drifts
    (OpenCV's pipeline took 1.0 and 1.5 ms a frame in two runs of this benchmark 40 minutes apart)."""
    cores = thread_count(0)
    unit = "opencv (the ratios' unit)"
    rows = {unit: [], "detection": [], "+ edges and edge fit": [], "+ grey-level fit (default)": [],
            f"default, {cores} threads (threads=0)": [], "default, with the camera": [],
            "default, with a distorted camera": [], "default, with an OpenCV-model camera": [],
            "default, frame padded to 4x area": [],
            "opencv, frame padded to 4x area": []}
    for (img, pol), cam_dict in zip(frames, cameras):
        cam, distorted = camera_from_dict(cam_dict), camera_from_dict({**cam_dict, "kappa1": 4e-4})
        # The same pinhole in OpenCV's model, with a typical webcam's distortion (undistorted by Newton per pixel).
        K = cam.H_px_from_image @ np.diag([cam.focal, cam.focal, 1.0])
        opencv_cam = camera_from_dict({"model": "opencv", "width": cam.width, "height": cam.height, "K": K.tolist(),
                                       "dist": [-0.1, 0.05, 1e-4, -1e-4, 0.0]})
        big = np.pad(img, ((0, img.shape[0]), (0, img.shape[1])), mode="edge")
        rows[unit].append(_best(lambda: opencv_pipeline(img, pol)))
        rows["detection"].append(_best(lambda: detect_blobs(img, DetectParams(polarity=pol))))
        rows["+ edges and edge fit"].append(_best(lambda: find_ellipses(img, polarity=pol, refine="none")))
        rows["+ grey-level fit (default)"].append(_best(lambda: find_ellipses(img, polarity=pol)))
        rows[f"default, {cores} threads (threads=0)"].append(_best(lambda: find_ellipses(img, polarity=pol, threads=0)))
        rows["default, with the camera"].append(_best(lambda: find_ellipses(img, camera=cam, polarity=pol)))
        rows["default, with a distorted camera"].append(_best(lambda: find_ellipses(img, camera=distorted,
                                                                                    polarity=pol)))
        rows["default, with an OpenCV-model camera"].append(_best(lambda: find_ellipses(img, camera=opencv_cam,
                                                                                        polarity=pol)))
        rows["default, frame padded to 4x area"].append(_best(lambda: find_ellipses(big, polarity=pol)))
        rows["opencv, frame padded to 4x area"].append(_best(lambda: opencv_pipeline(big, pol)))
    print(f"\n{'stage (cumulative)':<38} {'ms/frame':>9} {'vs opencv':>10}")
    t_cv = statistics.median(rows[unit])
    for name, ts in rows.items():
        t = statistics.median(ts)
        print(f"{name:<38} {1e3 * t:>9.2f} {t / t_cv:>9.1f}x")


def photograph_times():
    """The default pipeline's time on the real photographs of ../shared/data (their dots dark, clutter round
    them), on one thread and on every core, beside OpenCV's pipeline on the same images."""
    sets = {"rct-10x10 (640 x 480)": sorted(find_shared("rct-10x10/images").glob("*.png")),
            "niftycal-laparoscope (1920 x 540)": sorted(find_shared("niftycal-laparoscope").glob("*/*.png"))}
    if not any(sets.values()):
        print(f"\n(no real photographs at {find_shared('')}: their timings left out)")
        return
    cores = thread_count(0)
    print(f"\n{'real photographs':<34} {'frames':>6} {'blobs':>6} {'ms/frame':>9} {f'{cores} threads':>10} "
          f"{'opencv':>7} {'vs opencv':>10}")
    for name, files in sets.items():
        if not files:
            continue
        imgs = [read_image(str(f)) for f in files]
        blobs = statistics.median(len(find_ellipses(img)) for img in imgs)
        one = statistics.median(_best(lambda: find_ellipses(img), 3) for img in imgs)
        every = statistics.median(_best(lambda: find_ellipses(img, threads=0), 3) for img in imgs)
        cv = statistics.median(_best(lambda: opencv_pipeline(img, "dark"), 3) for img in imgs)
        print(f"{name:<34} {len(imgs):>6} {blobs:>6.0f} {1e3 * one:>9.2f} {1e3 * every:>10.2f} {1e3 * cv:>7.2f} "
              f"{one / cv:>9.1f}x")


if __name__ == "__main__":
    main()
