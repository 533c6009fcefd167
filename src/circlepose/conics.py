"""Conics: coefficients, symmetric matrices and geometric ellipses.

A conic is ``A x^2 + B xy + C y^2 + D x + E y + F = 0``, stored as the
coefficient vector ``[A, B, C, D, E, F]`` or as the symmetric matrix
``[[A, B/2, D/2], [B/2, C, E/2], [D/2, E/2, F]]`` (``docs/conventions.md``).
The seed writes ``a'x^2 + 2h'xy + b'y^2 + 2g'x + 2f'y + d' = 0`` (its eq. 1),
so ``A=a', B=2h', C=b', D=2g', E=2f', F=d'``.

Every function takes a leading batch axis (``(..., 6)`` coefficients or
``(..., 3, 3)`` matrices) and never raises for one bad row: rows that are not
real ellipses come back as NaN geometry and are named by `classify_conic`.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

import numba
import numpy as np

__all__ = [
    "ConicKind",
    "Ellipse",
    "as_conic_coefficients",
    "ellipse_params_to_conic",
    "classify_conic",
    "conic_to_ellipse",
    "conic_to_ellipse_params",
    "conic_to_matrix",
    "ellipse_to_conic",
    "matrix_to_conic",
    "normalize_conic",
    "transform_conic",
]

# Rank and sign tests are relative to the largest eigenvalue of the
# unit-norm matrix: rounding alone moves eigenvalues by a few eps, so below
# 16 eps the smallest has no trustworthy digit left and the conic is called
# degenerate rather than guessed at.
DEGENERATE_RTOL = 16 * np.finfo(float).eps


class ConicKind(enum.IntEnum):
    """What a conic is; `classify_conic` returns these codes."""

    REAL_ELLIPSE = 0
    IMAGINARY_ELLIPSE = 1
    HYPERBOLA = 2
    PARABOLA = 3
    DEGENERATE = 4  # rank < 3: a line pair, a double line or a point
    NOT_FINITE = 5


class Ellipse(NamedTuple):
    """Geometric ellipse; the angle is the major axis from +x toward +y."""

    center: np.ndarray  # (..., 2)
    semi_axes: np.ndarray  # (..., 2), a >= b
    angle_deg: np.ndarray  # (...,), in [0, 180)


def conic_to_matrix(coeffs) -> np.ndarray:
    """``(..., 6)`` coefficients to ``(..., 3, 3)`` symmetric matrices."""
    c = np.asarray(coeffs, dtype=float)
    if c.shape[-1:] != (6,):
        raise ValueError(f"conic coefficients must have shape (..., 6), got {c.shape}")
    return c[..., _MATRIX_INDEX] * _MATRIX_SCALE  # (one gather: the image stage converts one conic per blob)


# [[A, B/2, D/2], [B/2, C, E/2], [D/2, E/2, F]] from (A, B, C, D, E, F), and back from the upper triangle
_MATRIX_INDEX = np.array([[0, 1, 3], [1, 2, 4], [3, 4, 5]])
_MATRIX_SCALE = np.array([[1.0, 0.5, 0.5], [0.5, 1.0, 0.5], [0.5, 0.5, 1.0]])
_UPPER = (np.array([0, 0, 1, 0, 1, 2]), np.array([0, 1, 1, 2, 2, 2]))
_UPPER_SCALE = np.array([1.0, 2.0, 1.0, 2.0, 2.0, 1.0])


def matrix_to_conic(M) -> np.ndarray:
    """``(..., 3, 3)`` matrices (symmetrised) to ``(..., 6)`` coefficients."""
    M = np.asarray(M, dtype=float)
    if M.shape[-2:] != (3, 3):
        raise ValueError(f"conic matrices must have shape (..., 3, 3), got {M.shape}")
    S = 0.5 * (M + np.swapaxes(M, -1, -2))
    return S[..., _UPPER[0], _UPPER[1]] * _UPPER_SCALE


def as_conic_coefficients(conics) -> np.ndarray:
    """Accept ``(..., 6)`` coefficients or ``(..., 3, 3)`` matrices; return coefficients."""
    c = np.asarray(conics, dtype=float)
    if c.shape[-1:] == (6,):
        return c
    if c.shape[-2:] == (3, 3):
        return matrix_to_conic(c)
    raise ValueError(f"conics must have shape (..., 6) or (..., 3, 3), got {c.shape}")


def normalize_conic(coeffs) -> np.ndarray:
    """Scale each conic to unit Euclidean norm with ``A + C >= 0``.

    The conic's point set does not change. All-zero or non-finite rows come
    back unchanged.
    """
    c = np.asarray(coeffs, dtype=float)
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    sign = np.where(c[..., :1] + c[..., 2:3] < 0, -1.0, 1.0)
    ok = np.isfinite(norm) & (norm > 0)
    return np.where(ok, c * sign / np.where(ok, norm, 1.0), c)


def _ellipse_terms(A, B, C, D, E, F):
    """For conic coefficients with ``A + C >= 0``, elementwise (floats and arrays alike; compiled for one conic
    in `conic_to_ellipse_params`): the upper-left 2x2 block's eigenvalues ``(lam_big, lam_small)`` and
    determinant, the centre ``(x0, y0)``, the conic's value there, and the real ellipse's semi-axes ``(a, b)``
    and the larger eigenvalue's direction ``0.5 atan2(B, A - C)`` (the major axis is across it). Where there is
    no centre (``det2 = 0``) or no real ellipse these are inf or NaN: the callers choose."""
    lam_big = 0.5 * (A + C) + np.hypot(0.5 * (A - C), 0.5 * B)
    # The 2x2 block's determinant as A C - B^2 / 4, which cancels to 5-10x fewer bits than (mean - mu) lam_big
    # (measured against exact fractions on 3000 ellipses of axis ratios down to 1e-4).
    det2 = A * C - 0.25 * B * B
    lam_small = det2 / lam_big
    x0 = (B * E - 2 * C * D) / (4 * det2)
    y0 = (B * D - 2 * A * E) / (4 * det2)
    value = F + 0.5 * (D * x0 + E * y0)  # (the gradient vanishes at the centre)
    return (lam_big, lam_small, det2, x0, y0, value, np.sqrt(-value / lam_small), np.sqrt(-value / lam_big),
            0.5 * np.arctan2(B, A - C))


def _central_form(c):
    """For unit-norm conics ``c`` (..., 6) with ``A + C >= 0``: the upper-left 2x2 block's eigenvalues
    ``(lam_big, lam_small)`` and determinant, the centre ``(x0, y0)`` (0 where there is none), the conic's
    value there and that value's rounding (``eps`` of the terms it cancels from)."""
    A, B, C, D, E, F = np.moveaxis(c, -1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_big, lam_small, det2, x0, y0, value, _, _, _ = _ellipse_terms(A, B, C, D, E, F)
    lam_small = np.where(lam_big > 0, lam_small, 0.0)
    central = det2 != 0
    x0, y0, value = np.where(central, x0, 0.0), np.where(central, y0, 0.0), np.where(central, value, F)
    rounding = np.finfo(float).eps * (np.abs(F) + 0.5 * (np.abs(D * x0) + np.abs(E * y0)))
    return lam_big, lam_small, det2, x0, y0, value, rounding


def classify_conic(coeffs, rtol: float = DEGENERATE_RTOL) -> np.ndarray:
    """Classify conics (``(..., 6)`` coefficients or ``(..., 3, 3)`` matrices); returns ``(...,)`` int codes of
    `ConicKind`.

    The tests are on the eigenvalues of the unit-norm matrix and of its
    upper-left 2x2 block, relative to their largest magnitude. A central
    conic (an ellipse or hyperbola) is first moved so that its centre is the
    origin, where the matrix's eigenvalues are the 2x2 block's and the
    conic's value at its centre. Uncentred, a small ellipse far from the
    origin (5 px at 10^4 px, in a big image) has a smallest eigenvalue of
    ``b^2 / d^4`` of the largest and was called degenerate, though its
    coefficients hold it to ``eps (d / b)^2``: the value at the centre is the
    sum that cancels, and it is degenerate only within ``rtol / eps`` times
    that sum's rounding.
    """
    c = as_conic_coefficients(coeffs)
    finite = np.isfinite(c).all(axis=-1)
    c = np.where(finite[..., None], normalize_conic(c), 0.0)
    lam_big, lam_small, det2, _, _, value, rounding = _central_form(c)
    parabola = np.abs(det2) <= rtol * np.maximum(lam_big, 1e-300) ** 2
    central = ~parabola & np.isfinite(value)
    lam = np.where(central[..., None], np.stack([lam_big, lam_small, value], axis=-1),
                   np.linalg.eigvalsh(conic_to_matrix(c)))
    scale = np.max(np.abs(lam), axis=-1)
    safe = np.where(scale > 0, scale, 1.0)
    degenerate = ((np.min(np.abs(lam), axis=-1) <= rtol * safe) | (scale == 0)
                  | (central & (np.abs(value) <= rtol / np.finfo(float).eps * rounding)))
    det3 = np.prod(lam, axis=-1)
    kind = np.full(c.shape[:-1], ConicKind.DEGENERATE, dtype=np.int8)
    kind = np.where(det2 < 0, ConicKind.HYPERBOLA, kind)
    kind = np.where(det2 > 0, np.where(det3 < 0, ConicKind.REAL_ELLIPSE, ConicKind.IMAGINARY_ELLIPSE), kind)
    kind = np.where(parabola, ConicKind.PARABOLA, kind)
    kind = np.where(degenerate, ConicKind.DEGENERATE, kind)
    kind = np.where(finite, kind, ConicKind.NOT_FINITE)
    return kind.astype(np.int8)


def conic_to_ellipse(coeffs) -> Ellipse:
    """Centre, semi-axes (a >= b) and major-axis angle of real ellipses (``(..., 6)`` coefficients or
    ``(..., 3, 3)`` matrices).

    Rows that are not real ellipses (see `classify_conic`) give NaN.
    A circle has angle 0.
    """
    c = as_conic_coefficients(coeffs)
    kind = classify_conic(c)
    c = normalize_conic(np.where((kind == ConicKind.REAL_ELLIPSE)[..., None], c, np.array([1, 0, 1, 0, 0, -1.0])))
    A, B, C = c[..., 0], c[..., 1], c[..., 2]
    *_, x0, y0, _, a, b, across = _ellipse_terms(*np.moveaxis(c, -1, 0))
    angle = np.degrees(across) + 90.0  # (the major axis is across the larger eigenvalue's direction)
    angle = np.where((A == C) & (B == 0), 0.0, np.mod(angle, 180.0))
    bad = kind != ConicKind.REAL_ELLIPSE
    nan = np.nan
    center = np.where(bad[..., None], nan, np.stack([x0, y0], axis=-1))
    semi = np.where(bad[..., None], nan, np.stack([a, b], axis=-1))
    return Ellipse(center, semi, np.where(bad, nan, angle))


def _ellipse_coefficients(x0, y0, a, b, ct, st):
    """``(A, B, C, D, E, F)`` of ``(u/a)^2 + (v/b)^2 = 1`` scaled by ``a^2 b^2`` (``u, v`` along the axes at
    angle ``(ct, st)``); elementwise, so floats and arrays alike."""
    A = b * b * ct * ct + a * a * st * st
    C = b * b * st * st + a * a * ct * ct
    B = 2 * ct * st * (b * b - a * a)
    return A, B, C, -2 * A * x0 - B * y0, -B * x0 - 2 * C * y0, A * x0 * x0 + B * x0 * y0 + C * y0 * y0 - a * a * b * b


def ellipse_to_conic(center, semi_axes, angle_deg) -> np.ndarray:
    """Unit-norm conic coefficients ``(..., 6)`` of geometric ellipses."""
    center = np.asarray(center, dtype=float)
    semi_axes = np.asarray(semi_axes, dtype=float)
    if center.shape[-1:] != (2,) or semi_axes.shape[-1:] != (2,):
        raise ValueError("center and semi_axes must have shape (..., 2)")
    t = np.radians(np.asarray(angle_deg, dtype=float))
    coeffs = _ellipse_coefficients(center[..., 0], center[..., 1], semi_axes[..., 0], semi_axes[..., 1],
                                   np.cos(t), np.sin(t))
    return normalize_conic(np.stack(coeffs, axis=-1))


_coefficients = numba.njit(cache=True, inline="always")(_ellipse_coefficients)


@numba.njit(cache=True)
def ellipse_params_to_conic(q) -> np.ndarray:
    """`ellipse_to_conic` of one ellipse ``q = (xc, yc, a, b, angle_rad)``, compiled: the image stage calls it
    per blob, where numpy's calls for one conic cost more than the blob's edge fit. ``A + C = a^2 + b^2 > 0``:
    only the norm needs fixing."""
    c = _coefficients(q[0], q[1], q[2], q[3], math.cos(q[4]), math.sin(q[4]))
    norm = math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2] + c[3] * c[3] + c[4] * c[4] + c[5] * c[5])
    return np.array(c) / norm


