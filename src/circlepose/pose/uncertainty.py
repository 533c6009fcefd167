"""How well each circle pose is known: the ellipse's covariance carried through `circle.circle_pose`.

Contract
--------
Input: per circle the fitted ellipse ``q = (xc, yc, a, b, angle_rad)`` in
some plane coordinates, its covariance ``(5, 5)`` (from the image stage's
fit, `fit.EllipseFit.cov`), the homography ``H_image_from_q`` (3 x 3) that
carries those coordinates to the image plane ``z = f`` (for the image
stage's "ideal pixels", ``inv(camera.H_px_from_image)``), the focal length
and the radius. Output: for each of the two solutions, the covariance of the
centre ``(3, 3)`` and of the normal ``(3, 3)`` in the camera frame, to first
order: ``J cov J^T`` with ``J = d pose / d q``.

Method
------
``J`` by central differences of the closed-form pose (each step 1e-4 of the
parameter's own standard deviation, floored, well inside the linear regime
and far above rounding); the perturbed solutions are matched to the nominal
ones by their normals, since `circle_pose` does not order the pair. The
pose is smooth in ``q`` away from a head-on view, where the two solutions
merge and the normal's direction within the tilt is undetermined: there the
normal's spread is that of the merged pair and is still what the data allow.

Returns zeros (never NaN) for a solution that is not valid; infinities when
the covariance is.
"""

from __future__ import annotations

import numpy as np

from ..conics import ellipse_to_conic, transform_conic
from .circle import circle_pose

__all__ = ["pose_covariance", "angle_std_deg"]


def _poses(q, Hinv, focal, radius):
    conic = transform_conic(ellipse_to_conic(q[:, :2], q[:, 2:4], np.degrees(q[:, 4])), Hinv)
    return circle_pose(conic, focal, radius)


def pose_covariance(q, cov, H_image_from_q, focal, radius, nominal=None):
    """``(center_cov, normal_cov)``, each ``(N, 2, 3, 3)``, for ellipses ``q`` ``(N, 5)`` with covariances ``(N, 5, 5)``.

    ``nominal``: the `circle_pose` of the same ellipses, when the caller has it already.
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    cov = np.asarray(cov, dtype=float).reshape(len(q), 5, 5)
    Hinv = np.asarray(H_image_from_q, dtype=float)
    nominal = _poses(q, Hinv, focal, radius) if nominal is None else nominal
    sd = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, np.inf))
    steps = np.where(np.isfinite(sd) & (sd > 0), 1e-4 * sd, 1e-7)
    n = len(q)
    Jc = np.zeros((n, 2, 3, 5))
    Jn = np.zeros((n, 2, 3, 5))
    # All ten perturbed sets in one batch (`circle_pose` is vectorised; ten calls cost 3x as much).
    dq = np.zeros((5, n, 5))
    dq[np.arange(5), :, np.arange(5)] = steps.T
    focal10, radius10 = (np.tile(np.broadcast_to(np.asarray(v, dtype=float), (n,)), 10) for v in (focal, radius))
    both = _poses(np.concatenate([q + dq, q - dq]).reshape(10 * n, 5), Hinv, focal10, radius10)
    for k in range(5):
        for part, sign in ((k, 1.0), (5 + k, -1.0)):
            rows = slice(part * n, (part + 1) * n)
            center, normal, valid = both.center[rows], both.normal[rows], both.valid[rows]
            # Match each nominal solution to the nearer perturbed one.
            same = np.abs(np.einsum("nja,nja->nj", nominal.normal, normal))
            swap = np.abs(np.einsum("nja,nja->nj", nominal.normal, normal[:, ::-1]))
            order = np.where((swap > same).any(axis=1) & valid.all(axis=1), 1, 0)
            c = np.where(order[:, None, None] == 1, center[:, ::-1], center)
            m = np.where(order[:, None, None] == 1, normal[:, ::-1], normal)
            Jc[..., k] += sign * c / (2 * steps[:, k, None, None])
            Jn[..., k] += sign * m / (2 * steps[:, k, None, None])
    with np.errstate(invalid="ignore"):
        center_cov = np.einsum("njak,nkl,njbl->njab", Jc, cov, Jc)
        normal_cov = np.einsum("njak,nkl,njbl->njab", Jn, cov, Jn)
    bad = ~nominal.valid
    center_cov[bad] = 0.0
    normal_cov[bad] = 0.0
    return center_cov, normal_cov


def angle_std_deg(normal_cov):
    """The RMS angle (degrees) by which a unit normal with covariance ``normal_cov`` (..., 3, 3) misses the truth."""
    return np.degrees(np.sqrt(np.clip(np.trace(normal_cov, axis1=-2, axis2=-1), 0, np.inf)))
