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

Two detectors, and why the gradient one is the default (measured by
``benchmarks/bench_ellipses.py``: 246 circles on 10 rendered frames, PSF
0.6-0.8 px, contrast 150-190, noise 1, edge fit then ellipse fit, no
grey-level refinement): gradient maxima with the curvature correction give
mean centre / semi-axis errors of 0.0019 / 0.0033 px (bias -0.003 px);
the seed's kind, `moment_edges` (Tabatabai-Mitchell moments in a
3.5 px circular window) with its circular-arc correction, 0.0027 / 0.0081
px (bias -0.008 px: the two-level step model ignores the blur), at 1.5x
the time. The grey-level fit (`refine`), seeded by the gradient edges,
reaches 0.0014 / 0.0011 px with no bias and is the image stage's default.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import map_coordinates, spline_filter

__all__ = ["EdgePoints", "curvature_correction", "gradient_edges", "moment_edges", "moment_arc_correction"]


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


def _normal_and_curvature(points, fit):
    """Outward unit normal (N, 2) and radius of curvature (N,) of the fitted ellipse near each point.

    The ellipse point at the scaled polar angle stands in for the foot point:
    the points are within a pixel of the ellipse, where both barely change.
    """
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
    return np.stack([ct * nx - st * ny, st * nx + ct * ny], axis=1), rho


def curvature_correction(points, fit, sigma_px):
    """Move points outward by ``sigma^2 / (2 rho)``, ``rho`` the fitted ellipse's radius of curvature there."""
    n, rho = _normal_and_curvature(points, fit)
    return points + (sigma_px**2 / (2 * rho))[:, None] * n


def _window(radius, S=32):
    """Offsets and exact-area weights (S x S supersampled) of the pixels a disc of `radius` covers."""
    r = int(np.ceil(radius + 0.5))
    oy, ox = np.mgrid[-r:r + 1, -r:r + 1]
    sub = (np.arange(S) + 0.5) / S - 0.5
    sy, sx = np.meshgrid(sub, sub, indexing="ij")
    w = ((ox[..., None, None] + sx) ** 2 + (oy[..., None, None] + sy) ** 2 <= radius * radius).mean(axis=(2, 3))
    keep = w > 0
    return ox[keep].astype(float), oy[keep].astype(float), w[keep] / w[keep].sum()


_MOMENT_RADIUS = 3.5
_WX, _WY, _WW = _window(_MOMENT_RADIUS)


def moment_edges(roi, at_uv) -> EdgePoints:
    """Tabatabai-Mitchell moment-preserving edges in a circular window around pixels ``at_uv`` (N, 2).

    A. J. Tabatabai and O. R. Mitchell, IEEE PAMI 6(2), 1984: the first three
    grey-level moments of the window fix a two-level step (levels ``h1 < h2``
    and the dark fraction ``p1``); the window's intensity centroid gives the
    edge's normal; the straight edge that leaves ``p1`` of the disc's area on
    the dark side gives its position. The seed's detector (its ref. [46])
    replaces the line by a circular arc: `moment_arc_correction` does that
    once an ellipse gives the curvature. Returns the points, the unit normal
    (dark to bright) and the contrast ``h2 - h1`` as the magnitude.
    """
    I = np.asarray(roi, dtype=np.float64)
    uv = np.asarray(at_uv, dtype=int)
    H, W = I.shape
    cols = np.clip(uv[:, :1] + _WX.astype(int), 0, W - 1)
    rows = np.clip(uv[:, 1:] + _WY.astype(int), 0, H - 1)
    v = I[rows, cols]  # (N, K) window values
    m1 = v @ _WW
    m2 = (v * v) @ _WW
    m3 = (v * v * v) @ _WW
    sd = np.sqrt(np.maximum(m2 - m1 * m1, 1e-30))
    skew = (m3 + 2 * m1**3 - 3 * m1 * m2) / sd**3
    p1 = 0.5 * (1 + skew * np.sqrt(1.0 / (4.0 + skew * skew)))  # dark fraction
    contrast = sd / np.sqrt(np.maximum(p1 * (1 - p1), 1e-12))
    mx = (v - m1[:, None]) @ (_WW * _WX)
    my = (v - m1[:, None]) @ (_WW * _WY)
    nn = np.hypot(mx, my)
    n = np.stack([mx, my], axis=1) / np.where(nn > 0, nn, 1.0)[:, None]
    # Line at signed distance rho along n with dark area p1 pi R^2:
    # the segment beyond it, R^2 acos(rho/R) - rho sqrt(R^2 - rho^2), is (1 - p1) pi R^2.
    R = _MOMENT_RADIUS
    target = (1 - p1) * np.pi * R * R
    rho = np.zeros(len(p1))
    for _ in range(30):
        root = np.sqrt(np.maximum(R * R - rho * rho, 1e-12))
        f = R * R * np.arccos(np.clip(rho / R, -1, 1)) - rho * root - target
        rho = np.clip(rho + f / (2 * root), -0.999 * R, 0.999 * R)
    pts = uv + rho[:, None] * n
    return EdgePoints(pts, n, contrast, float("nan"))


def moment_arc_correction(points, fit, at_uv):
    """The seed's circular-arc boundary: shift each moment edge by ``L^2 / (6 rho_c)`` outward.

    A convex arc of radius ``rho_c`` leaves, over the window's chord of
    half-length ``L = sqrt(R^2 - d^2)``, the area ``L^3 / (3 rho_c)`` (between
    the arc and its tangent at the apex) less on its inside than the tangent
    line would: the equal-area line lies ``L^2 / (6 rho_c)`` inside the arc.
    """
    n, rho_c = _normal_and_curvature(points, fit)
    d = np.sum((points - np.asarray(at_uv, dtype=float)) * n, axis=1)
    L2 = np.maximum(_MOMENT_RADIUS**2 - d * d, 0.0)
    return points + (L2 / (6 * rho_c))[:, None] * n
