"""Ellipse fitting to edge points: Taubin's algebraic fit, then orthogonal-distance least squares.

Contract
--------
Input: points ``(N, 2)`` on (part of) an ellipse, in pixels or on the image
plane, ``N >= 6``. Output: an `EllipseFit`: the conic, the geometric ellipse
(centre, semi-axes ``a >= b``, major-axis angle), the covariance of
``(xc, yc, a, b, angle_rad)``, the RMS orthogonal residual, the number of
points used, and ``reason`` (empty when the fit succeeded; a failed fit is
falsy and says why).

Method
------
1. Taubin's fit (G. Taubin, IEEE PAMI 13(11), 1991) on centred and scaled
   points: minimise ``sum (z_i . theta)^2 / sum |grad z_i . theta|^2``, the
   generalised eigenproblem ``M theta = lambda N theta`` with the constant
   term eliminated. Unlike Fitzgibbon's ellipse-specific fit it has no
   shrinking bias on arcs, so it starts the next step close.
2. Orthogonal-distance (geometric) least squares over ``(xc, yc, a, b,
   angle)`` by Gauss-Newton/Levenberg-Marquardt with variable projection:
   each point's foot on the ellipse by Newton's method in its parameter
   ``t``; the residual is the signed distance ``d_i = n_i . (p_i - x(t_i))``
   and, since ``t_i`` is optimal, ``dd_i/dparam = -n_i . dx/dparam`` (the
   envelope theorem). This is the maximum-likelihood fit for isotropic point
   noise: accurate on arcs of 90 degrees and more.
3. ``robust=True``: started from the least-median-of-squares choice among
   Taubin's ellipses of random 6-point subsets (`_least_median_start`: gross
   outliers turn Taubin's fit of all the points into a hyperbola), then
   iteratively reweighted with Tukey's biweight (scale from the median
   absolute residual), which gives outlying edge points no weight.
4. On short arcs, where the objective has several local minima along a flat
   valley, restarts along its worst-determined direction (`fit_core`).

The covariance is ``s^2 (J^T W J)^-1`` at the solution, ``s^2`` the weighted
residual variance with ``N - 5`` degrees of freedom; for edge points whose
errors are correlated along the curve (they share the pixels of a filter),
the sandwich with that correlation (`correlated_covariance`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import math

import numba
import numpy as np

from .conics import conic_to_ellipse, conic_to_ellipse_params, ellipse_params_to_conic, transform_conic

__all__ = ["EllipseFit", "correlated_covariance", "fit_ellipse", "fit_ellipses", "taubin_conic"]

MIN_POINTS = 6


@dataclass(frozen=True, eq=False)
class EllipseFit:
    conic: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    center: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    semi_axes: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    angle_deg: float = float("nan")
    cov: np.ndarray = field(default_factory=lambda: np.full((5, 5), np.nan))  # (xc, yc, a, b, angle_rad)
    rms: float = float("nan")
    n_points: int = 0
    residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reason: str = ""

    def __bool__(self):
        return not self.reason

    @property
    def params(self) -> np.ndarray:
        """``(xc, yc, a, b, angle_rad)``, to start another fit from."""
        return np.array([*self.center, *self.semi_axes, math.radians(self.angle_deg)])


def taubin_conic(points) -> np.ndarray:
    """Taubin's algebraic fit: unit-norm conic coefficients ``(..., 6)`` of points ``(..., N, 2)``, in the
    points' coordinates; for one set ``(N, 2)``, raises `numpy.linalg.LinAlgError` when they determine no
    conic (coincident or collinear), and in a batch such a set's row is NaN."""
    with np.errstate(divide="ignore", invalid="ignore"):  # (degenerate sets come out NaN)
        t1, F, mean, scale = _taubin(np.asarray(points, dtype=float))
        # Undo the normalisation x_n = (x - mean) / scale: x = scale x_n + mean (finite where the set has no conic,
        # whose row is NaN anyway).
        ok = np.isfinite(F) & (scale[..., 0, 0] > 0)
        s = np.where(ok, scale[..., 0, 0], 1.0)
        m = np.where(ok[..., None], mean[..., 0, :], 0.0)
        H = np.zeros((*s.shape, 3, 3))
        H[..., 0, 0] = H[..., 1, 1] = s
        H[..., :2, 2] = m
        H[..., 2, 2] = 1.0
        c = transform_conic(np.concatenate([t1, F[..., None]], axis=-1), H)
    if c.ndim == 1 and not np.isfinite(c).all():
        raise np.linalg.LinAlgError("the points determine no conic (coincident or collinear)")
    return c


def taubin_start(points) -> np.ndarray:
    """Taubin's fit as ellipse parameters ``(..., 5)`` ``(xc, yc, a, b, angle_rad)``, NaN where it is no
    ellipse (or the points determine no conic).

    Read off in the normalised coordinates and carried back (a shift and a
    scale), not from `taubin_conic`'s coefficients in the points' own:
    those of a 5 px ellipse 10^8 px from the origin hold it to eps (10^8 / 5)^2,
    which classified it as no ellipse.
    """
    return _start(*_taubin(np.asarray(points, dtype=float)))


