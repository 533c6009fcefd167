"""The ellipse and blur whose image gives the gradient edge detector's points: the detector's own response to
the exact blurred ellipse, fitted (analysis by synthesis).

Contract
--------
Given the gradient maxima ``m_i = (px_i, py_i)`` of one blob (`edges.gradient_edge_core`, pixel centres at
integers) and their log-parabolas' widths ``w_i`` (the profile's ``sigma^2``), find the ellipse ``q = (xc, yc,
a, b, angle)`` and the total blur ``s`` (the optics', the pixel's and the gradient filter's, as one Gaussian)
that solve::

    min  sum_i (o_i - o^_i(q, s))^2     subject to     median_i (log w_i - log w^_i(q, s)) = 0

where, at the point's pixel ``c_i`` (``m_i`` rounded: the detector's vertex lies within half a pixel of it
along the gradient), ``d_i(q, s)`` is the blurred ellipse's unit gradient, ``o_i = (m_i - c_i) . d_i`` the
point's offset along it, and ``o^_i``, ``w^_i`` the vertex offset and width of the parabola through the
logarithms of the blurred ellipse's gradient magnitude at ``c_i - d_i, c_i, c_i + d_i``: what the detector
returns at that pixel if the image is the ellipse's light blurred by a Gaussian of ``s``. The gradient is a
line integral round the ellipse (divergence theorem: ``grad (1_E * G_s)(p) = -int G_s(p - X(t)) N(t) dt``,
``N`` the outward normal times the arc's speed), on `conics.blur_nodes`.

Why: the detector's points lie off the edge by what the curvature, the blur and the sampling make of it, and on
a dot under two blurs wide the gradient maxima sit about a blur apart whatever its width, so they barely move
with ``b``: shifting the points by a model's offset and refitting (a fixed point) converges at a rate of ``1 -
dm/db``, slowly, and the blur read from the widths as a disc's comes out 6-15% low (`tests/test_edges.py`'s
thinnest dots). Gauss-Newton with the constraint (a Lagrange multiplier, 7 x 7) does not wait on that rate. Its
Jacobian is by forward differences at the start (the model is smooth in all six; the analytic one would be the
line integrals' derivatives through the logarithms and the moving samples), then Broyden's rank-one updates.

Preconditions: ``q`` close (the edge fit with `edges.shift_out`: within a fraction of a blur), ``s > 0``, at
least six points. One solution; returns ``(q, s, x, y, r, J, ok)``: ``(x, y)`` the points moved onto ``q`` by
what the detector adds to its edge (each by its pixel's predicted vertex's offset from that vertex's foot on
``q``), ``r`` the residuals ``o - o^`` and ``J`` their Jacobian in ``q`` (``n x 5``, Broyden's at the solution,
for the covariance), ``ok`` False where a step left valid ellipses or blurs (then ``q`` and ``s`` are the
start's, ``(x, y)`` the points as given, and ``r`` and ``J`` not to be used). With fewer than six finite
widths, ``s`` stays as given.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .conics import blur_nodes
from .fit import FAST, at_foot, ellipse_move, exp_neg_half, feet

# Steps at most. From the disc's shift, on benchmarks/bench_small_dots.py's sweep of the edge fit, ten were no
# closer (0.0018 px on average, noise-free, against 0.0016): on dots a blur wide the last steps follow the
# model's own error and the noise, both amplified by 1 / (dm/db).
STEPS = 3
# The nodes' spacing in blurs (`conics.blur_nodes`): the trapezoid rule's relative error ~exp(-2 pi^2 / 1.2^2) =
# 1e-6, far under the model's own (1e-3 px), at two thirds of `conics.NODE_SPACING`'s nodes.
SPACING = 1.2
# Forward-difference steps: px for the centre and axes, radians per px of the major axis, and in log s.
_H_PX, _H_LOG_S = 1e-4, 1e-4


@numba.njit(cache=True, error_model="numpy", fastmath=FAST, inline="always")
def _gradient_at(x, y, X, Y, Nx, Ny, inv_s2):
    """The blurred ellipse's gradient at ``(x, y)`` to a positive factor (``-int G N dt``, trapezoid rule)."""
    gx = gy = 0.0
    for j in range(X.shape[0]):
        dx, dy = x - X[j], y - Y[j]
        G = exp_neg_half((dx * dx + dy * dy) * inv_s2)
        gx -= G * Nx[j]
        gy -= G * Ny[j]
    return gx, gy


