"""Calibration from real photographs of a circle grid: circlepose against OpenCV, side by side.

    make bench        # or: .venv/bin/python benchmarks/bench_calibration.py

rct-10x10 (../shared/data/rct-10x10/, 15 webcam photographs of a 10 x 10 dot
grid). OpenCV: findCirclesGrid (symmetric grid) + calibrateCamera, on every
photograph it finds a grid in and on the photographs circlepose uses.
circlepose: its grid finder, subpixel grey-level ellipse centres and the
bias-corrected bundle adjustment (`calibration.multiview`). Prints the
intrinsics, the RMS (OpenCV's definition) and the images and dots used;
then both with the printed grid's skew and the card's bow fitted (OpenCV's
centres through the same profile search), with a held-out check of them
(camera from 8 photographs, the others' RMS), with each dot's position
fitted (``--target-dots``, also with ``--gamma fit``; and OpenCV's
``calibrateCameraRO`` on both detectors' centres, circlepose's in the
light as stored and as fitted, beside circlepose's own fit of the same,
with its held-out check), and with OpenCV's
tilted-sensor model, like for like;
then both on a rendered replica of the same session (the calibrated camera
and poses, white noise 3 and 10 grey levels), whose RMS is what the
detectors themselves leave.

Then each dot's pose by the seed's method alone (`circlepose.locate` with
circlepose's calibration; of each dot's two solutions the one nearer the
plate's normal from the calibration is reported, the normals and centres
stay each dot's own), as the
seed's Tables I and II report them: per photograph, the plate's tilt, how far
the dots' normals are from their mean (mean angle), the RMS normal error the
image noise alone predicts (`locate`'s ``normal_std_deg``), the centres'
RMS distance from their best-fit plane and the mean error of the spacing to
the nearest dot (25.4 mm: twice the dots' 12.7 mm diameter). Last, the same
on the rendered replica, whose pixels are what the fit's model says (a
blurred step and white noise): what the method itself reaches on this
session's dots, poses and camera.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from circlepose.calibration.dot_bundle import dot_bundle  # noqa: E402
from circlepose.calibration.multiview import (GRID_PARAMS, calibrate_images, deformed, grid_extent,  # noqa: E402
                                             jackknife_std, released_bundle, shaped_bundle)
from circlepose.ellipses import find_ellipses  # noqa: E402
from circlepose.grid import find_grid  # noqa: E402
from circlepose.location import locate  # noqa: E402
from circlepose.target import load_target  # noqa: E402
from tests.shared_data import find_shared  # noqa: E402

DATA = find_shared("rct-10x10/images")
TARGET = Path(__file__).resolve().parents[1] / "examples" / "rct-10x10-target.json"
GRID = np.zeros((100, 3))  # the target's dots row by row, in OpenCV's order of a symmetric 10 x 10 grid
GRID[:, :2] = np.stack(np.divmod(np.arange(100), 10)[::-1], axis=1) * 25.4


def opencv(images, shape=(), flags=0):
    """findCirclesGrid + calibrateCamera; with ``shape`` terms, also the target's skew and bow (the same
    profile search as circlepose's, on OpenCV's centres). Returns ``(rms, K, dist, used, shape)``."""
    obj = GRID
    ip, used = [], []
    for k, img in enumerate(images):
        ok, c = cv2.findCirclesGrid(img, (10, 10), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
        if ok:
            ip.append(c.reshape(-1, 2).astype(np.float64))
            used.append(k)
    size = images[0].shape[::-1]
    extent = grid_extent(obj)
    s, _, (rms, K, d, *_) = shaped_bundle([obj] * len(ip), ip, size, flags, shape, extent)
    return rms, K, d.ravel(), used, s


def row(name, rms, K, d, n_img, n_dots, t):
    print(f"{name:<38} {rms:>8.4f} {K[0, 0]:>8.2f} {K[1, 1]:>8.2f} {K[0, 2]:>7.2f} {K[1, 2]:>7.2f} "
          f"{d[0]:>8.4f} {d[1]:>8.4f} {n_img:>4} {n_dots:>5} {t:>7.2f}")


def main():
    if not DATA.exists():
        print(f"(data not found at {DATA})")
        return
    images = [cv2.imread(str(DATA / f"{k}.png"), cv2.IMREAD_GRAYSCALE) for k in range(15)]
    print(f"{'method':<38} {'rms px':>8} {'fx':>8} {'fy':>8} {'cx':>7} {'cy':>7} {'k1':>8} {'k2':>8} {'imgs':>4} "
          f"{'dots':>5} {'s':>7}")
    t = time.perf_counter()
    rms, K, d, used, _ = opencv(images)
    row("OpenCV findCirclesGrid+calibrate", rms, K, d, len(used), 100 * len(used), time.perf_counter() - t)
    t = time.perf_counter()
    cal = calibrate_images(images, load_target(TARGET))
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    rms2, K2, d2, used2, _ = opencv([images[k] for k in cal.used])
    row("OpenCV, circlepose's images", rms2, K2, d2, len(used2), 100 * len(used2), time.perf_counter() - t)
    row("circlepose calibrate images", cal.rms_px, cal.camera.K, cal.camera.dist, len(cal.used), cal.n_dots, t_ours)
    print(f"skipped by circlepose: {cal.skipped}")
    t = time.perf_counter()
    fitted = calibrate_images(images, load_target(TARGET), gamma="fit")
    row("circlepose, --gamma fit", fitted.rms_px, fitted.camera.K, fitted.camera.dist, len(fitted.used),
        fitted.n_dots, time.perf_counter() - t)
    print(f"fitted tone curve: gamma {fitted.camera.gamma:.3f} +- {fitted.std['gamma']:.3f}")
    print("\nThe same with the printed grid's skew (--target-shear) and the card's bow (--target-warp) fitted, "
          "with each dot's position fitted (--target-dots), and with a tilted sensor (--tilted):")
    for terms, flag in ((("shear",), "--target-shear"), (("shear", "warp"), "--target-shear --target-warp")):
        t = time.perf_counter()
        rms3, K3, d3, used3, s3 = opencv(images, shape=terms)
        row(f"OpenCV + {' + '.join(terms)}", rms3, K3, d3, len(used3), 100 * len(used3), time.perf_counter() - t)
        t = time.perf_counter()
        c = calibrate_images(images, load_target(TARGET), target_shape=terms)
        row(f"circlepose {flag}", c.rms_px, c.camera.K, c.camera.dist, len(c.used), c.n_dots, time.perf_counter() - t)
        print("  shape (std: the larger of formal and jackknife; signs by each one's target axes): OpenCV's centres "
              f"{np.round(s3, 5).tolist()}, circlepose's " +
              ", ".join(f"{k} {v:+.5f} +- {c.std[k]:.5f}" for k, v in c.target_shape.items()))
    t = time.perf_counter()
    dots = calibrate_images(images, load_target(TARGET), target_shape=("dots",))
    row("circlepose --target-dots", dots.rms_px, dots.camera.K, dots.camera.dist, len(dots.used), dots.n_dots,
        time.perf_counter() - t)
    t = time.perf_counter()
    dots = calibrate_images(images, load_target(TARGET), target_shape=("dots",), gamma="fit")
    row("circlepose --target-dots --gamma fit", dots.rms_px, dots.camera.K, dots.camera.dist, len(dots.used),
        dots.n_dots, time.perf_counter() - t)
    held_out(c)
    released(images, cal, fitted)
    std_check(cal)
    t = time.perf_counter()
    rms4, K4, d4, used4, _ = opencv(images, flags=cv2.CALIB_TILTED_MODEL)
    row("OpenCV, tilted sensor", rms4, K4, d4, len(used4), 100 * len(used4), time.perf_counter() - t)
    t = time.perf_counter()
    c = calibrate_images(images, load_target(TARGET), distortion=("tilted",))
    row("circlepose --tilted", c.rms_px, c.camera.K, c.camera.dist, len(c.used), c.n_dots, time.perf_counter() - t)
    rendered = replica(cal)
    print("\nPer-dot poses, images taken as linear (gamma 1):")
    dot_poses(images, cal)
    print(f"\nPer-dot poses with the fitted gamma {fitted.camera.gamma:.2f}:")
    dot_poses(images, fitted)
    for sigma, replicas in rendered.items():
        print(f"\nPer-dot poses on the rendered replica, white noise {sigma:g} (the same camera, poses and dots; "
              "the plate's normal is the truth):")
        dot_poses(replicas, cal)


def held_out_rms(objects, points, K, d):
    """The RMS reprojection error of photographs left out of a calibration ``(K, d)``: each one's pose by
    solvePnP on its target points ``objects``, then its dots' residuals ``points``."""
    err = []
    for o, q in zip(objects, points):
        o, q = np.asarray(o, dtype=np.float64), np.asarray(q, dtype=np.float64)
        _, r, t = cv2.solvePnP(o, q, K, d)
        err.append(np.sum((cv2.projectPoints(o, r, t, K, d)[0].reshape(-1, 2) - q) ** 2, axis=1))
    return np.sqrt(np.mean(np.concatenate(err)))