def _start(t1, F, mean, scale):
    """`taubin_start` from `_taubin`'s output."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q = _from_conic(np.concatenate([t1, F[..., None]], axis=-1))
    s = scale[..., 0, 0, None]
    return np.concatenate([mean[..., 0, :] + s * q[..., :2], s * q[..., 2:4], q[..., 4:]], axis=-1)


def _taubin(p):
    """Taubin's conic of the points ``(..., N, 2)`` in normalised coordinates, ``x_n = (x - mean) / scale``:
    ``(A..E (..., 5), F (...,), mean (..., 1, 2), scale (..., 1, 1))``, NaN where they determine none."""
    mean = p.mean(axis=-2, keepdims=True)
    scale = np.sqrt(np.mean(np.sum((p - mean) ** 2, axis=-1), axis=-1) / 2.0)[..., None, None]
    xy = (p - mean) / scale
    x, y = xy[..., 0], xy[..., 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    Z = np.stack([x * x, x * y, y * y, x, y, one], axis=-1)
    M = np.swapaxes(Z, -1, -2) @ Z / x.shape[-1]
    # Taubin's N: mean of the gradients' outer products (the constant term has none).
    gx = np.stack([2 * x, y, zero, one, zero], axis=-1)
    gy = np.stack([zero, x, 2 * y, zero, one], axis=-1)
    Nm = (np.swapaxes(gx, -1, -2) @ gx + np.swapaxes(gy, -1, -2) @ gy) / x.shape[-1]
    # Eliminate the constant term F = -m12 . theta1 / m22, then the symmetric-definite problem Mr t = l Nm t,
    # whitened by Nm's eigenvectors (batched; a singular Nm, from collinear points, gives NaN, not an error).
    m22 = M[..., 5, 5, None, None]
    Mr = M[..., :5, :5] - M[..., :5, 5, None] * M[..., None, 5, :5] / m22
    good = np.isfinite(Mr).all(axis=(-1, -2)) & np.isfinite(Nm).all(axis=(-1, -2))
    Nm = np.where(good[..., None, None], Nm, np.eye(5))
    w, U = np.linalg.eigh(Nm)
    good &= w[..., 0] > 1e-12 * w[..., -1]
    W = U / np.sqrt(np.where(w > 0, w, 1.0))[..., None, :]
    S = np.swapaxes(W, -1, -2) @ np.where(good[..., None, None], Mr, np.eye(5)) @ W
    t1 = (W @ np.linalg.eigh(S)[1][..., :, :1])[..., 0]
    F = -np.sum(M[..., 5, :5] * t1, axis=-1) / m22[..., 0, 0]
    ok = good & (scale[..., 0, 0] > 0)
    return np.where(ok[..., None], t1, np.nan), np.where(ok, F, np.nan), mean, scale


@numba.njit(cache=True, inline="always")
def to_frame(x, y, xc, yc, ct, st):
    """``(x, y)`` in the frame of an ellipse centred at ``(xc, yc)`` whose major axis is at ``(ct, st)``."""
    return ct * (x - xc) + st * (y - yc), -st * (x - xc) + ct * (y - yc)


@numba.njit(cache=True, inline="always")
def sampson_terms(x, y, xc, yc, ia2, ib2, ct, st):
    """``F = u^2 / a^2 + v^2 / b^2 - 1`` at ``(x, y)`` (``ia2 = 1 / a^2``, ``ib2 = 1 / b^2``) and a quarter of
    ``|grad F|^2``: Sampson's distance is ``|F| / (2 sqrt(g2))``."""
    u, v = to_frame(x, y, xc, yc, ct, st)
    return u * u * ia2 + v * v * ib2 - 1.0, u * u * ia2 * ia2 + v * v * ib2 * ib2


@numba.njit(cache=True, inline="always")
def _sampson_foot(u, v, a, b):
    """The first-order foot of ``(u, v)`` on ``(a cos t, b sin t)``: within ~(d / rho)^2 rad of the true one."""
    gu, gv = u / (a * a), v / (b * b)
    k = 0.5 * ((u * gu + v * gv) - 1.0) / (gu * gu + gv * gv + 1e-300)
    c, s = (u - k * gu) / a, (v - k * gv) / b
    nrm = 1.0 / math.sqrt(c * c + s * s + 1e-300)
    return c * nrm, s * nrm


@numba.njit(cache=True, inline="always")
def foot_point(u, v, a, b):
    """A foot of ``(u, v)`` on the axis-aligned ellipse ``(a cos t, b sin t)``, as ``(cos t, sin t, converged)``:
    Newton's method on the derivative of half the squared distance, from the first-order foot (a
    stationary point of the distance, not always the nearest: see `nearest_foot`). Newton converges
    quadratically: after a step below 1e-3 rad the foot is good to ~1e-6 rad, and the distance,
    stationary in the foot, to ~rho 1e-12.
    """
    c, s = _sampson_foot(u, v, a, b)
    ab2 = a * a - b * b
    converged = False
    for _ in range(12):
        g = ab2 * s * c - u * a * s + v * b * c
        h = ab2 * (c * c - s * s) - u * a * c - v * b * s
        if abs(h) < 1e-12:
            h = 1e-12 if h >= 0 else -1e-12
        step = g / h
        if abs(step) < 1e-2:
            s2 = step * step
            cs, sn = 1.0 - 0.5 * s2 * (1.0 - s2 / 12.0), step * (1.0 - s2 / 6.0)
        else:
            cs, sn = math.cos(step), math.sin(step)
        c, s = c * cs + s * sn, s * cs - c * sn
        if abs(step) < 1e-3:
            converged = True
            break
    nrm = 1.0 / math.sqrt(c * c + s * s)
    return c * nrm, s * nrm, converged


@numba.njit(cache=True)
def nearest_foot(u, v, a, b):
    """The nearest point to ``(u, v)`` of the axis-aligned ellipse ``(a cos t, b sin t)``, as ``(cos t, sin t)``,
    for any point (Eberly, "Distance from a point to an ellipse", 2013).

    Inside the ellipse's evolute (the astroid ``(a |u|)^(2/3) + (b |v|)^(2/3) = |a^2 - b^2|^(2/3)``) four
    normals pass through the point, and Newton's method on the angle (`foot_point`, `_turn`) from the
    first-order foot may settle on one that is not the nearest (18 px off inside a 20 x 6 px ellipse),
    also just outside the evolute's cusps; `feet` tries Newton first, which is cheaper.

    Here, with ``a >= b`` and the point in the first quadrant, the nearest point is
    ``(a^2 u / (t + a^2), b^2 v / (t + b^2))`` at the one root ``t > -b^2`` of
    ``F(t) = (a u / (t + a^2))^2 + (b v / (t + b^2))^2 - 1``, which is convex and decreasing there:
    Newton from ``t = max(a u - a^2, b v - b^2)`` (where ``F >= 0``) rises to it without overshooting
    (at most 14 steps, 2 on average, over points to 3 semi-axes away). The other normals' feet have
    ``t < -b^2``, so they lie in other quadrants: a foot in the point's quadrant is the nearest. On the
    major axis (``v = 0``) inside the evolute, the nearest points are off the axis,
    ``x = a^2 u / (a^2 - b^2)``.
    """
    swap = b > a
    if swap:
        u, v, a, b = v, u, b, a
    x0, y0 = abs(u), abs(v)
    if y0 < 1e-250 * b:  # on the axis to any precision (and 1 / tau below would overflow)
        y0 = 0.0
    a2, b2, e2 = a * a, b * b, (a - b) * (a + b)
    if y0 > 0 and x0 > 0:
        # In tau = t + b^2: near the major axis inside the evolute t + b^2 is tiny and t would lose it.
        # Each term of F is 1 at one end of the start: F >= 0 there.
        tau = max(a * x0 - e2, b * y0)
        for _ in range(100):
            p, r = a * x0 / (tau + e2), b * y0 / tau
            f = p * p + r * r - 1.0
            df = -2.0 * (p * p / (tau + e2) + r * r / tau)
            tau_new = tau - f / df
            if not tau_new > tau:  # converged to rounding (Newton never overshoots here)
                break
            tau = tau_new
        x, y = a2 * x0 / (tau + e2), b2 * y0 / tau
    elif y0 > 0:  # on the minor axis
        x, y = 0.0, b
    elif x0 * a < e2:  # on the major axis, inside the evolute (the centre included)
        x = a2 * x0 / e2
        y = b * math.sqrt(max(1.0 - (x / a) ** 2, 0.0))
    else:
        x, y = a, 0.0
    x, y = math.copysign(x, u), math.copysign(y, v)
    c, s = (y / b, x / a) if swap else (x / a, y / b)
    nrm = 1.0 / math.sqrt(c * c + s * s)
    return c * nrm, s * nrm


