"""Circle pose from its image conic and known radius (seed Sections III-A, III-B-1).

Contract
--------
Input: an image-plane conic ``[A, B, C, D, E, F]`` (undistorted, metric, on
the plane ``z = f`` of the camera frame), the effective focal length ``f`` and
the circle's radius ``r``. Output: every circle of radius ``r`` in front of the
camera whose image is that conic: its centre and unit normal in the camera
frame, the normal facing the camera (``normal . center < 0``).

Method
------
The cone ``X^T Q X = 0`` through the lens centre and the conic
(`cone.cone_from_conic`, eq. 3 and 34) is rotated to its central form
``l1 X^2 + l2 Y^2 + l3 Z^2 = 0`` (eqs. 6-11, 18) by the eigenvectors
``e1, e2, e3`` of ``Q``, ordered ``l1 >= l2 > 0 > l3`` and ``e3`` toward
``+z``. Planes cutting it in circles (eqs. 23-31; case II when
``l1 > l2``) have, in the central frame, the normals::

    n = (+-sqrt((l1 - l2)/(l1 - l3)), 0, sqrt((l2 - l3)/(l1 - l3)))     (31)

On such a plane the cone's quadratic form is ``l2 |u|^2``; the circle's
centre is where the form's gradient is normal to the plane,
``c ~ Q^-1 n``, and its radius fixes the scale. This is eqs. (36)-(42)
(the seed's ``A = l2``, ``p = Z'_o``) in closed form::

    c = r / sqrt(-l1 l3) * (l3 n_x, 0, l1 n_z),   n . c = r l2 / sqrt(-l1 l3) > 0   (41)

and in the camera frame ``center = [e1 e2 e3] c``,
``normal = -[e1 e2 e3] n`` (flipped to face the camera).

Solutions
---------
Two in general, equally valid from one image (the seed resolves them with a
second image: `two_view`). When ``l1 - l2 <= HEAD_ON_RTOL (l1 - l3)`` the
view is head-on (case IV, eq. 33): one solution, ``valid[:, 1]`` False. The
order of the two is not meaningful.

Degenerate input
----------------
Non-finite coefficients, ``f <= 0``, ``r <= 0``, hyperbolas, parabolas, line
pairs (a plane through the lens centre, where the seed's method fails),
imaginary ellipses, rank-deficient cones and poses beyond float64's range give no solution and a
`cone.PoseStatus` code per row; a single conic raises ``ValueError``.

Accuracy
--------
Backward stable: the result is the exact pose of a conic within a few ulps
of the input. How far that moves the pose is the problem's own condition
(``docs/conventions.md``, "Accuracy"): the distance has relative error about
``eps / |l3|`` (``l3 ~ -(r/distance)^2``), the normal about
``min(eps / tilt, sqrt(eps))`` near head-on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..eig3 import sym3_eig
from ._inputs import conic_rows, per_row
from .cone import PoseStatus, classify_cone_eigenvalues, cone_from_conic, status_message

# Below this relative eigenvalue gap (rounding noise: the gap itself is exact
# to a few eps) the two solutions differ by under 2 sqrt(HEAD_ON_RTOL) ~ 4e-8
# rad, the head-on resolution of float64 coefficients: report one.
HEAD_ON_RTOL = 8 * np.finfo(float).eps


@dataclass(frozen=True)
class CirclePose:
    """Both solutions per conic, camera frame.

    Attributes
    ----------
    center, normal : ndarray, (N, 2, 3)
        Zero where ``valid`` is False (never NaN); always mask with ``valid``.
    valid : ndarray of bool, (N, 2)
    status : ndarray of int8, (N,)
        `PoseStatus` codes; ``reasons`` gives them in words.
    """

    center: np.ndarray
    normal: np.ndarray
    valid: np.ndarray
    status: np.ndarray

    @property
    def reasons(self) -> list[str]:
        return [status_message(s) for s in np.atleast_1d(self.status)]


@numba.njit(cache=True, error_model="numpy", inline="always")
def circle_from_cone(q00, q01, q02, q11, q12, q22, r):
    """Both solutions for one scaled cone (`cone.cone_from_conic`).

    Returns ``(status, count, c0, n0, c1, n1)``: `PoseStatus` code, number of
    solutions (0, 1 head-on, or 2) and centres and normals as 3-tuples, zero
    when not a solution. Branch-free, for the vectorised kernel.
    """
    l1, l2, l3, e1, e2, e3, ok = sym3_eig(q00, q01, q02, q11, q12, q22)
    st = classify_cone_eigenvalues(l1, l3) if ok else 6
    good = st == 0
    g = l1 - l3
    d12 = max(l1 - l2, 0.0)
    ig = 1.0 / g
    # max(., 0) both guards rounding and lets LLVM use the vector sqrt.
    nz = math.sqrt(max((l2 - l3) * ig, 0.0))
    k = r / math.sqrt(max(-l1 * l3, 1e-300))
    head_on = d12 <= HEAD_ON_RTOL * g
    nx = math.sqrt(max(d12 * ig, 0.0))
    nx = 0.0 if head_on else nx
    count = (1 if head_on else 2) if good else 0
    # Eq. (41) in the central frame, rotated to the camera frame; the second
    # solution mirrors n_x. Slots that are not solutions are zero (selects).
    cx, cz = k * l3 * nx, k * l1 * nz
    s0, s1 = good, count == 2
    c0 = (cx * e1[0] + cz * e3[0], cx * e1[1] + cz * e3[1], cx * e1[2] + cz * e3[2])
    c1 = (cz * e3[0] - cx * e1[0], cz * e3[1] - cx * e1[1], cz * e3[2] - cx * e1[2])
    # (0 - x, not -x: a head-on normal's zero components come out +0.0, not the -0.0 that JSON prints.)
    n0 = (0.0 - (nx * e1[0] + nz * e3[0]), 0.0 - (nx * e1[1] + nz * e3[1]), 0.0 - (nx * e1[2] + nz * e3[2]))
    n1 = (nx * e1[0] - nz * e3[0], nx * e1[1] - nz * e3[1], nx * e1[2] - nz * e3[2])
    z = (0.0, 0.0, 0.0)
    return st, count, c0 if s0 else z, n0 if s0 else z, c1 if s1 else z, n1 if s1 else z


# Rows per block. The compiled loop vectorises only over unit-stride arrays,
# so each block is gathered into (8, BLOCK) columns, solved, and scattered.
_BLOCK = 256


@numba.njit(cache=True, error_model="numpy", inline="always")
def _solve_block(a, m, o):
    """Rows ``a[0:6]`` conic, ``a[6]`` focal, ``a[7]`` radius; results into ``o`` (13, m)."""
    for j in range(m):
        q00, q01, q02, q11, q12, q22, st = cone_from_conic(a[0, j], a[1, j], a[2, j], a[3, j], a[4, j], a[5, j], a[6, j])
        r = a[7, j]
        good_r = math.isfinite(r) and r > 0.0
        st2, count, c0, n0, c1, n1 = circle_from_cone(q00, q01, q02, q11, q12, q22, r if good_r else 1.0)
        st = st if st != 0 else (st2 if good_r else 3)  # BAD_RADIUS
        # A radius near float64's top overflows the scale (inf * 0 is NaN): said, never a NaN pose.
        finite = math.isfinite(c0[0] + c0[1] + c0[2] + c1[0] + c1[1] + c1[2])
        st = 8 if st == 0 and not finite else st  # OVERFLOW
        keep = st == 0  # a select, not a product: garbage lanes may hold NaN
        for k in range(3):
            o[k, j] = c0[k] if keep else 0.0
            o[3 + k, j] = n0[k] if keep else 0.0
            o[6 + k, j] = c1[k] if keep else 0.0
            o[9 + k, j] = n1[k] if keep else 0.0
        o[12, j] = 4 * st + (count if keep else 0)


@numba.njit(cache=True, error_model="numpy")
def _circle_pose_kernel(conics, focal, radius, center, normal, valid, status):
    n, nf, nr = conics.shape[0], focal.shape[0], radius.shape[0]
    a = np.empty((8, _BLOCK))
    o = np.empty((13, _BLOCK))
    for s in range(0, n, _BLOCK):
        m = min(_BLOCK, n - s)
        for j in range(m):
            for k in range(6):
                a[k, j] = conics[s + j, k]
            a[6, j] = focal[s + j if nf > 1 else 0]
            a[7, j] = radius[s + j if nr > 1 else 0]
        _solve_block(a, m, o)
        for j in range(m):
            i = s + j
            for k in range(3):
                center[i, 0, k] = o[k, j]
                normal[i, 0, k] = o[3 + k, j]
                center[i, 1, k] = o[6 + k, j]
                normal[i, 1, k] = o[9 + k, j]
            code = int(o[12, j])
            status[i] = code // 4
            valid[i, 0] = code % 4 >= 1
            valid[i, 1] = code % 4 == 2


def circle_pose(conics, focal, radius) -> CirclePose:
    """Centres and normals of circles of known radius from their image conics.

    Parameters
    ----------
    conics : array_like, (N, 6) or (N, 3, 3), or a single (6,) / (3, 3)
        Image-plane conics (``docs/conventions.md``).
    focal : float or (N,) array
        Effective focal length, the distance of the image plane (1 for
        normalised coordinates).
    radius : float or (N,) array
        Circle radius; lengths come out in its unit.

    Returns
    -------
    CirclePose
        ``center``, ``normal`` (N, 2, 3), ``valid`` (N, 2), ``status`` (N,);
        for a single conic the batch axis is dropped.

    Raises
    ------
    ValueError
        On wrong shapes, or for a single conic that has no solution.

    Examples
    --------
    The seed's Section V-A-1 example (f = 1, r = 4):

    >>> p = circle_pose([204.024, -102.452, 225.0, -127.567, -177.452, 66.976], 1.0, 4.0)
    >>> p.center.round(2)
    array([[11.98, 13.34, 27.9 ],
           [11.83, 13.66, 27.81]])
    >>> circle_pose([1, 0, -1, 0, 0, -1], 1.0, 4.0)
    Traceback (most recent call last):
    ...
    ValueError: conic is not an ellipse (a hyperbola, parabola or line pair; a circle whose plane passes through the lens centre images as a line)
    """
    coeffs, single = conic_rows(conics)
    n = coeffs.shape[0]
    f = per_row(focal, n, "focal")
    r = per_row(radius, n, "radius")
    center = np.empty((n, 2, 3))
    normal = np.empty((n, 2, 3))
    valid = np.empty((n, 2), dtype=np.bool_)
    status = np.empty(n, dtype=np.int8)
    _circle_pose_kernel(coeffs, f, r, center, normal, valid, status)
    if single:
        if status[0] != PoseStatus.OK:
            raise ValueError(status_message(status[0]))
        return CirclePose(center[0], normal[0], valid[0], status[0])
    return CirclePose(center, normal, valid, status)