@numba.njit(cache=True, error_model="numpy", fastmath=FAST, inline="always")
def _magnitudes_either_side(x, y, ux, uy, X, Y, Nx, Ny, inv_s2):
    """`_gradient_at`'s squared magnitude at ``(x, y) + (ux, uy)`` and at ``(x, y) - (ux, uy)``, in one pass."""
    ax = ay = bx = by = 0.0
    for j in range(X.shape[0]):
        dx, dy = x - X[j], y - Y[j]
        d2, cross = dx * dx + dy * dy + ux * ux + uy * uy, 2.0 * (dx * ux + dy * uy)
        Ga = exp_neg_half((d2 + cross) * inv_s2)
        Gb = exp_neg_half((d2 - cross) * inv_s2)
        ax -= Ga * Nx[j]
        ay -= Ga * Ny[j]
        bx -= Gb * Nx[j]
        by -= Gb * Ny[j]
    return ax * ax + ay * ay, bx * bx + by * by


@numba.njit(cache=True, error_model="numpy", fastmath=FAST)
def detector_response(px, py, q, s, r, log_w, dx_out, dy_out):
    """At each point's pixel, the detector's response to the ellipse ``q`` blurred by ``s``: into ``r`` the
    point's offset less the predicted vertex offset, ``o - o^``; into ``log_w`` the predicted width's
    logarithm (NaN where the log-magnitude is not concave there); into ``(dx_out, dy_out)`` the gradient's
    direction. The detector clamps its vertex to half a pixel; the prediction does not, so that the residual
    stays smooth in ``q``."""
    X, Y, Xp, Yp, _, _ = blur_nodes(q, s, SPACING)
    Nx, Ny = Yp, -Xp  # (counterclockwise nodes: the outward normal times the speed)
    inv_s2 = 1.0 / (s * s)
    for i in range(px.shape[0]):
        cx, cy = float(round(px[i])), float(round(py[i]))
        gx, gy = _gradient_at(cx, cy, X, Y, Nx, Ny, inv_s2)
        m0 = math.sqrt(gx * gx + gy * gy)
        if not m0 > 0:
            r[i], log_w[i], dx_out[i], dy_out[i] = np.nan, np.nan, np.nan, np.nan
            continue
        dx, dy = gx / m0, gy / m0
        ahead, behind = _magnitudes_either_side(cx, cy, dx, dy, X, Y, Nx, Ny, inv_s2)
        lp, lm = 0.5 * math.log(max(ahead, 1e-300)), 0.5 * math.log(max(behind, 1e-300))
        l0 = math.log(m0)
        den = lm - 2.0 * l0 + lp
        off = 0.5 * (lm - lp) / den if den < 0 else 0.0
        r[i] = (px[i] - cx) * dx + (py[i] - cy) * dy - off
        log_w[i] = math.log(-1.0 / den) if den < 0 else np.nan
        dx_out[i], dy_out[i] = dx, dy


@numba.njit(cache=True)
def _evaluate(px, py, log_w_meas, q, log_s, r, log_w, dx, dy):
    """The constraint, ``median(log w - log w^)`` (NaN where fewer than six widths are finite on both sides),
    with `detector_response` into the arrays."""
    detector_response(px, py, q, math.exp(log_s), r, log_w, dx, dy)
    diff = log_w_meas - log_w
    ok = np.isfinite(diff)
    return np.median(diff[ok]) if ok.sum() >= 6 else np.nan