@numba.njit(cache=True, inline="always")
def _turn(u, v, a, b, c, s):
    """A Newton step on the derivative of half the squared distance from ``(u, v)`` to the ellipse
    ``(a cos t, b sin t)``, from the foot ``(c, s) = (cos t, sin t)``, with no branch, so that loops over
    points vectorise: ``(c, s, step)``. The step is applied as a rotation, with cos and sin to 4th order, so
    a warm start (the last iteration's foot, which an LM step barely moves) costs no trigonometry.

    The rotation is cut at 0.1 rad (where the 4th-order cos and sin are
    still good to 1e-7: a slightly short step); ``step`` is the uncut one
    (inf or NaN where the Newton step has none), for the caller's check.
    ``(c, s)`` must be a unit vector to 1e-7 or better: the result is brought
    back to unit length by one Newton step of ``1 / sqrt`` (no root or
    division), which squares the error (1e-7 -> 1e-14).
    """
    ab2 = a * a - b * b
    step = (ab2 * s * c - u * a * s + v * b * c) / (ab2 * (c * c - s * s) - u * a * c - v * b * s)
    t = min(max(step, -0.1), 0.1)
    t2 = t * t
    cs, sn = 1.0 - 0.5 * t2 * (1.0 - t2 / 12.0), t * (1.0 - t2 / 6.0)
    c, s = c * cs + s * sn, s * cs - c * sn
    nrm = 1.5 - 0.5 * (c * c + s * s)
    return c * nrm, s * nrm, step


@numba.njit(cache=True, inline="always")
def _off_quadrant(c, s, u, v):
    """Whether the foot ``(c, s)`` of ``(u, v)`` may not be its nearest (`nearest_foot`): outside the point's
    quadrant, or the point on an axis. Branch-free, so that loops over points vectorise."""
    return (c * u < 0) | (s * v < 0) | (u * v == 0)


# Fast-math without "no infinities / no NaNs", so that the checks for them still hold.
FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}


@numba.njit(cache=True, fastmath=FAST)
def algebraic_start(px, py):
    """A start for `fit_core` from the points ``(px, py)``, compiled: ``(xc, yc, a, b, angle)`` of the conic
    with ``A + C = 1`` nearest them in algebraic distance, on centred and scaled points; NaN where it is no
    ellipse (or the points fix no conic; read by `conics.conic_to_ellipse_params`). ``A + C`` is invariant
    under rotation and never 0 on an ellipse.

    For the image stage's edge points all round a blob: a start from which the orthogonal-distance fit
    settles at its first step, where the blob's moments ellipse, a few hundredths of a pixel off, takes a
    second evaluation (on `benchmarks/bench_ellipses.py`'s frames the edge fit took 18.4 us a blob from the
    moments, 11.1 from here, this start's 1.7 included; on rct photographs 12.1 and 7.4). Not Taubin's
    (`taubin_start`: two 5 x 5 eigenproblems in numpy, 0.2 ms a call); on an arc, where algebraic fits are
    biased, Taubin's is the start to use.
    """
    n = px.shape[0]
    nan = np.full(5, np.nan)
    if n < 5:
        return nan
    mx, my = px.mean(), py.mean()
    s2 = 0.0
    for i in range(n):
        s2 += (px[i] - mx) ** 2 + (py[i] - my) ** 2
    scale = math.sqrt(s2 / (2.0 * n))
    if not scale > 0:
        return nan
    # (x^2 - y^2) / 2 u + x y B + x D + y E + F = -(x^2 + y^2) / 2, with A = (1 + u) / 2, C = (1 - u) / 2: the
    # normal equations' sums one by one, so that the loop vectorises.
    hh = hp = hx = hy = h1 = pp = px_ = py_ = p1 = xx = x1 = yy = y1 = ht = pt = xt = yt = t1 = 0.0
    inv = 1.0 / scale
    for i in range(n):
        x, y = (px[i] - mx) * inv, (py[i] - my) * inv
        h, p, t = 0.5 * (x * x - y * y), x * y, -0.5 * (x * x + y * y)
        hh += h * h
        hp += h * p
        hx += h * x
        hy += h * y
        h1 += h
        pp += p * p
        px_ += p * x
        py_ += p * y
        p1 += p
        xx += x * x
        x1 += x
        yy += y * y
        y1 += y
        ht += h * t
        pt += p * t
        xt += x * t
        yt += y * t
        t1 += t
    M = np.array([[hh, hp, hx, hy, h1], [hp, pp, px_, py_, p1], [hx, px_, xx, p1, x1], [hy, py_, p1, yy, y1],
                  [h1, p1, x1, y1, float(n)]])
    r = np.array([ht, pt, xt, yt, t1])
    L = cholesky(M, 1e-12 * n)
    if L.shape[0] == 0:
        return nan
    u, B, D, E, F = cholesky_solve(L, r)
    q = conic_to_ellipse_params(0.5 * (1.0 + u), B, 0.5 * (1.0 - u), D, E, F)
    return np.array([mx + scale * q[0], my + scale * q[1], scale * q[2], scale * q[3], q[4]])


@numba.njit(cache=True, error_model="numpy", fastmath=FAST)
def feet(px, py, q, fc, fs, cold, fc_out, fs_out):
    """Each point's nearest point on the ellipse ``q`` (its foot, as ``(cos t, sin t)``) into ``(fc_out,
    fs_out)``, from ``(fc, fs)`` or, when ``cold``, from the first-order foot (the two pairs may be the same
    arrays).

    Vectorised: every point takes a fixed number of branch-free Newton steps
    (`_turn`: one from a warm start, which an LM step leaves within 1e-3 rad
    of its new foot; two cold, which leave every pixel of the bench's bands
    within that: a third, as before, cost 1.5x the feet), and only the few
    whose last step was still above 1e-3 rad, or whose foot is not in the
    point's quadrant (another normal's, not the nearest, `nearest_foot`), or
    on an axis, go through `foot_point`'s loop, and from there, if its foot
    fails those tests too, to `nearest_foot`. Written by hand because the
    grey-level fit's cost is this loop over every pixel of the band.
    """
    xc, yc, a, b = q[0], q[1], q[2], q[3]
    ct, st = math.cos(q[4]), math.sin(q[4])
    n = px.shape[0]
    loose = np.empty(n, np.bool_)
    if cold:
        for i in range(n):
            u, v = to_frame(px[i], py[i], xc, yc, ct, st)
            c, s = _sampson_foot(u, v, a, b)
            c, s, _ = _turn(u, v, a, b, c, s)
            c, s, step = _turn(u, v, a, b, c, s)
            fc_out[i], fs_out[i] = c, s
            loose[i] = (not abs(step) <= 1e-3) | _off_quadrant(c, s, u, v)
    else:
        for i in range(n):
            u, v = to_frame(px[i], py[i], xc, yc, ct, st)
            c, s, step = _turn(u, v, a, b, fc[i], fs[i])
            fc_out[i], fs_out[i] = c, s
            loose[i] = (not abs(step) <= 1e-3) | _off_quadrant(c, s, u, v)
    for i in range(n):
        if loose[i]:
            u, v = to_frame(px[i], py[i], xc, yc, ct, st)
            c, s, converged = foot_point(u, v, a, b)
            if not converged or _off_quadrant(c, s, u, v):
                c, s = nearest_foot(u, v, a, b)
            fc_out[i], fs_out[i] = c, s


