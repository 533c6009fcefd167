"""A replica of the seed's real experiment (its Section V-B), rendered instead of photographed.

The set-up as the seed describes it: a 2/3-inch CCD with 510 x 492 effective
elements digitised to 640 x 480 (so ``Ncx = 510``, ``Nfx = 640`` and the
scale factor ``sx`` is not 1), a 25 mm lens with radial distortion, a
back-lit plate of 6 x 5 holes of 25 mm diameter on a 37 mm pitch, inclined
about 13 degrees at about 864 mm, on a translation stage with 40 mm of travel.

The process is the seed's too: calibrate the camera by Tsai's non-coplanar
method from images of the plate at five heights of the stage (the holes'
centres are the calibration points; their image points are the ellipse
centres, corrected for the perspective shift between an ellipse's centre
and its circle's projected centre with the camera of the previous pass),
then, with the calibrated camera and the known radius, locate the holes in
an image of the plate at 10 mm and report the six the seed reports (first
and last columns) in its Tables I and II. The true camera is known here, so
the tables also give the errors against the truth.
"""

from __future__ import annotations

import time

import numpy as np

from .calibration.tsai import Sensor, calibrate_tsai
from .camera import TsaiCamera
from .ellipses import find_ellipses
from .forward import ellipse_center_shift
from .location import locate
from .simulate import render

ROWS, COLS, PITCH, RADIUS = 5, 6, 37.0, 12.5
HEIGHTS = (0.0, 10.0, 20.0, 30.0, 40.0)
TEST_HEIGHT = 10.0
# The seed's Table II circles: (column, row) of the first and last columns.
SEED_CIRCLES = [(0, 0), (5, 0), (0, 1), (5, 1), (0, 2), (0, 4)]
SEED_TABLE1 = {"reference": (89.72, 76.73, 13.27),
               "circles": [(88.73, 76.06, 13.99), (89.61, 74.99, 15.01), (88.75, 76.54, 13.52),
                           (89.87, 76.39, 13.61), (89.11, 76.43, 13.60), (87.46, 77.93, 12.34)],
               "average": (88.92, 76.39, 13.68), "deviation": (0.80, 0.34, 0.41)}
SEED_TABLE2 = {"reference": [(0, 0, 10), (185, 0, 10), (0, 37, 10), (185, 37, 10), (0, 74, 10), (0, 148, 10)],
               "estimated": [(0.38, 0.63, 8.05), (184.78, -0.03, 11.01), (0.24, 37.27, 9.31),
                             (184.64, 37.43, 9.15), (0.26, 74.34, 8.92), (0.46, 148.60, 7.92)],
               "deviation": (0.32, 0.38, 1.28)}


def true_camera() -> TsaiCamera:
    """The replica's camera: Table I's reference angles put the plate's normal 13.27 deg off the axis."""
    alpha, beta = np.radians(89.72), np.radians(76.73)
    n = np.array([np.cos(alpha), np.cos(beta), 0.0])
    n[2] = np.sqrt(1 - n[0] ** 2 - n[1] ** 2)  # world +z (the plate's normal) in the camera frame
    x = np.cross([0.0, 1.0, 0.0], n)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(n, x), n], axis=1)  # columns: world axes in camera
    centre_world = np.array([(COLS - 1) * PITCH / 2, (ROWS - 1) * PITCH / 2, TEST_HEIGHT])
    T = np.array([0.0, 0.0, 864.0]) - R @ centre_world
    return TsaiCamera(width=640, height=480, f=25.0, kappa1=4.0e-4, sx=1.02, Cx=321.3, Cy=238.7, dx=8.8 / 510,
                      dy=6.6 / 492, Ncx=510, Nfx=640, R=R, T=T)


SENSOR = Sensor(width=640, height=480, dx=8.8 / 510, dy=6.6 / 492, Ncx=510, Nfx=640, Cx=319.5, Cy=239.5)


def _scene(camera, height, seed):
    return {"camera": camera.to_dict(), "target": {"grid": {"rows": ROWS, "cols": COLS, "pitch": PITCH,
                                                             "radius": RADIUS, "origin": [0, 0, height]}},
            "polarity": "bright", "background": 12, "foreground": 202, "blur_px": 0.6, "noise": 1.0, "seed": seed}


