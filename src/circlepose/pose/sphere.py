"""Sphere centre from its image conic and known radius (seed Section IV, eqs. 50-56).

Contract
--------
Input: the image-plane conic of a sphere's occluding contour, the effective
focal length ``f`` and the sphere's radius ``r``. Output: the sphere's
centre in the camera frame; it is unique.

Method
------
The rays tangent to a sphere form a right circular cone around the line
from the lens centre to the sphere's centre (eqs. 52-55). In the central
frame of the cone (`eig3.sym3_eig`, eq. 10) it reads
``l X^2 + l Y^2 + l3 Z^2 = 0`` with half-angle ``tan^2 a = -l3 / l``, and
``sin a = r / distance``, so (eq. 56)::

    center = r sqrt((l - l3) / -l3) e3

with ``e3`` the cone's axis toward ``+z``. This is exact: the centre does
not project to the ellipse's centre (the approximation many tools use).
With noise the two positive eigenvalues differ; ``l`` is their mean.

Degenerate input
----------------
As `circle.circle_pose`; batched rows that have no solution come back as
NaN with a `cone.PoseStatus` code (``return_status=True``); a single conic
raises ``ValueError``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..eig3 import sym3_eig
from ._inputs import conic_rows, per_row
from .cone import PoseStatus, classify_cone_eigenvalues, cone_from_conic, status_message


@numba.njit(cache=True, error_model="numpy")
def _sphere_kernel(conics, focal, radius, center, status):
    nf, nr = focal.shape[0], radius.shape[0]
    for i in range(conics.shape[0]):
        r = radius[i if nr > 1 else 0]
        q00, q01, q02, q11, q12, q22, st = cone_from_conic(
            conics[i, 0], conics[i, 1], conics[i, 2], conics[i, 3], conics[i, 4], conics[i, 5],
            focal[i if nf > 1 else 0],
        )
        l1, l2, l3, e1, e2, e3, ok = sym3_eig(q00, q01, q02, q11, q12, q22)
        if st == 0:
            st = classify_cone_eigenvalues(l1, l3) if ok else 6
        if st == 0 and not (math.isfinite(r) and r > 0.0):
            st = 3
        lm = 0.5 * (l1 + l2)
        dist = r * math.sqrt(max((lm - l3) / -l3, 0.0))  # eq. (56)
        if st == 0 and not math.isfinite(dist):  # (|e3| = 1: the centre is finite with it)
            st = 8  # OVERFLOW
        for a in range(3):
            center[i, a] = dist * e3[a] if st == 0 else np.nan
        status[i] = st


def sphere_center(conics, focal, radius, *, return_status: bool = False):
    """Centres of spheres of known radius from their image conics.

    Parameters
    ----------
    conics : array_like, (N, 6) or (N, 3, 3), or a single (6,) / (3, 3)
    focal, radius : float or (N,) array
    return_status : bool
        Also return the ``(N,)`` `PoseStatus` codes.

    Returns
    -------
    center : ndarray, (N, 3) (or (3,) for a single conic)
        Camera frame; NaN rows where ``status != 0``.

    Examples
    --------
    The seed's Section V-A-3 example (f = 3, r = 5):

    >>> sphere_center([300, -200, 255, -720, -900, 1800], 3.0, 5.0).round(6)
    array([20., 25., 30.])
    """
    coeffs, single = conic_rows(conics)
    n = coeffs.shape[0]
    center = np.empty((n, 3))
    status = np.empty(n, dtype=np.int8)
    _sphere_kernel(coeffs, per_row(focal, n, "focal"), per_row(radius, n, "radius"), center, status)
    if single:
        if status[0] != PoseStatus.OK:
            raise ValueError(status_message(status[0]))
        center, status = center[0], status[0]
    return (center, status) if return_status else center
