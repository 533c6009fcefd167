"""Closed-form eigen-decomposition of the 3x3 symmetric matrix of a cone.

Written by hand because the batched solvers on offer are either slow
(``numpy.linalg.eigh`` on ``(N, 3, 3)`` runs LAPACK per matrix, about
0.5 M/s here) or inaccurate where circle pose needs them most: the textbook
trigonometric formula gives the two nearly equal eigenvalues of a near
head-on view with only ``sqrt(eps)`` accuracy, so the tilt would have a
quarter of the digits. Instead (after D. Eberly, "A robust eigensolver for
3x3 symmetric matrices", 2014):

1. the eigenvalue farthest from the other two (the largest or the
   smallest, by the sign of ``det(Q - tr(Q)/3 I)``) by the trigonometric
   formula, which is accurate for that one;
2. its eigenvector from the best-conditioned cross product of two rows of
   ``Q - lambda I``, polished by the Rayleigh quotient;
3. the other two from the 2x2 problem on the plane orthogonal to it, by a
   Jacobi rotation, whose eigenvalue gap ``2 hypot((a - c)/2, b)`` is exact
   to rounding even when it is zero (a head-on view, or the edge-on view
   where the two smallest meet).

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

    Returns ``(l1, l2, l3, e1, e2, e3, ok)`` with ``l1 >= l2 >= l3``, ``e_i``
    unit eigenvectors as 3-tuples forming a right-handed frame with
    ``e3[2] >= 0``, and ``ok`` False for a zero or non-finite matrix.
    The input should be scaled to ``max |q| ~ 1``. Branch-free, so that
    loops calling it vectorise.
    """
    # 1. The isolated eigenvalue: the largest if det(Q - m I) > 0, else the
    # smallest, l = m + sg p (1 + 2 tau(s)), s = sqrt((1 + |r|) / 2) >= 0.7:
    # the trigonometric root of the characteristic cubic, with the trisected
    # cosine from a polynomial (no acos/cos: they do not vectorise), always
    # away from the double-root end where it would lose half its digits.
    m = (q00 + q11 + q22) * (1.0 / 3.0)
    a00, a11, a22 = q00 - m, q11 - m, q22 - m
    p2 = (a00 * a00 + a11 * a11 + a22 * a22 + 2.0 * (q01 * q01 + q02 * q02 + q12 * q12)) * (1.0 / 6.0)
    ok = p2 > 0.0
    p = math.sqrt(p2)
    detA = a00 * (a11 * a22 - q12 * q12) - q01 * (q01 * a22 - q12 * q02) + q02 * (q01 * q12 - a11 * q02)
    r = 0.5 * detA / (p2 * p if ok else 1.0)
    top = r > 0.0
    sg = 1.0 if top else -1.0
    s = math.sqrt(min(max(0.5 * (1.0 + abs(r)), 0.0), 1.0))
    lf = m + sg * p * (1.0 + 2.0 * _tau(s))

    # 2. Its eigenvector, then the Rayleigh quotient (error quadratic in the
    # eigenvector's) and the eigenvector again.
    fx, fy, fz, ok2 = _best_cross(q00 - lf, q01, q02, q01, q11 - lf, q12, q02, q12, q22 - lf)
    lf = _rayleigh(q00, q01, q02, q11, q12, q22, fx, fy, fz)
    fx, fy, fz, ok2 = _best_cross(q00 - lf, q01, q02, q01, q11 - lf, q12, q02, q12, q22 - lf)
    lf = _rayleigh(q00, q01, q02, q11, q12, q22, fx, fy, fz)
    # A multiple of the identity (p = 0) has no cross product but any frame
    # is an eigenframe, and the fallback (0, 0, 1) with its (u, v) is one.
    ok = (ok and ok2) or (not ok and m != 0.0)

    # 3. Orthonormal basis (u, v) of the plane orthogonal to it.
    use_x = abs(fx) > abs(fy)
    w0 = fx if use_x else fy
    sn = 1.0 / math.sqrt(w0 * w0 + fz * fz)
    ux = -fz * sn if use_x else 0.0
    uy = 0.0 if use_x else fz * sn
    uz = fx * sn if use_x else -fy * sn
    vx, vy, vz = fy * uz - fz * uy, fz * ux - fx * uz, fx * uy - fy * ux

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
    # Eigenvector of the larger in (u, v), in the form without cancellation.
    pos = hd >= 0.0
    wx = hd + rad if pos else b
    wy = b if pos else rad - hd
    wn2 = wx * wx + wy * wy
    iso = wn2 == 0.0  # a == c and b == 0: every direction; take u
    w = 1.0 / math.sqrt(1.0 if iso else wn2)
    cs = 1.0 if iso else wx * w
    sn = 0.0 if iso else wy * w
    bx, by, bz = cs * ux + sn * vx, cs * uy + sn * vy, cs * uz + sn * vz  # larger of the pair
    sx, sy, sz = cs * vx - sn * ux, cs * vy - sn * uy, cs * vz - sn * uz  # smaller

    l1 = lf if top else mean + rad
    l2 = mean + rad if top else mean - rad
    l3 = mean - rad if top else lf
    e1x, e1y, e1z = (fx, fy, fz) if top else (bx, by, bz)
    e3x, e3y, e3z = (sx, sy, sz) if top else (fx, fy, fz)
    flip = -1.0 if e3z < 0.0 else 1.0
    e3x, e3y, e3z = flip * e3x, flip * e3y, flip * e3z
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
