"""Best-accuracy refinement: the ellipse fitted to the grey levels themselves.

Contract
--------
Input: the image, an ellipse from the edge fit (the seed) and the blob's
polarity. Output: an `EllipseFit` (the same fields as `fit.fit_ellipse`;
``rms`` in grey levels; ``cov`` White's sandwich, `robust_covariance`, which
real photographs' uneven residuals need) plus the fitted background,
contrast and blur, or a falsy fit with the reason.

Model
-----
Every pixel within a band around the ellipse is modelled as a blurred,
pixel-integrated ellipse edge with unknown background ``B``, contrast ``C``
and blur ``s``::

    I(p) = B + C Phi(-(d(p) + s^2 / (2 rho(p))) / s)

``d`` the signed orthogonal distance of the pixel centre to the ellipse
(> 0 outside), ``rho`` the ellipse's radius of curvature at the foot point,
``Phi`` the standard normal CDF. The ``s^2 / (2 rho)`` term is the
curvature shift of a Gaussian-blurred disc's edge (its half-level contour
lies ``s^2 / (2 R)`` inside); ``s^2`` absorbs the PSF and the pixel's own
extent (variance 1/12 per axis). The parameters ``(xc, yc, a, b, angle, B,
C, s)`` are found by Levenberg-Marquardt with the analytic Jacobian
(``dd/dparam`` as in `fit._resid_jac`), compiled. Unlike edge points, nothing here is
interpolated, so there is no sampling-phase bias; every pixel of the band
weighs in, so the estimate is the maximum-likelihood one under white noise.

The shift is first-order in ``s / rho``: on small dots, and at the ends of
oblique ones, the model's edge is no longer the light's. Where the minor
semi-axis is under `EXACT_MINOR` blur sigmas or the sharpest radius of
curvature ``b^2 / a`` under `EXACT_RHO`, the fit goes on from its result
with the exact light of the Gaussian-blurred ellipse
(`_grey_eval_exact`, a line integral round the ellipse, 1.1x the
evaluation's cost there on the image's pixels, 3x off their grid):
`benchmarks/bench_small_dots.py`, noise-free dots 3.5-10 px in radius,
PSF 0.8-1.6 px, to 75 degrees oblique, semi-axes within 0.002 px, where
the local model was up to 1.05 px off (15 degrees of tilt read from the
axes) on the most oblique and 0.08 px on head-on dots 2.2 blur sigmas in
radius.

Where the camera clipped (an 8-bit image's 255: a white background often
is; or its 0, crushed blacks), the model is clipped too,
``clip(I(p), 0, 255)``: such pixels only say the light was at least (at
most) that. Fitting them as if unclipped moves the edge by a quarter pixel
on a background 25% over the top or dots 30% under the black (measured on
rendered plates; clipped, the error stays within 0.005 px).

A dense grid's dots can lie closer than the band is wide: then the band
holds a neighbour's edge, which the model has not got. The neighbours'
pixels, out to `NEIGHBOUR_SIGMAS` blur sigmas past their moments ellipses,
stay out (``others``; on 9 px dots 4 px apart the semi-axes came out 0.06
px short with them in, and the residuals at 18 grey levels, not the noise's 1).

The whole fit is compiled (`grey_solve`), and each model evaluation costs no
trigonometry and no library call, so that its loop over pixels vectorises:
the feet move as rotations (`fit.feet`), one polynomial ``exp`` gives both
the density and the CDF (`_gauss`, `_normal_cdf`), and B and C are solved
exactly before the first step; it stops at 1/20 of a standard deviation,
and a step that settles (`_settled_step`) is taken without evaluating the
model again. Measured on `benchmarks/bench_ellipses.py`'s frames (25-60 px
across, about 1400 pixels in the band): from the seed the image stage
gives, one model evaluation (20 us) and about 0.06 ms a circle in all,
covariance included.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .camera import ideal_pixels
from .conics import blur_nodes, node_count
from .fit import (FAST, EllipseFit, at_foot, canonical, covariance, damped_step, ellipse_move, exp_neg_half, feet,
                  fit_result, newton_step, sampson_terms, settled)

__all__ = ["clip_levels", "refine_grey"]

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_SQRT_HALF = math.sqrt(0.5)


@numba.njit(cache=True, inline="always")
def _gauss(z):
    """``exp(-z^2 / 2)`` (`fit.exp_neg_half`: libm's exp is a call that keeps the grey-level fit's loop over
    pixels from vectorising, 5x slower)."""
    return exp_neg_half(z * z)


@numba.njit(cache=True, inline="always")
def _normal_cdf(z, e):
    """``Phi(z)`` from ``e = exp(-z^2 / 2)``, which the density needs anyway.

    Abramowitz and Stegun 7.1.26 (|error| < 1.5e-7 / 2, 1e-5 grey levels at
    full contrast); written out because libm's erfc costs half of the
    grey-level fit. ``Phi(-z) = 1 - Phi(z)`` holds exactly, so the model edge
    stays antisymmetric and the approximation moves no edge.
    """
    x = abs(z) * _SQRT_HALF
    t = 1.0 / (1.0 + 0.3275911 * x)
    tail = 0.5 * t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429)))) * e
    return 1.0 - tail if z >= 0 else tail


@numba.njit(cache=True, error_model="numpy", fastmath=FAST)
def _grey_eval(px, py, vals, q, fc, fs, cold, r, J, fc_out, fs_out, lo, hi):
    """Residuals ``r = clip(model, lo, hi) - vals`` and their Jacobian ``J`` (8, n: a row per parameter, so
    that the loop over pixels vectorises) at ``q``; returns the cost.

    A pixel whose model is beyond a level where the camera clips (``hi``, or
    its black ``lo``) has a zero Jacobian column: it says only that the light was
    at least (at most) that.

    ``(fc, fs)`` hold each pixel's last foot point (`fit.feet`), the
    new ones go to ``(fc_out, fs_out)``. This loop is the grey-level fit's whole cost.
    """
    feet(px, py, q, fc, fs, cold, fc_out, fs_out)
    xc, yc, a, b, th, B, C, sg = q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7]
    ct, st = math.cos(th), math.sin(th)
    inv_sg = 1.0 / sg
    cost = 0.0
    for i in range(px.shape[0]):
        d, g, inv_rho = at_foot(px[i], py[i], xc, yc, a, b, ct, st, fc_out[i], fs_out[i])
        z = -(d + 0.5 * sg * sg * inv_rho) * inv_sg
        e = _gauss(z)
        phi = _INV_SQRT_2PI * e
        cdf = _normal_cdf(z, e)
        model = B + C * cdf
        live = 1.0 if lo < model < hi else 0.0
        ri = min(max(model, lo), hi) - vals[i]
        r[i] = ri
        cost += ri * ri
        k = live * C * phi * inv_sg  # dmodel/dd = -k, dd/dparam = -g
        for m in range(5):
            J[m, i] = k * g[m]
        J[5, i] = live
        J[6, i] = live * cdf
        J[7, i] = live * C * phi * (-z * inv_sg - inv_rho)
    return cost


@numba.njit(cache=True, inline="always", fastmath=FAST)
def _column_factors(X, Yp, u, inv_s, ex, phi, dx):
    """Into ``ex, phi, dx``: at each node ``(X, Y)`` (``Y' = Yp``) for the pixel column ``u``, blur ``1 / inv_s``:
    ``exp(-zx^2 / 2)``, ``Phi(zx) Y'`` and ``(X - u) Y'``, ``zx = (X - u) / s`` (`_grey_eval_exact`'s x factors)."""
    for j in range(X.shape[0]):
        d = X[j] - u
        z = d * inv_s
        ex[j] = exp_neg_half(z * z)
        phi[j] = _normal_cdf(z, ex[j]) * Yp[j]
        dx[j] = d * Yp[j]


@numba.njit(cache=True, inline="always", fastmath=FAST)
def _row_factors(Y, Xp, v, inv_s, ey, dy):
    """Into ``ey, dy``: at each node for the pixel row ``v``: ``exp(-zy^2 / 2)`` and ``(Y - v) X'``."""
    for j in range(Y.shape[0]):
        d = Y[j] - v
        z = d * inv_s
        ey[j] = exp_neg_half(z * z)
        dy[j] = d * Xp[j]


@numba.njit(cache=True)
def _grid_of(px, py):
    """``(u0, v0, nu, nv)``: the box of integer columns ``u0 .. u0 + nu - 1`` and rows that holds the points
    ``(px, py)`` where all of them are on the integer grid (pixel centres), else ``nu = nv = 0``."""
    n = px.shape[0]
    if n == 0:
        return 0, 0, 0, 0
    u_lo, u_hi, v_lo, v_hi = px[0], px[0], py[0], py[0]
    for i in range(n):
        if not (px[i] == math.floor(px[i]) and py[i] == math.floor(py[i]) and abs(px[i]) + abs(py[i]) < 1e9):
            return 0, 0, 0, 0
        u_lo, u_hi, v_lo, v_hi = min(u_lo, px[i]), max(u_hi, px[i]), min(v_lo, py[i]), max(v_hi, py[i])
    return int(u_lo), int(v_lo), int(u_hi - u_lo) + 1, int(v_hi - v_lo) + 1


@numba.njit(cache=True, error_model="numpy", fastmath=FAST)
def _grey_eval_exact(px, py, vals, q, r, J, lo, hi):
    """`_grey_eval` with the blurred ellipse's exact light, for ellipses too small or too sharply curved for
    the local model (`needs_exact`); returns the cost.

    The light at ``p`` is the ellipse's indicator convolved with the isotropic
    Gaussian ``G_s``. By Green's theorem (``dQ/dX = G_s(X - p)`` for ``Q = Phi((X
    - px) / s) phi((Y - py) / s) / s``) it is a line integral round the
    boundary ``X(t)`` (counterclockwise, ``t`` the eccentric angle)::

        F(p) = int Phi((X - px) / s) phi((Y - py) / s) / s  Y'(t) dt

    and its derivatives are integrals of ``G_s(X - p)`` against the
    boundary's normal velocity, ``dF/dq = int G_s(X - p) (X_q Y' - Y_q X') dt``,
    and for the blur (``dG_s/ds = s lap G_s``, then the divergence theorem)
    ``dF/ds = -int G_s(X - p) ((X - px) Y' - (Y - py) X') dt / s``. The
    integrands are periodic and smooth in ``t``: the trapezoid rule on
    `conics.blur_nodes` converges geometrically. Written by hand:
    no library integrates a Gaussian over an ellipse, and the local model's
    shift ``s^2 / (2 rho)`` is only its first order in ``s / rho`` (0.1-0.5 px
    large on dots 7 px across at blur 1.2-1.6 px, 60 degrees oblique).
    Each pixel costs one pass over the nodes. The Gaussian factors in x and
    in y, so on the image's own pixels (integer centres, a few columns and
    rows) each column's and each row's exponentials are formed once, and a
    pixel's pass has none (on the rct photographs' dots 8.3 us an evaluation,
    where two exponentials a node and pixel took 19.0, as they still do off
    the grid, in a camera's ideal pixels; the laparoscope's, 57 and 177).
    Even so this is kept to the ellipses that need it.
    """
    xc, yc, B, C, sg = q[0], q[1], q[5], q[6], q[7]
    ct, st = math.cos(q[4]), math.sin(q[4])
    X, Y, Xp, Yp, c, s = blur_nodes(q, sg)
    m = X.shape[0]
    dt = 2.0 * math.pi / m
    W = np.empty((5, m))  # each parameter's normal velocity times the arc's speed: X_q Y' - Y_q X'
    W[0] = Yp
    W[1] = -Xp
    W[2] = c * (ct * Yp - st * Xp)
    W[3] = -s * (st * Yp + ct * Xp)
    W[4] = -(Y - yc) * Yp - (X - xc) * Xp
    inv_sg = 1.0 / sg
    f_scale = dt * inv_sg * _INV_SQRT_2PI
    g_scale = dt * inv_sg * inv_sg / (2.0 * math.pi)
    u0, v0, nu, nv = _grid_of(px, py)
    grid = 0 < nu * nv and nu + nv < px.shape[0]
    # Per column u: exp(-zx^2 / 2), Phi(zx) Y' and (X - u) Y'; per row v: exp(-zy^2 / 2) and (Y - v) X'. On the
    # grid, a table of every column's and row's; off it, one row of each, formed again for each pixel.
    EX, PY, DX = np.empty((nu if grid else 1, m)), np.empty((nu if grid else 1, m)), np.empty((nu if grid else 1, m))
    EY, DY = np.empty((nv if grid else 1, m)), np.empty((nv if grid else 1, m))
    if grid:
        for k in range(nu):
            _column_factors(X, Yp, u0 + k, inv_sg, EX[k], PY[k], DX[k])
        for k in range(nv):
            _row_factors(Y, Xp, v0 + k, inv_sg, EY[k], DY[k])
    cost = 0.0
    for i in range(px.shape[0]):
        u, v = 0, 0
        if grid:
            u, v = int(px[i]) - u0, int(py[i]) - v0
        else:
            _column_factors(X, Yp, px[i], inv_sg, EX[0], PY[0], DX[0])
            _row_factors(Y, Xp, py[i], inv_sg, EY[0], DY[0])
        ex, phi, dx, ey, dy = EX[u], PY[u], DX[u], EY[v], DY[v]
        F = g0 = g1 = g2 = g3 = g4 = gs = 0.0
        for j in range(m):
            F += phi[j] * ey[j]
            G = ex[j] * ey[j]
            g0 += G * W[0, j]
            g1 += G * W[1, j]
            g2 += G * W[2, j]
            g3 += G * W[3, j]
            g4 += G * W[4, j]
            gs += G * (dx[j] - dy[j])
        F *= f_scale
        model = B + C * F
        live = 1.0 if lo < model < hi else 0.0
        ri = min(max(model, lo), hi) - vals[i]
        r[i] = ri
        cost += ri * ri
        k = live * C * g_scale
        J[0, i], J[1, i], J[2, i], J[3, i], J[4, i] = k * g0, k * g1, k * g2, k * g3, k * g4
        J[5, i] = live
        J[6, i] = live * F
        J[7, i] = -k * gs * inv_sg
    return cost


@numba.njit(cache=True, error_model="numpy", fastmath=FAST)
def _gram(A, G):
    """``G = A A^T`` for the (m, n) ``A``, in place: a row's products with the others as loops over the
    pixels, which vectorise (BLAS is no faster on this shape)."""
    m, n = A.shape
    for a in range(m):
        for b in range(a + 1):
            acc = 0.0
            for i in range(n):
                acc += A[a, i] * A[b, i]
            G[a, b] = G[b, a] = acc


@numba.njit(cache=True, error_model="numpy", fastmath=FAST)
def _normal_equations(J, r, H, g):
    """``H = J J^T`` (`_gram`) and ``g = J r`` for the (8, n) Jacobian, in place."""
    _gram(J, H)
    m, n = J.shape
    for a in range(m):
        acc = 0.0
        for i in range(n):
            acc += J[a, i] * r[i]
        g[a] = acc


@numba.njit(cache=True)
def _settled_step(q, H, g, cost, dof):
    """The Gauss-Newton step if it is settled (`fit.newton_step`) on the scale of the blur ``s``, else empty.

    The step moves the edge by at most ``delta``: its `fit.ellipse_move`, the blur's and
    ``s dC / C``. Measured on `benchmarks/bench_ellipses.py`'s frames: such a
    step lands within ``1.0 delta^2 / s`` of the evaluated fit's end; every
    first step from the image stage's seed settles, within 0.01 standard
    deviations of that end (0.017 on plates at 0-70 degrees, blur up to
    1.5 px, noise up to 4 levels: `tests/test_refine.py`).
    """
    step, std, std_max = newton_step(H, g, cost, dof)
    if step.shape[0] == 0:
        return step
    s = q[7]
    delta = max(ellipse_move(q, step), abs(step[7]), s * abs(step[6] / q[6]))
    return step if settled(q, step, std, std_max, delta, s) else np.empty(0)


@numba.njit(cache=True, error_model="numpy", fastmath=FAST)
def _solve_levels(J, r):
    """The model is linear in B and C: their exact least-squares moves ``(dB, dC)`` from the residuals ``r``
    and the Jacobian ``J`` (its rows 5 and 6: 1 and Phi, both 0 where clipped), applied to ``r`` in place;
    returns them and the new cost. Unmoved where nearly everything is clipped."""
    n = r.shape[0]
    s1 = sc = scc = sr = scr = 0.0
    for i in range(n):
        c = J[6, i]
        s1 += J[5, i]
        sc += c
        scc += c * c
        sr += r[i]
        scr += c * r[i]
    det = s1 * scc - sc * sc
    if not det > 1e-12 * max(s1 * scc, 1e-300):
        det = np.inf
    dB, dC = -(scc * sr - sc * scr) / det, -(s1 * scr - sc * sr) / det
    cost = 0.0
    for i in range(n):
        r[i] += J[5, i] * dB + dC * J[6, i]
        cost += r[i] * r[i]
    return dB, dC, cost


@numba.njit(cache=True, fastmath=FAST)
def _move_residuals(J, r, step):
    """``r += J^T step`` in place: the residuals after a step, to first order."""
    for m in range(J.shape[0]):
        t = step[m]
        for i in range(r.shape[0]):
            r[i] += J[m, i] * t


@numba.njit(cache=True, inline="always")
def _edge_clipped(q, lo, hi):
    """Whether the fit ``q``'s edge, where the light crosses its mid-level ``B + C / 2``, lies beyond a level
    where the camera clipped (``lo``, ``hi``); False where that level is NaN (a step that broke the fit, which
    its own tests refuse)."""
    mid = q[5] + 0.5 * q[6]
    return math.isfinite(mid) and not lo < mid < hi


@numba.njit(cache=True, error_model="numpy")
def _grey_lm(px, py, vals, q, max_iter, lo, hi, reach, exact=False):
    """Levenberg-Marquardt on the grey-level model; returns ``(q, residuals, J, J J^T, converged)`` (the
    middle three at the last evaluated parameters; ``converged`` False after ``max_iter`` steps or
    out of its band); ``exact``: the model is `_grey_eval_exact`, not `_grey_eval`.

    It stops once a step moves the parameters by less than 1/20 of their
    standard deviation (``step^T H step <= s^2 / 400``; the estimate's
    mean-square error grows by 0.25% at most), accepted without evaluating
    the model again; or once the Gauss-Newton step is settled
    (`_settled_step`), also accepted unevaluated: from the edge fit's seed,
    that is the first step, and the fit costs one model evaluation, not two
    (never where some pixel clipped). The returned residuals are then moved
    by the step to first order. It also stops where no damped step lowers
    the cost, or one leaves it unchanged to the last bit: where pixels clip,
    a minimum can be such a flat point, and taking its steps of 1e-15
    standard deviations used to run to the cap (8 of the rct photographs'
    1541 fits, with bright clutter's 3-7 ms each). It stops, too, after a
    step that lowers the cost by no more than a move of 1/20 standard
    deviation from the minimum would raise it (``tiny * cost``): where the
    paper clips white, Gauss-Newton steps failed and damped ones crept on by
    turns (`tests/test_refine.py`: 87 evaluations, now 12, 5e-4 px from where
    the crawl ends). Over the rct photographs' 1548 fits, 9333 evaluations
    of the local model in all, now 7882, at the 99th percentile of a fit 43,
    now 18; with the laparoscope's, every record's centre within 0.08 of its
    standard deviation of where it was, 99% within 0.006. A step that takes the
    ellipse (`fit.ellipse_move`) further than ``reach`` from the start, out of the
    band of pixels it is fitted to, ends the fit unconverged: its edge is
    no longer in the data (rct photograph 2's clutter, 124 x 83 px, walked
    to semi-axes of thousands of pixels in 136 steps, 30 ms; on the
    laparoscope's folded card, against a background clipped white, 16 dots'
    fits grew 3.6-8.5 px too wide at contrasts of 480-2250 levels of 255). So does
    a step to a minor semi-axis under `LINE_SIGMAS` blur sigmas, and one that puts
    the edge's mid-level (``B + C / 2``) beyond a clip, which `grey_solve` refuses
    (`CLIPPED_EDGE`): on the photographs no fit that converged within the clips
    ever stepped there, and none that did came back (rct and laparoscope, 1320
    fits where pixels clip; 56 crossed, at their 5th to 11th step, and walked on
    for up to 42).
    """
    n = px.shape[0]
    q0 = q
    r, fc, fs, J = np.empty(n), np.empty(n), np.empty(n), np.empty((8, n))
    # The second set, for trial steps, only when the first step does not settle.
    r2, fc2, fs2, J2 = np.empty(0), np.empty(0), np.empty(0), np.empty((8, 0))
    if exact:
        _grey_eval_exact(px, py, vals, q, r, J, lo, hi)
    else:
        _grey_eval(px, py, vals, q, fc, fs, True, r, J, fc, fs, lo, hi)
    dB, dC, cost = _solve_levels(J, r)
    for k in (0, 1, 2, 3, 4, 7):  # the rows proportional to C
        J[k] *= (q[6] + dC) / q[6]
    q = q.copy()
    q[5] += dB
    q[6] += dC
    H, g = np.empty((8, 8)), np.empty(8)
    _normal_equations(J, r, H, g)
    tiny = 1.0 / (400.0 * max(n - 8, 1))
    lam = 1e-3
    # Where the camera clipped, pixels enter and leave the clip with each step: the model bends there.
    may_settle = not (math.isfinite(lo) or math.isfinite(hi))
    for _ in range(max_iter):
        step = _settled_step(q, H, g, cost, max(n - 8, 1)) if may_settle else np.empty(0)
        if step.shape[0]:
            _move_residuals(J, r, step)
            return q + step, r, J, H, True
        if J2.shape[1] != n:
            r2, fc2, fs2, J2 = np.empty(n), np.empty(n), np.empty(n), np.empty((8, n))
        improved = False
        for _ in range(12):
            step = damped_step(H, g, lam)
            q2 = q + step
            if q2[2] <= 0 or q2[3] <= 0 or q2[7] <= 0.05:
                lam *= 10
                continue
            if lam <= 1e-3 and step @ (H @ step) <= tiny * cost:
                return q2, r, J, H, True
            c2 = (_grey_eval_exact(px, py, vals, q2, r2, J2, lo, hi) if exact else
                  _grey_eval(px, py, vals, q2, fc, fs, False, r2, J2, fc2, fs2, lo, hi))
            if c2 == cost:
                return q, r, J, H, True
            if c2 < cost:
                if (ellipse_move(q0, q2 - q0) > reach or min(q2[2], q2[3]) < LINE_SIGMAS * q2[7]
                        or _edge_clipped(q2, lo, hi)):
                    return q2, r, J, H, False
                crept = cost - c2 <= tiny * cost
                q, cost = q2, c2
                r, r2, J, J2 = r2, r, J2, J
                _normal_equations(J, r, H, g)
                fc, fc2, fs, fs2 = fc2, fc, fs2, fs
                if crept:
                    return q, r, J, H, True
                lam = max(lam / 10, 1e-12)
                improved = True
                break
            lam *= 10
        if not improved:
            return q, r, J, H, True
    return q, r, J, H, False


@numba.njit(cache=True, fastmath=FAST)
def _score_products(J, r, P):
    """``sum_i s_i s_i^T``, ``s_i = r_i (J[:5, i] - P^T J[5:, i])``: the sandwich's meat, row by row so that
    the loops over pixels vectorise (4x faster than a pixel at a time)."""
    n = J.shape[1]
    S = np.empty((5, n))
    for a in range(5):
        p0, p1, p2 = P[0, a], P[1, a], P[2, a]
        for i in range(n):
            S[a, i] = r[i] * (J[a, i] - J[5, i] * p0 - J[6, i] * p1 - J[7, i] * p2)
    M = np.empty((5, 5))
    _gram(S, M)
    return M


@numba.njit(cache=True)
def robust_covariance(J, H, r, dof):
    """The covariance of ``(xc, yc, a, b, angle)``, honest when the residuals are not white noise.

    White's sandwich, ``He^-1 (sum_i r_i^2 Je_i Je_i^T) He^-1``, ``Je`` the
    geometric columns of the Jacobian with background, contrast and blur
    projected out (Frisch-Waugh), ``He = Je^T Je`` (``H = J^T J``), ``dof``:
    the pixels less the fitted parameters. For white noise it is the usual
    ``s^2 (J^T J)^-1`` (within 1% on rendered plates). On real photographs
    the residuals are several times larger at the edge, which fixes the
    ellipse, than in the flat parts (rct webcam: 20-25 grey levels against
    1.5-13): there the per-dot normals scatter by 5.3 degrees RMS, this
    predicts 3.8 and the usual estimate 2.3. (Adding the neighbouring
    pixels' products, Newey-West on the grid, raises it by another 5-10%.)
    """
    H33 = covariance(np.ascontiguousarray(H[5:, 5:]), 1.0)  # all inf when singular (everything clipped)
    if not np.isfinite(H33[0, 0]):
        return np.full((5, 5), np.inf)
    P = H33 @ np.ascontiguousarray(H[5:, :5])
    He = H[:5, :5] - np.ascontiguousarray(H[:5, 5:]) @ P
    M = _score_products(J, r, P)
    Hi = covariance(He, 1.0)
    if not np.isfinite(Hi[0, 0]):
        return Hi
    return Hi @ M @ Hi * (J.shape[1] / dof)


@numba.njit(cache=True, inline="always")
def _in_band(x, y, xc, yc, ia2, ib2, ct, st, half):
    """Whether ``(x, y)`` is within ``half`` of the ellipse (``ia2 = 1 / a^2``, ``ib2 = 1 / b^2``).

    By the first-order (Sampson) distance ``|F| / |grad F|``, squared: exact
    enough to choose pixels; the exact foot points are then needed for those alone.
    """
    F, g2 = sampson_terms(x, y, xc, yc, ia2, ib2, ct, st)
    return F * F <= 4.0 * half * half * g2


@numba.njit(cache=True)
def _band_pixels(px, py, vals, q, half):
    """The pixels (coordinates ``px, py``) within ``half`` of the ellipse ``q``."""
    keep = np.empty(px.shape[0], np.bool_)
    ct, st = math.cos(q[4]), math.sin(q[4])
    for i in range(px.shape[0]):
        keep[i] = _in_band(px[i], py[i], q[0], q[1], 1.0 / q[2] ** 2, 1.0 / q[3] ** 2, ct, st, half)
    return px[keep], py[keep], vals[keep]


@numba.njit(cache=True, inline="always")
def _near_or_inside(x, y, xc, yc, ia2, ib2, ct, st, reach):
    """Whether ``(x, y)`` is inside the ellipse or within ``reach`` of it (Sampson's distance, which is
    short of the true one outside: it errs toward "near")."""
    F, g2 = sampson_terms(x, y, xc, yc, ia2, ib2, ct, st)
    return F <= 0.0 or F * F <= 4.0 * reach * reach * g2


@numba.njit(cache=True, fastmath=FAST)
def _clear_of(keep, x0, y, others, reach):
    """``keep[j] &= `` pixel ``(x0 + j, y)`` is not `_near_or_inside` any ellipse of ``others`` (m, 5)."""
    for k in range(others.shape[0]):
        o = others[k]
        ct, st = math.cos(o[4]), math.sin(o[4])
        ia2, ib2 = 1.0 / o[2] ** 2, 1.0 / o[3] ** 2
        for j in range(keep.shape[0]):
            keep[j] = keep[j] and not _near_or_inside(x0 + j, y, o[0], o[1], ia2, ib2, ct, st, reach)


@numba.njit(cache=True, inline="always")
def _row_span(dy, Axx, Axy, Ayy, r2):
    """Where the row at ``dy`` from the centre meets ``Axx dx^2 + 2 Axy dx dy + Ayy dy^2 <= r2``: ``(lo, hi)``
    in ``dx``, or ``lo > hi`` when it does not."""
    disc = (Axy * Axy - Axx * Ayy) * dy * dy + Axx * r2
    if not disc >= 0:
        return 1.0, -1.0
    root = math.sqrt(disc)
    return (-Axy * dy - root) / Axx, (-Axy * dy + root) / Axx


@numba.njit(cache=True, fastmath=FAST)
def _image_band(img, box, q, half, others, reach):
    """`_band_pixels` of the image pixels in ``box = (u0, u1, v0, v1)`` (inclusive), their centres at integers,
    less those in or within ``reach`` of the neighbouring blobs' ellipses ``others`` (m, 5).

    Only where the test can pass: with ``rho^2 = u^2 / a^2 + v^2 / b^2`` and
    ``b <= a``, Sampson's ``|rho^2 - 1| <= 2 half |grad F| / 2`` and
    ``|grad F| / 2 <= rho / b`` give ``rho_in <= rho <= rho_out``,
    ``rho = sqrt(1 + (half / b)^2) -+ half / b``: each row's span between
    those ellipses, a third of the box on a circle (the same pixels, in the
    same order). Row by row: the test for every pixel of the spans first (a
    loop that vectorises), then the chosen ones copied out.
    """
    u0, u1, v0, v1 = box
    w = u1 - u0 + 1
    m = w * (v1 - v0 + 1)
    px, py, vals = np.empty(m), np.empty(m), np.empty(m)
    keep = np.empty(w, np.bool_)
    ct, st = math.cos(q[4]), math.sin(q[4])
    ia2, ib2 = 1.0 / q[2] ** 2, 1.0 / q[3] ** 2
    # rho^2 = Axx dx^2 + 2 Axy dx dy + Ayy dy^2 in the image's offsets from the centre
    Axx, Axy, Ayy = ct * ct * ia2 + st * st * ib2, ct * st * (ia2 - ib2), st * st * ia2 + ct * ct * ib2
    k = half / min(q[2], q[3])
    r_out2 = (math.sqrt(1.0 + k * k) + k) ** 2 * (1.0 + 1e-9) + 1e-9  # (widened past rounding)
    r_in2 = (math.sqrt(1.0 + k * k) - k) ** 2 * (1.0 - 1e-9) - 1e-9
    n = 0
    for y in range(v0, v1 + 1):
        dy = y - q[1]
        lo, hi = _row_span(dy, Axx, Axy, Ayy, r_out2)
        if lo > hi:
            continue
        a0, a1 = max(math.ceil(q[0] + lo), u0), min(math.floor(q[0] + hi), u1)  # the outer span, pixels
        ilo, ihi = _row_span(dy, Axx, Axy, Ayy, r_in2)
        b0, b1 = a1 + 1, a1  # the inner span left out (empty unless the row meets the inner ellipse)
        if ilo < ihi:
            b0, b1 = max(math.floor(q[0] + ilo) + 1, a0), min(math.ceil(q[0] + ihi) - 1, a1)
            if b0 > b1:
                b0, b1 = a1 + 1, a1
        for x0, x1 in ((a0, b0 - 1), (b1 + 1, a1)):
            if x0 > x1:
                continue
            seg = keep[:x1 - x0 + 1]
            for j in range(seg.shape[0]):
                seg[j] = _in_band(x0 + j, y, q[0], q[1], ia2, ib2, ct, st, half)
            if others.shape[0]:
                _clear_of(seg, x0, y, others, reach)
            for j in range(seg.shape[0]):
                if seg[j]:
                    px[n], py[n], vals[n] = x0 + j, y, img[y, x0 + j]
                    n += 1
    return px[:n], py[:n], vals[:n]


_REASONS = ("", "too few pixels around the ellipse for the grey-level fit", "grey-level fit did not converge",
            "the edge fit is not a usable start for the grey-level fit", "the ellipse is outside the image",
            "the grey-level fit's edge is at a level where the camera clipped",
            "the grey-level fit put the blob's own level far past where the camera clipped")
NOT_CONVERGED = 2  # the status (`_REASONS`) of a fit that diverged, left its band or ran to the cap
NO_START = 3  # the status of a fit with no usable start (a non-finite ellipse, or the map failing there)
CLIPPED_EDGE = 5  # the status of a fit whose edge's mid-level is beyond a clip level (`grey_solve`)
EXTRAPOLATED = 6  # the status of a fit whose blob level is beyond a clip by more than `EXTRAPOLATION` (`grey_solve`)
EXTRAPOLATION = 0.4  # of the contrast that the pixels show

# Where the local model's shift, first-order in s / rho, is off (`_grey_eval_exact`): the minor semi-axis under
# EXACT_MINOR blur sigmas, or the sharpest curvature's radius b^2 / a under EXACT_RHO. Measured on rendered dots
# (a sweep: noise-free, b 2.5-8 s, a / b 1-4, blur 1.2 px; and benchmarks/bench_small_dots.py): beyond both,
# the local model's semi-axes are within 0.004 s; inside, up to 0.024 s large on circles of radius 2.5 s,
# 0.054 s short on the major axis at a = 4 b, and on dots 7 px across, 60 degrees oblique, blur 1.6 px, 0.5 px
# (6 degrees of tilt).
EXACT_MINOR, EXACT_RHO = 4.0, 2.0
# Under LINE_SIGMAS blur sigmas wide, an ellipse's light across its minor axis is a blurred line's, whose
# width and contrast show only as their product (the next term, which tells them apart, is b^2 / (6 s^2) of
# the light: 1% at 0.25): a fit that goes there walks that valley. rct photograph 5's bright streak at
# (285.0, 52.3), 10 x 3.8 px, took the exact model from b = 3.5 px and C = 122 levels (of the 148 its pixels
# show) to 0.23 px and 2360 in 100 steps (199 evaluations, 6.9 ms; now 69, 3.2 ms);
# benchmarks/bench_small_dots.py's most oblique dots have b / s of about 0.5.
LINE_SIGMAS = 0.25
EXACT_WORK = 1e6  # pixels x nodes a model evaluation at most (about 1.3 ms, 4 off the pixel grid): a long thin
# ellipse keeps the local model


@numba.njit(cache=True)
def needs_exact(q, n_pixels):
    """Whether the grey-level fit ``q`` (8 parameters) on ``n_pixels`` goes on with the exact model."""
    a, b, s = max(q[2], q[3]), min(q[2], q[3]), q[7]
    return (b < EXACT_MINOR * s or b * b / a < EXACT_RHO * s) and node_count(a, s) * n_pixels <= EXACT_WORK


@numba.njit(cache=True)
def grey_solve(px, py, vals, q0, lo=-np.inf, hi=np.inf, reach=np.inf, from_end=False):
    """The grey-level fit on chosen pixels from ``q0`` (8 parameters): ``(q, cov, residuals, status)``, canonical.

    ``lo, hi``: the levels where the camera clips (-inf, inf: never); they
    bind only where some pixel reached them. ``reach``: the band's half
    width (the pixels' greatest distance from ``q0``'s ellipse): a fit whose
    edge moves beyond it has left its data, and has not converged. ``cov``:
    `robust_covariance` of the ellipse's five parameters. ``status`` indexes
    `_REASONS` (0: success). ``from_end``: ``q0`` is where another fit of
    nearly these pixels ended (`grey_fit_ideal`'s): where that needs the exact
    model, the fit starts on it, not on the local model's walk to its own
    minimum and back.

    The edge is where the light crosses ``B + C / 2``. A fit that puts that
    level beyond a clip has not seen its edge, only the edge's tail, and
    places it by extrapolation (`CLIPPED_EDGE`): where pixels clip, contrast
    and blur can grow together. Measured: 7 of rct photographs 10 and 12's
    far dots, black cores clipped, contrasts of 460-960 levels of 255 and
    minor semi-axes of 1.3-1.7 px against the edge fit's 2.3-2.7 (their
    neighbours' 2.0-2.9); on the laparoscope's folded card, 32 dots 1.2-4.8
    px too wide. Where the blob's own level (``B + C``) lies beyond the clip
    by more than `EXTRAPOLATION` of the contrast the pixels show, the fit
    has walked that valley too, with its edge still in sight (`EXTRAPOLATED`):
    on the rct photographs, 2 dots of 1509 (images 11 and 12, 7 px across,
    cores clipped black: their levels 120 and 150 under the black, minor
    semi-axes 0.4 and 0.6 px under the edge fit's and their neighbours'),
    where the next is 0.31 and the 99th percentile 0.07; the laparoscope's
    at most 0.12.
    """
    n = px.shape[0]
    if n < 20:
        return q0, np.full((5, 5), np.inf), np.zeros(n), 1
    lo = lo if vals.min() <= lo else -np.inf
    hi = hi if vals.max() >= hi else np.inf
    exact = from_end and needs_exact(q0, n)
    q, r, J, H, converged = _grey_lm(px, py, vals, q0, 100, lo, hi, reach, exact)
    if converged and not exact and needs_exact(q, n):  # from the local model's fit, which is close: a step or two
        q, r, J, H, converged = _grey_lm(px, py, vals, q, 100, lo, hi, reach, True)
    if _edge_clipped(q, lo, hi):  # (where `_grey_lm` stops unconverged too)
        return q0, np.full((5, 5), np.inf), r, CLIPPED_EDGE
    if not (converged and np.all(np.isfinite(q)) and q[2] > 0 and q[3] > 0 and q[7] > 0):
        return q0, np.full((5, 5), np.inf), r, NOT_CONVERGED
    level = q[5] + q[6]
    shown = abs(min(max(q[5], lo), hi) - min(max(level, lo), hi))
    if max(lo - level, level - hi) > EXTRAPOLATION * shown:
        return q0, np.full((5, 5), np.inf), r, EXTRAPOLATED
    q, cov = canonical(q, robust_covariance(J, H, r, max(n - 8, 1)))
    return q, cov, r, 0


@numba.njit(cache=True)
def _band_box(q_box, H, W, blur_px, band_sigmas):
    """The pixel box ``(u0, u1, v0, v1)`` (inclusive) around the ellipse ``q_box`` that holds its band, the
    band's half width, the blur to start from and a status (`_REASONS`: 3, 4 when there is no box)."""
    s0 = max(blur_px if math.isfinite(blur_px) else 1.0, 0.3)
    half = band_sigmas * s0 + 0.5
    if not (np.all(np.isfinite(q_box)) and max(q_box[2], q_box[3]) < max(H, W)):
        return (0, 0, 0, 0), half, s0, NO_START
    box, status = _box_around(q_box, H, W, half)
    return box, half, s0, status


@numba.njit(cache=True)
def _box_around(q, H, W, half):
    """The pixel box ``(u0, u1, v0, v1)`` (inclusive) that holds the ellipse ``q`` and ``half`` (and a pixel)
    round it, clipped to the image, and a status (`_REASONS`: 4 when nothing is left)."""
    bx, by, ba = q[0], q[1], max(q[2], q[3])
    u0, u1 = max(math.floor(bx - ba - half - 1), 0), min(math.ceil(bx + ba + half + 1), W - 1)
    v0, v1 = max(math.floor(by - ba - half - 1), 0), min(math.ceil(by + ba + half + 1), H - 1)
    return (u0, u1, v0, v1), 0 if u1 > u0 and v1 > v0 else 4


NEIGHBOUR_SIGMAS = 3.0  # a neighbouring blob's edge is left out to this many blur sigmas (0.13% of its contrast)
BAND_SIGMAS = 4.0  # the band's half width, in blur sigmas (`refine_grey`'s default)


@numba.njit(cache=True)
def neighbour_reach(s0):
    """How far from a neighbouring blob's ellipse its light reaches, for blur ``s0`` (and half a pixel)."""
    return NEIGHBOUR_SIGMAS * s0 + 0.5


@numba.njit(cache=True, nogil=True)
def grey_band(img, q5, inside_level, outside_level, blur_px, band_sigmas, others):
    """What `grey_fit_image` fits: ``(px, py, vals, q0, half, status)``, the band's pixels and levels round
    the ellipse ``q5``, the 8 parameters to start from, the band's half width and a status (`_band_box`'s)."""
    box, half, s0, status = _band_box(q5, img.shape[0], img.shape[1], blur_px, band_sigmas)
    q0 = np.array([q5[0], q5[1], q5[2], q5[3], q5[4], outside_level, inside_level - outside_level, s0])
    if status:
        return np.zeros(0), np.zeros(0), np.zeros(0), q0, half, status
    px, py, vals = _image_band(img, box, q5, half, _reaching(others, q5, half, s0), neighbour_reach(s0))
    return px, py, vals, q0, half, status


@numba.njit(cache=True, nogil=True)
def grey_fit_image(img, q5, inside_level, outside_level, blur_px, band_sigmas, lo, hi, others):
    """The grey-level fit of the ellipse ``q5`` on the image's own pixels (`refine_grey`'s),
    compiled for the image stage's chain: ``(q, cov, residuals, status)`` as `grey_solve`; ``others``:
    the neighbouring blobs' ellipses (m, 5), whose pixels stay out."""
    px, py, vals, q0, half, status = grey_band(img, q5, inside_level, outside_level, blur_px, band_sigmas, others)
    if status:
        return q0, np.full((5, 5), np.inf), np.zeros(0), status
    return grey_solve(px, py, vals, q0, lo, hi, half)


@numba.njit(cache=True)
def grey_fit_ideal(img, m, q5, q_box, inside_level, outside_level, blur_px, band_sigmas, lo, hi, others, end):
    """The grey-level fit of the ellipse ``q5`` in a camera's ideal pixels (``m``: its `camera.ideal_map`) on
    the image pixels near ``q_box``, the ellipse in pixels (`ideal_band`): ``(q, cov, residuals, status)`` as
    `grey_solve`.

    ``end``: where the fit in pixels from ``q_box`` (with these levels and blur) ended, 8 parameters, or
    none (an empty array, or NaN). The band is still round ``q5``, but the fit starts where that one ended,
    moved as it moved in pixels: its centre through the map's local linear part, its axes' move and its blur
    times the map's local scale (0.93-1.00 on the rct photographs' dots). From ``q5`` it walked the whole
    way again: on the rct photographs (OpenCV's model; pixels clipped, so no first step settles) 1.6x the
    time (107 -> 66 us a dot, before the scale; with it 109 of 400 fits end after one evaluation, 35
    without). 99% of those fits end within 0.1 std of where they did from ``q5`` (median 0.003); of the 15
    of 1504 further, 12 at a lower cost."""
    px, py, vals, half, s0, (a, b, e, d), status = ideal_band(img, m, q5, q_box, blur_px, band_sigmas, others)
    from_end = status == 0 and end.shape[0] == 8 and np.all(np.isfinite(end))
    if from_end:
        move = _move(q_box, end)
        du, dv = move[0], move[1]
        k = math.sqrt(abs(a * d - b * e))  # ideal pixels a pixel, for lengths
        q0 = np.array([q5[0] + a * du + e * dv, q5[1] + b * du + d * dv, q5[2] + k * move[2], q5[3] + k * move[3],
                       q5[4] + move[4], end[5], end[6], k * end[7]])
    else:
        q0 = np.array([q5[0], q5[1], q5[2], q5[3], q5[4], outside_level, inside_level - outside_level, s0])
    if status:
        return q0, np.full((5, 5), np.inf), np.zeros(0), status
    return grey_solve(px, py, vals, q0, lo, hi, half, from_end)


@numba.njit(cache=True)
def ideal_band(img, m, q5, q_box, blur_px, band_sigmas, others):
    """What `grey_fit_ideal` fits: ``(px, py, vals, half, s0, (a, b, e, d), status)``, the band's pixels in
    ideal pixels (``m``: the camera's `camera.ideal_map`) and their levels round the ellipse ``q5`` there,
    ``q_box`` in pixels, the band's half width, the blur to start from, the map's local linear part at
    ``q_box``'s centre (``(x, y)`` moves by ``(a du + e dv, b du + d dv)``) and a status (`_band_box`'s, or
    `NO_START` where ``q5`` is no ellipse or the map fails there).

    Only pixels near the band go through the undistortion, the costly part: ``half`` over the map's smallest
    local scale, and a pixel for the two ellipses' difference."""
    none = np.zeros(0)
    box, half, s0, status = _band_box(q_box, img.shape[0], img.shape[1], blur_px, band_sigmas)
    if status or not np.all(np.isfinite(q5)):
        return none, none, none, half, s0, (np.nan, np.nan, np.nan, np.nan), status or NO_START
    cu, cv = np.array([q_box[0], q_box[0] + 1.0, q_box[0]]), np.array([q_box[1], q_box[1], q_box[1] + 1.0])
    x, y = ideal_pixels(m, cu, cv)
    a, b, e, d = x[1] - x[0], y[1] - y[0], x[2] - x[0], y[2] - y[0]
    big = math.sqrt(0.5 * (a * a + b * b + e * e + d * d + math.hypot(a * a + b * b - e * e - d * d,
                                                                        2 * (a * e + b * d))))
    scale = abs(a * d - b * e) / big if big > 0 else 0.0  # the smallest singular value: det / the largest
    if not scale > 0:  # (NaN too: the map fails at the centre)
        return none, none, none, half, s0, (a, b, e, d), NO_START
    half_px = min(half / scale + 1.0, max(img.shape[0], img.shape[1]))
    box, status = _box_around(q_box, img.shape[0], img.shape[1], half_px)
    if status:
        return none, none, none, half, s0, (a, b, e, d), status
    u, v, vals = _image_band(img, box, q_box, half_px, _reaching(others, q_box, half_px, s0), neighbour_reach(s0))
    x, y = ideal_pixels(m, u, v)
    px, py, vals = _band_pixels(x, y, vals, q5, half)
    return px, py, vals, half, s0, (a, b, e, d), 0


@numba.njit(cache=True)
def _move(q, end):
    """The move from the ellipse ``q`` to ``end``, ``(dxc, dyc, da, db, dangle)``, with ``end``'s axes taken
    in ``q``'s order (a canonical fit, `fit.canonical`, may have swapped them, near a circle, and turned its
    angle by pi / 2) and the turn the smallest."""
    a, b, turn = end[2], end[3], (end[4] - q[4] + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    if abs(turn) > 0.25 * math.pi:
        a, b, turn = b, a, turn - math.copysign(0.5 * math.pi, turn)
    return np.array([end[0] - q[0], end[1] - q[1], a - q[2], b - q[3], turn])


@numba.njit(cache=True)
def _reaching(others, q5, half, s0):
    """Those of the ellipses ``others`` (m, 5) whose light may reach the band (``half`` wide) round ``q5``."""
    reach = max(q5[2], q5[3]) + half + neighbour_reach(s0)
    keep = np.zeros(others.shape[0], np.bool_)
    for k in range(others.shape[0]):
        o = others[k]
        keep[k] = math.hypot(o[0] - q5[0], o[1] - q5[1]) - max(o[2], o[3]) < reach
    return others[keep]


def clip_levels(image) -> tuple:
    """Where a camera's integer ``image`` clips, ``(black, top)``: 0 and its type's top level, or the type's
    bottom where a signed image goes below 0 (a difference of images, say, whose 0 is no camera's black:
    clipped there, every dark dot's fit failed); none (-inf, inf) for floats."""
    a = np.asarray(image)
    if a.dtype.kind not in "ui":
        return -np.inf, np.inf
    info = np.iinfo(a.dtype)
    return (float(info.min) if a.dtype.kind == "i" and a.size and a.min() < 0 else 0.0), float(info.max)


def refine_grey(image, fit, inside_level, outside_level, blur_px, band_sigmas=BAND_SIGMAS, clip=None, others=None):
    """Refine an edge fit on the grey levels; returns ``(EllipseFit, {"background", "contrast", "blur_px"})``,
    or a falsy fit and ``{"status"}`` (`_REASONS`' index).

    ``clip``: ``(black, top)``, the levels where the camera clipped (default:
    `clip_levels` of the image); pixels there constrain the model
    from one side only. ``others``: the ellipses (m, 5) of neighbouring
    blobs: their pixels and their blurred edges' (`neighbour_reach`) stay
    out of the fit. (In a camera's undistorted pixels: `grey_fit_ideal`.)
    """
    img = np.asarray(image)
    lo, hi = clip_levels(img) if clip is None else clip
    others = np.zeros((0, 5)) if others is None else np.asarray(others, dtype=np.float64).reshape(-1, 5)
    q, cov, r, status = grey_fit_image(img, fit.params, inside_level, outside_level, float(blur_px), band_sigmas,
                                       lo, hi, others)
    if status:
        return EllipseFit(reason=_REASONS[status]), {"status": status}
    extra = {"background": float(q[5]), "contrast": float(q[6]), "blur_px": float(q[7])}
    return fit_result(q[:5], cov, r, np.ones(len(r))), extra
