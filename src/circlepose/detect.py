"""Candidate detection: elliptical blobs of either polarity, robust to uneven lighting.

Contract
--------
Input: a 2-D grey-level image. Output: a list of `Candidate` (its label
mask's bounding box grown into a region of interest, area, moments ellipse,
polarity, contrast), in raster order of their centroids.

Method
------
The threshold is local: the mid-level between a grey dilation and erosion
of the image over a window (``window``), so a dot in a dim corner is cut at
its own contrast (real photographs have vignetting and shading). Where that
window sees no contrast (inside a blob wider than it, or flat background),
a window `FALLBACK_SCALE` times wider gives the threshold. Connected
components (8-connected) of each polarity are kept when their area, their
moments ellipse (axis ratio, fill ratio ``area / (pi a b)``, close to 1 for
an ellipse) and their contrast (to a ring around them) pass the limits;
blobs touching the image border are left out unless asked. A ring (a rim,
a washer, a marker's band; `_ring_filled`) is taken with its hole filled,
so that its outer edge is a blob as its hole is.
"""

from __future__ import annotations

from dataclasses import dataclass

import functools
import math
import numbers

import cv2
import numba
import numpy as np

__all__ = ["Candidate", "DetectParams", "detect_blobs"]


@dataclass(frozen=True)
class DetectParams:
    polarity: str = "auto"  # "dark" (dark blobs on light), "bright", or "auto" (both)
    min_area: float = 12.0  # pixels
    max_area: float | None = None  # pixels (default: none; the shape tests reject what is not an ellipse)
    min_axis_ratio: float = 0.15  # minor / major of the moments ellipse
    fill_tolerance: float = 0.12  # |area / (pi a b) - 1|
    min_contrast: float = 12.0  # grey levels (of 255) between inside and the ring around
    window: int | None = None  # local threshold window (default: max(31, min(H, W) / 5))
    include_border: bool = False
    margin: int = 4  # region of interest beyond the blob's box, pixels

    def __post_init__(self):
        if self.polarity not in ("auto", "dark", "bright"):
            raise ValueError(f"polarity must be 'auto', 'dark' or 'bright', got {self.polarity!r}")

        def number(name, ok, what, integer=False):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or not ok(v) or (
                    integer and v != int(v)):
                raise ValueError(f"{name} must be {what}, got {v!r}")

        number("min_area", lambda v: v >= 0, "a number >= 0")
        if self.max_area is not None:
            number("max_area", lambda v: v >= self.min_area, f"a number >= min_area ({self.min_area:g}), or None")
        number("min_axis_ratio", lambda v: 0 <= v <= 1, "a number in [0, 1]")
        number("fill_tolerance", lambda v: v >= 0, "a number >= 0")
        number("min_contrast", lambda v: v >= 0, "a number >= 0")
        if self.window is not None:
            number("window", lambda v: v >= 3, "an integer >= 3 (pixels), or None", integer=True)
        number("margin", lambda v: v >= 0, "an integer >= 0 (pixels)", integer=True)


@dataclass(frozen=True, eq=False)
class Candidate:
    label_mask: np.ndarray  # bool, the ROI's shape: this blob's pixels
    roi: tuple  # (v0, v1, u0, u1), slice bounds in the image
    area: float
    centroid: np.ndarray  # (u, v)
    axes: np.ndarray  # moments ellipse semi-axes (a, b)
    angle_rad: float  # moments ellipse major-axis angle
    polarity: str  # "dark" or "bright"
    inside_level: float
    outside_level: float

    @property
    def contrast(self):
        return abs(self.outside_level - self.inside_level)

    @functools.cached_property
    def ellipse(self) -> np.ndarray:
        """The moments ellipse ``(xc, yc, a, b, angle_rad)``."""
        return np.array([*self.centroid, *self.axes, self.angle_rad], dtype=np.float64)


FALLBACK_SCALE = 4  # where the window sees no contrast, the threshold comes from a window this many times wider


