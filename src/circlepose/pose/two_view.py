"""Circle of unknown radius from two views with known camera motion (seed Section III-B-2).

Contract
--------
Input: the image-plane conics of one circle in two views, the focal length
of each, and the camera motion between them: either the seed's case, the
camera moved ``shift`` along its own ``+z`` (eqs. 43-49), or any rigid
motion ``X_cam2 = R_cam2_from_cam1 X_cam1 + t_cam2_from_cam1``. Output: the
radius, the centre and the normal in the first camera's frame (normal
facing camera 1), and how well the views agree.

Method
------
Each view alone fixes the circle up to scale: with unit radius
(`circle.circle_pose`) its two solutions are ``(r c_k, n_k)``. The true
solutions ``i`` of view 1 and ``j`` of view 2 satisfy::

    R n1_i = +-n2_j,        r (c2_j - R c1_i) = t

The seed's eq. (45) is the z-row of the second equation for ``R = I``,
``t = (0, 0, -h)``; here ``r`` is its least-squares solution over all three
rows, ``r = t . w / |w|^2`` with ``w = c2_j - R c1_i``. Of the (up to four)
pairs, the one with the smallest ``angle(R n1_i, n2_j) + |r w - t| / |t|``
and ``r > 0`` is chosen (the seed's sign tests, eq. 48, do the same for
noise-free data). The reported centre and normal average the two views'
estimates, carried to camera 1.

Solutions
---------
One per row. ``normal_angle_deg`` and ``center_residual`` (in the length
unit of ``t``) are the chosen pair's disagreement: zero for exact data.

Degenerate input
----------------
Rows with a view that has no solution, or a zero motion, or no pair with
``r > 0``, are not valid (zeros, a `cone.PoseStatus` code); a single pair
raises ``ValueError``. A motion along the line of sight of the circle's
centre with both views head-on leaves the radius unobservable beyond the
first order; expect large residuals then.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._inputs import conic_rows
from .circle import circle_pose
from .cone import PoseStatus, status_message

# Status for rows where both views are fine but no pair is consistent.
NO_CONSISTENT_PAIR = 7
_EXTRA_MESSAGES = {
    NO_CONSISTENT_PAIR: "the two views admit no common circle in front of both cameras "
    "(check the motion's direction and units)",
}


def two_view_message(code: int) -> str:
    return _EXTRA_MESSAGES.get(int(code)) or status_message(code)


@dataclass(frozen=True)
class TwoViewPose:
    """One circle per row, first camera's frame; zeros where not ``valid``."""

    radius: np.ndarray  # (N,)
    center: np.ndarray  # (N, 3)
    normal: np.ndarray  # (N, 3)
    normal_angle_deg: np.ndarray  # (N,)
    center_residual: np.ndarray  # (N,)
    valid: np.ndarray  # (N,)
    status: np.ndarray  # (N,)