@numba.njit(cache=True, inline="always")
def at_foot(x, y, xc, yc, a, b, ct, st, c, s):
    """Signed orthogonal distance ``d`` (> 0 outside) of ``(x, y)`` to the ellipse ``(xc, yc, a, b)`` at angle
    ``(ct, st)`` whose foot is ``(c, s)`` (`feet`), ``g`` (5,) with ``dd/dparam = -g``: the outward
    normal's share of each parameter's move (the foot is optimal: the envelope theorem), and the
    ellipse's curvature ``1 / rho`` at the foot. Shared by the edge fit and the grey-level fit."""
    u, v = to_frame(x, y, xc, yc, ct, st)
    ex, ey = a * c, b * s
    nx, ny = c / a, s / b  # outward normal: gradient of (x/a)^2 + (y/b)^2
    nn = 1.0 / math.sqrt(nx * nx + ny * ny)
    nx, ny = nx * nn, ny * nn
    d = nx * (u - ex) + ny * (v - ey)
    # The curvature there, 1 / rho = a b / (a^2 s^2 + b^2 c^2)^(3/2) = nn^3 / (a b)^2: no root or division more.
    inv_rho = nn * nn * nn / (a * a * b * b)
    return d, (ct * nx - st * ny, st * nx + ct * ny, nx * c, ny * s, ny * ex - nx * ey), inv_rho


@numba.njit(cache=True, error_model="numpy", fastmath=FAST)
def _resid_jac(px, py, q, d, J, fc, fs, cold, fc_out, fs_out):
    """Signed orthogonal distances ``d`` and their Jacobian ``J`` (N, 5) at ``q`` (`at_foot`).

    ``(fc, fs)`` hold each point's last foot as ``(cos t, sin t)`` (see
    `feet`; ignored when ``cold``), the new ones go to ``(fc_out,
    fs_out)``. Compiled: it is the inner loop of every fit.
    """
    feet(px, py, q, fc, fs, cold, fc_out, fs_out)
    ct, st = math.cos(q[4]), math.sin(q[4])
    for i in range(px.shape[0]):
        d[i], g, _ = at_foot(px[i], py[i], q[0], q[1], q[2], q[3], ct, st, fc_out[i], fs_out[i])
        for k in range(5):
            J[i, k] = -g[k]


def _residuals_jacobian(p, q):
    """`_resid_jac` for an (N, 2) array: ``(d, J)``."""
    p = np.ascontiguousarray(p, dtype=float)
    d = np.empty(len(p))
    J = np.empty((len(p), 5))
    fc, fs = np.empty(len(p)), np.empty(len(p))
    _resid_jac(p[:, 0].copy(), p[:, 1].copy(), np.asarray(q, dtype=float), d, J, fc, fs, True, fc, fs)
    return d, J