def _grid_order(centres):
    """Detected centres (30, 2) sorted into the plate's row-major order (rows by v, then u)."""
    order = np.argsort(centres[:, 1])
    rows = [order[r * COLS:(r + 1) * COLS] for r in range(ROWS)]
    return np.concatenate([row[np.argsort(centres[row, 0])] for row in rows])


def _world_centres(height):
    r, c = np.divmod(np.arange(ROWS * COLS), COLS)
    return np.stack([c * PITCH, r * PITCH, np.full(ROWS * COLS, height)], axis=1)


def run(overlay_path=None, log=print) -> dict:
    t0 = time.perf_counter()
    truth_cam = true_camera()
    world, pixels = [], []
    for k, h in enumerate(HEIGHTS):
        img, _ = render(_scene(truth_cam, h, seed=k))
        found = [f for f in find_ellipses(img, polarity="bright") if "center" in f]
        if len(found) != ROWS * COLS:
            raise RuntimeError(f"calibration image at {h} mm: found {len(found)} holes, expected {ROWS * COLS}")
        c = np.array([f["center"] for f in found])
        pixels.append(c[_grid_order(c)])
        world.append(_world_centres(h))
    world, ellipse_centres = np.concatenate(world), np.concatenate(pixels)
    log(f"  rendered and measured {len(HEIGHTS)} calibration images ({len(world)} points) "
        f"in {time.perf_counter() - t0:.1f} s")
    points = ellipse_centres
    for p in range(3):
        cal = calibrate_tsai(world, points, SENSOR, method="noncoplanar")
        log(f"  Tsai calibration pass {p + 1}: f = {cal.camera.f:.4f} mm, kappa1 = {cal.camera.kappa1:.3e}, "
            f"sx = {cal.camera.sx:.5f}, centre = ({cal.camera.Cx:.2f}, {cal.camera.Cy:.2f}), rms = {cal.rms_px:.4f} px")
        points = ellipse_centres + ellipse_center_shift(cal.camera.project, world, RADIUS)
    cam = cal.camera

    img, truth = render(_scene(truth_cam, TEST_HEIGHT, seed=99))
    res = locate(img, cam, RADIUS, coplanar=True)
    found = [c for c in res["circles"] if c["chosen"] is not None]
    centres_px = np.array([c["ellipse"]["center"] for c in found])
    ids = _grid_order(centres_px) if len(found) == ROWS * COLS else None
    if ids is None:
        raise RuntimeError(f"test image: located {len(found)} holes, expected {ROWS * COLS}")
    by_id = {int(i): found[j] for i, j in enumerate(ids)}
    for i, c in by_id.items():
        c["id"] = i
    if overlay_path:
        from .location import overlay

        overlay(img, cam, {"circles": [by_id[i] for i in range(ROWS * COLS)]}, overlay_path)

    reference_normal = cam.R[:, 2]  # the plate's normal in the calibrated camera frame (away from it)
    rows1, rows2 = [], []
    for col, row in SEED_CIRCLES:
        c = by_id[row * COLS + col]
        n = np.array(c["solutions"][c["chosen"]]["normal"])
        n = -n if n[2] < 0 else n  # the seed's sense: along +z
        rows1.append(np.degrees(np.arccos(np.clip(n, -1, 1))))
        rows2.append(np.array(c["center_world"]))
    rows1, rows2 = np.array(rows1), np.array(rows2)
    ref_angles = np.degrees(np.arccos(np.clip(reference_normal, -1, 1)))
    ref_world = np.array(SEED_TABLE2["reference"], dtype=float)
    true_n = truth_cam.R[:, 2]
    all_n = np.array([np.array(by_id[i]["solutions"][by_id[i]["chosen"]]["normal"]) for i in range(ROWS * COLS)])
    all_w = np.array([by_id[i]["center_world"] for i in range(ROWS * COLS)])
    normal_err_true = np.degrees(np.arccos(np.clip(np.abs(all_n @ true_n), -1, 1)))
    centre_err_true = np.linalg.norm(all_w - _world_centres(TEST_HEIGHT), axis=1)
    return {
        "table1": {"reference": ref_angles.tolist(), "circles": rows1.tolist(),
                   "average": rows1.mean(axis=0).tolist(),
                   "deviation": np.abs(ref_angles - rows1.mean(axis=0)).tolist()},
        "table2": {"reference": ref_world.tolist(), "estimated": rows2.tolist(),
                   "deviation": np.abs(rows2 - ref_world).mean(axis=0).tolist()},
        "calibration": {"f": cam.f, "kappa1": cam.kappa1, "sx": cam.sx, "Cx": cam.Cx, "Cy": cam.Cy,
                        "rms_px": cal.rms_px, "true": {"f": truth_cam.f, "kappa1": truth_cam.kappa1,
                                                        "sx": truth_cam.sx, "Cx": truth_cam.Cx, "Cy": truth_cam.Cy}},
        "all_30": {"mean_normal_error_deg_vs_truth": float(normal_err_true.mean()),
                   "mean_centre_error_mm_vs_truth": float(centre_err_true.mean())},
        "seconds": time.perf_counter() - t0,
    }


