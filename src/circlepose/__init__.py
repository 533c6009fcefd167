"""circlepose: 3-D location of circular features and spheres from camera images.

The system of Safaee-Rad, Tchoukanov, Smith and Benhabib, "Three-dimensional
location estimation of circular features for machine vision", IEEE Trans.
Robotics and Automation 8(5), 1992. Conventions: ``docs/conventions.md``.

Names are imported on first use (PEP 562), so the command line's ``--help``
does not wait for numba and OpenCV.
"""

import importlib

__version__ = "0.1.0"

_NAMES = {
    "CirclePose": ".pose", "PoseStatus": ".pose", "TwoViewPose": ".pose", "circle_pose": ".pose",
    "sphere_center": ".pose", "two_view_pose": ".pose",
    "OpenCVCamera": ".camera", "TsaiCamera": ".camera", "DivisionCamera": ".camera",
    "load_camera": ".camera_file", "save_camera": ".camera_file", "camera_from_dict": ".camera_file",
    "as_camera": ".camera_file", "load_target": ".target", "target_from_dict": ".target",
    "as_target": ".target",
    "find_ellipses": ".ellipses", "calibrate_images": ".calibration.multiview", "locate": ".location",
}
_MODULES = {"conics", "forward", "camera", "camera_file", "ellipses", "simulate", "seed", "pose", "calibration",
            "fit", "edges", "detect", "refine", "target", "eig3", "location", "grid"}

__all__ = sorted(_NAMES) + ["conics", "forward"]


def __getattr__(name):
    if name in _NAMES:
        return getattr(importlib.import_module(_NAMES[name], __name__), name)
    if name in _MODULES:
        return importlib.import_module("." + name, __name__)
    raise AttributeError(f"module 'circlepose' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_NAMES) | _MODULES)