def held_out(cal, splits=6):
    """Whether the target's shape is real: calibrated (on circlepose's centres) on 8 of the photographs, flat,
    skewed, and skewed and bowed, the other photographs' RMS with the camera fixed (each pose by solvePnP)."""
    rng = np.random.default_rng(1)
    n = len(cal.used)
    size = (cal.camera.width, cal.camera.height)
    extent = grid_extent(load_target(TARGET).center)
    print(f"held-out photographs' RMS, camera from the other 8 ({splits} splits): flat, skewed, skewed and bowed")
    for _ in range(splits):
        train = sorted(rng.choice(n, 8, replace=False))
        test = [k for k in range(n) if k not in train]
        objs, pts = [cal.object_points[k] for k in train], [cal.image_points[k] for k in train]
        out = []
        for terms in ((), ("shear",), ("shear", "warp")):
            s, _, (_, K, d, *_) = shaped_bundle(objs, pts, size, 0, terms, extent)
            out.append(held_out_rms([deformed(cal.object_points[k], s, extent) for k in test],
                                    [cal.image_points[k] for k in test], K, d))
        print("  " + " -> ".join(f"{x:.4f}" for x in out) + " px (" +
              ", ".join(f"{100 * (x / out[0] - 1):+.1f}%" for x in out[1:]) + ")")