def format_tables(r) -> str:
    t1, t2, s1, s2 = r["table1"], r["table2"], SEED_TABLE1, SEED_TABLE2
    f3 = lambda v: "  ".join(f"{x:7.2f}" for x in v)  # noqa: E731
    lines = ["TABLE I  Estimated orientation angles of the surface normals (degrees)",
             f"{'':<20} {'this replica: alpha   beta   gamma':<36} {'seed: alpha   beta   gamma'}",
             f"{'Reference angles':<20} {f3(t1['reference']):<36} {f3(s1['reference'])}"]
    for k, (a, b) in enumerate(zip(t1["circles"], s1["circles"])):
        lines.append(f"{'Circle ' + str(k + 1):<20} {f3(a):<36} {f3(b)}")
    lines += [f"{'Average angles':<20} {f3(t1['average']):<36} {f3(s1['average'])}",
              f"{'Average deviations':<20} {'  '.join(f'{x:7.3f}' for x in t1['deviation']):<36} {f3(s1['deviation'])}",
              "", "TABLE II  Estimated positions (mm, world frame)",
              f"{'Circle':<8} {'reference':<24} {'this replica':<27} {'seed'}"]
    for k, (ref, est, seed_est) in enumerate(zip(t2["reference"], t2["estimated"], s2["estimated"])):
        lines.append(f"{k + 1:<8} {f3(ref):<24} {f3(est):<27} {f3(seed_est)}")
    lines.append(f"{'Average deviations':<33} {'  '.join(f'{x:7.3f}' for x in t2['deviation']):<27} {f3(s2['deviation'])}")
    ratio1 = np.array(s1["deviation"]) / np.maximum(t1["deviation"], 1e-9)
    ratio2 = np.array(s2["deviation"]) / np.maximum(t2["deviation"], 1e-9)
    c = r["calibration"]
    lines += ["", f"calibrated: f = {c['f']:.4f} (true {c['true']['f']}), kappa1 = {c['kappa1']:.4e} "
              f"(true {c['true']['kappa1']:.1e}), sx = {c['sx']:.5f} (true {c['true']['sx']}), "
              f"centre = ({c['Cx']:.2f}, {c['Cy']:.2f}) (true ({c['true']['Cx']}, {c['true']['Cy']})), "
              f"rms = {c['rms_px']:.4f} px",
              f"the seed's average deviations / this replica's: Table I {'  '.join(f'{x:.0f}x' for x in ratio1)}; "
              f"Table II {'  '.join(f'{x:.0f}x' for x in ratio2)}",
              f"all 30 holes against the true set-up: mean normal error "
              f"{r['all_30']['mean_normal_error_deg_vs_truth']:.4f} deg, mean centre error "
              f"{r['all_30']['mean_centre_error_mm_vs_truth']:.4f} mm; {r['seconds']:.1f} s"]
    return "\n".join(lines)
