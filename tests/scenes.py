"""Rendered test scenes (circlepose.simulate) with known geometry."""

import numpy as np

from circlepose.simulate import render


def head_on_circle(radius_px, center_px, polarity="dark", background=200.0, foreground=30.0, blur=0.7, noise=0.0,
                   seed=0):
    """A circle ``radius_px`` pixels in radius seen head-on (an exact circle in the image, no distortion) with
    its centre at ``center_px`` in a 160 x 120 frame: `render`'s ``(image, truth)``."""
    cu, cv = center_px
    return render({"camera": {"model": "opencv", "width": 160, "height": 120,
                              "K": [[1000.0, 0, cu], [0, 1000.0, cv], [0, 0, 1]], "dist": [0] * 5},
                   "target": {"circles": [{"center": [0, 0, 1000.0], "radius": float(radius_px)}]},
                   "polarity": polarity, "background": background, "foreground": foreground, "blur_px": blur,
                   "noise": noise, "seed": seed})


def oblique_dot(radius, tilt_deg, blur, offset=(0.0, 0.0), noise=0.0, seed=0, background=200 * 256.0,
                foreground=30 * 256.0):
    """A dark dot ``radius`` px in radius tilted ``tilt_deg`` about an oblique axis (near-orthographic: 1000 px
    focal length, 1000 px away), at a frame's centre plus ``offset``, 16 bits (no rounding shows):
    ``(image, true ellipse (xc, yc, a, b, angle_rad))``."""
    t, w = np.radians(tilt_deg), 0.4
    size = int(2 * radius + 12 * blur + 24)
    img, truth = render({"camera": {"model": "opencv", "width": size, "height": size,
                                    "K": [[1000.0, 0, size / 2 - offset[0]], [0, 1000.0, size / 2 - offset[1]],
                                          [0, 0, 1]], "dist": [0] * 5},
                         "target": {"circles": [{"center": [0, 0, 1000.0], "radius": float(radius),
                                                 "normal": [np.sin(t) * np.cos(w), np.sin(t) * np.sin(w),
                                                            -np.cos(t)]}]},
                         "polarity": "dark", "background": background, "foreground": foreground, "blur_px": blur,
                         "noise": noise, "bit_depth": 16, "seed": seed})
    e = truth["circles"][0]["ellipse_px"]
    return img, np.array([*e["center"], *e["semi_axes"], np.radians(e["angle_deg"])])


def rot_x(deg):
    a = np.radians(deg)
    return [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]


def seed_plate(tilt_deg=13.0, kappa1=0.0, sx=1.0, polarity="bright", noise=1.0, blur=0.7, seed=1,
               T=(-92.5, -74.0, 864.0), **extra):
    """The seed's plate: 6 x 5 circles of 25 mm on a 37 mm pitch, about 864 mm away, through a 25 mm lens."""
    scene = {"camera": {"model": "tsai", "width": 640, "height": 480, "f": 25.0, "kappa1": kappa1, "sx": sx,
                        "Cx": 321.0, "Cy": 238.0, "dx": 0.017255, "dy": 0.013415, "Ncx": 510, "Nfx": 640,
                        "R": rot_x(tilt_deg), "T": list(T)},
             "target": {"grid": {"rows": 5, "cols": 6, "pitch": 37.0, "radius": 12.5}},
             "polarity": polarity, "blur_px": blur, "noise": noise, "seed": seed,
             "background": 20 if polarity == "bright" else 200, "foreground": 200 if polarity == "bright" else 20}
    scene.update(extra)
    return render(scene)


WASHER_CAMERA = {"model": "opencv", "width": 320, "height": 240, "K": [[400, 0, 160], [0, 400, 120], [0, 0, 1]],
                 "dist": [0] * 5}