_ellipse_terms_c = numba.njit(cache=True, inline="always", error_model="numpy")(_ellipse_terms)


@numba.njit(cache=True, error_model="numpy")
def conic_to_ellipse_params(A, B, C, D, E, F) -> np.ndarray:
    """`conic_to_ellipse` of one conic with ``A + C > 0``, compiled: ``(xc, yc, a, b, angle_rad)`` (the inverse
    of `ellipse_params_to_conic`), NaN where it is no real ellipse. Its kind is read off the signs alone, not
    with `classify_conic`'s tolerances: for a fit's start (`fit.algebraic_start`), whose fit has its own tests."""
    _, _, det2, x0, y0, value, a, b, across = _ellipse_terms_c(A, B, C, D, E, F)
    if not (det2 > 0 and value < 0):
        return np.full(5, np.nan)
    return np.array([x0, y0, a, b, across + 0.5 * math.pi])


NODE_SPACING = 0.8  # `blur_nodes`' spacing along the ellipse, in blur sigmas
MAX_NODES = 4096  # `blur_nodes`' most: a trial step of a fit to an absurd ellipse is not worth the memory


@numba.njit(cache=True, inline="always")
def node_count(a, sigma, spacing=NODE_SPACING):
    """How many `blur_nodes` an ellipse of major semi-axis ``a`` takes for a blur ``sigma`` (what the exact models'
    cost goes as)."""
    return int(min(max(16.0, math.ceil(2.0 * math.pi * a / (spacing * sigma))), MAX_NODES))


