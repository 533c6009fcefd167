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
(``dd/dparam`` from `fit._resid_jac`), compiled. Unlike edge points, nothing here is
interpolated, so there is no sampling-phase bias; every pixel of the band
weighs in, so the estimate is the maximum-likelihood one under white noise.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .conics import ellipse_to_conic
from .fit import EllipseFit, _resid_jac, canonical, damped_step

__all__ = ["refine_grey"]

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_SQRT_HALF = math.sqrt(0.5)


@numba.njit(cache=True, error_model="numpy")
def _grey_model(px, py, vals, q, r, J, d, Jd, t):
    """Residuals ``r = model - vals`` and their Jacobian ``J`` (n, 8) at ``q``."""
    _resid_jac(px, py, q[:5], d, Jd, t)
    a, b, B, C, s = q[2], q[3], q[5], q[6], q[7]
    for i in range(px.shape[0]):
        c, sn = math.cos(t[i]), math.sin(t[i])
        w = a * a * sn * sn + b * b * c * c
        rho = w * math.sqrt(w) / (a * b)  # radius of curvature at the foot (no pow: it is the inner loop)
        z = -(d[i] + s * s / (2.0 * rho)) / s
        cdf = 0.5 * math.erfc(-z * _SQRT_HALF)
        phi = _INV_SQRT_2PI * math.exp(-0.5 * z * z)
        r[i] = B + C * cdf - vals[i]
        g = -C * phi / s  # dz/dd = -1/s (the curvature term's own dependence is second order)
        for k in range(5):
            J[i, k] = g * Jd[i, k]
        J[i, 5] = 1.0
        J[i, 6] = cdf
        J[i, 7] = C * phi * (-z / s - 1.0 / rho)


@numba.njit(cache=True, error_model="numpy")
def _grey_lm(px, py, vals, q, max_iter):
    """Levenberg-Marquardt on the grey-level model; returns ``(q, residuals, J^T J)``."""
    n = px.shape[0]
    r, J = np.empty(n), np.empty((n, 8))
    r2, J2 = np.empty(n), np.empty((n, 8))
    d, Jd, t = np.empty(n), np.empty((n, 5)), np.full(n, np.nan)
    _grey_model(px, py, vals, q, r, J, d, Jd, t)
    cost = r @ r
    lam = 1e-3
    t2 = t.copy()
    for _ in range(max_iter):
        H = J.T @ J
        g = J.T @ r
        improved = False
        step = np.zeros(8)
        for _ in range(12):
            step = damped_step(H, g, lam)
            q2 = q + step
            if q2[2] <= 0 or q2[3] <= 0 or q2[7] <= 0.05:
                lam *= 10
                continue
            t2[:] = t
            _grey_model(px, py, vals, q2, r2, J2, d, Jd, t2)
            c2 = r2 @ r2
            if c2 <= cost:
                q, cost = q2, c2
                r[:] = r2
                J[:, :] = J2
                t[:] = t2
                lam = max(lam / 10, 1e-12)
                improved = True
                break
            lam *= 10
        # Converged when the step moves nothing by more than 1e-7 (px, grey levels).
        if not improved or np.all(np.abs(step) <= 1e-7 * (1 + np.abs(q))):
            break
    return q, r, J.T @ J


def refine_grey(image, fit, inside_level, outside_level, blur_px, band_sigmas=3.0, coords=None, box_fit=None):
    """Refine an edge fit on the grey levels; returns ``(EllipseFit, {"background", "contrast", "blur_px"})``.

    ``coords``, if given, maps pixel centres ``(N, 2)`` to the coordinates the
    ellipse ``fit`` lives in (e.g. undistorted "ideal" pixels, where a circle's
    image is an exact ellipse); then ``box_fit``, the ellipse in pixels, says
    which pixels to look at.
    """
    img = np.asarray(image, dtype=np.float64)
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
    vals = img[v0:v1 + 1, u0:u1 + 1].ravel()
    # The band, by the first-order (Sampson) distance F / |grad F|: exact enough to
    # choose pixels, and the exact foot points are then needed for those alone.
    ct, st = np.cos(th), np.sin(th)
    u = ct * (px - xc) + st * (py - yc)
    v = -st * (px - xc) + ct * (py - yc)
    F = (u / a) ** 2 + (v / b) ** 2 - 1.0
    grad = 2.0 * np.sqrt((u / (a * a)) ** 2 + (v / (b * b)) ** 2)
    sel = np.abs(F) <= half * np.maximum(grad, 1e-12)
    if sel.sum() < 20:
        return EllipseFit(reason="too few pixels around the ellipse for the grey-level fit"), {}
    px, py, vals = px[sel], py[sel], vals[sel]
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