def washer(R_world_from_target, T, radii=(40.0, 30.0), noise=1.0, rng=None, supersample=16):
    """A bright washer seen by `WASHER_CAMERA`: its edges (``radii``) nested, rendered as a ring (16 bits, then
    levels 20 to 190 and white noise ``noise`` from ``rng``): ``(image, truth)``."""
    rng = np.random.default_rng(1) if rng is None else rng
    img, truth = render({"camera": WASHER_CAMERA, "target": {"circles": [{"id": k, "center": [0, 0, 0], "radius": r}
                                                                         for k, r in enumerate(radii)]},
                         "target_pose": {"R": R_world_from_target, "T": T}, "noise": 0, "blur_px": 0.7, "bit_depth": 16,
                         "polarity": "bright", "background": 0, "foreground": 65535, "supersample": supersample})
    return 20 + 170.0 * (img / 65535.0) + rng.normal(0, noise, img.shape), truth


def match(found_centers, truth_centers):
    """Index of the nearest truth centre for each found one."""
    f = np.asarray(found_centers, dtype=float)
    t = np.asarray(truth_centers, dtype=float)
    return np.argmin(np.linalg.norm(f[:, None] - t[None], axis=2), axis=1)


def halcon_descr(rows=7, cols=7, mark_dist=0.0125, diameter_ratio=0.5, z="z 0"):
    """A HALCON plate description as gen_caltab writes one (metres; the origin at the grid's centre, x to the
    right, y down, rows from the top), with its rim, frame, corner triangle and frame width lines."""
    half_w, half_h, r = (cols + 1) * mark_dist / 2, (rows + 1) * mark_dist / 2, mark_dist * diameter_ratio / 2
    lines = ["# Plate Description Version 2", "# (generated by gen_caltab)", "#", f"# {rows} rows x {cols} columns",
             "", "# Number of marks in y-dimension (rows)", f"r {rows}", "",
             "# Number of marks in x-dimension (columns)", f"c {cols}", "",
             "# offset of coordinate system in z-dimension [meter] (optional):", z, "",
             "# rim of the calibration plate (min x, max y, max x, min y) [meter]:",
             f"o {-half_w - mark_dist / 10:g} {half_h + mark_dist / 10:g} {half_w + mark_dist / 10:g} "
             f"{-half_h - mark_dist / 10:g}",
             "# outer border of the black frame (min x, max y, max x, min y) [meter]:",
             f"i {-half_w:g} {half_h:g} {half_w:g} {-half_h:g}",
             "# triangular corner mark given by two corner points (x,y, x,y) [meter]",
             f"t {-half_w:g} {-half_h + mark_dist:g} {-half_w + mark_dist:g} {-half_h:g}",
             "# width of the black frame [meter]:", f"w {mark_dist / 4:g}", "",
             "# calibration marks: x y radius [meter]"]
    for i in range(rows):
        y = (i - (rows - 1) / 2) * mark_dist
        lines += ["", f"# calibration marks at y = {y:g} m"]
        lines += [f"{(j - (cols - 1) / 2) * mark_dist:g} {y:g} {r:g}" for j in range(cols)]
    return "\n".join(lines) + "\n"


HALCON_SEED_LIKE = {"Focus": 0.025, "Kappa": -1500.0, "Sx": 1.375e-5, "Sy": 1.3415e-5, "Cx": 321.0, "Cy": 238.0,
                    "ImageWidth": 640, "ImageHeight": 480}  # the seed's camera as HALCON's division model (metres)


def halcon_cam_par(**params):
    """A HALCON camera parameter file as write_cam_par writes one: each parameter's line, its type line and its
    description (``params`` name the parameters, HALCON_SEED_LIKE's by default, in their order)."""
    params = {**HALCON_SEED_LIKE, **params}
    lines = ["# INTERNAL CAMERA PARAMETERS", "", "ParGroup: Camera: Parameter;", '\t"Internal camera parameters";', ""]
    for name, value in params.items():
        kind = "INT:1:32768;" if name.startswith("Image") else "DOUBLE::;"
        lines += [f"{name}:{name.lower()[:5]}:\t{value};", f"\t{kind}", f'\t"{name} of the camera";', ""]
    return "\n".join(lines)