@numba.njit(cache=True)
def blur_nodes(q, sigma, spacing=NODE_SPACING):
    """Trapezoid nodes round the ellipse ``q = (xc, yc, a, b, angle_rad)`` for integrals of a Gaussian of
    ``sigma`` over it (`refine._grey_eval_exact`, `detector_fit.detector_response`): ``(X, Y, Xp, Yp, c, s)``,
    the points at equal steps of the eccentric angle ``t`` (counterclockwise), their derivatives in ``t``, and
    ``cos t, sin t``. At most ``spacing`` sigmas apart along the arc (at least 16, at most `MAX_NODES`): the
    integrands are periodic and smooth, so the trapezoid rule's error falls geometrically, as ``exp(-2 pi^2 /
    spacing^2)``: 4e-14 at `NODE_SPACING`."""
    xc, yc, a, b = q[0], q[1], q[2], q[3]
    ct, st = math.cos(q[4]), math.sin(q[4])
    m = node_count(max(a, b), sigma, spacing)
    t = np.arange(m) * (2.0 * math.pi / m)
    c, s = np.cos(t), np.sin(t)
    u, v, du, dv = a * c, b * s, -a * s, b * c
    return (xc + ct * u - st * v, yc + st * u + ct * v, ct * du - st * dv, st * du + ct * dv, c, s)


def transform_conic(coeffs, H_new_from_old) -> np.ndarray:
    """The conic in new coordinates, where points map as ``p_new ~ H p_old``.

    ``M_new = H^-T M_old H^-1``; `H_new_from_old` is ``(3, 3)`` or
    ``(..., 3, 3)`` and broadcasts against the conics. Returns unit-norm
    coefficients.
    """
    M = conic_to_matrix(coeffs)
    H = np.asarray(H_new_from_old, dtype=float)
    if H.shape[-2:] != (3, 3):
        raise ValueError(f"H must have shape (..., 3, 3), got {H.shape}")
    try:
        Hinv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        raise ValueError("H_new_from_old is singular: it maps the plane onto a line or a point") from None
    return normalize_conic(matrix_to_conic(np.swapaxes(Hinv, -1, -2) @ M @ Hinv))
