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

import cv2
import numpy as np

__all__ = ["Candidate", "DetectParams", "detect_blobs"]


@dataclass(frozen=True)
class DetectParams:
    polarity: str = "auto"  # "dark" (dark blobs on light), "bright", or "auto" (both)
    min_area: float = 12.0  # pixels
    max_area: float = 40000.0
    min_axis_ratio: float = 0.15  # minor / major of the moments ellipse
    fill_tolerance: float = 0.12  # |area / (pi a b) - 1|
    min_contrast: float = 12.0  # grey levels between inside and the ring around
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
    4x coarser image (max/min pooling keeps them envelopes) and brought back
    by linear interpolation: 20x cheaper than at full resolution.
    """
    H, W = img.shape
    f = 4
    pool = np.ones((f, f), np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (max(3, window // f) | 1,) * 2)
    hi = cv2.dilate(np.ascontiguousarray(cv2.dilate(img, pool)[::f, ::f]), k)
    lo = cv2.erode(np.ascontiguousarray(cv2.erode(img, pool)[::f, ::f]), k)
    # Smooth the envelopes so the threshold does not follow single blobs.
    s = max(window / (4 * f), 1.0)
    hi = cv2.resize(cv2.GaussianBlur(hi, (0, 0), s), (W, H), interpolation=cv2.INTER_LINEAR)
    lo = cv2.resize(cv2.GaussianBlur(lo, (0, 0), s), (W, H), interpolation=cv2.INTER_LINEAR)
    return 0.5 * (hi + lo), hi - lo


def detect_blobs(image, params: DetectParams = DetectParams()) -> list[Candidate]:
    img = np.asarray(image, dtype=np.float32)
    H, W = img.shape
    window = params.window or int(max(31, min(H, W) // 5)) | 1
    thr, spread = _local_threshold(img, window)
    polarities = ("dark", "bright") if params.polarity == "auto" else (params.polarity,)
    out = []
    for pol in polarities:
        mask = ((img < thr) if pol == "dark" else (img > thr)) & (spread >= params.min_contrast)
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
        for k in range(1, n):
            u0, v0, w, h, area = stats[k]
            if not (params.min_area <= area <= params.max_area):
                continue
            if not params.include_border and (u0 == 0 or v0 == 0 or u0 + w >= W or v0 + h >= H):
                continue
            m = params.margin
            V0, V1, U0, U1 = max(v0 - m, 0), min(v0 + h + m, H), max(u0 - m, 0), min(u0 + w + m, W)
            lab = labels[V0:V1, U0:U1] == k
            vv, uu = np.nonzero(lab)
            cu, cv = uu.mean(), vv.mean()
            cov = np.cov(np.stack([uu - cu, vv - cv]), bias=True) + np.eye(2) / 12.0  # pixel extent
            ev, evec = np.linalg.eigh(cov)
            a, b = 2 * np.sqrt(ev[1]), 2 * np.sqrt(max(ev[0], 1e-12))
            angle = float(np.arctan2(evec[1, 1], evec[0, 1]))
            if b / a < params.min_axis_ratio or abs(area / (np.pi * a * b) - 1) > params.fill_tolerance:
                continue
            roi_img = img[V0:V1, U0:U1]
            ring = cv2.dilate(lab.astype(np.uint8), np.ones((5, 5), np.uint8), iterations=1).astype(bool) & ~lab
            ring &= labels[V0:V1, U0:U1] == 0
            core = cv2.erode(lab.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            if not ring.any() or not core.any():
                continue
            inside, outside = float(np.median(roi_img[core])), float(np.median(roi_img[ring]))
            if abs(outside - inside) < params.min_contrast:
                continue
            out.append(Candidate(lab, (V0, V1, U0, U1), float(area), np.array([cu + U0, cv + V0]), np.array([a, b]),
                                 angle, pol, inside, outside))
    out.sort(key=lambda c: (round(c.centroid[1]), c.centroid[0]))
    return out