def _complete_views(images, cal):
    """``{photograph: (circlepose's centres, OpenCV's)}``, both (100, 2) in `GRID`'s order, for the photographs
    where both find every dot."""
    out = {}
    for o, p, k in zip(cal.object_points, cal.image_points, cal.used):
        ok, c = cv2.findCirclesGrid(images[k], (10, 10), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
        if len(o) == 100 and ok:
            order = np.lexsort((o[:, 0], o[:, 1]))  # row by row, as `GRID`
            # OpenCV's order of a symmetric grid may start at any corner: its centres are put in ours, dot by
            # dot (the nearest, within 2 px), so that a released dot is the same dot in every view.
            c = c.reshape(-1, 2)
            near = np.argmin(np.linalg.norm(p[order][:, None] - c[None], axis=2), axis=1)
            if np.allclose(o[order], GRID) and len(set(near)) == 100 and \
                    np.linalg.norm(c[near] - p[order], axis=1).max() <= 2:
                out[k] = (p[order].astype(np.float32), c[near])
    return out


def released(images, cal, fitted, fixed=9, splits=6):
    """Each dot's position fitted too: OpenCV's release-object method (``calibrateCameraRO``, the dot
    ``fixed`` and its two ends of the grid held, the rest free in 3-D) on circlepose's bias-corrected centres
    (in the light as stored, ``cal``, and in the fitted tone curve's, ``fitted``) and on OpenCV's, like for
    like, on the photographs where all have all 100 dots (RO needs the same points in every view), beside
    circlepose's `dot_bundle` (the same gauge) on the same points: the same minimum, and the time of each;
    then the held-out check (a camera and card from 8 of them by `dot_bundle`, the others' RMS, each pose by
    solvePnP)."""
    size = (cal.camera.width, cal.camera.height)
    obj = GRID.astype(np.float32)
    views, views_g = _complete_views(images, cal), _complete_views(images, fitted)
    both = sorted(set(views) & set(views_g))
    ours, theirs, ours_g = ([v[k][j] for k in both] for v, j in ((views, 0), (views, 1), (views_g, 0)))
    print(f"each dot's position fitted (calibrateCameraRO), the {len(ours)} photographs with every dot found by both:")
    for name, pts in (("OpenCV's centres", theirs), ("circlepose's centres", ours),
                      (f"circlepose's, gamma {fitted.camera.gamma:.2f}", ours_g)):
        # (OpenCV's default stop: 100 steps and 1e-12 give the same RMS to 1e-14, at twice its 9 s a call.)
        rms, K, *_ = cv2.calibrateCamera([obj] * len(pts), pts, size, None, None)
        t = time.perf_counter()
        rms_ro, K_ro, _, _, _, card = cv2.calibrateCameraRO([obj] * len(pts), pts, size, fixed, None, None)
        t_ro = time.perf_counter() - t
        moved = np.sqrt(np.mean(np.sum((card.reshape(-1, 3) - obj) ** 2, axis=1)))
        print(f"  {name:<26} flat {rms:.4f} px (fx {K[0, 0]:.2f}) -> released {rms_ro:.4f} px "
              f"(fx {K_ro[0, 0]:.2f}; the dots move {moved:.2f} mm RMS), {t_ro:.1f} s")
        t = time.perf_counter()
        b = _dot_bundle(obj, pts, size, fixed)
        t_own = time.perf_counter() - t
        print(f"  {'':<26} circlepose's dot_bundle {b.rms_px:.4f} px (fx {b.K[0, 0]:.2f}; its card within "
              f"{np.abs(b.card - card.reshape(-1, 3)).max():.1e} mm of OpenCV's), {t_own:.2f} s: "
              f"{t_ro / t_own:.0f}x faster")
    # Whether the principal point's move (20 px, with the card released) is the photographs' or the free card's:
    # the same held-out check with it held where the flat card puts it.
    rng = np.random.default_rng(1)
    lines = []
    for _ in range(splits):
        train = sorted(rng.choice(len(ours), 8, replace=False))
        test = [k for k in range(len(ours)) if k not in train]
        pts = [ours[k] for k in train]
        _, K, d, _, _ = cv2.calibrateCamera([obj] * len(train), pts, size, None, None)
        out, c = [held_out_rms([obj] * len(test), [ours[k] for k in test], K, d)], [K[:2, 2]]
        for held in (False, True):
            b = _dot_bundle(obj, pts, size, fixed, hold_centre=held)
            out.append(held_out_rms([b.card] * len(test), [ours[k] for k in test], b.K, b.dist))
            c.append(b.K[:2, 2])
        lines.append(f"    {out[0]:.4f} -> {out[1]:.4f} ({100 * (out[1] / out[0] - 1):+.1f}%), c held {out[2]:.4f} "
                     f"({100 * (out[2] / out[0] - 1):+.1f}%); c flat ({c[0][0]:.1f}, {c[0][1]:.1f}), released "
                     f"({c[1][0]:.1f}, {c[1][1]:.1f})")
    print(f"  held-out RMS, circlepose's centres, camera and card from 8 ({splits} splits), flat -> released, and "
          "released with the principal point c held at the flat card's:")
    print("\n".join(lines))


def _dot_bundle(obj, pts, size, fixed, hold_centre=False):
    """`dot_bundle` on views that show every dot of ``obj``, from the flat card's calibration (``hold_centre``:
    its principal point held)."""
    _, K, d, rvecs, tvecs = cv2.calibrateCamera([obj] * len(pts), pts, size, None, None)
    rows = [np.arange(len(obj))] * len(pts)
    return dot_bundle(rows, [p.astype(np.float64) for p in pts], K, d, rvecs, tvecs, obj, range(5), fixed,
                      intrinsics=(0, 1) if hold_centre else (0, 1, 2, 3))


def std_check(cal, splits=6):
    """Whether the reported standard deviations are honest: the intrinsics from two disjoint sets of 7
    photographs (circlepose's centres, flat target) differ by ``d``; ``d / sqrt(std_1^2 + std_2^2)`` should
    have an RMS near 1 (below it: conservative). For the bundle adjustment's formal deviations and for the
    jackknife over the photographs (`jackknife_std`), which ``calibrate images`` reports as ``std``; the same
    with each dot fitted (`released_bundle`, whose jackknife refits the card)."""
    rng = np.random.default_rng(1)
    size = (cal.camera.width, cal.camera.height)
    extent = grid_extent(load_target(TARGET).center)
    z = {"formal": [], "jackknife": []}
    z_shear = {"formal": [], "jackknife": []}
    z_dots = {"formal": [], "jackknife": []}
    index = {tuple(p): k for k, p in enumerate(GRID.tolist())}
    for _ in range(splits):
        order = rng.permutation(len(cal.used))
        halves, sheared, released_halves = [], [], []
        for part in (order[:7], order[7:14]):
            rows = [np.array([index[tuple(p)] for p in cal.object_points[k].tolist()]) for k in part]
            card, objs, (_, K, d, rvecs, tvecs, std_int, _, _), _ = released_bundle(
                rows, [cal.image_points[k] for k in part], size, 0, GRID, 9)
            jk = jackknife_std(objs, [cal.image_points[k] for k in part], size, 0, K, d, [0, 1, 2, 3], None,
                               (rows, card, rvecs, tvecs, 9))
            released_halves.append((np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]), std_int.ravel()[:4],
                                    np.array([jk[k] for k in ("fx", "fy", "cx", "cy")])))
            objs, pts = [cal.object_points[k] for k in part], [cal.image_points[k] for k in part]
            _, _, (_, K, d, _, _, std_int, _, _) = shaped_bundle(objs, pts, size, 0, (), extent)
            value = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
            jk = jackknife_std(objs, pts, size, 0, K, d, [0, 1, 2, 3])
            halves.append((value, std_int.ravel()[:4], np.array([jk[k] for k in ("fx", "fy", "cx", "cy")])))
            shape, shape_std, (_, K, d, *_) = shaped_bundle(objs, pts, size, 0, ("shear",), extent)
            jk = jackknife_std(None, pts, size, 0, K, d, [0], (objs, ("shear",), extent, shape, shape_std))
            sheared.append((shape[0], shape_std["target_shear"], jk["target_shear"]))
        for zz, ((v1, f1, j1), (v2, f2, j2)) in ((z, halves), (z_shear, sheared), (z_dots, released_halves)):
            zz["formal"].append((v1 - v2) / np.hypot(f1, f2))
            zz["jackknife"].append((v1 - v2) / np.hypot(j1, j2))
    print(f"honesty of the std (from two disjoint sets of 7 photographs, {splits} splits): RMS of difference / std, "
          "fx, fy, cx, cy: " + ", ".join(f"{k} {np.sqrt(np.mean(np.square(v))):.2f}" for k, v in z.items())
          + "; the skew (--target-shear): "
          + ", ".join(f"{k} {np.sqrt(np.mean(np.square(v))):.2f}" for k, v in z_shear.items())
          + "; fx, fy, cx, cy with each dot fitted (--target-dots): "
          + ", ".join(f"{k} {np.sqrt(np.mean(np.square(v))):.2f}" for k, v in z_dots.items()))