def _local_threshold(img, window, min_contrast):
    """Mid-level and spread of the local grey envelopes (dilation, erosion) over ``window``.

    The envelopes are smooth at the window's scale, so they are formed on a
    coarser image, 4x or a 12th of the window (max/min pooling keeps them
    envelopes), and brought back by linear interpolation: 40x cheaper than
    at full resolution, and on bigger frames (whose default window is wider)
    no costlier a pixel. (A 24th, as before, cost twice as much at 640 x 480;
    the blobs are the same, their fitted ellipses within 1e-7 px.) Returned
    on the coarse grid, for `_threshold_masks`.

    Where the spread is under ``min_contrast`` (flat background, or the
    inside of a blob wider than the window, which would come out as a ring)
    the envelopes over `FALLBACK_SCALE` times the window take over, formed on
    a grid as much coarser, so that they cost a few percent more: a dot 240
    px across in a 300 px frame (window 61) is found whole.
    """
    f = max(4, window // 12)
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (max(3, window // f) | 1,) * 2)
    s = max(window / (4 * f), 1.0)
    # Pooled in the image's own type (max and min commute with the conversion), then in float32, where the
    # blur does not round.
    hi0, lo0 = _pool(img, f)

    def envelopes(hi, lo):
        # Smoothed so the threshold does not follow single blobs. Linear interpolation commutes with the
        # sums: combined on the coarse grid.
        hi = cv2.GaussianBlur(cv2.dilate(hi.astype(np.float32), k), (0, 0), s)
        lo = cv2.GaussianBlur(cv2.erode(lo.astype(np.float32), k), (0, 0), s)
        return 0.5 * (hi + lo), hi - lo

    mid, spread = envelopes(hi0, lo0)
    flat = spread < min_contrast
    if flat.any():  # the wider window: the same kernel on a grid FALLBACK_SCALE times coarser
        m = FALLBACK_SCALE
        mid2, spread2 = (cv2.resize(a, (mid.shape[1], mid.shape[0]), interpolation=cv2.INTER_LINEAR) for a in
                         envelopes(_pool(hi0, m)[0], _pool(lo0, m)[1]))
        mid, spread = np.where(flat, mid2, mid), np.where(flat, spread2, spread)
    return mid, spread


@numba.njit(cache=True, nogil=True)
def _pool(img, f):
    """``cv2.dilate(img, ones((f, f)))[::f, ::f]`` and the same erosion, in one pass: the maximum and minimum
    of the ``f x f`` windows (rows and columns ``[k f - f // 2, k f - f // 2 + f)``, clipped to the image)
    that the subsampled outputs see. OpenCV's filters compute every pixel's, and 1 in ``f^2`` is kept:
    1.3x (640 x 480) to 3.2x (1280 x 960) slower."""
    H, W = img.shape
    h, w = -(-H // f), -(-W // f)
    hi, lo = np.empty((h, w), img.dtype), np.empty((h, w), img.dtype)
    col_hi, col_lo = np.empty(W, img.dtype), np.empty(W, img.dtype)
    for i in range(h):
        r0, r1 = max(i * f - f // 2, 0), min(i * f - f // 2 + f, H)
        col_hi[:] = img[r0]
        col_lo[:] = img[r0]
        for r in range(r0 + 1, r1):  # down the band of rows: a loop across the columns, which vectorises
            row = img[r]
            for x in range(W):
                col_hi[x] = max(col_hi[x], row[x])
                col_lo[x] = min(col_lo[x], row[x])
        for j in range(w):
            c0, c1 = max(j * f - f // 2, 0), min(j * f - f // 2 + f, W)
            a, b = col_hi[c0], col_lo[c0]
            for x in range(c0 + 1, c1):
                a, b = max(a, col_hi[x]), min(b, col_lo[x])
            hi[i, j], lo[i, j] = a, b
    return hi, lo


@numba.njit(cache=True, inline="always")
def _linear_source(i, scale, n):
    """OpenCV's INTER_LINEAR resize: the source index and weight of the next one for output index ``i``."""
    t = (i + 0.5) * scale - 0.5
    j = int(math.floor(t))
    if j < 0:
        return 0, 0.0
    if j >= n - 1:
        return n - 1, 0.0
    return j, t - j


@numba.njit(cache=True, nogil=True)
def _threshold_masks(img, mid, spread, min_contrast, dark_too, bright_too):
    """The dark and bright masks (0 / 255): ``img`` below (above) the mid-level and the spread at least
    ``min_contrast``, both brought from the coarse grid to the pixels as OpenCV's linear resize does;
    a polarity not asked for (``dark_too``, ``bright_too``) gives an empty mask.

    One pass over the image in its own type, a row at a time (the coarse
    rows interpolated across once, the pixels' loop vectorised):
    OpenCV's two resizes to float32, the image's conversion to float32 and
    the comparisons move 10x the bytes: 0.21 ms against their 1.8 at
    640 x 480, 0.54 against 4.5 at 1280 x 960 (the same masks, bit for bit).
    """
    H, W = img.shape
    h, w = mid.shape
    across = np.empty((2, h, W), np.float32)  # every coarse row of mid and spread, interpolated across
    js, j1s, fxs = np.empty(W, np.int64), np.empty(W, np.int64), np.empty(W, np.float32)
    for x in range(W):
        j, fx = _linear_source(x, w / W, w)
        js[x], j1s[x], fxs[x] = j, min(j + 1, w - 1), fx
    for i in range(h):  # a row at a time (3x faster than down the columns), in float32 (2x faster than float64)
        a0, a1, m, s = across[0, i], across[1, i], mid[i], spread[i]
        for x in range(W):
            j, j1, fx = js[x], j1s[x], fxs[x]
            a0[x] = m[j] + fx * (m[j1] - m[j])
            a1[x] = s[j] + fx * (s[j1] - s[j])
    dark = np.empty((H if dark_too else 0, W), np.uint8)
    bright = np.empty((H if bright_too else 0, W), np.uint8)
    mc = np.float32(min_contrast)
    for y in range(H):
        i0, fy = _linear_source(y, h / H, h)
        i1 = min(i0 + 1, h - 1)
        g = np.float32(fy)
        m0, m1, s0, s1 = across[0, i0], across[0, i1], across[1, i0], across[1, i1]
        row = img[y]
        if dark_too and bright_too:
            d_row, b_row = dark[y], bright[y]
            for x in range(W):
                t = m0[x] + g * (m1[x] - m0[x])
                ok = s0[x] + g * (s1[x] - s0[x]) >= mc
                v = np.float32(row[x])
                d_row[x] = np.uint8(255) * np.uint8(ok & (v < t))
                b_row[x] = np.uint8(255) * np.uint8(ok & (v > t))
        else:
            out, sign = (dark[y], np.float32(1.0)) if dark_too else (bright[y], np.float32(-1.0))
            for x in range(W):  # dark: v < t; bright: -v < -t
                t = m0[x] + g * (m1[x] - m0[x])
                ok = s0[x] + g * (s1[x] - s0[x]) >= mc
                out[x] = np.uint8(255) * np.uint8(ok & (sign * np.float32(row[x]) < sign * t))
    return dark, bright


@numba.njit(cache=True)
def _component_boxes(labels, mask, n):
    """OpenCV's component statistics (u0, v0, width, height, area) per label, in one pass.

    ``connectedComponentsWithStats`` takes 5x longer than the labelling itself here.
    Run by run, a run's pixels costing one comparison each, and the labels read
    only where the (8-bit, 1/4 the bytes) ``mask`` has some pixel in a block of 32;
    within a run, 32 pixels of the mask at a time where all are set (a row's
    contiguous mask pixels are one component's) or none are.
    """
    lo_u = np.full(n, labels.shape[1])
    lo_v = np.full(n, labels.shape[0])
    hi_u = np.full(n, -1)
    hi_v = np.full(n, -1)
    area = np.zeros(n, np.int64)
    W = labels.shape[1]
    for y in range(labels.shape[0]):
        row, mrow = labels[y], mask[y]
        x = 0
        while x < W:
            if x + 32 <= W:
                block = mrow[x:x + 32]
                any_set = 0
                for j in range(32):
                    any_set |= block[j]
                if any_set == 0:
                    x += 32
                    continue
            k, x0 = row[x], x
            x += 1
            while x + 32 <= W:
                block = mrow[x:x + 32]
                all_set, any_set = block[0], block[0]
                for j in range(1, 32):
                    all_set &= block[j]
                    any_set |= block[j]
                if not (all_set if k else any_set == 0):
                    break
                x += 32
            while x < W and row[x] == k:
                x += 1
            if k:
                area[k] += x - x0
                lo_u[k] = min(lo_u[k], x0)
                hi_u[k] = max(hi_u[k], x - 1)
                lo_v[k] = min(lo_v[k], y)
                hi_v[k] = max(hi_v[k], y)
    out = np.empty((n, 5), np.int64)
    for k in range(n):
        out[k, 0], out[k, 1] = lo_u[k], lo_v[k]
        out[k, 2], out[k, 3], out[k, 4] = hi_u[k] - lo_u[k] + 1, hi_v[k] - lo_v[k] + 1, area[k]
    return out


@numba.njit(cache=True)
def _blob_stats(img, labels, k, V0, V1, U0, U1, levels):
    """Centroid and second central moments of component ``k``, its inside and outside levels, and its
    pixels in the box (a bool mask).

    Inside: the median of its pixels whose 8 neighbours are all in it (the
    core); outside: the median of the unlabelled pixels within 2 pixels
    (Chebyshev) of it (the ring); for blobs over 400 pixels, on every other
    row and column, which still leaves a hundred samples or more for each
    median. NaN levels when either set is empty. The core and the ring come
    from the blob's own pixels, eroded by the 3 x 3 square and dilated by
    the 5 x 5 in its box (a mask pixel next to the blob is the blob's: they
    are 8-connected), so the cost follows the blobs, not the frame (OpenCV's
    filters on the whole mask took 0.1 ms at 640 x 480, 0.5 at 1280 x 960).
    Compiled: per-blob numpy calls cost more than labelling the frame.
    """
    h, w = V1 - V0, U1 - U0
    wp = w + 4
    # Flat bytes and unsigned offsets: an index that may be negative (an offset plus the loop's) takes numba's
    # wrap-around test at each pixel, which keeps a loop from vectorising (1.4-1.6x on the blobs' statistics).
    mine = np.empty(h * w, np.uint8)
    padded = np.zeros((h + 4) * wp + 4, np.uint8)  # mine, 2 pixels of nothing round it (+4: the last reads)
    # The moments' sums in integers: exact, and no chain of dependent float adds to wait on.
    n, su, sv, suu, suv, svv = 0, 0, 0, 0, 0, 0
    label = np.int32(k)  # (OpenCV's labels)
    for y in range(h):
        row = labels[V0 + y]
        o, op = np.uint64(y * w), np.uint64((y + 2) * wp + 2)
        rn, ru, ruu = 0, 0, 0
        for x in range(np.uint64(w)):
            m = np.uint8(row[np.uint64(U0) + x] == label)
            mine[o + x] = padded[op + x] = m
            f, xi = np.int64(m), np.int64(x)
            rn += f
            ru += f * xi
            ruu += f * xi * xi
        n += rn
        su += ru
        sv += rn * y
        suu += ruu
        suv += ru * y
        svv += rn * y * y
    n, su, sv, suu, suv, svv = float(n), float(su), float(sv), float(suu), float(suv), float(svv)
    cu, cv = su / n, sv / n
    # Along the padded rows (any of 5, all of 3) at every position, then down the columns: long loops, which
    # vectorise (the last 4 of each row are across the row's end, and never read).
    N, M = (h + 4) * wp, h * wp
    any5, all3 = np.empty(N, np.uint8), np.empty(N, np.uint8)
    p0, p1, p2, p3, p4 = padded[:N], padded[1:N + 1], padded[2:N + 2], padded[3:N + 3], padded[4:N + 4]
    for i in range(N):
        any5[i] = p0[i] | p1[i] | p2[i] | p3[i] | p4[i]
        all3[i] = p1[i] & p2[i] & p3[i]
    near, core = np.empty(M, np.uint8), np.empty(M, np.uint8)
    a0, a1, a2, a3, a4 = any5[:M], any5[wp:wp + M], any5[2 * wp:2 * wp + M], any5[3 * wp:3 * wp + M], any5[4 * wp:]
    c1, c2, c3 = all3[wp:wp + M], all3[2 * wp:2 * wp + M], all3[3 * wp:3 * wp + M]
    for i in range(M):
        near[i] = a0[i] | a1[i] | a2[i] | a3[i] | a4[i]
        core[i] = c1[i] & c2[i] & c3[i]
    stride = 2 if n > 400 else 1
    inner = np.empty(h * w)
    ring = np.empty(h * w)
    nc = nr = 0
    for y in range(0, h, stride):
        irow, lrow = img[V0 + y], labels[V0 + y]
        for x in range(0, w, stride):
            i = y * wp + x
            if core[i]:
                inner[nc] = irow[U0 + x]
                nc += 1
            elif near[i] and not mine[y * w + x] and lrow[U0 + x] == 0:
                ring[nr] = irow[U0 + x]
                nr += 1
    return (cu + U0, cv + V0, suu / n - cu * cu, suv / n - cu * cv, svv / n - cv * cv, _median(inner[:nc], levels),
            _median(ring[:nr], levels), mine.view(np.bool_).reshape(h, w))


@numba.njit(cache=True)
def _kth(x, k, levels):
    """The ``k``-th smallest (from 0) of ``x``, integers in ``[0, levels)`` (256 or 65536), by counting its
    high byte, then its low byte among those in the high byte's bin (a radix select)."""
    shift = 8 if levels > 256 else 0
    counts = np.zeros(256, np.int64)
    for v in x:
        counts[int(v) >> shift] += 1
    hb = 0
    while k >= counts[hb]:
        k -= counts[hb]
        hb += 1
    if shift == 0:
        return float(hb)
    counts[:] = 0
    for v in x:
        iv = int(v)
        if iv >> 8 == hb:
            counts[iv & 255] += 1
    lb = 0
    while k >= counts[lb]:
        k -= counts[lb]
        lb += 1
    return float(hb << 8 | lb)


@numba.njit(cache=True)
def _median(x, levels):
    """``np.median(x)`` (NaN when empty); for an 8- or 16-bit image's levels (``levels`` 256, 65536; 0 for
    others) by counting (`_kth`): the selection of np.median cost a third of the blobs' statistics."""
    n = x.shape[0]
    if n == 0:
        return np.nan
    if levels == 0:
        return np.median(x)
    lo = _kth(x, (n - 1) // 2, levels)
    return lo if n % 2 else 0.5 * (lo + _kth(x, n // 2, levels))


@numba.njit(cache=True)
def _flood(free, seen, y0, x0, stack):
    """Marks in ``seen`` the pixels of ``free`` 4-connected to ``(y0, x0)``; their count and coordinate sums."""
    h, w = free.shape
    stack[0, 0], stack[0, 1] = y0, x0
    seen[y0, x0] = True
    top, n, sy, sx = 1, 0, 0.0, 0.0
    while top:
        top -= 1
        y, x = stack[top, 0], stack[top, 1]
        n += 1
        sy += y
        sx += x
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            Y, X = y + dy, x + dx
            if 0 <= Y < h and 0 <= X < w and free[Y, X] and not seen[Y, X]:
                seen[Y, X] = True
                stack[top, 0], stack[top, 1] = Y, X
                top += 1
    return n, sy, sx


RING_OFFSET = 0.25  # a ring's hole: its centroid within this many of the filled blob's minor semi-axes of it
RING_MISMATCH = 0.1  # a filled ring: the share of its area that its moments ellipse does not share, at most
RING_SPECK = 0.02  # a hole under this share of a ring's own area is a speck in it (noise, dust): filled, not counted


@numba.njit(cache=True)
def _ring_filled(mine):
    """Whether ``mine`` is a ring, and then its hole filled: ``(ring, filled, n, cu, cv, cuu, cuv, cvv)``,
    the filled blob's area and moments (centroid in the box's coordinates).

    A ring has one hole (the pixels not in it that no 4-connected path of such pixels joins to the box's
    border; specks, `RING_SPECK`, are filled and not counted), about its centre (`RING_OFFSET`), and
    filled it is an ellipse (`RING_MISMATCH`): a rim's image (a washer, a pipe's end, a marker's band),
    whose outer ellipse is then a blob; its hole is one of the other polarity. A card with dots printed
    on it has many holes (or only specks), and one dot is seldom at its centre; filled, a card passes the
    fill test (a rectangle has 3 / pi of its moments ellipse's area), but the pixels that it and its
    moments ellipse do not share are a fifth of it, a digitised ellipse's a few hundredths: left as they
    are.
    """
    h, w = mine.shape
    free = np.ones((h + 2, w + 2), np.bool_)  # not the blob's; a frame of nothing round the box
    free[1:h + 1, 1:w + 1] = ~mine
    seen = np.zeros((h + 2, w + 2), np.bool_)
    stack = np.empty(((h + 2) * (w + 2), 2), np.int64)
    _flood(free, seen, 0, 0, stack)
    outside = seen.copy()
    holes, n_hole, hy, hx = 0, 0, 0.0, 0.0
    speck = RING_SPECK * mine.sum()
    for y in range(1, h + 1):
        for x in range(1, w + 1):
            if free[y, x] and not seen[y, x]:
                n, sy, sx = _flood(free, seen, y, x, stack)
                if n < speck:  # (filled, and not counted)
                    continue
                holes += 1
                if holes > 1:
                    return False, mine, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
                n_hole, hy, hx = n, sy, sx
    if holes == 0:
        return False, mine, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    filled = np.empty((h, w), np.bool_)
    n, su, sv, suu, suv, svv = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for y in range(h):
        for x in range(w):
            f = not outside[y + 1, x + 1]
            filled[y, x] = f
            if f:
                n += 1.0
                su += x
                sv += y
                suu += x * x
                suv += x * y
                svv += y * y
    cu, cv = su / n, sv / n
    cuu, cuv, cvv = suu / n - cu * cu, suv / n - cu * cv, svv / n - cv * cv
    a, b, angle = _moments_ellipse(cuu, cuv, cvv)
    if math.hypot(hx / n_hole - 1.0 - cu, hy / n_hole - 1.0 - cv) > RING_OFFSET * b:
        return False, mine, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    ct, st = math.cos(angle), math.sin(angle)
    apart = 0.0
    for y in range(h):
        for x in range(w):
            du, dv = x - cu, y - cv
            inside = ((ct * du + st * dv) / a) ** 2 + ((ct * dv - st * du) / b) ** 2 <= 1.0
            apart += inside != filled[y, x]
    return apart <= RING_MISMATCH * n, filled, n, cu, cv, cuu, cuv, cvv


@numba.njit(cache=True, inline="always")
def _moments_ellipse(cuu, cuv, cvv):
    """Semi-axes and angle of the moments ellipse (a pixel's own extent adds 1/12), by the closed-form 2 x 2
    eigenvalues."""
    cuu += 1.0 / 12.0
    cvv += 1.0 / 12.0
    mean, half = 0.5 * (cuu + cvv), math.hypot(0.5 * (cuu - cvv), cuv)
    return 2.0 * math.sqrt(mean + half), 2.0 * math.sqrt(max(mean - half, 1e-12)), 0.5 * math.atan2(2.0 * cuv,
                                                                                                    cuu - cvv)


@numba.njit(cache=True, nogil=True)
def _select(img, mask, labels, n, p):
    """The components that pass the limits ``p`` (see `detect_blobs`): rows of
    ``(label, V0, V1, U0, U1, area, cu, cv, a, b, angle, inside, outside)``, and their masks in their boxes."""
    min_area, max_area, include_border, margin, min_axis_ratio, fill_tolerance, min_contrast, levels = p
    H, W = labels.shape
    stats = _component_boxes(labels, mask, n)
    out = np.empty((n, 13))
    masks = [np.empty((0, 0), np.bool_)]
    m = 0
    for k in range(1, n):
        u0, v0, w, h, area = stats[k]
        if not (min_area <= area <= max_area):
            continue
        if not include_border and (u0 == 0 or v0 == 0 or u0 + w >= W or v0 + h >= H):
            continue
        mg = int(margin)
        V0, V1, U0, U1 = max(v0 - mg, 0), min(v0 + h + mg, H), max(u0 - mg, 0), min(u0 + w + mg, W)
        cu, cv, cuu, cuv, cvv, inside, outside, mine = _blob_stats(img, labels, k, V0, V1, U0, U1, levels)
        if not np.isfinite(inside + outside):  # no core or no ring
            continue
        a, b, angle = _moments_ellipse(cuu, cuv, cvv)
        if area / (math.pi * a * b) < 1 - fill_tolerance:  # a ring? Its hole filled, the outer ellipse's
            ring, filled, n_f, fu, fv, fuu, fuv, fvv = _ring_filled(mine)
            if ring:  # (the levels stay the ring's own: its core, and the pixels round it)
                mine, area, cu, cv = filled, n_f, fu + U0, fv + V0
                a, b, angle = _moments_ellipse(fuu, fuv, fvv)
        if b / a < min_axis_ratio or abs(area / (math.pi * a * b) - 1) > fill_tolerance:
            continue
        if abs(outside - inside) < min_contrast:
            continue
        out[m] = np.array([k, V0, V1, U0, U1, area, cu, cv, a, b, angle, inside, outside], dtype=np.float64)
        masks.append(mine)
        m += 1
    return out[:m], masks[1:]


def detect_blobs(image, params: DetectParams = DetectParams()) -> list[Candidate]:
    img = np.asarray(image)
    if img.dtype not in (np.uint8, np.uint16):  # (8- and 16-bit images are read in their own type)
        img = img.astype(np.float32)
    H, W = img.shape
    window = params.window or int(max(31, min(H, W) // 5)) | 1
    polarities = ("dark", "bright") if params.polarity == "auto" else (params.polarity,)
    by_polarity = dict(zip(("dark", "bright"), _threshold_masks(
        img, *_local_threshold(img, window, float(params.min_contrast)), float(params.min_contrast), "dark" in polarities,
        "bright" in polarities)))
    max_area = params.max_area if params.max_area is not None else float(H * W)
    limits = (float(params.min_area), float(max_area), bool(params.include_border), float(params.margin),
              float(params.min_axis_ratio), float(params.fill_tolerance), float(params.min_contrast),
              {np.dtype(np.uint8): 256, np.dtype(np.uint16): 65536}.get(img.dtype, 0))
    found = []
    for pol in polarities:
        mask = by_polarity[pol]
        n, labels = cv2.connectedComponents(mask, connectivity=8)
        rows, masks = _select(img, mask, labels, n, limits)
        found += ((row, mine, pol) for row, mine in zip(rows.tolist(), masks))  # (numpy scalars: 8 us a blob)
    found.sort(key=lambda f: (round(f[0][7]), f[0][6]))  # raster order of the centroids
    out = []
    for (k, V0, V1, U0, U1, area, cu, cv, a, b, angle, inside, outside), mine, pol in found:
        out.append(Candidate(mine, (int(V0), int(V1), int(U0), int(U1)), area, np.array([cu, cv]),
                             np.array([a, b]), angle, pol, inside, outside))
    return out
