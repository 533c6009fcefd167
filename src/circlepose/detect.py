"""Candidate detection: elliptical blobs of either polarity, robust to uneven lighting.

Contract
--------
Input: a 2-D grey-level image. Output: a list of `Candidate` (its label
mask's bounding box grown into a region of interest, area, moments ellipse,
polarity, contrast), in raster order of their centroids.

Method
------
The threshold is local: the mid-level between a grey dilation and erosion
of the image over a window wider than the largest blob (``window``), so a
dot in a dim corner is cut at its own contrast (real photographs have
vignetting and shading). Connected components (8-connected) of each
polarity are kept when their area, their moments ellipse (axis ratio, fill
ratio ``area / (pi a b)``, close to 1 for an ellipse) and their contrast
(to a ring around them) pass the limits; blobs touching the image border
are left out unless asked.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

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


def _local_threshold(img, window):
    """Mid-level and spread of the local grey envelopes (dilation, erosion) over ``window``.

    The envelopes are smooth at the window's scale, so they are formed on a
    coarser image, 4x or a 24th of the window (max/min pooling keeps them
    envelopes), and brought back by linear interpolation: 20x cheaper than
    at full resolution, and on bigger frames (whose default window is wider)
    no costlier a pixel.
    """
    H, W = img.shape
    f = max(4, window // 24)
    pool = np.ones((f, f), np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (max(3, window // f) | 1,) * 2)
    # Pooled in the image's own type (8- and 16-bit: 4x faster than float32; max and min commute with the
    # conversion), then in float32, where the blur does not round.
    hi = cv2.dilate(cv2.dilate(img, pool)[::f, ::f].astype(np.float32), k)
    lo = cv2.erode(cv2.erode(img, pool)[::f, ::f].astype(np.float32), k)
    # Smooth the envelopes so the threshold does not follow single blobs.
    s = max(window / (4 * f), 1.0)
    hi, lo = cv2.GaussianBlur(hi, (0, 0), s), cv2.GaussianBlur(lo, (0, 0), s)
    # Linear interpolation commutes with the sums: combine on the coarse grid, then bring back.
    return (cv2.resize(0.5 * (hi + lo), (W, H), interpolation=cv2.INTER_LINEAR),
            cv2.resize(hi - lo, (W, H), interpolation=cv2.INTER_LINEAR))


@numba.njit(cache=True)
def _component_boxes(labels, n):
    """OpenCV's component statistics (u0, v0, width, height, area) per label, in one pass.

    ``connectedComponentsWithStats`` takes 5x longer than the labelling itself here.
    """
    lo_u = np.full(n, labels.shape[1])
    lo_v = np.full(n, labels.shape[0])
    hi_u = np.full(n, -1)
    hi_v = np.full(n, -1)
    area = np.zeros(n, np.int64)
    for y in range(labels.shape[0]):
        for x in range(labels.shape[1]):
            k = labels[y, x]
            if k:
                area[k] += 1
                lo_u[k] = min(lo_u[k], x)
                hi_u[k] = max(hi_u[k], x)
                lo_v[k] = min(lo_v[k], y)
                hi_v[k] = max(hi_v[k], y)
    out = np.empty((n, 5), np.int64)
    for k in range(n):
        out[k, 0], out[k, 1] = lo_u[k], lo_v[k]
        out[k, 2], out[k, 3], out[k, 4] = hi_u[k] - lo_u[k] + 1, hi_v[k] - lo_v[k] + 1, area[k]
    return out


@numba.njit(cache=True)
def _spread(m, r, grow):
    """``m`` (bool) dilated (``grow``) or eroded by the (2r + 1)-square, out of the box counting as outside.

    The square is separable: window counts from running sums along the
    rows, then down the columns (row by row, so that the loops stream).
    """
    h, w = m.shape
    need = 1 if grow else 2 * r + 1
    S = np.zeros(w + 2 * r + 1, np.int64)  # a row's running sums, r zeros padded each side
    T = np.zeros((h + 2 * r + 1, w), np.int64)  # running sums down the columns of the row pass
    for y in range(h):
        acc = 0  # in a register: a chain through memory would cost twice the whole pass
        for x in range(w):
            acc += m[y, x]
            S[r + x + 1] = acc
        S[w + r + 1:] = acc
        for x in range(w):
            T[y + r + 1, x] = T[y + r, x] + (S[x + 2 * r + 1] - S[x] >= need)
    for y in range(h + r, h + 2 * r):
        T[y + 1] = T[y]
    out = np.empty((h, w), np.bool_)
    for y in range(h):
        for x in range(w):
            out[y, x] = T[y + 2 * r + 1, x] - T[y, x] >= need
    return out


@numba.njit(cache=True)
def _blob_stats(img, labels, k, V0, V1, U0, U1):
    """Centroid and second central moments of component ``k``, and its inside and outside levels.

    Inside: the median of its pixels whose 8 neighbours are all in it (the
    core); outside: the median of the unlabelled pixels within 2 pixels
    (Chebyshev) of it (the ring); for blobs over 400 pixels, on every other
    row and column, which still leaves a hundred samples or more for each
    median. NaN levels when either set is empty. Compiled: per-blob numpy
    calls cost more than labelling the frame.
    """
    h, w = V1 - V0, U1 - U0
    mine = np.empty((h, w), np.bool_)
    n, su, sv, suu, suv, svv = 0, 0.0, 0.0, 0.0, 0.0, 0.0
    for y in range(h):
        for x in range(w):
            mine[y, x] = labels[V0 + y, U0 + x] == k
            if mine[y, x]:
                n += 1
                su += x
                sv += y
                suu += x * x
                suv += x * y
                svv += y * y
    cu, cv = su / n, sv / n
    core, near = _spread(mine, 1, False), _spread(mine, 2, True)
    stride = 2 if n > 400 else 1
    inner = np.empty(h * w)
    ring = np.empty(h * w)
    nc = nr = 0
    for y in range(0, h, stride):
        for x in range(0, w, stride):
            if core[y, x]:
                inner[nc] = img[V0 + y, U0 + x]
                nc += 1
            elif near[y, x] and labels[V0 + y, U0 + x] == 0:
                ring[nr] = img[V0 + y, U0 + x]
                nr += 1
    inside = np.median(inner[:nc]) if nc else np.nan
    outside = np.median(ring[:nr]) if nr else np.nan
    return cu + U0, cv + V0, suu / n - cu * cu, suv / n - cu * cv, svv / n - cv * cv, inside, outside


@numba.njit(cache=True)
def _select(img, labels, n, p):
    """The components that pass the limits ``p`` (see `detect_blobs`): rows of
    ``(label, V0, V1, U0, U1, area, cu, cv, a, b, angle, inside, outside)``."""
    min_area, max_area, include_border, margin, min_axis_ratio, fill_tolerance, min_contrast = p
    H, W = labels.shape
    stats = _component_boxes(labels, n)
    out = np.empty((n, 13))
    m = 0
    for k in range(1, n):
        u0, v0, w, h, area = stats[k]
        if not (min_area <= area <= max_area):
            continue
        if not include_border and (u0 == 0 or v0 == 0 or u0 + w >= W or v0 + h >= H):
            continue
        mg = int(margin)
        V0, V1, U0, U1 = max(v0 - mg, 0), min(v0 + h + mg, H), max(u0 - mg, 0), min(u0 + w + mg, W)
        cu, cv, cuu, cuv, cvv, inside, outside = _blob_stats(img, labels, k, V0, V1, U0, U1)
        if not np.isfinite(inside + outside):  # no core or no ring
            continue
        # The moments ellipse (a pixel's own extent adds 1/12), by the closed-form 2 x 2 eigenvalues.
        cuu += 1.0 / 12.0
        cvv += 1.0 / 12.0
        mean, half = 0.5 * (cuu + cvv), math.hypot(0.5 * (cuu - cvv), cuv)
        a, b = 2.0 * math.sqrt(mean + half), 2.0 * math.sqrt(max(mean - half, 1e-12))
        if b / a < min_axis_ratio or abs(area / (math.pi * a * b) - 1) > fill_tolerance:
            continue
        if abs(outside - inside) < min_contrast:
            continue
        out[m] = np.array([k, V0, V1, U0, U1, area, cu, cv, a, b, 0.5 * math.atan2(2.0 * cuv, cuu - cvv), inside,
                           outside], dtype=np.float64)
        m += 1
    return out[:m]


def detect_blobs(image, params: DetectParams = DetectParams()) -> list[Candidate]:
    native = np.asarray(image)
    img = native.astype(np.float32, copy=False)
    H, W = img.shape
    window = params.window or int(max(31, min(H, W) // 5)) | 1
    thr, spread = _local_threshold(native if native.dtype in (np.uint8, np.uint16) else img, window)
    spread_ok = cv2.compare(spread, float(params.min_contrast), cv2.CMP_GE)  # the same for both polarities
    polarities = ("dark", "bright") if params.polarity == "auto" else (params.polarity,)
    max_area = params.max_area if params.max_area is not None else float(H * W)
    limits = (float(params.min_area), float(max_area), bool(params.include_border), float(params.margin),
              float(params.min_axis_ratio), float(params.fill_tolerance), float(params.min_contrast))
    out = []
    for pol in polarities:
        # OpenCV's comparisons: one vectorised pass each, no temporaries (0/255 masks).
        mask = cv2.bitwise_and(cv2.compare(img, thr, cv2.CMP_LT if pol == "dark" else cv2.CMP_GT), spread_ok)
        n, labels = cv2.connectedComponents(mask, connectivity=8)
        for k, V0, V1, U0, U1, area, cu, cv, a, b, angle, inside, outside in _select(img, labels, n, limits):
            V0, V1, U0, U1 = int(V0), int(V1), int(U0), int(U1)
            out.append(Candidate(labels[V0:V1, U0:U1] == k, (V0, V1, U0, U1), area, np.array([cu, cv]),
                                 np.array([a, b]), angle, pol, inside, outside))
    out.sort(key=lambda c: (round(c.centroid[1]), c.centroid[0]))
    return out
