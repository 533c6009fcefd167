"""Closed-form eigen-decomposition of the 3x3 symmetric matrix of a cone.

Written by hand because the batched solvers on offer are either slow
(``numpy.linalg.eigh`` on ``(N, 3, 3)`` runs LAPACK per matrix, about
0.5 M/s here) or inaccurate where circle pose needs them most: the textbook
trigonometric formula gives the two nearly equal eigenvalues of a near
head-on view with only ``sqrt(eps)`` accuracy, so the tilt would have a
quarter of the digits. Instead (after D. Eberly, "A robust eigensolver for
3x3 symmetric matrices", 2014):

1. the smallest eigenvalue by the trigonometric formula: for the cone of a
   real ellipse it is the only negative one, so it is well separated in
   every case but the cone of a plane through the lens centre;
2. its eigenvector from the best-conditioned cross product of two rows of
   ``Q - lambda3 I``, then ``lambda3`` again as the Rayleigh quotient;
3. the other two from the 2x2 problem on the plane orthogonal to it, by a
   Jacobi rotation, whose eigenvalue gap ``2 hypot((a - c)/2, b)`` is exact
   to rounding even when it is zero.

Errors are a few ulps of ``max |lambda|`` in eigenvalues and
``eps max|lambda| / gap`` in eigenvectors, as for LAPACK.
"""

from __future__ import annotations

import math

import numba
import numpy as np


def _trisection_chebyshev(degree: int = 20) -> np.ndarray:
    """Chebyshev coefficients of ``tau(s)`` on ``s`` in [0, 1], see `sym3_eig`.

    ``t = -1/2 - tau`` is the smallest root of ``4 t^3 - 3 t = r`` with
    ``s = sqrt((1 - r) / 2)``, i.e. ``cos(acos(r)/3 + 2 pi/3)``; ``tau`` solves
    ``tau = s / sqrt(3 + 2 tau)``, a contraction (factor <= 0.2) that gives
    it to rounding at every node. ``tau`` is analytic on [0, 1] (its nearest
    singularity is at ``s = -1``), so degree 20 is exact to ~1e-16.
    """
    x = np.cos(np.pi * (np.arange(degree + 1) + 0.5) / (degree + 1))
    s = 0.5 * (x + 1.0)
    tau = s / np.sqrt(3.0)
    for _ in range(60):
        tau = s / np.sqrt(3.0 + 2.0 * tau)
    return np.polynomial.chebyshev.chebfit(x, tau, degree)


_TAU_CHEB = _trisection_chebyshev()


@numba.njit(cache=True, error_model="numpy", inline="always")
def _tau(s):
    # Clenshaw recurrence in x = 2 s - 1.
    x2 = 2.0 * (2.0 * s - 1.0)
    b1 = 0.0
    b2 = 0.0
    for k in range(_TAU_CHEB.shape[0] - 1, 0, -1):
        b1, b2 = _TAU_CHEB[k] + x2 * b1 - b2, b1
    return _TAU_CHEB[0] + 0.5 * x2 * b1 - b2


@numba.njit(cache=True, error_model="numpy", inline="always")
def _best_cross(r0x, r0y, r0z, r1x, r1y, r1z, r2x, r2y, r2z):
    """Unit vector orthogonal to the rows of a rank-2 matrix (largest cross product).

    Branch-free (selects only) so that loops over it vectorise; ``ok`` is
    False for a matrix of rank < 2.
    """
    ax, ay, az = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    bx, by, bz = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    cx, cy, cz = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    na = ax * ax + ay * ay + az * az
    nb = bx * bx + by * by + bz * bz
    nc = cx * cx + cy * cy + cz * cz
    use_b = nb > na
    ax = bx if use_b else ax
    ay = by if use_b else ay
    az = bz if use_b else az
    na = nb if use_b else na
    use_c = nc > na
    ax = cx if use_c else ax
    ay = cy if use_c else ay
    az = cz if use_c else az
    na = nc if use_c else na
    ok = na > 0.0
    s = 1.0 / math.sqrt(na if ok else 1.0)
    return ax * s, ay * s, (az * s if ok else 1.0), ok


@numba.njit(cache=True, error_model="numpy", inline="always")
def _rayleigh(q00, q01, q02, q11, q12, q22, x, y, z):
    return x * (q00 * x + q01 * y + q02 * z) + y * (q01 * x + q11 * y + q12 * z) + z * (q02 * x + q12 * y + q22 * z)


