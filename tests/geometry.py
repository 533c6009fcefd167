"""Random circles and spheres in front of a camera, with samplers pushed to the singular cases."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

EPS = np.finfo(float).eps


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotate_about(axis, angle, v):
    """Rodrigues: rotate v about the unit axis."""
    axis = unit(axis)
    return v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * np.dot(axis, v) * (1 - np.cos(angle))


def circle_scene(field_deg, azimuth_deg, distance, tilt_deg, tilt_dir_deg):
    """Centre at `distance` along a ray `field_deg` off the optical axis; normal tilted
    `tilt_deg` from the line of sight (0 = head-on), facing the camera."""
    f, a = np.radians(field_deg), np.radians(azimuth_deg)
    ray = np.array([np.sin(f) * np.cos(a), np.sin(f) * np.sin(a), np.cos(f)])
    center = distance * ray
    perp = unit(np.cross(ray, [0.0, 0.0, 1.0]) if field_deg > 1e-6 else np.array([1.0, 0.0, 0.0]))
    perp = rotate_about(ray, np.radians(tilt_dir_deg), perp)
    normal = rotate_about(perp, np.radians(tilt_deg), -ray)
    return center, unit(normal)


def _pushed(lo, hi, near):
    """Floats in [lo, hi], often very close to the singular value `near`."""
    offsets = st.sampled_from([0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2])
    base = st.floats(lo, hi, allow_nan=False)
    if near == lo:
        close = offsets.map(lambda o: lo + o * (hi - lo))
    else:
        close = offsets.map(lambda o: hi - o * (hi - lo))
    return st.one_of(base, close)


tilts = st.one_of(_pushed(0.0, 89.9, 0.0), _pushed(0.0, 89.9, 89.9))
fields = st.floats(0.0, 60.0)
azimuths = st.floats(0.0, 360.0)
distances_in_radii = st.floats(np.log10(5.0), 4.0).map(lambda e: 10.0**e)
focals = st.floats(np.log10(0.5), 2.0).map(lambda e: 10.0**e)
radii = st.floats(-3.0, 3.0).map(lambda e: 10.0**e)
