"""Forward models: the image-plane conic of a 3-D circle and of a sphere.

Both build the cone ``X^T Q X = 0`` of camera-frame rays (`pose.cone`) and
cut it with the image plane ``z = f``: ``A = Q00, B = 2 Q01, C = Q11,
D = 2 f Q02, E = 2 f Q12, F = f^2 Q22``. Inputs are camera-frame and
batched over a leading axis; outputs are unit-norm coefficients ``(N, 6)``.
"""

from __future__ import annotations

import numpy as np

from .conics import normalize_conic

__all__ = ["circle_conic", "circle_rim", "cone_to_conic", "ellipse_center_shift", "projected_ellipses", "sphere_conic"]


def cone_to_conic(Q, focal) -> np.ndarray:
    """Image-plane conic ``(N, 6)`` of cones ``(N, 3, 3)`` with vertex at the lens centre; ``focal`` a float
    or one per cone ``(N,)``."""
    Q = np.asarray(Q, dtype=float)
    f = np.asarray(focal, dtype=float)
    return normalize_conic(
        np.stack(
            [Q[..., 0, 0], 2 * Q[..., 0, 1], Q[..., 1, 1], 2 * f * Q[..., 0, 2], 2 * f * Q[..., 1, 2],
             f * f * Q[..., 2, 2]],
            axis=-1,
        )
    )


def circle_conic(center_cam, normal_cam, radius, focal) -> np.ndarray:
    """Image-plane conics of circles (centre, unit normal, radius), camera frame.

    A ray ``X`` meets the circle's plane ``n . P = d`` (``d = n . c``) at
    ``P = d X / (n . X)``; ``|P - c| = r`` gives
    ``Q = d^2 I - d (c n^T + n c^T) + (|c|^2 - r^2) n n^T``.
    """
    c = np.asarray(center_cam, dtype=float)
    n = np.asarray(normal_cam, dtype=float)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    r = np.asarray(radius, dtype=float)[..., None, None]
    d = np.einsum("...a,...a->...", n, c)[..., None, None]
    cn = c[..., :, None] * n[..., None, :]
    nn = n[..., :, None] * n[..., None, :]
    cc = np.einsum("...a,...a->...", c, c)[..., None, None]
    Q = d * d * np.eye(3) - d * (cn + np.swapaxes(cn, -1, -2)) + (cc - r * r) * nn
    return cone_to_conic(Q, focal)


def sphere_conic(center_cam, radius, focal) -> np.ndarray:
    """Image-plane conics of spheres' occluding contours, camera frame.

    The tangent cone (seed eq. 54): ``Q = (|c|^2 - r^2) I - c c^T``.
    """
    c = np.asarray(center_cam, dtype=float)
    r = np.asarray(radius, dtype=float)[..., None, None]
    cc = np.einsum("...a,...a->...", c, c)[..., None, None]
    Q = (cc - r * r) * np.eye(3) - c[..., :, None] * c[..., None, :]
    return cone_to_conic(Q, focal)


def plane_axes(normals):
    """Two unit axes ``(u, v)``, each ``(M, 3)``, in the planes of unit ``normals`` (M, 3), with ``(u, v, n)``
    right-handed: ``u`` across x (across y where the normal is near x)."""
    nrm = np.asarray(normals, dtype=float)
    u = np.cross(nrm, np.where(np.abs(nrm[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(nrm, u)


def circle_rim(centers, normals, radii, n):
    """``n`` points evenly round each circle (centre, unit normal, radius), ``(M, n, 3)`` in the circles' frame."""
    centers = np.atleast_2d(np.asarray(centers, dtype=float))
    radii = np.broadcast_to(np.asarray(radii, dtype=float), (len(centers),))
    u, v = plane_axes(np.broadcast_to(np.asarray(normals, dtype=float), centers.shape))
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)[None, :, None]
    return centers[:, None] + radii[:, None, None] * (np.cos(t) * u[:, None] + np.sin(t) * v[:, None])


def projected_ellipses(project, centers, radii, n=48, normals=None):
    """The image ellipses (`fit.EllipseFit`, pixels) of circles and their projected centres ``(M, 2)``.

    The circles lie in the plane ``z = 0`` of the frame of `centers` (a target's),
    or normal to ``normals`` (M, 3) when given;
    `project` maps ``(M, 3)`` points of that frame to ``(M, 2)`` pixels through the
    whole camera (perspective and distortion); each ellipse is fitted to ``n`` projected rim points.
    """
    from .fit import fit_ellipses

    centers = np.asarray(centers, dtype=float)
    rim = circle_rim(centers, [0.0, 0.0, 1.0] if normals is None else normals, radii, n)
    rim_px = np.asarray(project(rim.reshape(-1, 3))).reshape(-1, n, 2)
    return fit_ellipses(rim_px), np.asarray(project(centers)).reshape(-1, 2)


def ellipse_center_shift(project, centers, radii, n=48, normals=None) -> np.ndarray:
    """Projected centre minus the centre of the image ellipse, per circle, in pixels (`projected_ellipses`).

    Adding the shift to a measured ellipse centre gives the projection of the circle's centre.
    """
    fits, ctr_px = projected_ellipses(project, centers, radii, n, normals)
    return ctr_px - np.array([f.center for f in fits])