@numba.njit(cache=True)
def cholesky(A, min_pivot=1e-300):
    """The lower Cholesky factor of the small symmetric ``A``, or an empty (0, 0) array when ``A`` is not
    positive definite (a pivot, the square of a diagonal element of the factor, at most ``min_pivot``).
    Written out, as is `cholesky_solve`: LAPACK's call costs several times the
    arithmetic of the 5 x 5 and 8 x 8 systems inside the compiled fits."""
    m = A.shape[0]
    L = A.copy()
    for j in range(m):
        d = L[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > min_pivot:
            return np.empty((0, 0))
        d = math.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, m):
            t = L[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return L


@numba.njit(cache=True)
def cholesky_solve(L, b):
    """``x`` with ``L L^T x = b``, ``L`` from `cholesky`."""
    m = L.shape[0]
    x = b.copy()
    for i in range(m):  # L y = b
        for k in range(i):
            x[i] -= L[i, k] * x[k]
        x[i] /= L[i, i]
    for i in range(m - 1, -1, -1):  # L^T x = y
        for k in range(i + 1, m):
            x[i] -= L[k, i] * x[k]
        x[i] /= L[i, i]
    return x


# Tukey's biweight: 95% efficient for Gaussian residuals, and points beyond TUKEY_C sigma weigh nothing. Huber's
# weights, which never reach 0, let 30% of gross outliers pull the fit off a right start (to a = 2e9).
TUKEY_C = 4.685


@numba.njit(cache=True)
def _tukey_cut(d):
    """Tukey's cut for residuals ``d``: `TUKEY_C` robust sigmas (from the median absolute residual)."""
    return TUKEY_C * (1.4826 * np.median(np.abs(d)) + 1e-12)


VALLEY = 0.02  # centre std / minor semi-axis beyond which the fit searches along its valley
# ... and its points leave a gap round the ellipse wider than this (an arc under 240 degrees): the valley is an
# arc's. Noisy points all round have none (8 of the 10 searches on rct photograph 1, all on clutter).
VALLEY_GAP = math.radians(120.0)
_VALLEY_STEPS = (0.5, -0.5, 1.0, -1.0, 2.0, -2.0, 3.0, -3.0, 4.0, -4.0, 6.0, -6.0)  # in standard deviations along the weakest direction


@numba.njit(cache=True)
def newton_step(H, g, cost, dof):
    """The Gauss-Newton step ``-H^-1 g`` and the smallest and largest standard deviations (white noise,
    ``s2 H^-1``) of the centre and semi-axes (the first four parameters) at its end, ``s2`` the cost
    predicted there (``cost + g^T step``: the cost here holds the misfit too) per degree of freedom;
    an empty step when ``H`` is not positive definite.

    For the fits' settled-step rule, `settled`.
    """
    L = cholesky(H)
    if L.shape[0] == 0:
        return np.empty(0), np.inf, np.inf
    step = cholesky_solve(L, -g)
    m = H.shape[0]
    lo, hi = np.inf, 0.0
    for j in range(4):  # (H^-1)_jj = |L^-1 e_j|^2
        e = np.zeros(m)
        e[j] = 1.0
        for i in range(j, m):
            for k in range(j, i):
                e[i] -= L[i, k] * e[k]
            e[i] /= L[i, i]
        lo, hi = min(lo, e @ e), max(hi, e @ e)
    s2 = max(cost + g @ step, 0.0) / dof
    return step, math.sqrt(s2 * lo), math.sqrt(s2 * hi)


@numba.njit(cache=True, inline="always")
def ellipse_move(q, dq):
    """How far the ellipse ``q = (xc, yc, a, b, angle, ...)`` moves with the change ``dq``: the largest of the
    moves of its centre and semi-axes and ``|a - b| |sin(dangle)|`` (short of its edge's largest move, never
    beyond it)."""
    return max(abs(dq[0]), abs(dq[1]), abs(dq[2]), abs(dq[3]), abs(q[2] - q[3]) * abs(math.sin(dq[4])))


@numba.njit(cache=True)
def settled(q, step, std, std_max, delta, L):
    """Whether the Gauss-Newton ``step`` (`newton_step`, with its ``std`` and ``std_max``) from the ellipse
    ``q`` may be taken without evaluating the model again.

    A step that moves the ellipse by at most ``delta`` lands within about
    ``delta^2 / L`` of where an evaluated fit would, ``L`` the length over
    which the model bends (the grey-level edge's blur; the edge points'
    smallest radius of curvature); and the angle bends on its own: the
    ellipticity ``(a - b) / 2`` turns by ``2 dangle`` while it grows by
    ``(da - db) / 2``, and the linear step leaves ``(a - b) dangle^2 +
    |da - db| |dangle|`` off (near circles: large turns). Taken
    when twice the larger is at most 1/20 of that standard deviation, the
    fits' stopping tolerance, and only
    - on well-determined ellipses (no standard deviation beyond `VALLEY` of
      the minor semi-axis): on a short arc the objective's valley bends on
      the scale of the errors themselves (there, 31 of the 200 trials of
      `tests/test_fit.py`'s short-arc test would stop short of a minimum);
    - for steps of at most 0.5% of ``L`` and 0.01 rad: the covariance comes
      from the Jacobian before the step, which then differs from the one
      after by about as much (noisy fits, whose tolerance is wider, would
      otherwise settle with a covariance several per cent off).
    """
    if std_max > VALLEY * min(q[2], q[3]) or delta > 0.005 * L or abs(step[4]) > 0.01:
        return False
    turn = abs(step[4])
    return 2.0 * max(delta * delta / L, (abs(q[2] - q[3]) * turn + abs(step[2] - step[3])) * turn) <= std / 20.0


@numba.njit(cache=True)
def damped_step(H, g, lam):
    """The Levenberg-Marquardt step: solve ``(H + lam diag(H)) step = -g`` (shared by the ellipse fits);
    `np.linalg.solve` only where the damped matrix is not positive definite."""
    A = H.copy()
    for j in range(H.shape[0]):
        A[j, j] += lam * (H[j, j] + 1e-18)
    L = cholesky(A)
    if L.shape[0] == 0:
        return np.linalg.solve(A, -g)
    return cholesky_solve(L, -g)


@numba.njit(cache=True)
def canonical(q, cov):
    """``(xc, yc, a, b, angle, ...)`` with ``a >= b`` and the angle in [0, pi); the covariance rows follow."""
    q, cov = q.copy(), cov.copy()
    if q[3] > q[2]:
        q[2], q[3], q[4] = q[3], q[2], q[4] + np.pi / 2
        for k in range(cov.shape[0]):  # swap rows 2 and 3, then columns
            cov[2, k], cov[3, k] = cov[3, k], cov[2, k]
        for k in range(cov.shape[0]):
            cov[k, 2], cov[k, 3] = cov[k, 3], cov[k, 2]
    q[4] = q[4] % np.pi
    if q[4] * (180.0 / np.pi) >= 180.0:  # (-1e-17 % pi is pi in floats: an axis-aligned ellipse came out 180.0)
        q[4] = 0.0
    return q, cov


@numba.njit(cache=True)
def covariance(H, s2):
    """``s2 H^-1`` for the symmetric normal matrix ``H``; all ``inf`` when ``H`` is singular: a diagonal
    not positive, or a pivot below 1e-14 in the Cholesky factor of ``H`` scaled to a unit diagonal (then that
    matrix's smallest eigenvalue is below 1e-14 too: a parameter the data do not fix, in any units).

    By Cholesky (LAPACK's dpotrf and dpotri), written out: a LAPACK call
    costs about 3 us on the fits' 5 x 5 and 8 x 8 matrices, ten times the
    arithmetic, and the image stage inverts several per blob.
    """
    m = H.shape[0]
    d = np.empty(m)
    for i in range(m):
        if not (H[i, i] > 0 and math.isfinite(H[i, i])):
            return np.full((m, m), np.inf)
        d[i] = 1.0 / math.sqrt(H[i, i])
    S = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            S[i, j] = H[i, j] * d[i] * d[j]
    L = cholesky(S, 1e-14)
    if L.shape[0] == 0:
        return np.full((m, m), np.inf)
    Li = np.zeros((m, m))  # L^-1, lower triangular
    for j in range(m):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            acc = 0.0
            for k in range(j, i):
                acc += L[i, k] * Li[k, j]
            Li[i, j] = -acc / L[i, i]
    out = np.empty((m, m))
    for i in range(m):
        for j in range(i + 1):
            acc = 0.0
            for k in range(i, m):
                acc += Li[k, i] * Li[k, j]
            out[i, j] = out[j, i] = acc * d[i] * d[j] * s2
    return out


@numba.njit(cache=True, fastmath=FAST)
def _weighted_normal(J, w, d, H, g):
    """``H = J^T W J``, ``g = J^T W d`` (``W = diag(w)``) in place, in one pass; returns ``d^T W d``."""
    H[:] = 0.0
    g[:] = 0.0
    cost = 0.0
    for i in range(J.shape[0]):
        wi = w[i]
        for a in range(5):
            ja = wi * J[i, a]
            for b in range(a + 1):
                H[a, b] += ja * J[i, b]
            g[a] += ja * d[i]
        cost += wi * d[i] * d[i]
    for a in range(5):
        for b in range(a):
            H[b, a] = H[a, b]
    return cost


@numba.njit(cache=True, error_model="numpy")
def _lm(px, py, q, robust, max_iter):
    """Levenberg-Marquardt on the orthogonal distances (IRLS Huber weights if robust).

    Returns ``(q, weights, d, J)``, the residuals and Jacobian at the solution
    (at the last evaluated point when the last step, below 1/20 of the
    standard deviations or, unless robust, `settled`, is taken without
    evaluating it, the residuals then moved by it to first order: as in the
    grey-level fit).
    """
    n = px.shape[0]
    d = np.empty(n)
    J = np.empty((n, 5))
    d_new = np.empty(n)
    J_new = np.empty((n, 5))
    w = np.ones(n)
    fc, fs, fc_new, fs_new = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    H, g = np.empty((5, 5)), np.empty(5)
    _resid_jac(px, py, q, d, J, fc, fs, True, fc, fs)
    tiny = 1.0 / (400.0 * max(n - 5, 1))
    lam = 1e-3
    for it in range(max_iter):
        if robust:  # (from the start's residuals too: unit weights took a first step toward the outliers)
            k = _tukey_cut(d)
            for i in range(n):
                z = d[i] / k
                w[i] = (1.0 - z * z) ** 2 if abs(z) < 1.0 else 0.0
        cost = _weighted_normal(J, w, d, H, g)
        if not robust:  # (the weights would move with the step)
            step, std, std_max = newton_step(H, g, cost, max(n - 5, 1))
            a, b = max(q[2], q[3]), min(q[2], q[3])
            if step.shape[0] and b > 0 and settled(q, step, std, std_max, ellipse_move(q, step),
                                                   b * b / a):  # bending over the smallest radius, b^2 / a
                for i in range(n):
                    for k in range(5):
                        d[i] += J[i, k] * step[k]
                return q + step, w, d, J
        improved = False
        step = np.zeros(5)
        for _ in range(10):
            step = damped_step(H, g, lam)
            q_new = q + step
            if q_new[2] <= 0 or q_new[3] <= 0:
                lam *= 10
                continue
            if lam <= 1e-3 and step @ (H @ step) <= tiny * cost:  # below 1/20 sigma: take it and stop
                return q_new, w, d, J
            _resid_jac(px, py, q_new, d_new, J_new, fc, fs, False, fc_new, fs_new)
            cost_new = 0.0
            for i in range(n):
                cost_new += w[i] * d_new[i] * d_new[i]
            if cost_new <= cost:
                q = q_new
                d, d_new, J, J_new = d_new, d, J_new, J
                fc, fc_new, fs, fs_new = fc_new, fc, fs_new, fs
                lam = max(lam / 10, 1e-12)
                improved = True
                break
            lam *= 10
        if not improved or np.all(np.abs(step) <= 1e-12 * (1 + np.abs(q))):
            break
    return q, w, d, J


@numba.njit(cache=True)
def _loss(d, k):
    """The fit's objective at residuals ``d``: ``sum d^2``, or Tukey's biweight with cut ``k`` (robust fits)."""
    if k == np.inf:
        return d @ d
    out = 0.0
    for x in d:
        out += k * k / 6.0 * (1.0 - (1.0 - min((x / k) ** 2, 1.0)) ** 3)
    return out


@numba.njit(cache=True, error_model="numpy")
def _widest_gap(px, py, w, q):
    """The widest gap between the points ``(px, py)`` of weight ``w > 0`` round the ellipse ``q``, in its
    eccentric angle."""
    ct, st = math.cos(q[4]), math.sin(q[4])
    t = np.empty(px.shape[0])
    m = 0
    for i in range(px.shape[0]):
        if w[i] > 0:
            u, v = to_frame(px[i], py[i], q[0], q[1], ct, st)
            t[m] = math.atan2(v / q[3], u / q[2])
            m += 1
    if m < 2:
        return 2.0 * math.pi
    t = np.sort(t[:m])
    gap = t[0] + 2.0 * math.pi - t[-1]
    for i in range(1, t.shape[0]):
        gap = max(gap, t[i] - t[i - 1])
    return gap


@numba.njit(cache=True, nogil=True)
def fit_core(px, py, q0, robust, max_iter, smoothing_px=0.0):
    """Compiled `fit_ellipse` from a start ``q0``: ``(q, cov, d, w)``, canonical, ``cov = s^2 (J^T W J)^-1``,
    or with ``smoothing_px > 0`` `correlated_covariance`.

    On a short arc the orthogonal-distance objective is a long, flat, curved
    valley with several local minima: from Taubin's start, on a 90-degree
    arc at 0.2 px of noise, a third of the fits stop in one that is not the
    lowest (started at the true ellipse, they find lower ones). So where the
    centre is that poorly determined (its std beyond `VALLEY` of the minor
    semi-axis: arcs under about 150 degrees) and its points leave a gap
    (`VALLEY_GAP`), but it is within the ellipse's size (beyond, the points
    fix no ellipse to search for), the fit starts again at 0.5,
    1, 2, 3, 4 and 6 standard deviations either way along its
    worst-determined direction and keeps the lowest minimum
    (`benchmarks/bench_fit.py`: the centre's RMS on 90-degree arcs at 0.2 px
    1.17-1.29x the KCR bound, was 1.24-1.43x, and at 0.1 px 1.04-1.11x, was
    1.06-1.15x; within 3% of the best that fits also started at the true
    ellipse find; full ellipses never search).
    """
    q, w, d, J = _lm(px, py, q0.copy(), robust, max_iter)
    H, g = np.empty((5, 5)), np.empty(5)
    n = px.shape[0]
    cost = _weighted_normal(J, w, d, H, g)
    cov = covariance(H, cost / max(n - 5, 1))
    c_std = math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))  # (NaN: no search)
    if (VALLEY * min(q[2], q[3]) < c_std < max(q[2], q[3]) and np.all(np.isfinite(cov))
            and _widest_gap(px, py, w, q) > VALLEY_GAP):
        k = _tukey_cut(d) if robust else np.inf
        best = _loss(d, k)
        ev, V = np.linalg.eigh(cov)
        step = math.sqrt(ev[-1]) * V[:, -1]
        for t in _VALLEY_STEPS:
            qs = q + t * step
            if qs[2] <= 0 or qs[3] <= 0:
                continue
            q2, w2, d2, J2 = _lm(px, py, qs, robust, max_iter)
            c2 = _loss(d2, k)
            if fit_ok(q2) and c2 < best:
                best, q, w, d, J = c2, q2, w2, d2, J2
        cost = _weighted_normal(J, w, d, H, g)
        cov = covariance(H, cost / max(n - 5, 1))
    if smoothing_px > 0 and fit_ok(q):
        cov = _sandwich(px, py, q, J, w, H, cost, smoothing_px)
    q, cov = canonical(q, cov)
    return q, cov, d, w