def two_view_pose(conics1, conics2, focal, *, shift=None, R_cam2_from_cam1=None, t_cam2_from_cam1=None,
                  focal2=None) -> TwoViewPose:
    """Radius, centre and normal of circles seen in two views.

    Parameters
    ----------
    conics1, conics2 : array_like, (N, 6) or (N, 3, 3), or single
        Image-plane conics of the same circles in view 1 and view 2.
    focal : float or (N,) array
        Focal length of view 1 (and of view 2 unless `focal2` is given).
    shift : float, optional
        The seed's motion: the camera moved this far along its own ``+z``.
    R_cam2_from_cam1, t_cam2_from_cam1 : (3, 3) and (3,), optional
        Any rigid motion instead of `shift`.

    Examples
    --------
    The seed's Section V-A-2 example (f = 1, h = 20):

    >>> p = two_view_pose([204.024, -102.452, 225.0, -127.567, -177.452, 66.976],
    ...                   [103.661, -173.205, 160.770, -37.062, -300.0, 267.904], 1.0, shift=20.0)
    >>> round(float(p.radius), 3), p.center.round(2)
    (4.0, array([11.83, 13.66, 27.81]))
    """
    if (shift is None) == (t_cam2_from_cam1 is None):
        raise ValueError("give either shift or t_cam2_from_cam1 (with R_cam2_from_cam1)")
    if shift is not None:
        shift = float(shift)
        if not np.isfinite(shift) or shift == 0:  # (zero: "no common circle", which sent users to the direction)
            raise ValueError(f"shift must be a finite number other than 0 (the camera moves between the views), "
                             f"got {shift!r}")
        R = np.eye(3)
        t = np.array([0.0, 0.0, -shift])
    else:
        R = np.eye(3) if R_cam2_from_cam1 is None else np.asarray(R_cam2_from_cam1, dtype=float)
        t = np.asarray(t_cam2_from_cam1, dtype=float)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ValueError("R_cam2_from_cam1 must be (3, 3) and t_cam2_from_cam1 (3,)")
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise ValueError("camera motion must be finite")
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-9 or np.linalg.det(R) < 0:
            raise ValueError("R_cam2_from_cam1 is not a rotation matrix")
        if not np.any(t):  # (a turn about the lens centre shows no depth)
            raise ValueError("the camera motion must not be zero: t_cam2_from_cam1 is [0, 0, 0]")
    c1, single1 = conic_rows(conics1)
    c2, single2 = conic_rows(conics2)
    if c1.shape != c2.shape:
        raise ValueError(f"conics1 and conics2 must have the same shape, got {c1.shape} and {c2.shape}")
    single = single1 and single2
    p1 = circle_pose(c1, focal, 1.0)
    p2 = circle_pose(c2, focal if focal2 is None else focal2, 1.0)
    # The pose scales with the motion: solved for a motion of length about 1 and scaled back by a power of two
    # (exact), so that a long one overflows only where its pose does.
    scale = math.ldexp(1.0, math.frexp(float(np.max(np.abs(t))))[1] - 1)
    t = t / scale
    t_norm = float(np.linalg.norm(t))

    # All four pairs at once: (N, i, j).
    n1 = p1.normal @ R.T  # view-1 normals in camera 2
    cos = np.abs(np.einsum("nia,nja->nij", n1, p2.normal))
    angle = np.arccos(np.clip(cos, 0.0, 1.0))
    w = p2.center[:, None, :, :] - (p1.center @ R.T)[:, :, None, :]  # (N, i, j, 3)
    ww = np.einsum("nija,nija->nij", w, w)
    r = np.einsum("nija,a->nij", w, t) / np.where(ww > 0, ww, 1.0)
    misfit = np.linalg.norm(r[..., None] * w - t, axis=-1)
    ok = p1.valid[:, :, None] & p2.valid[:, None, :] & (ww > 0) & (r > 0) & (t_norm > 0)
    cost = np.where(ok, angle + misfit / max(t_norm, 1e-300), np.inf)
    best = np.argmin(cost.reshape(len(c1), 4), axis=1)
    bi, bj = best // 2, best % 2
    rows = np.arange(len(c1))
    valid = np.isfinite(cost[rows, bi, bj])

    radius = np.where(valid, r[rows, bi, bj], 0.0)
    n1b = p1.normal[rows, bi]
    n2b = p2.normal[rows, bj] @ R  # back to camera 1
    n2b *= np.where(np.einsum("na,na->n", n1b, n2b) < 0, -1.0, 1.0)[:, None]
    normal = n1b + n2b
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    center1 = radius[:, None] * p1.center[rows, bi]
    center2 = (radius[:, None] * p2.center[rows, bj] - t) @ R  # R^T (r c2 - t)
    center = 0.5 * (center1 + center2)
    with np.errstate(over="ignore"):
        radius, center, misfit = radius * scale, center * scale, misfit * scale
    overflow = valid & ~(np.isfinite(radius) & np.isfinite(center).all(axis=1))
    valid &= ~overflow
    radius = np.where(valid, radius, 0.0)

    status = np.where(p1.status != 0, p1.status, p2.status).astype(np.int8)
    status = np.where((status == 0) & ~valid, NO_CONSISTENT_PAIR, status).astype(np.int8)
    status[overflow] = PoseStatus.OVERFLOW
    if t_norm == 0:
        status[:] = NO_CONSISTENT_PAIR
    zero = ~valid
    out = TwoViewPose(
        radius=radius,
        center=np.where(zero[:, None], 0.0, center),
        normal=np.where(zero[:, None], 0.0, normal),
        normal_angle_deg=np.where(zero, 0.0, np.degrees(angle[rows, bi, bj])),
        center_residual=np.where(zero, 0.0, misfit[rows, bi, bj]),
        valid=valid,
        status=status,
    )
    if single:
        if status[0] != PoseStatus.OK:
            raise ValueError(two_view_message(status[0]))
        return TwoViewPose(*(np.asarray(getattr(out, k))[0] for k in out.__dataclass_fields__))
    return out
