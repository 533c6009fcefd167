"""The cone through the lens centre and an image-plane conic, and row status.

An image-plane conic ``A x^2 + B xy + C y^2 + D x + E y + F = 0`` on the
plane ``z = f`` of the camera frame spans, with the lens centre, the cone
``X^T Q X = 0`` of camera-frame points (substitute ``x = f X/Z``,
``y = f Y/Z`` and divide by ``f^2 / Z^2``)::

    Q = [[A,       B/2,     D/(2f)],
         [B/2,     C,       E/(2f)],
         [D/(2f),  E/(2f),  F/f^2 ]]

This is the seed's eq. (3) carried to the camera frame by eq. (34) (its
translation from the image frame cancels ``u, v, w, d``), up to the factor
``f^2``; with this scaling its Section V-A eigenvalues come out as printed.

`cone_from_conic` scales ``Q`` to ``max |q| = 1``, orients it so that its
upper-left block is positive definite and reports why a row has no pose.
"""

from __future__ import annotations

import enum
import math

import numba

from ..conics import DEGENERATE_RTOL


class PoseStatus(enum.IntEnum):
    """Why a row has (or has no) solution; ``MESSAGES`` says it in words."""

    OK = 0
    NOT_FINITE = 1
    BAD_FOCAL = 2
    BAD_RADIUS = 3
    NOT_ELLIPSE = 4
    IMAGINARY = 5
    DEGENERATE = 6
    OVERFLOW = 8  # (7 is `two_view`'s: no consistent pair)


MESSAGES = {
    PoseStatus.OK: "ok",
    PoseStatus.NOT_FINITE: "conic coefficients must be finite numbers",
    PoseStatus.BAD_FOCAL: "focal length must be a finite number > 0",
    PoseStatus.BAD_RADIUS: "radius must be a finite number > 0",
    PoseStatus.NOT_ELLIPSE: "conic is not an ellipse (a hyperbola, parabola or line pair; "
    "a circle whose plane passes through the lens centre images as a line)",
    PoseStatus.IMAGINARY: "conic is an imaginary ellipse (no real points)",
    PoseStatus.DEGENERATE: "conic is degenerate (a single point or too ill-conditioned to invert)",
    PoseStatus.OVERFLOW: "the pose is beyond float64's range (a radius or motion near 1e308 in these units?)",
}


def status_message(code: int) -> str:
    return MESSAGES[PoseStatus(int(code))]


@numba.njit(cache=True, error_model="numpy", inline="always")
def cone_from_conic(A, B, C, D, E, F, f):
    """Scaled cone matrix entries ``(q00, q01, q02, q11, q12, q22)`` and a status.

    Branch-free, for the vectorised solver loops. On a status other than OK
    the entries are meaningless (but finite).
    """
    finite = (
        math.isfinite(A) and math.isfinite(B) and math.isfinite(C)
        and math.isfinite(D) and math.isfinite(E) and math.isfinite(F)
    )
    good_f = math.isfinite(f) and f > 0.0
    g = 1.0 / f if good_f else 1.0
    q00, q01, q02 = A, 0.5 * B, 0.5 * D * g
    q11, q12, q22 = C, 0.5 * E * g, F * g * g
    s = max(abs(q00), abs(q01), abs(q02), abs(q11), abs(q12), abs(q22))
    scalable = s > 0.0 and math.isfinite(s)
    s = s if scalable else 1.0
    s = -s if q00 + q11 < 0.0 else s
    s = 1.0 / s
    q00, q01, q02, q11, q12, q22 = q00 * s, q01 * s, q02 * s, q11 * s, q12 * s, q22 * s
    # Upper-left block eigenvalues; both > 0 exactly when the conic is an ellipse.
    mean = 0.5 * (q00 + q11)
    hd = 0.5 * (q00 - q11)
    rad = math.sqrt(hd * hd + q01 * q01)
    ellipse = mean - rad > DEGENERATE_RTOL * (mean + rad)
    st = 0 if ellipse else 4  # NOT_ELLIPSE
    st = st if scalable else 6  # DEGENERATE
    st = st if good_f else 2  # BAD_FOCAL
    st = st if finite else 1  # NOT_FINITE
    if not (finite and good_f and scalable):
        q00, q01, q02, q11, q12, q22 = 1.0, 0.0, 0.0, 1.0, 0.0, -1.0
    return q00, q01, q02, q11, q12, q22, st


@numba.njit(cache=True, error_model="numpy", inline="always")
def classify_cone_eigenvalues(l1, l3):
    """Status from the largest and smallest cone eigenvalues (block already definite).

    By interlacing ``l2 >= `` the block's smaller eigenvalue ``> 0``, so only
    the sign of ``l3`` is left: negative for a real ellipse.
    """
    st = 6 if l3 >= -DEGENERATE_RTOL * l1 else 0  # DEGENERATE
    return 5 if l3 > DEGENERATE_RTOL * l1 else st  # IMAGINARY


def cone_matrix(conics, focal):
    """Unscaled cone matrices ``(..., 3, 3)`` (the formula above), for display and tests."""
    import numpy as np

    c = np.asarray(conics, dtype=float)
    f = np.asarray(focal, dtype=float)
    A, B, C, D, E, F = np.moveaxis(c, -1, 0)
    rows = [[A, B / 2, D / (2 * f)], [B / 2, C, E / (2 * f)], [D / (2 * f), E / (2 * f), F / (f * f)]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)