CORRELATION_CUTOFF = 4.0  # `correlated_covariance`'s pairs: within this many smoothing sigmas


@numba.njit(cache=True, inline="always")
def exp_neg_half(z2):
    """``exp(-z2 / 2)``, relative error < 5e-8 (clamped at ``z2 = 80``: 4e-18).

    As ``exp(-w / 32)^32``, the inner exp a degree-9 Taylor polynomial on
    ``w / 32 < 1.25``: written out because libm's exp is a call, which keeps
    a loop from vectorising.
    """
    w = min(0.5 * z2, 40.0) * (-1.0 / 32.0)
    p = 1.0 + w * (1.0 + w * (1 / 2 + w * (1 / 6 + w * (1 / 24 + w * (1 / 120 + w * (1 / 720 + w * (
        1 / 5040 + w * (1 / 40320 + w * (1 / 362880)))))))))
    p *= p
    p *= p
    p *= p
    p *= p
    return p * p


@numba.njit(cache=True, fastmath=FAST)
def _lag_products(X, Y, U, k, inv2, T, weight):
    """``T_a += weight rho_a U_b``, ``T_b += weight rho_a U_a`` for the pairs ``(a, b = a + k mod n)`` of the
    points ``(X, Y)``, ``rho = exp(-|p_a - p_b|^2 inv2 / 2)``; ``U, T``: (5, n)."""
    n = X.shape[0]
    rho = np.empty(n)
    for a in range(n - k):
        rho[a] = (X[a] - X[a + k]) ** 2 + (Y[a] - Y[a + k]) ** 2
    for a in range(n - k, n):
        rho[a] = (X[a] - X[a + k - n]) ** 2 + (Y[a] - Y[a + k - n]) ** 2
    for a in range(n):
        rho[a] = weight * exp_neg_half(rho[a] * inv2)
    ahead = np.empty(n)  # rho_a U_b, gathered apart from T so that no loop reads what it writes
    for m in range(5):
        Um, Tm = U[m], T[m]
        for a in range(n - k):
            ahead[a] = rho[a] * Um[a + k]
            Tm[a + k] += rho[a] * Um[a]
        for a in range(n - k, n):
            ahead[a] = rho[a] * Um[a + k - n]
            Tm[a + k - n] += rho[a] * Um[a]
        for a in range(n):
            Tm[a] += ahead[a]