def replica(cal, noise=(3.0, 10.0)):
    """The same calibration on rendered photographs: circlepose's camera and poses, the target as specified,
    blur 0.6 px, white noise; what is left of the real RMS is neither detector's doing. Returns the
    rendered photographs, ``{noise: {photograph: image}}``."""
    import json

    from circlepose.simulate import render

    target = json.loads(TARGET.read_text())
    out = {}
    for sigma in noise:
        images = {}
        for k, pose in zip(cal.used, cal.poses):
            R = cv2.Rodrigues(np.array(pose["rvec"]))[0]
            cam = {**cal.camera.to_dict(), "R": R.tolist(), "T": np.ravel(pose["tvec"]).tolist()}
            images[k] = render({"camera": cam, "target": target, "polarity": "dark", "background": 250,
                                "foreground": 13, "blur_px": 0.6, "noise": sigma, "seed": k, "psf_oversample": 2,
                                "supersample": 8})[0]
        ours = calibrate_images(list(images.values()), load_target(TARGET))
        rms, _, _, used, _ = opencv(list(images.values()))
        print(f"rendered replica, noise {sigma:g}: circlepose {ours.rms_px:.4f} px ({len(ours.used)} images), "
              f"OpenCV {rms:.4f} px ({len(used)} images)")
        out[sigma] = images
    return out


