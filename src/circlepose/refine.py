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
(``dd/dparam`` from `fit._resid_jac`). Unlike edge points, nothing here is
interpolated, so there is no sampling-phase bias; every pixel of the band
weighs in, so the estimate is the maximum-likelihood one under white noise.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.special import ndtr

from .conics import ellipse_to_conic
from .fit import EllipseFit, _resid_jac

__all__ = ["refine_grey"]

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


def _curvature_radius(a, b, t):
    c, s = np.cos(t), np.sin(t)
    return (a * a * s * s + b * b * c * c) ** 1.5 / (a * b)


def refine_grey(image, fit, inside_level, outside_level, blur_px, band_sigmas=4.0):
    """Refine an edge fit on the grey levels; returns ``(EllipseFit, {"background", "contrast", "blur_px"})``."""
    img = np.asarray(image, dtype=np.float64)
    H, W = img.shape
    xc, yc = fit.center
    a, b = fit.semi_axes
    th = np.radians(fit.angle_deg)
    s0 = max(float(blur_px) if np.isfinite(blur_px) else 1.0, 0.3)
    half = band_sigmas * s0 + 1.0
    u0, u1 = int(max(np.floor(xc - a - half), 0)), int(min(np.ceil(xc + a + half), W - 1))
    v0, v1 = int(max(np.floor(yc - a - half), 0)), int(min(np.ceil(yc + a + half), H - 1))
    vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    px, py = uu.ravel().astype(np.float64), vv.ravel().astype(np.float64)
    vals = img[v0:v1 + 1, u0:u1 + 1].ravel()
    n = len(px)
    d = np.empty(n)
    Jd = np.empty((n, 5))
    t = np.full(n, np.nan)
    _resid_jac(px, py, np.array([xc, yc, a, b, th]), d, Jd, t)
    sel = np.abs(d) <= half
    if sel.sum() < 20:
        return EllipseFit(reason="too few pixels around the ellipse for the grey-level fit"), {}
    px, py, vals = px[sel], py[sel], vals[sel]
    n = len(px)
    d, Jd, t = np.empty(n), np.empty((n, 5)), np.full(n, np.nan)
    # Outside minus inside in the model's sign: C > 0 means the inside is brighter.
    q0 = np.array([xc, yc, a, b, th, outside_level, inside_level - outside_level, s0])

    def model(q):
        _resid_jac(px, py, q[:5], d, Jd, t)
        rho = _curvature_radius(q[2], q[3], t)
        s = q[7]
        z = -(d + s * s / (2 * rho)) / s
        return q[5] + q[6] * ndtr(z), z, rho

    def fun(q):
        return model(q)[0] - vals

    def jac(q):
        _, z, rho = model(q)
        s = q[7]
        phi = _INV_SQRT_2PI * np.exp(-0.5 * z * z)
        J = np.empty((n, 8))
        # d/dq (geometry): dz = -dd / s (the curvature term's own dependence is second order).
        J[:, :5] = (q[6] * phi / -s)[:, None] * Jd
        J[:, 5] = 1.0
        J[:, 6] = ndtr(z)
        # dz/ds = (d + s^2/(2 rho))/s^2 - 1/rho  ... = -z/s - 1/rho
        J[:, 7] = q[6] * phi * (-z / s - 1.0 / rho)
        return J

    try:
        res = least_squares(fun, q0, jac=jac, method="lm", xtol=1e-10, ftol=1e-10, max_nfev=200)
    except (ValueError, FloatingPointError) as e:
        return EllipseFit(reason=f"grey-level fit failed: {e}"), {}
    q = res.x
    xc, yc, a, b, th, B, C, s = q
    if not (res.success and np.all(np.isfinite(q)) and a > 0 and b > 0 and s > 0):
        return EllipseFit(reason="grey-level fit did not converge"), {}
    r = res.fun
    dof = max(n - 8, 1)
    s2 = float(r @ r) / dof
    try:
        cov8 = s2 * np.linalg.inv(res.jac.T @ res.jac)
    except np.linalg.LinAlgError:
        cov8 = np.full((8, 8), np.inf)
    if b > a:  # canonical a >= b: swap the axes and their covariance rows
        a, b, th = b, a, th + np.pi / 2
        perm = [0, 1, 3, 2, 4, 5, 6, 7]
        cov8 = cov8[np.ix_(perm, perm)]
    th = np.mod(th, np.pi)
    return EllipseFit(conic=ellipse_to_conic([xc, yc], [a, b], np.degrees(th)), center=np.array([xc, yc]),
                      semi_axes=np.array([a, b]), angle_deg=float(np.degrees(th)), cov=cov8[:5, :5],
                      rms=float(np.sqrt(np.mean(r * r))), n_points=n, residuals=r, weights=np.ones(n),
                      reason=""), {"background": float(B), "contrast": float(C), "blur_px": float(s)}
