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
Gaussian-derivative gradient (``sigma_grad``, separable, `gradient_roi`);
non-maximum suppression of the magnitude along the gradient direction,
sampled from its cubic spline (mirror boundaries); the maximum located by a
parabola through the *logarithm* of three magnitudes one pixel apart along
the gradient (exact for the Gaussian profile of a blurred step, where the
plain parabola of Devernay's detector has a phase-dependent bias of a few
hundredths of a pixel). Only pixels in a band around the blob's own
boundary with a gradient of the right sign count, so neighbours' edges stay out.

A blurred curved edge's gradient maximum lies inside the true edge (toward
the centre of curvature, ``rho`` the local radius), whatever the polarity,
by ``sigma^2 / (2 rho)`` to first order and by the blurred disc's exact
shift in all (`disc_shift`: 5% less at ``rho = 3 sigma``): the image stage
shifts the points back once an ellipse gives ``rho``
(`curvature_correction`); where the sharpest radius of curvature is only a
few blurs the disc's shift misses the ends of oblique dots, and the image
stage fits the detector's own response to the exact blurred ellipse
(`detector_fit`). ``sigma`` comes from the data: the gradient of a
blurred step is a Gaussian of that sigma, so its logarithm's second
difference across the edge is ``-1 / sigma^2`` (on a curve, the blurred
disc's: `blur_on_curve`); the median over the edge is within 1% of the truth
on rendered edges (the peak height ``C / (sqrt(2 pi) sigma)`` would need the
contrast, which the blob's medians underestimate by 5-10%). On rendered
circles 3-10 px in radius the corrected edge fit is within 0.01 px; with the
first-order shift and the straight edge's width it was up to 0.15 px large.

Two detectors, and why the gradient one is the default (measured by
``benchmarks/bench_ellipses.py``: 300 circles on 12 rendered frames, PSF
0.6-0.8 px, contrast 150-190, noise 1, edge fit then ellipse fit, no
grey-level refinement): gradient maxima with the curvature correction give
mean centre / semi-axis errors of 0.0019 / 0.0014 px (bias -0.0001 px);
the seed's kind, `moment_edges` (Tabatabai-Mitchell moments in a
3.5 px circular window) with its circular-arc correction, 0.0026 / 0.0080
px (bias -0.008 px: the two-level step model ignores the blur), at 2.7x
the time. Per edge point (``benchmarks/bench_edges.py``) the gradient
detector's bias is -0.0005 to +0.003 px (radius 40 to 4 px), the moment
detector's -0.006 to -0.018 px (40 to 8 px). The grey-level fit (`refine`), seeded by
the gradient edges, reaches 0.0014 / 0.0011 px with no bias and is the
image stage's default.

The per-pixel work (zone, spline, maxima) is one compiled kernel: numpy
and scipy calls per blob cost more than the arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass

import functools
import math

import numba
import numpy as np

from .fit import at_foot, to_frame

__all__ = ["EdgePoints", "curvature_correction", "gradient_edges", "moment_edges", "moment_arc_correction",
           "unique_pixels"]


@dataclass(frozen=True, eq=False)
class EdgePoints:
    points: np.ndarray  # (N, 2) (u, v) in the ROI
    direction: np.ndarray  # (N, 2) unit, dark to bright
    magnitude: np.ndarray  # (N,)
    sigma_px: float  # total blur of the edge (optics, pixel, gradient filter)
    sigma_grad: float = 0.0  # the gradient filter's part of it

    @property
    def image_blur_px(self):
        return image_blur(self.sigma_px, self.sigma_grad)


@numba.njit(cache=True)
def image_blur(sigma_px, sigma_grad):
    """The image's own edge blur (optics and pixel): ``sigma_px`` less the gradient filter, in quadrature
    (NaN when ``sigma_px`` is)."""
    return math.sqrt(max(sigma_px * sigma_px - sigma_grad * sigma_grad, 0.0)) if math.isfinite(sigma_px) else np.nan


@functools.lru_cache(maxsize=8)
def gaussian_kernels(sigma, truncate=4.0):
    """Sampled Gaussian and its derivative (as scipy's ``gaussian_filter`` uses), for correlation, float32."""
    r = int(truncate * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    g /= g.sum()
    # Correlation: the derivative kernel is flipped relative to convolution.
    return g.astype(np.float32), (x / sigma**2 * g).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def gradient_roi(I, v0, v1, u0, u1, g0, g1):
    """``(gx, gy)`` of the float32 image ``I`` in the box ``[v0, v1) x [u0, u1)``: ``I`` correlated with the
    separable kernels ``g1 (x) g0`` and ``g0 (x) g1`` (`gaussian_kernels`), from the real pixels around
    the box, the image's border replicated.

    Written out (OpenCV's sepFilter2D does this filter well) because a
    blob's box is small: two filter calls on a padded crop cost about 1.4x
    this one pass, which folds the symmetric and antisymmetric taps. The
    box and ``r`` pixels round it are copied into one flat array, a row
    after another, so that each tap is one long loop over all of them,
    which vectorises (the last ``2 r`` of each row are filtered across into
    the next and dropped); the copy's offsets are unsigned, since an index
    that may be negative takes numba's wrap-around test at each pixel, which
    keeps a loop from vectorising. Row-long loops and the copy through
    signed offsets cost this filter 1.4x on bench_ellipses.py's blobs.
    """
    H, W = I.shape
    r = g0.shape[0] // 2
    h, w = v1 - v0, u1 - u0
    wp, hp = w + 2 * r, h + 2 * r
    n, m = hp * wp, h * wp
    P = np.empty(n + 2 * r, np.float32)
    P[n:] = 0.0  # (2 r past the end: the last row's dropped outputs read there)
    lo, hi = max(u0 - r, 0), min(u1 + r, W)
    for j in range(hp):
        row = I[min(max(v0 - r + j, 0), H - 1)]
        o = j * wp - (u0 - r)  # P's index of the row's pixel 0
        uo, ulo = np.uint64(o + lo), np.uint64(lo)
        for x in range(np.uint64(hi - lo)):
            P[uo + x] = row[ulo + x]
        for x in range(u0 - r, lo):
            P[o + x] = row[0]
        for x in range(hi, u1 + r):
            P[o + x] = row[W - 1]
    S, D = np.empty(n, np.float32), np.empty(n, np.float32)  # along the rows: smoothed, and differentiated
    Pc = P[r:r + n]
    for i in range(n):
        S[i] = g0[r] * Pc[i]
        D[i] = 0.0
    for k in range(1, r + 1):
        a, b = g0[r + k], g1[r + k]
        Pp, Pm = P[r + k:r + k + n], P[r - k:r - k + n]
        for i in range(n):
            S[i] += a * (Pp[i] + Pm[i])
            D[i] += b * (Pp[i] - Pm[i])
    GX, GY = np.empty(m, np.float32), np.empty(m, np.float32)  # then down the columns
    Dc = D[r * wp:r * wp + m]
    for i in range(m):
        GX[i] = g0[r] * Dc[i]
        GY[i] = 0.0
    for k in range(1, r + 1):
        a, b = g0[r + k], g1[r + k]
        p, q = (r + k) * wp, (r - k) * wp
        Dp, Dm, Sp, Sm = D[p:p + m], D[q:q + m], S[p:p + m], S[q:q + m]
        for i in range(m):
            GX[i] += a * (Dp[i] + Dm[i])
            GY[i] += b * (Sp[i] - Sm[i])
    gx, gy = np.empty(h * w, np.float32), np.empty(h * w, np.float32)
    for y in range(h):
        s, o = np.uint64(y * wp), np.uint64(y * w)
        for x in range(np.uint64(w)):
            gx[o + x] = GX[s + x]
            gy[o + x] = GY[s + x]
    return gx.reshape(h, w), gy.reshape(h, w)


def image_gradient(image, sigma_grad=1.0, roi=None):
    """``(gx, gy)`` (float32): the image correlated with a Gaussian derivative of ``sigma_grad``
    (`gradient_roi`). With ``roi = (v0, v1, u0, u1)``, only that region's, filtered from the image around
    it: the filter sees real pixels beyond the ROI, not replicated ones, and the cost follows the ROI."""
    I = np.asarray(image, dtype=np.float32)
    return gradient_roi(I, *(roi if roi is not None else (0, I.shape[0], 0, I.shape[1])),
                        *gaussian_kernels(sigma_grad))


@numba.njit(cache=True)
def _zone(mask, band):
    """Pixels within ``band`` (Chebyshev) of both a mask pixel and a non-mask pixel of the ROI.

    The square window is separable: "some mask pixel" is an OR along the
    rows, then down the columns; "some non-mask pixel" the negation of an
    AND. Each is a few long loops over flat bytes, one per offset in the
    window, which vectorise 32 pixels at a time: rows padded by ``band`` (0
    for the OR, 1 for the AND: the ROI's outside is neither). The box sums
    it replaced, through a running sum along each row, went a pixel at a
    time: 2.4x slower on bench_ellipses.py's blobs.
    """
    H, W = mask.shape
    Wp = W + 2 * band
    n = H * Wp
    m8 = np.ascontiguousarray(mask).reshape(H * W).view(np.uint8)
    uW = np.uint64(W)
    pa, pl = np.zeros(n + 2 * band, np.uint8), np.ones(n + 2 * band, np.uint8)
    for y in range(H):
        s, o = np.uint64(y * W), np.uint64(y * Wp + band)
        for x in range(uW):
            pa[o + x] = pl[o + x] = m8[s + x]
    ra, rl = np.zeros(n + 2 * band * Wp, np.uint8), np.ones(n + 2 * band * Wp, np.uint8)
    ua, ul = ra[band * Wp:band * Wp + n], rl[band * Wp:band * Wp + n]  # (the first and last band rows: padding)
    for k in range(2 * band + 1):
        sa, sl = pa[k:k + n], pl[k:k + n]
        for i in range(n):
            ua[i] |= sa[i]
            ul[i] &= sl[i]
    za, zl = np.zeros(n, np.uint8), np.ones(n, np.uint8)
    for k in range(2 * band + 1):
        sa, sl = ra[k * Wp:k * Wp + n], rl[k * Wp:k * Wp + n]
        for i in range(n):
            za[i] |= sa[i]
            zl[i] &= sl[i]
    zone = np.empty(H * W, np.uint8)
    for y in range(H):
        s, o = np.uint64(y * Wp), np.uint64(y * W)
        for x in range(uW):
            zone[o + x] = za[s + x] & ~zl[s + x]
    return zone.view(np.bool_).reshape(H, W)


@numba.njit(cache=True, nogil=True)
def gradient_edge_core(gx, gy, mask, sign, band, min_fraction):
    """Compiled `gradient_edges` before the blur estimate: ``(points, directions, magnitudes, widths)``."""
    return _edge_kernel(gx, gy, _zone(mask, band), mask, sign, min_fraction)


SIGMA_GRAD, BAND, MIN_FRACTION = 1.0, 3, 0.25  # `gradient_edges`' defaults, which the image stage uses
# The points' errors are correlated along the edge (`fit.correlated_covariance`) as white noise smoothed by
# the gradient filter along it. With that, the centres' errors over their std have RMS 0.96-1.07 on rendered
# frames (bench_ellipses.py's, noise 0.3-4, blur 0.3-1.5 px; 220-385 circles each); as independent points, 2.1.
CORRELATION_PX = SIGMA_GRAD


def gradient_edges(roi, mask, polarity, sigma_grad=SIGMA_GRAD, band=BAND, min_fraction=MIN_FRACTION,
                   gradient=None) -> EdgePoints:
    """Edge points of the blob ``mask`` in ``roi``; ``gradient``, if given, is the ROI's part of `image_gradient`
    of the whole image (then the filter sees the real pixels beyond the ROI, not replicated ones)."""
    gx, gy = image_gradient(roi, sigma_grad) if gradient is None else gradient
    pts, d, m0, widths = gradient_edge_core(gx, gy, np.asarray(mask, dtype=np.bool_),
                                            1.0 if polarity == "dark" else -1.0, band, min_fraction)
    return EdgePoints(pts, d, m0, blur_from_widths(widths), sigma_grad)


@numba.njit(cache=True)
def blur_from_widths(widths):
    """The edge's total blur: the median width of the log-parabolas, ``sigma^2 = -1 / (second difference)``
    of a Gaussian gradient profile (independent of the contrast, which the blob's medians underestimate)."""
    w = widths[np.isfinite(widths)]
    return math.sqrt(np.median(w)) if w.shape[0] else np.nan


@numba.njit(cache=True)
def blur_on_curve(widths, rho):
    """`blur_from_widths` for points whose log-parabolas' widths are ``widths`` where their curve's radius of
    curvature is ``rho`` (`normal_and_curvature`'s): each width less its edge's curvature.

    Across a blurred edge of radius of curvature ``rho`` the gradient's
    profile is not the straight edge's Gaussian: its width overstates ``s``
    by the blurred disc's ratio (`_disc_tables`; ``1 + s^2 / (4 rho^2)``
    far out, 2.6% on a circle of 4 px through a PSF of 0.8 px, less again
    below ``rho = 2.5 s``), which two fixed-point steps take out.
    """
    s2 = np.empty(widths.shape[0])
    for i in range(widths.shape[0]):
        w = widths[i]
        if not w > 0:
            s2[i] = np.nan
            continue
        s = math.sqrt(w)
        for _ in range(2):
            s = math.sqrt(w) / _disc_lookup(_DISC_WIDTHS, s / rho[i])
        s2[i] = s * s
    return blur_from_widths(s2)


@numba.njit(cache=True, inline="always")
def _bspline3(t):
    """Six times the cubic B-spline weights for the four samples around a point at fraction ``t`` in [0, 1)
    (`_spline_coefficients` leaves out the filters' gain of 36: no divisions at each sample)."""
    s = 1.0 - t
    return s * s * s, 4.0 - 6.0 * t * t + 3.0 * t * t * t, 4.0 - 6.0 * s * s + 3.0 * s * s * s, t * t * t


@numba.njit(cache=True)
def _spline_columns(c):
    """In place: cubic B-spline coefficients down each column of ``c``, mirror boundaries, less the gain
    ``(1 - z)(1 - 1/z) = 6`` (`_bspline3`'s weights hold it).

    Unser's recursive filter; each recursion is a chain of dependent
    multiply-adds, so it runs down the columns with the rows as vectors
    (across-column loops vectorise; along-row chains would not).
    """
    z = math.sqrt(3.0) - 2.0
    n, m = c.shape
    if n < 2:
        return
    first = np.zeros(m)
    zk = 1.0
    for k in range(30):  # z^30 < 1e-17: the causal start's sum over the mirrored line is exact to rounding
        i = k % (2 * n - 2)
        i = 2 * n - 2 - i if i >= n else i
        for j in range(m):
            first[j] += zk * c[i, j]
        zk *= z
    c[0, :] = first
    for k in range(1, n):
        for j in range(m):
            c[k, j] += z * c[k - 1, j]
    g = z / (z * z - 1.0)
    for j in range(m):
        c[n - 1, j] = g * (c[n - 1, j] + z * c[n - 2, j])
    for k in range(n - 2, -1, -1):
        for j in range(m):
            c[k, j] = z * (c[k + 1, j] - c[k, j])


@numba.njit(cache=True)
def _spline_coefficients(f):
    """Cubic B-spline coefficients interpolating ``f`` (2-D), mirror boundaries, over 36 (see `_bspline3`)."""
    ct = np.empty((f.shape[1], f.shape[0]))
    ct[:] = f.T
    _spline_columns(ct)
    c = np.ascontiguousarray(ct.T)
    _spline_columns(c)
    return c


@numba.njit(cache=True, inline="always")
def _mirror(i, n):
    i = -i if i < 0 else i
    i = 2 * (n - 1) - i if i > n - 1 else i
    return min(max(i, 0), n - 1)


@numba.njit(cache=True, inline="always")
def _spline_at(c, x, y):
    """The cubic spline with coefficients ``c`` at ``(x, y)`` (column, row), mirrored at the edges."""
    H, W = c.shape
    ix, iy = int(math.floor(x)), int(math.floor(y))
    wx0, wx1, wx2, wx3 = _bspline3(x - ix)
    wy0, wy1, wy2, wy3 = _bspline3(y - iy)
    if 1 <= ix < W - 2 and 1 <= iy < H - 2:  # interior: no index mirroring
        # Unsigned indices: numba then skips the wrap-around test of each of the 16 loads (1.5x faster).
        one = np.uint64(1)
        u0 = np.uint64(ix - 1)
        u1, u2, u3 = u0 + one, u0 + one + one, u0 + one + one + one
        out = 0.0
        for a in range(4):
            j = np.uint64(iy - 1 + a)
            row = wx0 * c[j, u0] + wx1 * c[j, u1] + wx2 * c[j, u2] + wx3 * c[j, u3]
            out += (wy0 if a == 0 else wy1 if a == 1 else wy2 if a == 2 else wy3) * row
        return out
    wx = (wx0, wx1, wx2, wx3)
    wy = (wy0, wy1, wy2, wy3)
    out = 0.0
    for a in range(4):
        yy = _mirror(iy - 1 + a, H)
        row = 0.0
        for b in range(4):
            row += wx[b] * c[yy, _mirror(ix - 1 + b, W)]
        out += wy[a] * row
    return out


@numba.njit(cache=True, fastmath={"reassoc", "nsz", "contract"})
def _magnitude(gx, gy, mask):
    """The gradient's magnitude (float64) and the mask's centroid (column, row), branch-free so that the
    loops vectorise (3x faster than with a branch on the mask)."""
    H, W = gx.shape
    mag = np.empty((H, W))
    n_in, su, sv = 0.0, 0.0, 0.0
    for y in range(H):
        row_n, row_u = 0.0, 0.0
        for x in range(W):
            gxx, gyy = np.float64(gx[y, x]), np.float64(gy[y, x])
            mag[y, x] = math.sqrt(gxx * gxx + gyy * gyy)
            m = np.float64(mask[y, x])
            row_n += m
            row_u += m * x
        n_in += row_n
        su += row_u
        sv += row_n * y
    n_in = max(n_in, 1.0)
    return mag, su / n_in, sv / n_in


TIE = 1e-9  # `_edge_kernel`'s margin for rounding, relative to the magnitude


@numba.njit(cache=True)
def _edge_kernel(gx, gy, zone, mask, sign, min_fraction):
    """Gradient maxima in the zone: points, unit directions, magnitudes and the log-parabolas' widths.

    Pixels whose gradient points the wrong way for the polarity (``sign`` 1:
    brightness grows outward) or is below ``min_fraction`` of the strongest
    are left out; a pixel is a maximum when its magnitude is not below the
    cubic-spline samples one pixel along the gradient either way (and above
    the one behind, so that of two tied pixels one is kept); the peak is the
    vertex of the parabola through their logarithms.
    """
    H, W = gx.shape
    mag, cu, cv = _magnitude(gx, gy, mask)
    peak, m = 0.0, 0
    for y in range(H):
        for x in range(W):
            if zone[y, x] and sign * (gx[y, x] * (x - cu) + gy[y, x] * (y - cv)) > 0:
                peak = max(peak, mag[y, x])
                m += 1
    # Cubic-spline samples: the blurred magnitude is smooth, and bilinear
    # samples of a peak are biased by the sampling phase.
    coef = _spline_coefficients(mag)
    pts, dirs = np.empty((m, 2)), np.empty((m, 2))
    mags, widths = np.empty(m), np.empty(m)
    k = 0
    for y in range(H):
        for x in range(W):
            m0 = mag[y, x]
            if not zone[y, x] or m0 <= 0 or m0 < min_fraction * peak:
                continue
            if sign * (gx[y, x] * (x - cu) + gy[y, x] * (y - cv)) <= 0:
                continue
            dx, dy = gx[y, x] / m0, gy[y, x] / m0
            # The spline passes through the pixels' magnitudes only to rounding: where two pixels tie (an
            # edge halfway between them), its sample of the other could beat both. A margin below float32's
            # resolution (the gradient's) separates rounding from any real difference.
            tie = TIE * m0
            # A pixel is a maximum only if it passes both samples: the side where the nearest pixel along
            # the gradient is higher goes first, since it fails more often (23% fewer samples on
            # bench_ellipses.py's frames; the same result whatever the order).
            ix, iy = int(round(dx)), int(round(dy))
            ahead = mag[min(max(y + iy, 0), H - 1), min(max(x + ix, 0), W - 1)]
            behind = mag[min(max(y - iy, 0), H - 1), min(max(x - ix, 0), W - 1)]
            if ahead >= behind:
                mp = _spline_at(coef, x + dx, y + dy)
                if not m0 + tie >= mp:
                    continue
                mm = _spline_at(coef, x - dx, y - dy)
                if not m0 > mm + tie:
                    continue
            else:
                mm = _spline_at(coef, x - dx, y - dy)
                if not m0 > mm + tie:
                    continue
                mp = _spline_at(coef, x + dx, y + dy)
                if not m0 + tie >= mp:
                    continue
            lm, l0, lp = math.log(max(mm, 1e-300)), math.log(m0), math.log(max(mp, 1e-300))
            den = lm - 2 * l0 + lp
            off = min(max(0.5 * (lm - lp) / den, -0.5), 0.5) if den < 0 else 0.0
            pts[k, 0], pts[k, 1] = x + off * dx, y + off * dy
            dirs[k, 0], dirs[k, 1] = dx, dy
            mags[k] = m0
            widths[k] = -1.0 / den if den < 0 else np.nan  # the log-parabola's sigma^2
            k += 1
    return pts[:k], dirs[:k], mags[:k], widths[:k]


@numba.njit(cache=True)
def normal_and_curvature(px, py, q):
    """Outward unit normal ``(nx, ny)`` and radius of curvature ``rho`` of the ellipse ``q = (xc, yc, a, b,
    angle_rad)`` near each point ``(px, py)``: `fit.at_foot`'s.

    The ellipse point at the scaled polar angle, ``(u / a, v / b)`` normalised,
    stands in for the foot point: the points are within a pixel of the
    ellipse, where both barely change.
    """
    xc, yc, a, b = q[0], q[1], q[2], q[3]
    ct, st = math.cos(q[4]), math.sin(q[4])
    n = px.shape[0]
    nx, ny, rho = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        u, v = to_frame(px[i], py[i], xc, yc, ct, st)
        c, s = u / a, v / b
        k = 1.0 / math.sqrt(c * c + s * s)
        _, g, inv_rho = at_foot(px[i], py[i], xc, yc, a, b, ct, st, c * k, s * k)
        nx[i], ny[i], rho[i] = g[0], g[1], 1.0 / inv_rho  # g's first two: the normal in the image
    return nx, ny, rho


def _disc_tables(n, v_max):
    """A Gaussian-blurred disc's gradient maximum: its shift inside the disc over the first-order
    ``s^2 / (2 r)``, and the width of the log-parabola there over ``s`` (its logarithm's curvature is
    ``-1 / width^2``), at ``v = s / r`` on ``n`` points of ``[0, v_max]``, ``r`` the maxima's own radius
    (what an ellipse fitted to them gives; the disc's is ``r`` plus the shift).

    In units of ``s``, a disc of radius ``k`` blurred by a unit Gaussian has the gradient magnitude
    ``exp(-r^2 / 2) I1(k r)`` (times a constant) at radius ``r``; its maximum solves
    ``r = k (I0(k r) / I1(k r) - 1 / (k r))``, which in the Bessel functions' argument ``x = k r`` is explicit:
    ``r^2 = x I0(x) / I1(x) - 1``, ``k = x / r`` (no root-finding: an import costs 1 ms, not 40). The
    logarithm's second derivative there is ``-1 + k^2 (log I1)''(x)``. Their series, ``s^2 / (2 k) -
    3 s^4 / (8 k^3)`` and ``1 + s^2 / (4 k^2)``, are 4% and 1% off at ``k = 3 s`` already.
    """
    from scipy.special import i0e, i1e

    w = np.linspace(1e-4, 0.8, 4000)  # about s / r, which r^2 = x - 1/2 + ... makes of x
    x = 1.0 / (w * w) + 0.5
    ratio = i0e(x) / i1e(x)  # I0 / I1
    r = np.sqrt(x * ratio - 1.0)  # (1 / r grows along the grid)
    k = x / r
    t = ratio - 1.0 / x  # I1' / I1
    width = np.sqrt(-1.0 / (-1.0 + k * k * (1.0 + 1.0 / (x * x) - t / x - t * t)))
    v = np.linspace(0.0, v_max, n)
    shift = np.interp(v, np.append(0.0, 1.0 / r), np.append(1.0, (k - r) * 2.0 * r))
    return shift, np.interp(v, np.append(0.0, 1.0 / r), np.append(1.0, width))


DISC_V_MAX = 0.55  # blur over the maxima's radius of curvature beyond which the tables' last values hold
_DISC_SHIFTS, _DISC_WIDTHS = _disc_tables(1025, DISC_V_MAX)


@numba.njit(cache=True, inline="always")
def _disc_lookup(table, u):
    """``table`` (`_disc_tables`') at ``u``, linearly interpolated, held beyond `DISC_V_MAX`."""
    x = min(u, DISC_V_MAX) * ((table.shape[0] - 1) / DISC_V_MAX)
    j = min(int(x), table.shape[0] - 2)
    t = x - j
    return (1.0 - t) * table[j] + t * table[j + 1]


@numba.njit(cache=True, inline="always")
def disc_shift(sigma_px, rho):
    """How far inside a blurred edge its gradient maxima lie, where their own curve's radius of curvature is
    ``rho``: the blurred disc's (`_disc_tables`)."""
    return sigma_px * sigma_px / (2.0 * rho) * _disc_lookup(_DISC_SHIFTS, sigma_px / rho)


@numba.njit(cache=True)
def shift_out(px, py, nx, ny, rho, sigma_px):
    """In place: the points ``(px, py)`` moved out along their normals ``(nx, ny)`` by `disc_shift` at their
    curve's radii of curvature ``rho`` (`normal_and_curvature`'s)."""
    for i in range(px.shape[0]):
        k = disc_shift(sigma_px, rho[i])
        px[i] += k * nx[i]
        py[i] += k * ny[i]


@numba.njit(cache=True)
def curvature_shift(px, py, q, sigma_px):
    """In place: `curvature_correction` of the points ``(px, py)`` for the ellipse ``q``."""
    nx, ny, rho = normal_and_curvature(px, py, q)
    shift_out(px, py, nx, ny, rho, sigma_px)


def curvature_correction(points, fit, sigma_px):
    """Move points outward by ``sigma^2 / (2 rho)``, ``rho`` the fitted ellipse's radius of curvature there."""
    px, py = np.array(points[:, 0], dtype=np.float64), np.array(points[:, 1], dtype=np.float64)
    curvature_shift(px, py, fit.params, float(sigma_px))
    return np.stack([px, py], axis=1)


def _window(radius, S=32):
    """Offsets and exact-area weights (S x S supersampled) of the pixels a disc of `radius` covers."""
    r = int(np.ceil(radius + 0.5))
    oy, ox = np.mgrid[-r:r + 1, -r:r + 1]
    sub = (np.arange(S) + 0.5) / S - 0.5
    sy, sx = np.meshgrid(sub, sub, indexing="ij")
    w = ((ox[..., None, None] + sx) ** 2 + (oy[..., None, None] + sy) ** 2 <= radius * radius).mean(axis=(2, 3))
    keep = w > 0
    return ox[keep].astype(np.int64), oy[keep].astype(np.int64), w[keep] / w[keep].sum()


_MOMENT_RADIUS = 3.5
_WX, _WY, _WW = _window(_MOMENT_RADIUS)


def unique_pixels(points) -> np.ndarray:
    """``np.unique(np.rint(points).astype(int), axis=0)``: the pixels (N, 2) nearest ``points``, once each, in
    the same order (by column, then row), through one integer key a pixel (np.unique along an axis sorts
    the rows as records: 90 us of a blob's 0.5 ms on the seed's detector path)."""
    p = np.rint(np.asarray(points, dtype=np.float64)).astype(np.int64).reshape(-1, 2)
    if not len(p):
        return p
    lo = p.min(axis=0)
    rows = int(p[:, 1].max() - lo[1]) + 1
    key = np.unique((p[:, 0] - lo[0]) * rows + (p[:, 1] - lo[1]))
    return np.stack([key // rows + lo[0], key % rows + lo[1]], axis=1)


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
    uv = np.asarray(at_uv, dtype=np.int64).reshape(-1, 2)
    pts, n, contrast = _moment_core(I, uv, _WX, _WY, _WW, _MOMENT_RADIUS)
    return EdgePoints(pts, n, contrast, float("nan"))


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _moment_core(I, uv, wx, wy, ww, R):
    """`moment_edges` at each pixel ``uv`` (N, 2) with the window's offsets ``wx, wy`` and weights ``ww``:
    ``(points, normals, contrasts)``; a flat window (no edge) gives its pixel, a zero normal and contrast.
    Compiled: as numpy arrays of (N, K) window values and a 30-step Newton loop for all points it cost
    1 ms a blob, 60% of the moment path."""
    H, W = I.shape
    N, K = uv.shape[0], ww.shape[0]
    pts, nrm, contrast = np.empty((N, 2)), np.empty((N, 2)), np.empty(N)
    v = np.empty(K)
    for i in range(N):
        m1 = m2 = m3 = 0.0
        for k in range(K):
            x = I[min(max(uv[i, 1] + wy[k], 0), H - 1), min(max(uv[i, 0] + wx[k], 0), W - 1)]
            v[k] = x
            m1 += x * ww[k]
            m2 += x * x * ww[k]
            m3 += x * x * x * ww[k]
        mx = my = 0.0
        for k in range(K):
            mx += (v[k] - m1) * ww[k] * wx[k]
            my += (v[k] - m1) * ww[k] * wy[k]
        sd = math.sqrt(max(m2 - m1 * m1, 1e-30))
        if sd <= 1e-9 * (1.0 + abs(m1)):  # a flat window, no edge (beyond the image, clipped): the pixel itself
            pts[i, 0], pts[i, 1] = uv[i, 0], uv[i, 1]
            nrm[i, 0] = nrm[i, 1] = contrast[i] = 0.0
            continue
        skew = (m3 + 2 * m1 ** 3 - 3 * m1 * m2) / sd ** 3
        p1 = 0.5 * (1 + skew * math.sqrt(1.0 / (4.0 + skew * skew)))  # dark fraction
        contrast[i] = sd / math.sqrt(max(p1 * (1 - p1), 1e-12))
        nn = math.hypot(mx, my)
        nx, ny = (mx / nn, my / nn) if nn > 0 else (mx, my)
        # Line at signed distance rho along n with dark area p1 pi R^2:
        # the segment beyond it, R^2 acos(rho/R) - rho sqrt(R^2 - rho^2), is (1 - p1) pi R^2.
        target = (1 - p1) * math.pi * R * R
        rho = 0.0
        for _ in range(30):
            root = math.sqrt(max(R * R - rho * rho, 1e-12))
            f = R * R * math.acos(min(max(rho / R, -1.0), 1.0)) - rho * root - target
            new = min(max(rho + f / (2 * root), -0.999 * R), 0.999 * R)
            done = abs(new - rho) <= 1e-15 * R
            rho = new
            if done:
                break
        pts[i, 0], pts[i, 1] = uv[i, 0] + rho * nx, uv[i, 1] + rho * ny
        nrm[i, 0], nrm[i, 1] = nx, ny
    return pts, nrm, contrast


def moment_arc_correction(points, fit, at_uv):
    """The seed's circular-arc boundary: shift each moment edge by ``L^2 / (6 rho_c)`` outward.

    A convex arc of radius ``rho_c`` leaves, over the window's chord of
    half-length ``L = sqrt(R^2 - d^2)``, the area ``L^3 / (3 rho_c)`` (between
    the arc and its tangent at the apex) less on its inside than the tangent
    line would: the equal-area line lies ``L^2 / (6 rho_c)`` inside the arc.
    """
    p = np.asarray(points, dtype=np.float64)
    nx, ny, rho_c = normal_and_curvature(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), fit.params)
    n = np.stack([nx, ny], axis=1)
    d = np.sum((p - np.asarray(at_uv, dtype=float)) * n, axis=1)
    L2 = np.maximum(_MOMENT_RADIUS**2 - d * d, 0.0)
    return points + (L2 / (6 * rho_c))[:, None] * n