@numba.njit(cache=True, error_model="numpy", inline="always")
def sym3_eig(q00, q01, q02, q11, q12, q22):
    """Eigen-decomposition of ``[[q00, q01, q02], [q01, q11, q12], [q02, q12, q22]]``.

    Returns ``(l1, l2, l3, e1, e2, e3, ok)`` with ``l1 >= l2`` and ``l3`` the
    smallest (``l2 >= l3`` up to rounding when the two are nearly equal), ``e_i``
    unit eigenvectors as 3-tuples forming a right-handed frame with
    ``e3[2] >= 0``, and ``ok`` False for a zero (or non-finite) matrix or
    one whose smallest eigenvalue is not simple. The input should be scaled
    to ``max |q| ~ 1``. Branch-free, so that loops calling it vectorise.
    """
    # 1. Smallest eigenvalue: l3 = m + 2 p cos(acos(r)/3 + 2 pi/3), the
    # trigonometric root of the characteristic cubic, with the cosine of the
    # trisected angle from a polynomial in s (no acos/cos: those do not vectorise).
    m = (q00 + q11 + q22) * (1.0 / 3.0)
    a00, a11, a22 = q00 - m, q11 - m, q22 - m
    p2 = (a00 * a00 + a11 * a11 + a22 * a22 + 2.0 * (q01 * q01 + q02 * q02 + q12 * q12)) * (1.0 / 6.0)
    nonzero = p2 > 0.0
    p = math.sqrt(p2)
    detA = a00 * (a11 * a22 - q12 * q12) - q01 * (q01 * a22 - q12 * q02) + q02 * (q01 * q12 - a11 * q02)
    r = 0.5 * detA / (p2 * p if nonzero else 1.0)
    s = math.sqrt(min(max(0.5 * (1.0 - r), 0.0), 1.0))
    l3 = m - p - 2.0 * p * _tau(s)

    # 2. Its eigenvector, then the Rayleigh quotient (error quadratic in the
    # eigenvector's), twice: the second pass recovers the digits step 1 loses
    # when l2 is near l3.
    e3x, e3y, e3z, ok = _best_cross(q00 - l3, q01, q02, q01, q11 - l3, q12, q02, q12, q22 - l3)
    l3 = _rayleigh(q00, q01, q02, q11, q12, q22, e3x, e3y, e3z)
    e3x, e3y, e3z, ok = _best_cross(q00 - l3, q01, q02, q01, q11 - l3, q12, q02, q12, q22 - l3)
    l3 = _rayleigh(q00, q01, q02, q11, q12, q22, e3x, e3y, e3z)
    flip = -1.0 if e3z < 0.0 else 1.0
    e3x, e3y, e3z = flip * e3x, flip * e3y, flip * e3z
    ok = ok and nonzero

    # 3. Orthonormal basis (u, v) of the plane orthogonal to e3.
    use_x = abs(e3x) > abs(e3y)
    w0 = e3x if use_x else e3y
    sn = 1.0 / math.sqrt(w0 * w0 + e3z * e3z)
    ux = -e3z * sn if use_x else 0.0
    uy = 0.0 if use_x else e3z * sn
    uz = e3x * sn if use_x else -e3y * sn
    vx, vy, vz = e3y * uz - e3z * uy, e3z * ux - e3x * uz, e3x * uy - e3y * ux

    # The 2x2 block [[a, b], [b, c]] of Q on (u, v) and its Jacobi rotation:
    # the gap 2 hypot((a - c)/2, b) is exact to rounding, even when zero.
    qux = q00 * ux + q01 * uy + q02 * uz
    quy = q01 * ux + q11 * uy + q12 * uz
    quz = q02 * ux + q12 * uy + q22 * uz
    a = ux * qux + uy * quy + uz * quz
    b = vx * qux + vy * quy + vz * quz
    c = _rayleigh(q00, q01, q02, q11, q12, q22, vx, vy, vz)
    hd = 0.5 * (a - c)
    rad = math.sqrt(hd * hd + b * b)  # no overflow: |q| <= 1
    mean = 0.5 * (a + c)
    l1 = mean + rad
    l2 = mean - rad
    # Eigenvector of l1 in (u, v), in the form without cancellation.
    pos = hd >= 0.0
    wx = hd + rad if pos else b
    wy = b if pos else rad - hd
    wn2 = wx * wx + wy * wy
    iso = wn2 == 0.0  # a == c and b == 0: every direction; take u
    w = 1.0 / math.sqrt(1.0 if iso else wn2)
    cs = 1.0 if iso else wx * w
    sn = 0.0 if iso else wy * w
    e1x, e1y, e1z = cs * ux + sn * vx, cs * uy + sn * vy, cs * uz + sn * vz
    # e2 = e3 x e1 keeps the frame right-handed.
    e2 = (e3y * e1z - e3z * e1y, e3z * e1x - e3x * e1z, e3x * e1y - e3y * e1x)
    return l1, l2, l3, (e1x, e1y, e1z), e2, (e3x, e3y, e3z), ok


@numba.njit(cache=True, error_model="numpy")
def _sym3_eig_batch(Q, lam, V, ok):
    for i in range(Q.shape[0]):
        l1, l2, l3, e1, e2, e3, good = sym3_eig(Q[i, 0, 0], Q[i, 0, 1], Q[i, 0, 2], Q[i, 1, 1], Q[i, 1, 2], Q[i, 2, 2])
        lam[i, 0], lam[i, 1], lam[i, 2] = l1, l2, l3
        for k in range(3):
            V[i, k, 0] = e1[k]
            V[i, k, 1] = e2[k]
            V[i, k, 2] = e3[k]
        ok[i] = good


def eig_sym3(Q):
    """Batched `sym3_eig` on ``(N, 3, 3)`` symmetric matrices.

    Returns ``lam`` (N, 3) descending, ``V`` (N, 3, 3) with eigenvectors in
    columns, and ``ok`` (N,). For tests and tools; the solvers call
    `sym3_eig` inside their own compiled loops.
    """
    Q = np.ascontiguousarray(Q, dtype=float)
    if Q.ndim != 3 or Q.shape[1:] != (3, 3):
        raise ValueError(f"Q must have shape (N, 3, 3), got {Q.shape}")
    n = Q.shape[0]
    lam = np.empty((n, 3))
    V = np.empty((n, 3, 3))
    ok = np.empty(n, dtype=np.bool_)
    _sym3_eig_batch(Q, lam, V, ok)
    return lam, V, ok
