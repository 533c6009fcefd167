"""Best-accuracy refinement: the ellipse fitted to the grey levels themselves.

Contract
--------
Input: the image, an ellipse from the edge fit (the seed) and the blob's
polarity. Output: an `EllipseFit` (the same fields as `fit.fit_ellipse`;
``rms`` in grey levels) plus the fitted background, contrast and blur, or a
falsy fit with the reason.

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
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .conics import ellipse_to_conic
from .fit import EllipseFit, canonical, damped_step, foot_point

__all__ = ["refine_grey"]

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_SQRT_HALF = math.sqrt(0.5)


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


@numba.njit(cache=True, error_model="numpy", fastmath={"contract"})
def _grey_eval(px, py, vals, q, fc, fs, cold, r, J):
    """Residuals ``r = model - vals`` and their Jacobian ``J`` (n, 8) at ``q``; returns the cost.

    ``(fc, fs)`` hold each pixel's foot point (`fit.foot_point`) and are
    updated. This loop is the grey-level fit's whole cost.
    """
    xc, yc, a, b, th, B, C, sg = q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7]
    ct, st = math.cos(th), math.sin(th)
    inv_sg = 1.0 / sg
    cost = 0.0
    for i in range(px.shape[0]):
        dx, dy = px[i] - xc, py[i] - yc
        u = ct * dx + st * dy  # the pixel in the ellipse's frame
        v = -st * dx + ct * dy
        c, s = foot_point(u, v, a, b, fc[i], fs[i], cold)
        fc[i], fs[i] = c, s
        ex, ey = a * c, b * s
        nx, ny = c / a, s / b  # outward normal: gradient of (x/a)^2 + (y/b)^2
        w = a * a * s * s + b * b * c * c
        nn = 1.0 / math.sqrt(nx * nx + ny * ny)
        nx, ny = nx * nn, ny * nn
        d = nx * (u - ex) + ny * (v - ey)
        rho = w * math.sqrt(w) / (a * b)  # radius of curvature at the foot
        z = -(d + 0.5 * sg * sg / rho) * inv_sg
        e = math.exp(-0.5 * z * z)
        phi = _INV_SQRT_2PI * e
        cdf = _normal_cdf(z, e)
        ri = B + C * cdf - vals[i]
        r[i] = ri
        cost += ri * ri
        k = C * phi * inv_sg  # dmodel/dd = -k; dd/dparam = -N . dx/dparam (the foot is optimal)
        J[i, 0] = k * (ct * nx - st * ny)
        J[i, 1] = k * (st * nx + ct * ny)
        J[i, 2] = k * nx * c
        J[i, 3] = k * ny * s
        J[i, 4] = k * (ny * ex - nx * ey)
        J[i, 5] = 1.0
        J[i, 6] = cdf
        J[i, 7] = C * phi * (-z * inv_sg - 1.0 / rho)
    return cost


@numba.njit(cache=True, error_model="numpy")
def _grey_lm(px, py, vals, q, max_iter):
    """Levenberg-Marquardt on the grey-level model; returns ``(q, residuals, J^T J)``.

    It stops once a step moves the parameters by less than 1/100 of their
    standard deviation (``step^T H step <= 1e-4 s^2``), accepted without
    evaluating the model again.
    """
    n = px.shape[0]
    r, r2 = np.empty(n), np.empty(n)
    fc, fs, fc2, fs2 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    J, J2 = np.empty((n, 8)), np.empty((n, 8))
    cost = _grey_eval(px, py, vals, q, fc, fs, True, r, J)
    # The model is linear in B and C: solve them exactly before the first step
    # (the medians that start them are off by a few grey levels).
    A = J[:, 5:7].copy()
    x = np.linalg.solve(A.T @ A, -(A.T @ r))
    r += A @ x
    scale = (q[6] + x[1]) / q[6]
    for k in (0, 1, 2, 3, 4, 7):
        J[:, k] *= scale
    q = q.copy()
    q[5] += x[0]
    q[6] += x[1]
    cost = r @ r
    H, g = J.T @ J, J.T @ r
    tiny = 1e-4 / max(n - 8, 1)
    lam = 1e-3
    for _ in range(max_iter):
        improved = False
        for _ in range(12):
            step = damped_step(H, g, lam)
            q2 = q + step
            if q2[2] <= 0 or q2[3] <= 0 or q2[7] <= 0.05:
                lam *= 10
                continue
            if lam <= 1e-3 and step @ (H @ step) <= tiny * cost:
                return q2, r, H
            fc2[:] = fc
            fs2[:] = fs
            c2 = _grey_eval(px, py, vals, q2, fc2, fs2, False, r2, J2)
            if c2 <= cost:
                q, cost = q2, c2
                r, r2, J, J2 = r2, r, J2, J
                H, g = J.T @ J, J.T @ r
                fc, fc2, fs, fs2 = fc2, fc, fs2, fs
                lam = max(lam / 10, 1e-12)
                improved = True
                break
            lam *= 10
        if not improved:
            break
    return q, r, H


@numba.njit(cache=True, error_model="numpy")
def _band_pixels(px, py, vals, xc, yc, a, b, th, half):
    """The pixels whose Sampson distance ``F / |grad F|`` to the ellipse is within ``half``.

    The first-order distance is exact enough to choose pixels; the exact foot
    points are then needed for those alone.
    """
    keep = np.empty(px.shape[0], np.bool_)
    ct, st = math.cos(th), math.sin(th)
    for i in range(px.shape[0]):
        u = ct * (px[i] - xc) + st * (py[i] - yc)
        v = -st * (px[i] - xc) + ct * (py[i] - yc)
        F = (u / a) ** 2 + (v / b) ** 2 - 1.0
        grad = 2.0 * math.sqrt((u / (a * a)) ** 2 + (v / (b * b)) ** 2)
        keep[i] = abs(F) <= half * max(grad, 1e-12)
    return px[keep], py[keep], vals[keep]


def refine_grey(image, fit, inside_level, outside_level, blur_px, band_sigmas=4.0, coords=None, box_fit=None):
    """Refine an edge fit on the grey levels; returns ``(EllipseFit, {"background", "contrast", "blur_px"})``.

    ``coords``, if given, maps pixel centres ``(N, 2)`` to the coordinates the
    ellipse ``fit`` lives in (e.g. undistorted "ideal" pixels, where a circle's
    image is an exact ellipse); then ``box_fit``, the ellipse in pixels, says
    which pixels to look at.
    """
    img = np.asarray(image)
    H, W = img.shape
    xc, yc = fit.center
    a, b = fit.semi_axes
    th = np.radians(fit.angle_deg)
    s0 = max(float(blur_px) if np.isfinite(blur_px) else 1.0, 0.3)
    half = band_sigmas * s0 + 0.5
    bx, by = (box_fit or fit).center
    ba = (box_fit or fit).semi_axes[0]
    if not (np.isfinite([xc, yc, a, b, th, bx, by, ba]).all() and ba < max(H, W)):
        return EllipseFit(reason="the edge fit is not a usable start for the grey-level fit"), {}
    u0, u1 = int(max(np.floor(bx - ba - half - 1), 0)), int(min(np.ceil(bx + ba + half + 1), W - 1))
    v0, v1 = int(max(np.floor(by - ba - half - 1), 0)), int(min(np.ceil(by + ba + half + 1), H - 1))
    if u1 <= u0 or v1 <= v0:
        return EllipseFit(reason="the ellipse is outside the image"), {}
    vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    px, py = uu.ravel().astype(np.float64), vv.ravel().astype(np.float64)
    if coords is not None:
        mapped = coords(np.stack([px, py], axis=1))
        px, py = np.ascontiguousarray(mapped[:, 0]), np.ascontiguousarray(mapped[:, 1])
    vals = img[v0:v1 + 1, u0:u1 + 1].astype(np.float64).ravel()
    px, py, vals = _band_pixels(px, py, vals, xc, yc, a, b, th, half)
    if len(px) < 20:
        return EllipseFit(reason="too few pixels around the ellipse for the grey-level fit"), {}
    n = len(px)
    q0 = np.array([xc, yc, a, b, th, outside_level, inside_level - outside_level, s0])
    q, r, JtJ = _grey_lm(px, py, vals, q0, 100)
    if not (np.all(np.isfinite(q)) and q[2] > 0 and q[3] > 0 and q[7] > 0):
        return EllipseFit(reason="grey-level fit did not converge"), {}
    s2 = float(r @ r) / max(n - 8, 1)
    try:
        cov8 = s2 * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        cov8 = np.full((8, 8), np.inf)
    q, cov8 = canonical(q, cov8)
    xc, yc, a, b, th, B, C, s = q
    return EllipseFit(conic=ellipse_to_conic([xc, yc], [a, b], np.degrees(th)), center=np.array([xc, yc]),
                      semi_axes=np.array([a, b]), angle_deg=float(np.degrees(th)), cov=cov8[:5, :5],
                      rms=float(np.sqrt(np.mean(r * r))), n_points=n, residuals=r, weights=np.ones(n),
                      reason=""), {"background": float(B), "contrast": float(C), "blur_px": float(s)}