@numba.njit(cache=True)
def detector_fit(px, py, widths, q0, s0, steps=STEPS):
    """The contract's fit from ``(q0, s0)``: ``(q, s, x, y, r, J, ok)`` (see the module's opening)."""
    n = px.shape[0]
    log_w_meas = np.log(np.where(widths > 0, widths, np.nan))
    theta = np.empty(6)
    theta[:5], theta[5] = q0[:5], math.log(s0)
    # The response at theta, and a scratch set for the Jacobian's and the trial steps' (swapped in when a step
    # is taken); the widths are only read for the constraint, so one array holds them for all.
    r, dx, dy = np.empty(n), np.empty(n), np.empty(n)
    r2, dx2, dy2, log_w = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    J, g = np.empty((n, 6)), np.empty(6)
    h = _evaluate(px, py, log_w_meas, theta[:5], theta[5], r, log_w, dx, dy)
    fail = (q0[:5].copy(), s0, px, py, r, J[:, :5].copy(), False)
    if not (n >= 6 and np.all(np.isfinite(r))):
        return fail
    m = 5 if not math.isfinite(h) else 6  # (too few widths: the blur as given)
    # The Jacobian by forward differences at the start, then Broyden's rank-one updates after each step (in a
    # norm where the angle counts as its arc at the major axis): superlinear, with no more evaluations than the
    # steps'.
    for k in range(m):
        hk = _H_LOG_S if k == 5 else _H_PX / max(theta[2], theta[3]) if k == 4 else _H_PX
        t2 = theta.copy()
        t2[k] += hk
        h2 = _evaluate(px, py, log_w_meas, t2[:5], t2[5], r2, log_w, dx2, dy2)
        J[:, k] = (r2 - r) / hk
        g[k] = (h2 - h) / hk
    scale = np.ones(6)
    for _ in range(steps):
        # Gauss-Newton with the constraint: [J^T J  g; g^T  0] [step; mu] = [-J^T r; -h]
        Jm = np.ascontiguousarray(J[:, :m])
        A, rhs = np.zeros((m + 1, m + 1)), np.zeros(m + 1)
        A[:m, :m] = Jm.T @ Jm
        # A ridge of 1e-10 of the largest curvature, with the angle as its arc at the major axis: a circle's
        # angle is no parameter at all, and its zero column must not take the step elsewhere.
        scale[4] = max(theta[2], theta[3]) ** 2
        ridge = 1e-10 * max(A[0, 0], A[1, 1], A[2, 2], A[3, 3], A[4, 4] / scale[4])
        for k in range(m):
            A[k, k] += ridge * scale[k]
        rhs[:m] = -(Jm.T @ r)
        if m == 6:
            A[6, :6], A[:6, 6], rhs[6] = g, g, -h
        else:
            A[5, 5] = 1.0  # (no constraint: its row and column out of the way)
        if not np.all(np.isfinite(A)):
            return fail
        step = np.zeros(6)
        step[:m] = np.linalg.solve(A, rhs)[:m]
        taken = False
        for _ in range(6):  # the full step, else halved until it gives a valid ellipse and blur, and a response
            t2 = theta + step
            if np.all(np.isfinite(t2)) and t2[2] > 0.05 and t2[3] > 0.05 and -1.5 < t2[5] < 3.0:
                h2 = _evaluate(px, py, log_w_meas, t2[:5], t2[5], r2, log_w, dx2, dy2)
                if np.all(np.isfinite(r2)) and (m == 5 or math.isfinite(h2)):
                    taken = True
                    break
            step *= 0.5
        if not taken:
            return fail
        ds = step[:m] * scale[:m]
        norm = step[:m] @ ds
        if norm > 0:
            J[:, :m] += np.outer(r2 - r - Jm @ step[:m], ds / norm)
            g[:m] += (h2 - h - g[:m] @ step[:m]) * ds / norm
        theta, h = t2, h2
        r, r2, dx, dx2, dy, dy2 = r2, r, dx2, dx, dy2, dy
        if ellipse_move(theta[:5] - step[:5], step[:5]) < 1e-5 and abs(step[5]) < 1e-5:
            break
    q = theta[:5].copy()
    x, y = _onto_ellipse(px, py, q, r, dx, dy)
    return q, math.exp(theta[5]), x, y, r, J[:, :5].copy(), True


@numba.njit(cache=True)
def _onto_ellipse(px, py, q, r, dx, dy):
    """The points moved by what the detector adds to the edge of ``q``, from its response there (``r, dx,
    dy``, `detector_response`'s): each by its pixel's predicted vertex's offset from its foot on ``q``, so
    that at the fit's solution they lie on ``q`` to its residuals (``(x, y)``, new arrays)."""
    n = px.shape[0]
    # The predicted vertex, c + o^ d, with o^ = (m - c) . d - r.
    cx, cy = np.round(px), np.round(py)
    o = (px - cx) * dx + (py - cy) * dy - r
    vx, vy = cx + o * dx, cy + o * dy
    fc, fs = np.empty(n), np.empty(n)
    feet(vx, vy, q, fc, fs, True, fc, fs)
    ct, st = math.cos(q[4]), math.sin(q[4])
    x, y = np.empty(n), np.empty(n)
    for i in range(n):  # (the vertex's foot is the vertex less its distance along the normal there)
        d, g, _ = at_foot(vx[i], vy[i], q[0], q[1], q[2], q[3], ct, st, fc[i], fs[i])
        x[i], y[i] = px[i] - d * g[0], py[i] - d * g[1]
    return x, y