def dot_poses(images, cal, radius=6.35, pitch=25.4):
    print(f"{'image':>5} {'tilt deg':>8} {'dots':>5} {'normal dev deg':>14} {'rms dev':>7} {'predicted rms':>13} "
          f"{'to plate deg':>12} {'depth ratio':>11} {'off-plane mm':>12} {'spacing err mm':>14}")
    devs, rms_devs, preds, to_plate, depth = [], [], [], [], []
    middle = load_target(TARGET).center.mean(axis=0)  # the plate's depth: at its middle
    for k, pose in zip(cal.used, cal.poses):
        R_cam_from_target = cv2.Rodrigues(np.array(pose["rvec"]))[0]
        plate = R_cam_from_target[:, 2]
        res = locate(images[k], cal.camera, radius, polarity="dark")
        # The grid's dots only (no text or clutter), less the big origin dot (id 0, twice the radius).
        grid = find_grid(find_ellipses(images[k], params=GRID_PARAMS), 10, 10, images[k].shape, min_fraction=0.9)
        dots = grid.centers[1:][grid.index[1:] >= 0]
        circles = [c for c in res["circles"] if c["solutions"]
                   and np.linalg.norm(dots - c["ellipse"]["center"], axis=1).min() < 0.5]
        sols = [max(c["solutions"], key=lambda s: abs(np.dot(s["normal"], plate))) for c in circles]
        n = np.array([s["normal"] for s in sols])
        x = np.array([s["center"] for s in sols])
        mean = n.mean(axis=0) / np.linalg.norm(n.mean(axis=0))
        dev = np.degrees(np.arccos(np.clip(n @ mean, -1, 1)))
        pred = np.sqrt(np.mean([s["normal_std_deg"] ** 2 for s in sols if s["normal_std_deg"] is not None]))
        plane_n = np.linalg.svd(x - x.mean(axis=0))[2][2]
        off = (x - x.mean(axis=0)) @ plane_n
        d = np.linalg.norm(x[:, None] - x[None], axis=2) + np.eye(len(x)) * 1e9
        spacing = d.min(axis=1)
        tilt = np.degrees(np.arccos(abs(mean[2])))
        devs.append(dev.mean())
        rms_devs.append(np.sqrt(np.mean(dev**2)))
        preds.append(pred)
        to_plate.append(np.degrees(np.arccos(min(abs(mean @ plate), 1.0))))
        depth.append(np.median(x[:, 2]) / (R_cam_from_target @ middle + np.ravel(pose["tvec"]))[2])
        print(f"{k:>5} {tilt:>8.1f} {len(x):>5} {dev.mean():>14.2f} {rms_devs[-1]:>7.2f} {pred:>13.2f} "
              f"{to_plate[-1]:>12.2f} "
              f"{depth[-1]:>11.4f} {np.sqrt(np.mean(off**2)):>12.3f} {np.mean(np.abs(spacing - pitch)):>14.3f}")
    print(f"{'all':>5} {'':>8} {'':>5} {np.mean(devs):>14.2f} {np.sqrt(np.mean(np.square(rms_devs))):>7.2f} "
          f"{np.sqrt(np.mean(np.square(preds))):>13.2f} "
          f"{np.mean(to_plate):>12.2f} {np.median(depth):>11.4f}")


if __name__ == "__main__":
    main()
