"""Rendered test scenes (circlepose.simulate) with known geometry."""

import numpy as np

from circlepose.simulate import render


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


def match(found_centers, truth_centers):
    """Index of the nearest truth centre for each found one."""
    f = np.asarray(found_centers, dtype=float)
    t = np.asarray(truth_centers, dtype=float)
    return np.argmin(np.linalg.norm(f[:, None] - t[None], axis=2), axis=1)
