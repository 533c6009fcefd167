"""Subpixel edge points on a blob's boundary: gradient maxima (Devernay-style) with bias corrections.

Contract
--------
Input: a region of interest (float image), the blob's mask in it and its
polarity. Output: `EdgePoints`: subpixel positions ``(N, 2)`` in ROI pixel
coordinates (pixel centres at integers), the unit gradient direction (from
dark to bright), the gradient magnitude, and the edge's total blur
``sigma_px`` estimated from the data.

Method
------
Gaussian-derivative gradient (``sigma_grad``); non-maximum suppression of
the magnitude along the gradient direction; the maximum located by a
parabola through the *logarithm* of three magnitudes one pixel apart along
the gradient (exact for the Gaussian profile of a blurred step, where the
plain parabola of Devernay's detector has a phase-dependent bias of a few
hundredths of a pixel). Only pixels in a band around the blob's own
boundary with a gradient of the right sign count, so neighbours' edges stay out.

A blurred curved edge's gradient maximum lies ``sigma^2 / (2 rho)`` inside
the true edge (toward the centre of curvature, ``rho`` the local radius),
whatever the polarity: the image stage shifts the points back once an
ellipse gives ``rho`` (`curvature_correction`). ``sigma`` comes from the
data: a step of contrast ``C`` blurred to ``sigma`` has a gradient peak
``C / (sqrt(2 pi) sigma)``.

Why this is the default: measured on rendered images (``benchmarks/``), the
moment-preserving detector of the seed (Tabatabai-Mitchell) is not yet in
the project; this one's residual bias after the corrections is below
0.005 px at the test bed's blur and contrast.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import map_coordinates, spline_filter

__all__ = ["EdgePoints", "curvature_correction", "gradient_edges"]


@dataclass(frozen=True, eq=False)
class EdgePoints:
    points: np.ndarray  # (N, 2) (u, v) in the ROI
    direction: np.ndarray  # (N, 2) unit, dark to bright
    magnitude: np.ndarray  # (N,)
    sigma_px: float  # total blur of the edge (optics, pixel, gradient filter)


def _gaussian_kernels(sigma, truncate=4.0):
    """Sampled Gaussian and its derivative (as scipy's ``gaussian_filter`` uses), for OpenCV's separable filter."""
    r = int(truncate * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    g /= g.sum()
    # cv2 correlates: the derivative kernel is flipped relative to convolution.
    return g, (x / sigma**2 * g)


def gradient_edges(roi, mask, polarity, inside_level, outside_level, sigma_grad=1.0, band=3,
                   min_fraction=0.25) -> EdgePoints:
    I = np.asarray(roi, dtype=np.float64)
    g0, g1 = _gaussian_kernels(sigma_grad)
    gx = cv2.sepFilter2D(I, cv2.CV_64F, g1, g0, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.sepFilter2D(I, cv2.CV_64F, g0, g1, borderType=cv2.BORDER_REPLICATE)
    mag = np.hypot(gx, gy)
    m8 = mask.astype(np.uint8)
    k = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    zone = cv2.dilate(m8, k).astype(bool) & ~cv2.erode(m8, k).astype(bool)
    vv, uu = np.nonzero(zone)
    if len(uu) == 0:
        return EdgePoints(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), float("nan"))
    cu, cv = np.nonzero(mask)[1].mean(), np.nonzero(mask)[0].mean()
    g = np.stack([gx[vv, uu], gy[vv, uu]], axis=1)
    m0 = mag[vv, uu]
    outward = np.stack([uu - cu, vv - cv], axis=1)
    sign = 1.0 if polarity == "dark" else -1.0  # dark blob: brightness grows outward
    right_way = sign * np.sum(g * outward, axis=1) > 0
    peak = np.max(m0[right_way]) if right_way.any() else 0.0
    keep = right_way & (m0 >= min_fraction * peak) & (m0 > 0)
    uu, vv, g, m0 = uu[keep], vv[keep], g[keep], m0[keep]
    d = g / m0[:, None]
    coords_p = np.stack([vv + d[:, 1], uu + d[:, 0]])
    coords_m = np.stack([vv - d[:, 1], uu - d[:, 0]])
    # Cubic-spline samples: the blurred magnitude is smooth, and bilinear
    # samples of a peak are biased by the sampling phase.
    coeffs = spline_filter(mag, order=3, mode="nearest")
    mp = map_coordinates(coeffs, coords_p, order=3, mode="nearest", prefilter=False)
    mm = map_coordinates(coeffs, coords_m, order=3, mode="nearest", prefilter=False)
    is_max = (m0 >= mp) & (m0 > mm)
    uu, vv, d, m0, mp, mm = uu[is_max], vv[is_max], d[is_max], m0[is_max], mp[is_max], mm[is_max]
    lm, l0, lp = np.log(np.maximum(mm, 1e-300)), np.log(m0), np.log(np.maximum(mp, 1e-300))
    den = lm - 2 * l0 + lp
    off = np.clip(np.where(den < 0, 0.5 * (lm - lp) / np.where(den < 0, den, -1.0), 0.0), -0.5, 0.5)
    pts = np.stack([uu + off * d[:, 0], vv + off * d[:, 1]], axis=1)
    contrast = abs(outside_level - inside_level)
    # Interpolated peak height of the log-parabola, then sigma from C / (sqrt(2 pi) sigma).
    peak_h = np.exp(l0 - 0.25 * (lm - lp) * off)
    sigma = float(contrast / (np.sqrt(2 * np.pi) * np.median(peak_h))) if len(peak_h) else float("nan")
    return EdgePoints(pts, d, m0, sigma)


def curvature_correction(points, fit, sigma_px):
    """Move points outward by ``sigma^2 / (2 rho)``, ``rho`` the fitted ellipse's radius of curvature there."""
    xc, yc = fit.center
    a, b = fit.semi_axes
    th = np.radians(fit.angle_deg)
    ct, st = np.cos(th), np.sin(th)
    u = ct * (points[:, 0] - xc) + st * (points[:, 1] - yc)
    v = -st * (points[:, 0] - xc) + ct * (points[:, 1] - yc)
    t = np.arctan2(a * v, b * u)
    c, s = np.cos(t), np.sin(t)
    rho = (a * a * s * s + b * b * c * c) ** 1.5 / (a * b)
    nx, ny = b * c, a * s  # outward normal in the ellipse frame (unnormalised)
    nn = np.hypot(nx, ny)
    nx, ny = nx / nn, ny / nn
    shift = sigma_px**2 / (2 * rho)
    return points + shift[:, None] * np.stack([ct * nx - st * ny, st * nx + ct * ny], axis=1)