@numba.njit(cache=True)
def _correlation_products(px, py, q, U, smoothing_px):
    """``U^T P U`` (`correlated_covariance`), ``U`` (n, 5)."""
    n = px.shape[0]
    # In order round the centre (a pseudo-angle, monotone in the angle and cheaper than atan2).
    order = np.empty(n)
    for a in range(n):
        dx, dy = px[a] - q[0], py[a] - q[1]
        t = dy / (abs(dx) + abs(dy) + 1e-300)
        order[a] = (t if dy >= 0 else 4.0 + t) if dx >= 0 else 2.0 - t
    order = np.argsort(order)
    X, Y = px[order], py[order]
    Us = np.empty((5, n))
    for a in range(n):
        for m in range(5):
            Us[m, a] = U[order[a], m]
    cut = CORRELATION_CUTOFF * smoothing_px
    lags = n  # every pair, on an ellipse that bends within the cutoff
    if min(q[2], q[3]) ** 2 / max(q[2], q[3]) > cut:
        lags = 0
        for a in range(n):  # the longest run of points after a point and within the cutoff of it
            k, b = 1, a + 1 if a + 1 < n else 0
            while k < n and (X[a] - X[b]) ** 2 + (Y[a] - Y[b]) ** 2 <= cut * cut:
                k += 1
                b = b + 1 if b + 1 < n else 0
            lags = max(lags, k - 1)
    T = Us.copy()  # P U
    inv2 = 1.0 / (2.0 * smoothing_px * smoothing_px)  # exp(-r^2 / (4 s^2)) = exp_neg_half(r^2 inv2)
    top = (n - 1) // 2  # lags beyond it would count pairs twice
    for k in range(1, min(lags, top) + 1):
        _lag_products(X, Y, Us, k, inv2, T, 1.0)
    if lags > top and n % 2 == 0:  # the window holds every pair: the middle lag pairs each point twice
        _lag_products(X, Y, Us, n // 2, inv2, T, 0.5)
    M = Us @ T.T
    return 0.5 * (M + M.T)


@numba.njit(cache=True, error_model="numpy")
def correlated_covariance(px, py, q, d, w, smoothing_px):
    """The fit's covariance when the points' errors are correlated along the curve as white noise smoothed
    by a Gaussian of ``smoothing_px`` would be; ``q`` canonical (`fit_core`'s), ``d, w`` its residuals and weights.

    ``s^2 H^-1 M H^-1``, ``M = U^T P U``, ``U = W J``, ``H = J^T W J``, with
    ``P_ij = exp(-|p_i - p_j|^2 / (4 smoothing_px^2))``, the correlation of
    such noise at two points ``|p_i - p_j|`` apart, and ``s^2 = d^T W d / (n -
    tr(H^-1 M))`` (the fit takes up ``tr(H^-1 M)`` of the noise's variance,
    not 5: on a small ellipse, a third of it). ``P`` is positive
    definite (Bochner: a Gaussian of the distance), so the result is too.
    Pairs more than ``CORRELATION_CUTOFF smoothing_px`` apart (``P < 0.02``,
    0.5% of the variance) are left out: with the points in order round the
    ellipse, those further apart in that order than the longest run within
    that distance (unless the ellipse bends within it: then all pairs).
    """
    n = px.shape[0]
    dd, J = np.empty(n), np.empty((n, 5))
    fc, fs = np.empty(n), np.empty(n)
    _resid_jac(px, py, q, dd, J, fc, fs, True, fc, fs)
    H, g = np.empty((5, 5)), np.empty(5)
    return _sandwich(px, py, q, J, w, H, _weighted_normal(J, w, d, H, g), smoothing_px)


@numba.njit(cache=True)
def _sandwich(px, py, q, J, w, H, cost, smoothing_px):
    """`correlated_covariance` from the Jacobian, weights, ``H`` and the cost ``d^T W d``."""
    Hi = covariance(H, 1.0)
    if not np.isfinite(Hi[0, 0]):
        return Hi
    M = _correlation_products(px, py, q, J * w.reshape(-1, 1), smoothing_px)
    # The fit absorbs tr(H^-1 M) of the noise's n, not 5: correlated noise is mostly the smooth kind.
    s2 = cost / max(px.shape[0] - np.trace(Hi @ M), 1.0)
    return Hi @ M @ Hi * s2


def _from_conic(conic):
    """``(..., 5)`` ellipse parameters of conics ``(..., 6)`` (NaN where one is no real ellipse)."""
    e = conic_to_ellipse(conic)
    return np.concatenate([e.center, e.semi_axes, np.radians(e.angle_deg)[..., None]], axis=-1)


def fit_ellipse(points, robust: bool = False, max_iter: int = 50, initial=None,
                correlation_px: float = 0.0) -> EllipseFit:
    """Fit an ellipse to edge points (see the module's contract).

    ``initial`` ``(xc, yc, a, b, angle_rad)`` replaces Taubin's start when a
    good one is known (a blob's moments, a previous fit). ``correlation_px``:
    when the points' errors are correlated along the curve as white noise
    smoothed by a Gaussian of this sigma (edge points from a filtered image),
    the covariance says so (`correlated_covariance`); 0: independent points.

    Examples
    --------
    >>> t = np.linspace(0, np.pi, 40)                      # a half ellipse
    >>> pts = np.stack([3 + 5 * np.cos(t), -1 + 2 * np.sin(t)], axis=1)
    >>> fit = fit_ellipse(pts)
    >>> fit.center.round(6), fit.semi_axes.round(6)
    (array([ 3., -1.]), array([5., 2.]))
    >>> fit_ellipse(pts[:4]).reason
    'need at least 6 points, got 4'
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {p.shape}")
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < MIN_POINTS:
        return EllipseFit(n_points=len(p), reason=f"need at least {MIN_POINTS} points, got {len(p)}")
    distinct = int(_distinct(p))
    if distinct < MIN_POINTS:  # (three points ten times over were "fitted", to nothing)
        return EllipseFit(n_points=len(p), reason=f"need at least {MIN_POINTS} distinct points, got {distinct}")
    if initial is not None:
        q = np.asarray(initial, dtype=float).copy()
        if q.shape != (5,) or not np.isfinite(q).all():
            raise ValueError(f"initial must be 5 finite numbers (xc, yc, a, b, angle_rad), got {initial!r}")
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            taubin = _taubin(p)
        q = _start(*taubin)
        if robust:
            q = _least_median_start(p, q)
        if not np.isfinite(q).all():
            return EllipseFit(n_points=len(p), reason="the points do not determine a conic (collinear or coincident)"
                              if not np.isfinite(taubin[0]).all() else
                              "the points do not lie on an ellipse (algebraic fit is not one)")
    return _fit_from(p, q, robust, max_iter, correlation_px)


ROBUST_SUBSETS = 200  # 6-point sets: all inliers in at least one with 99.9% odds up to 45% outliers
ROBUST_SCORED = 500  # points (a seeded sample) over which each start's median distance is taken


def _least_median_start(p, q_all):
    """The robust fit's start: of Taubin's ellipse through all the points (``q_all``) and through random
    6-point subsets of them, the one whose median Sampson distance to the points is least (Rousseeuw's least
    median of squares). Two gross outliers among 50 points made Taubin's fit of them all a hyperbola, and
    the robust weights, which start from it, had nothing to start from. Seeded: the same points, the same fit.
    The medians are taken over at most `ROBUST_SCORED` of the points."""
    n = len(p)
    rng = np.random.default_rng(0)
    sets = p[np.array([rng.choice(n, MIN_POINTS, replace=False) for _ in range(ROBUST_SUBSETS)])]
    with np.errstate(divide="ignore", invalid="ignore"):
        starts = np.concatenate([q_all[None], taubin_start(sets)])
    starts = starts[np.isfinite(starts).all(axis=1) & (starts[:, 2] > 0) & (starts[:, 3] > 0)]
    if not len(starts):
        return q_all
    if n > ROBUST_SCORED:
        p = p[rng.choice(n, ROBUST_SCORED, replace=False)]
    return starts[np.argmin(_median_sampson(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), starts))]


@numba.njit(cache=True)
def _median_sampson(px, py, starts):
    """For each ellipse ``starts[h]`` (xc, yc, a, b, angle), the median over the points of their Sampson
    distance to it (`sampson_terms`)."""
    d = np.empty(px.shape[0])
    out = np.empty(starts.shape[0])
    for h in range(starts.shape[0]):
        xc, yc, a, b, th = starts[h, 0], starts[h, 1], starts[h, 2], starts[h, 3], starts[h, 4]
        ct, st, ia2, ib2 = math.cos(th), math.sin(th), 1.0 / (a * a), 1.0 / (b * b)
        for i in range(px.shape[0]):
            F, g2 = sampson_terms(px[i], py[i], xc, yc, ia2, ib2, ct, st)
            d[i] = abs(F) / (2.0 * math.sqrt(g2) + 1e-300)
        out[h] = np.median(d)
    return out


def _fit_from(p, q, robust, max_iter, correlation_px):
    if not np.isfinite(q).all():
        return EllipseFit(n_points=len(p), reason="the points do not lie on an ellipse (algebraic fit is not one)")
    px, py = np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1])
    q, cov, d, w = fit_core(px, py, q, robust, max_iter, float(correlation_px))
    return fit_result(q, cov, d, w)


def fit_ellipses(points, robust: bool = False, max_iter: int = 50) -> list[EllipseFit]:
    """`fit_ellipse` of each of ``M`` point sets ``(M, N, 2)``, with Taubin's starts in one batch: set by set,
    their numpy calls cost several times the compiled fit (100 rims of 48 points: 4 ms, against 32)."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 3 or p.shape[2] != 2:
        raise ValueError(f"points must have shape (M, N, 2), got {p.shape}")
    if p.shape[1] < MIN_POINTS or robust:  # (robust: each its own least-median start)
        return [fit_ellipse(r, robust, max_iter) for r in p]
    starts = taubin_start(np.where(np.isfinite(p).all(axis=(1, 2))[:, None, None], p, np.nan))
    # (A set with non-finite points, or none that determine an ellipse, has a NaN start: fitted alone, it says why.)
    ok = np.isfinite(starts).all(axis=1) & (_distinct(p) >= MIN_POINTS)
    return [_fit_from(r, q, robust, max_iter, 0.0) if good else fit_ellipse(r, robust, max_iter)
            for r, q, good in zip(p, starts, ok)]


def _distinct(p):
    """How many distinct points each set ``(..., N, 2)`` holds (sorted as complex numbers: one batched sort,
    where `numpy.unique` a set at a time doubled `fit_ellipses`' time)."""
    z = np.sort(p[..., 0] + 1j * p[..., 1], axis=-1)
    return 1 + np.count_nonzero(z[..., 1:] != z[..., :-1], axis=-1)


@numba.njit(cache=True)
def fit_ok(q):
    """Whether a solved ellipse ``q`` (its first five parameters) is one: finite, both semi-axes positive."""
    return bool(np.all(np.isfinite(q[:5])) and q[2] > 0 and q[3] > 0)


def fit_result(q, cov, d, w) -> EllipseFit:
    """A solved ellipse ``q`` (its first five parameters), covariance, residuals and weights as an
    `EllipseFit` (falsy when it diverged): `fit_core`'s output, or the grey-level fit's."""
    if not fit_ok(q):
        return EllipseFit(n_points=len(d), reason="the fit diverged")
    return EllipseFit(conic=ellipse_params_to_conic(q), center=q[:2], semi_axes=q[2:4], angle_deg=math.degrees(q[4]),
                      cov=cov, rms=math.sqrt(float(d @ d) / len(d)), n_points=len(d), residuals=d, weights=w)
