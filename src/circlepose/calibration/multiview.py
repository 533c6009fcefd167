"""Multi-view calibration from photographs of a planar circle grid, with bias-free dot centres.

Contract
--------
Input: grey images of a target (a `target.Target`: ids, centres, radii on
the plane z = 0), their size. Output: an `OpenCVCamera`, the RMS
reprojection error in pixels (OpenCV's definition: the square root of the
mean squared residual length), per-image RMS and target poses, and the
standard deviations of the intrinsics (and of the target's shape, when
fitted): the larger of the bundle adjustment's formal ones and the
jackknife over the images (`jackknife_std`), which sees the errors an
image's dots share (5-13x the formal figure on the rct photographs).

Method
------
Each image: the image stage (`ellipses.find_ellipses`, grey-level
refinement) and the grid's order (`grid.find_grid`). The centre of a
circle's image is not the image of its centre (perspective, then lens
distortion, move them apart: up to pixels for big oblique dots, opencv
issue 7312), so treating ellipse centres as projected centres, as
``findCirclesGrid`` + ``calibrateCamera`` do, biases the calibration. Here
Zhang's method with OpenCV's distortion model (``cv2.calibrateCamera``,
which does the homography initialisation and the bundle adjustment well)
runs on centres corrected by the bias the current camera predicts: for each
dot, the ellipse fitted to its projected rim (distortion included) against
its projected centre. Three passes converge (the correction changes by well
under 0.001 px on the last); the fixed point is the bundle adjustment of
the projected circles themselves.

The model can grow where the data ask: OpenCV's rational, thin-prism and
tilted-sensor terms (``distortion``), and the target's shape
(``target_shape``, `deformed`, `shaped_bundle`): the printed grid's skew and
the card's bow. On the rct webcam photographs the skew is 0.0048 (the
columns lean by 0.28 degrees) and the bow 0.47 and 0.66 mm at the middle
(over 229 mm); they take the RMS from 0.178 to 0.166 px (skew) and 0.150 px
(both), and fx from 542.5 to 528.3 px, which suggests that a flat-target
calibration of this card is 2.6% long. They are the card's, not noise: fitted on 8 of the
photographs, they lower the other photographs' RMS by 4-12% (skew) and
12-25% (both), in each of six splits (`benchmarks/bench_calibration.py`).
The tilted sensor takes the RMS to 0.154 px but moves the principal point
by 62 px, which these views cannot tell from the tilt. Each dot's position
(``target_shape=("dots",)``, `released_bundle`) takes it to 0.101 px, and
lowers the held-out photographs' RMS by 28-41%: the card is further from its
file than skew and bow. It moves the principal point by 20 px, and held
out, the moved one predicts better (by 2-10% in RMS, in each of 6 splits).

The images' tone curve (``gamma``, `ellipses.linear_image`) moves the
dots' edges, not their centres: a dark dot in a gamma-encoded image looks
smaller by about ``0.8 sigma`` of blur. ``gamma="fit"`` estimates it once
the camera is calibrated, from the target's known dot size: the exponent
at which the fitted ellipses are, in the median, as big as the calibrated
camera projects the dots (`fit_gamma`), and calibrates again in that
light. On the rct webcam photographs it comes out near 2, an sRGB
camera's, and `locate`'s distances there lose a 6.5% bias. It absorbs
whatever else makes the dots look smaller or bigger (printing, flare) too,
which is what a user of the poses wants corrected.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import math
import numbers
import os

import cv2
import numpy as np

from .._json import finite_or_none
from .._threads import thread_map
from ..camera import DIST_NAMES, OpenCVCamera
from ..detect import DetectParams
from ..ellipses import ImageError, find_ellipses, grey_canvas, read_image, save_picture
from ..forward import ellipse_center_shift, projected_ellipses
from ..grid import GridError, find_grid
from ..target import TargetError, as_target, grid_shape
from .dot_bundle import dot_bundle

__all__ = ["MultiViewCalibration", "TooFewImagesError", "aligned", "calibrate_images", "ellipse_centre_bias",
           "deformed", "fit_gamma", "grid_extent", "jackknife_std", "overlay_card", "released_bundle", "shaped_bundle"]

GRID_PARAMS = DetectParams(polarity="dark", fill_tolerance=0.3, min_contrast=8)
DISTORTION_TERMS = {"rational": cv2.CALIB_RATIONAL_MODEL, "thin_prism": cv2.CALIB_THIN_PRISM_MODEL,
                    "tilted": cv2.CALIB_TILTED_MODEL}
_INTRINSICS = ("fx", "fy", "cx", "cy", *DIST_NAMES)  # calibrateCameraExtended's stdDeviationsIntrinsics
_TERM_FLAG = [0] * 5 + [cv2.CALIB_RATIONAL_MODEL] * 3 + [cv2.CALIB_THIN_PRISM_MODEL] * 4 + [cv2.CALIB_TILTED_MODEL] * 2


class TooFewImagesError(ValueError):
    """Fewer than 3 images in which the whole grid was found; ``skipped``: image index -> why."""

    def __init__(self, n_used, skipped):
        self.n_used, self.skipped = n_used, dict(skipped)
        super().__init__(self.describe())

    def describe(self, names=None):
        """The message, each skipped image by its index or, given ``names`` (index -> name), by its name."""
        why = "; ".join(f"{names[i] if names else f'image {i}'}: {r}" for i, r in sorted(self.skipped.items()))
        return (f"calibration needs at least 3 images in which the whole grid is found, got {self.n_used}"
                + (f" (skipped: {why})" if why else ""))


@dataclass(frozen=True, eq=False)
class MultiViewCalibration:
    camera: OpenCVCamera
    rms_px: float
    per_image_rms_px: list
    poses: list  # per used image: {"image": i, "rvec": [...], "tvec": [...]}
    std: dict  # the larger of std_formal and std_jackknife
    used: list  # indices of the images used
    skipped: dict = field(default_factory=dict)  # image index -> why
    n_dots: int = 0
    image_points: list = field(default_factory=list)  # per used image: (M, 2) bias-corrected dot centres
    projected: list = field(default_factory=list)  # per used image: (M, 2) the calibrated camera's projections
    object_points: list = field(default_factory=list)  # per used image: (M, 3) their target points, as specified
    target_shape: dict | None = None  # when fitted: target_shear, target_warp_x, target_warp_y (`deformed`)
    std_formal: dict = field(default_factory=dict)  # the bundle adjustment's, for white noise on each dot
    std_jackknife: dict = field(default_factory=dict)  # over the images left out (`jackknife_std`; >= 5 images)
    target_points: np.ndarray | None = None  # with the dots fitted (`released_bundle`): (N, 3), the target's order
    warnings: list = field(default_factory=list)  # what the figures do not show (`_warnings`)

    def fitted_target(self, target):
        """``target`` with the fitted shape (`deformed`; the dots' normals left +z, within 0.5 degrees on a
        bowed card), for `locate` on the same card; ``target`` itself when no shape was fitted."""
        if not self.target_shape:
            return target
        if self.target_points is not None:
            if len(self.target_points) != len(target):
                raise ValueError(f"the fitted card has {len(self.target_points)} dots, the target {len(target)}")
            return dataclasses.replace(target, center=self.target_points.copy())
        shape = [self.target_shape.get(n, 0.0) for n in _SHAPE_NAMES]
        return dataclasses.replace(target, center=deformed(target.center, shape, grid_extent(target.center)))

    def to_dict(self):
        return {**self.camera.to_dict(), "rms_px": self.rms_px, "per_image_rms_px": self.per_image_rms_px,
                "poses": self.poses, "std": self.std, "std_formal": self.std_formal,
                "std_jackknife": self.std_jackknife, "images_used": self.used,
                "images_skipped": {str(k): v for k, v in self.skipped.items()}, "n_dots": self.n_dots,
                **(self.target_shape or {}), **({"warnings": self.warnings} if self.warnings else {})}


def _projector(K, dist, rvec, tvec):
    def project(X):
        return cv2.projectPoints(np.ascontiguousarray(X, dtype=np.float64), rvec, tvec, K, dist)[0].reshape(-1, 2)

    return project


def ellipse_centre_bias(K, dist, rvec, tvec, centres, radii, n=48):
    """`forward.ellipse_center_shift` through OpenCV's camera model and a target pose."""
    return ellipse_center_shift(_projector(K, dist, rvec, tvec), centres, radii, n)


def _dot_sizes(ellipses, centers):
    """The mean semi-axis of the fitted ellipse at each of ``centers`` (M, 2) (NaN where none is within 1 px)."""
    el = [e for e in ellipses if "center" in e]
    if not el:
        return np.full(len(centers), np.nan)
    c = np.array([e["center"] for e in el])
    d = np.linalg.norm(np.asarray(centers)[:, None] - c[None], axis=2)
    k = d.argmin(axis=1)
    return np.where(d[np.arange(len(k)), k] < 1.0, np.array([np.mean(e["semi_axes"]) for e in el])[k], np.nan)


def fit_gamma(images, centers, predicted, start=1.0, log=None, found=None, threads=1):
    """The tone curve's exponent at which the dots are as big as the camera predicts: ``(gamma, std, ellipses)``.

    ``centers``, ``predicted``: per image, the dots' measured centres (M, 2)
    and the mean semi-axes (M,) of their projected rims (the calibrated
    camera's); ``found``: the images' `find_ellipses` at ``start``, if the
    caller has them. The median size ratio, measured / predicted, is
    monotone in gamma; a secant search on log gamma finds where it is 1.
    ``std``: the scatter of the images' own median ratios, through the
    ratio's slope (each image alone gives 1.6 to 3.6 on the rct photographs:
    focus, poses and the rest of the image formation differ, so the dots'
    scatter alone, ten times smaller, would overstate the precision), and
    never below the median's own. ``ellipses``: the images' ellipses at that
    gamma. Raises ``ValueError`` when no gamma in [0.25, 6] makes the sizes agree. ``threads``: as
    `calibrate_images`'.
    """
    image_of = np.concatenate([np.full(len(p), k) for k, p in enumerate(predicted)])
    pred = np.concatenate(predicted)

    def excess(g, found=None):  # median relative size error, the per-dot ratios, the ellipses
        found = found or thread_map(lambda im: find_ellipses(im, params=GRID_PARAMS, gamma=g), images, threads)
        q = np.concatenate([_dot_sizes(el, c) for el, c in zip(found, centers)]) / pred
        return float(np.nanmedian(q)) - 1.0, q, found

    x0, (r0, q, found) = math.log(start), excess(start, found)
    x1 = x0 + 0.4 * (1 if r0 < 0 else -1)  # a dark dot grows with gamma (a bright one shrinks: the secant adapts)
    r1, q, found = excess(math.exp(x1))
    for _ in range(10):
        if log:
            log(f"  gamma {math.exp(x1):.3f}: dots {100 * r1:+.2f}% against their predicted size")
        if r1 == r0 or abs(x1 - x0) < 2e-3:
            break
        x0, x1, r0 = x1, min(max(x1 - r1 * (x1 - x0) / (r1 - r0), math.log(0.25)), math.log(6.0)), r1
        r1, q, found = excess(math.exp(x1))
    slope = (r1 - r0) / (math.exp(x1) - math.exp(x0)) if x1 != x0 else 0.0
    if abs(r1) > 2e-3 or slope == 0:
        raise ValueError(f"no tone curve (gamma in 0.25..6) makes the dots their known size ({100 * r1:+.1f}% off)")
    ok = np.isfinite(q)
    per_image = [np.median(q[ok & (image_of == k)]) for k in range(len(predicted)) if np.any(ok & (image_of == k))]
    spread = np.std(per_image, ddof=1) / math.sqrt(len(per_image)) if len(per_image) > 1 else 0.0
    return math.exp(x1), float(max(spread, 1.2533 * np.std(q[ok]) / math.sqrt(ok.sum())) / abs(slope)), found


def _arrays(images):
    """The images as arrays, paths read (`ellipses.read_image`): ``(list, {index: why unreadable})``, None
    in the list where a file could not be read."""
    out, unreadable = [], {}
    for i, img in enumerate(images):
        if isinstance(img, (str, os.PathLike)):
            try:
                img = read_image(img)
            except ImageError as e:
                unreadable[i], img = str(e), None
        out.append(img)
    return out, unreadable


def calibrate_images(images, target, passes: int = 3, handedness: str = "front", log=None,
                     gamma: float | str = 1.0, distortion=(), target_shape=(),
                     threads: int = 1) -> MultiViewCalibration:
    """Calibrate from images of a planar grid ``target`` (see the module's contract).

    ``gamma``: the images' tone curve (`ellipses.linear_image`), or ``"fit"``
    to estimate it from the dots' known size (`fit_gamma`); the camera
    carries it. ``distortion``: OpenCV's extra terms to fit besides ``k1, k2,
    p1, p2, k3``, any of `DISTORTION_TERMS` (``"rational"``: k4-k6,
    ``"thin_prism"``: s1-s4, ``"tilted"``: the sensor's tilt). ``target_shape``:
    also fit the printed grid's ``"shear"`` (skew) and ``"warp"`` (bow),
    `deformed`, `shaped_bundle`; the poses are then the deformed target's;
    or, alone, each dot's position (``"dots"``, `released_bundle`).
    ``threads``: how many images have their dots fitted at once (0: one per CPU core).
    ``images``: arrays, or image files' paths (one that cannot be read is skipped, as a frame without the
    grid is); ``target``: a `target.Target`, or a target file's dict or path.
    """
    if handedness not in ("front", "back"):
        raise ValueError(f"handedness must be 'front' or 'back', got {handedness!r}")
    if isinstance(passes, bool) or not isinstance(passes, int) or passes < 1:
        raise ValueError(f"passes must be an integer >= 1, got {passes!r}")
    # (Else every image was skipped for it, one by one.)
    if not (isinstance(gamma, str) and gamma == "fit" or isinstance(gamma, numbers.Real)
            and not isinstance(gamma, bool) and gamma > 0 and math.isfinite(gamma)):
        raise ValueError(f"gamma must be a finite number > 0 or 'fit', got {gamma!r}")
    # One term may come as a string, not as its letters.
    distortion = (distortion,) if isinstance(distortion, str) else tuple(distortion)
    target_shape = (target_shape,) if isinstance(target_shape, str) else tuple(target_shape)
    target = as_target(target)
    images, unreadable = _arrays(images)
    flags = 0
    for name in distortion:
        if name not in DISTORTION_TERMS:
            raise ValueError(f"unknown distortion terms {name!r} (expected any of {', '.join(DISTORTION_TERMS)})")
        flags |= DISTORTION_TERMS[name]
    for name in target_shape:
        if name not in (*TARGET_TERMS, "dots"):
            raise ValueError(f"unknown target shape terms {name!r} (expected any of {', '.join(TARGET_TERMS)}, dots)")
    if "dots" in target_shape and len(set(target_shape)) > 1:
        raise ValueError("the target's dots fitted one by one already hold its skew and bow: 'dots' goes alone")
    fitting = gamma == "fit"
    g0 = 1.0 if fitting else float(gamma)
    if np.ptp(target.center[:, 2]) > 0:
        raise ValueError("multi-view calibration needs a planar target (z = 0)")
    shapes = [None if img is None else np.shape(img)[:2][::-1] for img in images]
    size = next((s for s in shapes if s is not None), (0, 0))
    sized = [i for i, s in enumerate(shapes) if s == size]
    skipped = {i: unreadable[i] if i in unreadable else
               f"image is {shapes[i][0]} x {shapes[i][1]}, the first image {size[0]} x {size[1]}"
               for i in sorted(set(range(len(images))) - set(sized))}

    def ellipses(i):
        try:
            return find_ellipses(images[i], params=GRID_PARAMS, gamma=g0)
        except ImageError as e:  # (an empty or constant frame is skipped, like one without the grid)
            return str(e)

    found = dict(zip(sized, thread_map(ellipses, sized, threads)))
    skipped.update({i: f for i, f in found.items() if isinstance(f, str)})
    found = {i: f for i, f in found.items() if not isinstance(f, str)}
    # When the light is fitted, this first calibration only starts it: no jackknife of its deviations.
    cal, (K, dist, rvecs, tvecs, measured, objects, radii) = _calibrate(found, skipped, size, target, passes,
                                                                       handedness, log, g0, flags, tuple(target_shape),
                                                                       jackknife=not fitting)
    if not fitting:
        return cal
    sizes = [[np.mean(f.semi_axes) for f in projected_ellipses(_projector(K, dist, r, t), o, rr)[0]]
             for r, t, o, rr in zip(rvecs, tvecs, objects, radii)]
    g, g_std, refound = fit_gamma([images[i] for i in cal.used], measured, sizes, log=log,
                                  found=[found[i] for i in cal.used], threads=threads)
    # The light moves the centres a little too (it weighs the pixels differently): calibrate again in it,
    # from the ellipses the search ended on.
    if log:
        log(f"  calibrating again in that light (gamma {g:.3f} +- {g_std:.3f})")
    cal, _ = _calibrate(dict(zip(cal.used, refound)), cal.skipped, size, target, passes, handedness, log, g, flags,
                        tuple(target_shape))
    return dataclasses.replace(cal, std={**cal.std, "gamma": g_std})


def _fitted_terms(flags):
    """Indices into OpenCV's 14 distortion terms that the calibration ``flags`` fit."""
    return [k for k in range(14) if k < 5 or flags & _TERM_FLAG[k]]


def _bundle(objects, points, size, flags, guess=None):
    """OpenCV's calibration (Zhang's initialisation, then the bundle adjustment) of target points and their
    images: ``calibrateCameraExtended``'s results. A non-planar target needs a ``guess``, ``(K, dist)``."""
    K, d = (None, None) if guess is None else (guess[0].copy(), guess[1].copy())
    return cv2.calibrateCameraExtended([o.astype(np.float32) for o in objects], [q.astype(np.float32) for q in points],
                                       size, K, d, flags=flags | (0 if guess is None else cv2.CALIB_USE_INTRINSIC_GUESS))


TARGET_TERMS = ("shear", "warp")
_SHAPE_NAMES = ("target_shear", "target_warp_x", "target_warp_y")


def deformed(objects, shape, extent):
    """Target points of a printed grid with ``shape = (shear, warp_x, warp_y)``::

        x' = x + shear y                                   (the print's skew: columns lean by atan(shear))
        z' = warp_x (1 - xn^2) + warp_y (1 - yn^2)         (the card's bow, mrcal's calobject_warp)

    ``xn, yn`` the point's place across the grid in [-1, 1]; ``extent = (x_mid, y_mid, half_x, half_y)``.
    """
    out = np.array(objects, dtype=np.float64)
    shear, wx, wy = shape
    xm, ym, hx, hy = extent
    xn, yn = (out[:, 0] - xm) / hx, (out[:, 1] - ym) / hy
    out[:, 0] += shear * out[:, 1]
    out[:, 2] += wx * (1 - xn * xn) + wy * (1 - yn * yn)
    return out


def grid_extent(centers):
    """``(x_mid, y_mid, half_x, half_y)`` of a grid's points (`deformed`'s ``extent``)."""
    lo, hi = np.min(centers[:, :2], axis=0), np.max(centers[:, :2], axis=0)
    return (*(0.5 * (lo + hi)), *(0.5 * (hi - lo)))


def shaped_bundle(flat, points, size, flags, terms, extent, start=None):
    """The bundle adjustment (`_bundle`) with the target's shape ``terms`` (of `TARGET_TERMS`) fitted too:
    ``(shape, shape_std, results)``, ``results`` `_bundle`'s at that shape (with no terms: flat, no std)."""
    if not terms:
        return np.zeros(3), {}, _bundle(flat, points, size, flags)
    # A bowed target is not flat: OpenCV calibrates it only from a start, the flat one's.
    guess = _bundle(flat, points, size, flags)[1:3] if "warp" in terms else None
    return _fit_shape(flat, points, size, flags, terms, extent, start, guess)


def _shape_index(terms):
    """Which of ``(shear, warp_x, warp_y)`` the shape ``terms`` (of `TARGET_TERMS`) fit."""
    return [0] * ("shear" in terms) + [1, 2] * ("warp" in terms)


def _shape_steps(idx, extent):
    """The profile's widest difference steps: a shear of 1e-3, a bow of 1e-3 of the grid (target units)."""
    return np.array([1e-3, 1e-3 * extent[2], 1e-3 * extent[3]])[idx]


def _bundle_at(flat, points, size, flags, idx, x, extent, guess):
    """`_bundle` of the target deformed to the shape terms ``idx`` at ``x``."""
    shape = np.zeros(3)
    shape[idx] = x
    return _bundle([deformed(o, shape, extent) for o in flat], points, size, flags, guess)


def _profile(flat, points, size, flags, idx, extent, guess, results=None):
    """The profile ``S(x)``: the squared residuals' sum of the bundle adjustment at the shape terms ``idx``
    at ``x`` (`_bundle_at`); each one's result goes to ``results[tuple(x)]`` when given."""
    n = sum(len(q) for q in points)

    def S(x):
        r = _bundle_at(flat, points, size, flags, idx, x, extent, guess)
        if results is not None:
            results[tuple(x)] = r
        return r[0] ** 2 * n

    return S


def _profile_derivatives(S, x, h, fun, hessian=True):
    """Central differences of the profile ``S`` at ``x`` (``fun = S(x)``) with steps ``h``: ``(g, H)``, from
    ``2 m`` evaluations, and ``2 m (m - 1)`` more for ``H``'s off-diagonal terms (``hessian="diagonal"``: 0)."""
    m = len(x)
    E = np.diag(h)
    fp, fm = np.array([S(x + E[i]) for i in range(m)]), np.array([S(x - E[i]) for i in range(m)])
    g = (fp - fm) / (2 * h)
    H = np.diag((fp - 2 * fun + fm) / h**2)
    if hessian == "diagonal":
        return g, H
    for i in range(m):
        for j in range(i):
            H[i, j] = H[j, i] = (S(x + E[i] + E[j]) - S(x + E[i] - E[j]) - S(x - E[i] + E[j])
                                 + S(x - E[i] - E[j])) / (4 * h[i] * h[j])
    return g, H


def _fit_shape(objects, points, size, flags, terms, extent, start, guess):
    """The target's shape (`deformed`) that minimises the bundle adjustment's residuals: ``(shape, std,
    results)``, ``results`` the bundle adjustment's there.

    The skew of a printed grid (paper fed askew) is the one deformation in
    its plane that the camera cannot absorb (a different x and y scale is
    nearly fx / fy); out of it, a card bows. The minimum of the profile,
    calibrated at each shape, is the joint least-squares estimate; its
    curvature ``H`` (of ``S``, the squared residuals' sum) gives the
    covariance ``2 s^2 H^-1``, ``s^2`` the mean square per degree of freedom.
    The shape enters the residuals almost linearly, so ``S`` is nearly
    quadratic: Newton's method on central differences (from ``start``, the
    last pass's shape) converges in a few steps of ``2 k^2 + 1``
    calibrations for ``k`` terms, a third of what a simplex search takes.
    ``guess``: the flat target's ``(K, dist)``, which a bowed one needs (`_bundle`).
    """
    n = sum(len(q) for q in points)
    idx = _shape_index(terms)
    results = {}  # shape -> the bundle adjustment there: the one at the minimum is the answer's
    S = _profile(objects, points, size, flags, idx, extent, guess, results)
    h0 = _shape_steps(idx, extent)
    m = len(idx)
    dof = 2 * n - 6 * len(points) - 4 - len(_fitted_terms(flags)) - m
    x = np.zeros(m) if start is None else np.asarray(start, dtype=float)[idx]
    fun, h, std = S(x), h0, np.full(m, np.inf)
    for _ in range(10):
        g, H = _profile_derivatives(S, x, h, fun)
        if not np.all(np.linalg.eigvalsh(H) > 0):
            break
        cov = 2 * fun / dof * np.linalg.inv(H)
        std = np.sqrt(np.diag(cov))
        step = np.clip(-np.linalg.solve(H, g), -50 * h0, 50 * h0)  # at most a shear of 0.05, a 5% bow
        for _ in range(6):  # halve until it goes down
            f2 = S(x + step)
            if f2 < fun:
                break
            step /= 2
        else:
            break
        x, fun = x + step, f2
        # Differences over a few standard deviations, where S is quadratic (over wider ones its cubic
        # part shifts the gradient, and so the minimum, by a standard deviation on rendered views).
        h_next = np.clip(3 * std, 1e-4 * h0, h0)
        if np.all(np.abs(step) < 0.05 * std) and np.all(np.abs(np.log(h_next / h)) < 0.7):
            break
        h = h_next
    shape = np.zeros(3)
    shape[idx] = x
    std = {_SHAPE_NAMES[k]: finite_or_none(v) for k, v in zip(idx, std)}
    return shape, std, results[tuple(x)]


def released_bundle(rows, points, size, flags, grid, fixed, start=None):
    """The bundle adjustment with each dot's position fitted too: ``(card, objects, results, left_out)``,
    ``card`` (N, 3) the dots of ``grid`` (N, 3, the target file's) where they are, ``objects`` each view's
    dots on it (its ``rows`` of ``grid``), ``results`` `_bundle`'s layout: ``(rms, K, dist, rvecs, tvecs,
    std_intrinsics, std_poses, per_view_rms)``, ``left_out`` `dot_bundle.DotBundle`'s.

    `dot_bundle.dot_bundle` on every view, whichever dots it shows, from two
    starts, keeping the lower minimum: the flat card's calibration, and the
    release-object method's own (Zhang's homography camera, no distortion,
    each pose by solvePnP). Each alone lands, now and then, in a minimum
    that the other's beats by a few variances: the flat card's distortion,
    fitted to the card's bends, in 3 of 49 rendered sets of 5-11 views tilted
    0.2-0.5 rad. The gauge (the first dot, the dot ``fixed``, the last dot's
    z) is OpenCV's release-object method's, and on views that show every dot
    the two agree (`tests/calibration/test_dot_bundle.py`). What it gains on
    the rct photographs: the module's contract.

    ``start``: ``(K, dist, rvecs, tvecs, card)``, a solution for nearly the
    same points (the previous pass's, `_calibrate`), the one start then.
    """
    if start is not None:
        K, d, rvecs, tvecs, card = start
        fits = [dot_bundle(rows, points, K, d, rvecs, tvecs, card, _fitted_terms(flags), fixed)]
    else:
        objects = [grid[r] for r in rows]
        _, K, d, rvecs, tvecs, *_ = _bundle(objects, points, size, flags)
        K0 = cv2.initCameraMatrix2D([o.astype(np.float32) for o in objects], [p.astype(np.float32) for p in points],
                                    size)
        poses0 = [cv2.solvePnP(o, p, K0, None)[1:] for o, p in zip(objects, points)]
        fits = [dot_bundle(rows, points, *s, grid, _fitted_terms(flags), fixed)
                for s in ((K, d, rvecs, tvecs), (K0, np.zeros(5), *zip(*poses0)))]
    b = _converged(min((f for f in fits if f.converged), key=lambda f: f.rms_px, default=fits[0]))
    return b.card, [b.card[r] for r in rows], (b.rms_px, b.K, b.dist, b.rvecs, b.tvecs, b.std_intrinsics,
                                               b.std_poses, b.per_view_rms_px), b.left_out


def _converged(b):
    """`dot_bundle`'s result ``b``, or ``ValueError`` when it did not converge."""
    if not b.converged:
        raise ValueError(f"fitting each dot did not converge in {b.iterations} steps: these images hardly fix the "
                         "card and the camera together (all seen nearly head-on?)")
    return b


def _moved(card, grid):
    """How far the fitted dots ``card`` are from the file's ``grid``: the RMS distance, in target units."""
    return float(np.sqrt(np.mean(np.sum((card - grid) ** 2, axis=1))))


def _calibrate(found, skipped, size, target, passes, handedness, log, gamma, flags=0, shape_terms=(), jackknife=True):
    """The calibration from each image's ellipses (``found``: image index -> `find_ellipses`), and
    ``(K, dist, rvecs, tvecs, measured, objects, radii)`` per used image for what follows (``objects``
    `deformed` by the fitted shape, ``shape_terms`` of `TARGET_TERMS`). ``jackknife``: whether the
    deviations include `jackknife_std`'s."""
    try:
        rows, cols, asymmetric = grid_shape(target)
    except TargetError:
        raise ValueError("multi-view calibration needs a grid target (rows x cols, or OpenCV's asymmetric "
                         "grid)") from None
    order = np.lexsort((target.center[:, 0], target.center[:, 1]))  # row by row, x along columns
    obj_all = target.center[order].astype(np.float64)
    rad_all = target.radius[order].astype(np.float64)
    # Whether a dot marks the origin (the rct target's big one) is the target file's to say: in an image,
    # perspective can make the near dots twice the area of the others (a wide grid seen close).
    marked = bool(rad_all.max() > 1.5 * np.median(rad_all))
    skipped = dict(skipped)
    measured, objects, rows_used, radii, used = [], [], [], [], []
    for i, el in found.items():
        try:
            g = find_grid(el, rows, cols, (size[1], size[0]), handedness=handedness, min_fraction=0.9, marked=marked,
                          asymmetric=asymmetric)
        except GridError as e:
            skipped[i] = str(e)
            continue
        ok = g.index >= 0
        measured.append(g.centers[ok].astype(np.float64))
        objects.append(obj_all[ok])
        rows_used.append(np.flatnonzero(ok))
        radii.append(rad_all[ok])
        used.append(i)
        if log:
            log(f"  image {i}: {ok.sum()} dots")
    if len(used) < 3:
        raise TooFewImagesError(len(used), skipped)
    flat = objects
    extent = grid_extent(obj_all)
    points = [m.copy() for m in measured]
    shape = np.zeros(3)
    dots = shape_terms == ("dots",)
    card = None
    left_out = 0  # images of dots that one photograph alone shows: not in the fit, its RMS or the dots used
    for p in range(passes):
        if dots:  # (each pass after the first from the one before: the points move by hundredths of a pixel)
            warm = None if card is None else (K, dist, rvecs, tvecs, card)
            card, objects, (rms, K, dist, rvecs, tvecs, std_int, _, per_view), left_out = released_bundle(
                rows_used, points, size, flags, obj_all, cols - 1, warm)
            if log and left_out and p == 0:  # (MIN_VIEWS 2: an image each)
                log(f"  {left_out} dot{'s' if left_out > 1 else ''} seen in one photograph only: left where the "
                    "target file puts them, out of the fit")
            shape_std = {}
        else:
            shape, shape_std, (rms, K, dist, rvecs, tvecs, std_int, _, per_view) = shaped_bundle(
                flat, points, size, flags, shape_terms, extent, start=shape)
            objects = [deformed(o, shape, extent) for o in flat]
        if p == 0 and (spread := attitude_spread_deg(rvecs)) < MIN_ATTITUDE_SPREAD_DEG:  # (the first poses tell)
            raise ValueError(f"the photographs show the target at one attitude (its normal turns by {spread:.2g} "
                             "degrees across them): the focal lengths and principal point need views tilted "
                             f"differently, by {WEAK_ATTITUDE_SPREAD_DEG:g} degrees or more (the same photograph "
                             "twice, or a camera that only moved sideways?)")
        if log:
            detail = (f", dots moved {_moved(card, obj_all):.3f} RMS" if dots else
                      f", target shear {shape[0]:+.5f}, warp ({shape[1]:+.3f}, {shape[2]:+.3f})" if shape_terms else "")
            log(f"  pass {p + 1}: rms {rms:.4f} px, fx {K[0, 0]:.2f}, fy {K[1, 1]:.2f}, "
                f"c ({K[0, 2]:.2f}, {K[1, 2]:.2f})" + detail)
        if p == passes - 1:
            break
        points = [m + ellipse_centre_bias(K, dist, r, t, o, rr)
                  for m, r, t, o, rr in zip(measured, rvecs, tvecs, objects, radii)]
    projected = [cv2.projectPoints(o, r, t, K, dist)[0].reshape(-1, 2) for o, r, t in zip(objects, rvecs, tvecs)]
    # OpenCV returns 14 terms whatever it fitted: keep the shortest of its layouts that holds them.
    fitted = _fitted_terms(flags)
    dist_all, dist = dist, dist.ravel()[:max(5, *(k + 1 for k in fitted))]
    kept = [0, 1, 2, 3, *(k + 4 for k in fitted)]
    std_formal = {_INTRINSICS[k]: float(std_int.ravel()[k]) for k in kept}
    std_formal.update({k: math.inf if v is None else v for k, v in shape_std.items()})
    between = (jackknife_std(objects, points, size, flags, K, dist_all, kept,
                             (flat, shape_terms, extent, shape, shape_std) if shape_terms and not dots else None,
                             (rows_used, card, rvecs, tvecs, cols - 1) if dots else None)
               if jackknife and len(used) >= JACKKNIFE_MIN_IMAGES else {})
    std = {k: max(v, between.get(k, 0.0)) for k, v in std_formal.items()}
    # None where the images do not fix a parameter.
    std, std_formal, between = ({k: finite_or_none(v) for k, v in d.items()} for d in (std, std_formal, between))
    cam = OpenCVCamera(width=size[0], height=size[1], K=K, dist=dist, gamma=gamma)
    poses = [{"image": i, "rvec": r.ravel().tolist(), "tvec": t.ravel().tolist()}
             for i, r, t in zip(used, rvecs, tvecs)]
    cal = MultiViewCalibration(camera=cam, rms_px=float(rms), per_image_rms_px=per_view.ravel().tolist(), poses=poses,
                               std=std, std_formal=std_formal, std_jackknife=between, used=used, skipped=skipped,
                               n_dots=int(sum(len(m) for m in measured)) - left_out,
                               image_points=points, projected=projected, object_points=flat,
                               target_shape=({"target_dots_moved": _moved(card, obj_all)} if dots else
                                             {n: float(shape[_SHAPE_NAMES.index(n)]) for n in shape_std} or None),
                               target_points=None if card is None else card[np.argsort(order)],
                               warnings=_warnings(spread, len(used), bool(between) or not jackknife))
    return cal, (K, dist, rvecs, tvecs, measured, objects, radii)


def _warnings(spread_deg, n_images, spread_measured):
    """What a calibration's figures do not show: a weak spread of attitudes (its fit trades the focal length
    for the distortion terms along a valley that the formal deviations do not see), and deviations that are
    only the formal ones."""
    out = []
    if spread_deg < WEAK_ATTITUDE_SPREAD_DEG:
        out.append(f"the target's normal turns by only {spread_deg:.2g} degrees across the images: the focal "
                   f"lengths and principal point are poorly fixed, whatever their deviations say (views tilted "
                   f"{WEAK_ATTITUDE_SPREAD_DEG:g} degrees or more apart fix them)")
    if not spread_measured:
        out.append(f"with {n_images} images the deviations are the formal ones, for white noise on each dot, which "
                   f"understate real photographs' errors (5-13x on the rct set); {JACKKNIFE_MIN_IMAGES} images or "
                   "more give their spread over the images too")
    return out


JACKKNIFE_MIN_IMAGES = 5  # each calibration left with 4 images at least
# Views whose target normals all lie within this of each other do not fix the pinhole (Zhang's constraints from
# them coincide), though the distortion terms can still pull the fit to a minimum with a small formal deviation:
# three copies of one rendered view gave fx 241 +- 0.2 px for a true 620.
MIN_ATTITUDE_SPREAD_DEG = 2.0
# Below this the calibration goes on, said: rct photographs 1-3, whose normals turn by 6.7 degrees in their
# own fit (2.2 in all fifteen's), gave fx 1761 +- 141 px (formal), OpenCV's calibrateCamera 1512, for 542.
WEAK_ATTITUDE_SPREAD_DEG = 10.0


def attitude_spread_deg(rvecs) -> float:
    """The largest angle between the target's normals in any two views (``rvecs``: each view's Rodrigues
    vector), in degrees."""
    n = np.array([cv2.Rodrigues(np.asarray(r, dtype=float))[0][:, 2] for r in rvecs])
    return float(np.degrees(np.arccos(np.clip((n @ n.T).min(), -1.0, 1.0))))


def jackknife_std(objects, points, size, flags, K, dist, kept, shape_fit=None, dots=None):
    """The intrinsics' standard deviations from their spread over the calibrations that leave one image
    out (the jackknife, ``sqrt((n - 1) / n sum (theta_i - theta_mean)^2)``), from the full calibration, with
    the same target points, measured centres and target shape.

    The bundle adjustment's own (formal) deviations assume independent white
    noise on every dot. On real photographs the errors are shared within an
    image (the card's flatness, the light, the focus): on the rct set the
    spread over images is 5x the formal figure for the focal lengths and
    11-13x for the principal point. The jackknife sees that spread; with
    white noise alone the two agree to within what a few views allow
    (`tests/calibration/test_multiview.py`).

    ``shape_fit``: ``(flat, terms, extent, shape, shape_std)`` when the
    target's shape was fitted (`shaped_bundle`: its flat points, terms,
    extent, shape and formal deviations). Each calibration that leaves an
    image out then refits the shape too, by one Newton step of its profile
    from the full calibration's shape (the profile is nearly quadratic,
    `_fit_shape`): the gradient and the curvature's diagonal by central
    differences (``2 m + 1`` calibrations for ``m`` terms), its correlations
    the full profile's; the shape terms' deviations come too (on the rct set
    the skew's is 6x its formal one; two halves of the set differ by 3.5
    formal deviations). Without a positive curvature the shape stays fixed
    and its deviations are left out.

    ``dots``: ``(rows, card, rvecs, tvecs, fixed)`` when each dot was fitted
    (`released_bundle`): each calibration that leaves an image out refits the
    card too (`dot_bundle.dot_bundle`, from the full one's card and poses).
    """
    n = len(points)
    if shape_fit is not None:
        flat, terms, extent, shape, shape_std = shape_fit
        idx = _shape_index(terms)
        x, h0 = np.asarray(shape, dtype=float)[idx], _shape_steps(idx, extent)
        formal = np.array([shape_std.get(_SHAPE_NAMES[k]) or np.inf for k in idx])
        h = np.clip(3 * formal, 1e-4 * h0, h0)  # as `_fit_shape`'s last differences
        n_all = sum(len(q) for q in points)
        S_all = _profile(flat, points, size, flags, idx, extent, (K, dist))
        try:
            _, H = _profile_derivatives(S_all, x, h, S_all(x))
        except cv2.error:
            H = np.zeros((len(idx), len(idx)))
        if not np.all(np.linalg.eigvalsh(H) > 0):
            objects, shape_fit, idx = [deformed(o, shape, extent) for o in flat], None, []
    else:
        idx = []
    names = [_INTRINSICS[k] for k in kept] + [_SHAPE_NAMES[k] for k in idx]
    est = np.empty((n, len(names)))
    for j in range(n):
        rest = [i for i in range(n) if i != j]
        pts = [points[i] for i in rest]
        try:
            if dots is not None:
                rows, card, rvecs, tvecs, fixed = dots
                b = _converged(dot_bundle([rows[i] for i in rest], pts, K, dist, [rvecs[i] for i in rest],
                                          [tvecs[i] for i in rest], card, _fitted_terms(flags), fixed))
                Kj, dj, xj = b.K, b.dist, np.zeros(0)
            elif shape_fit is None:
                _, Kj, dj, *_ = _bundle([objects[i] for i in rest], pts, size, flags, guess=(K, dist))
                xj = np.zeros(0)
            else:
                fl, n_rest = [flat[i] for i in rest], sum(len(q) for q in pts)
                S = _profile(fl, pts, size, flags, idx, extent, (K, dist))
                g, Hj = _profile_derivatives(S, x, h, S(x), hessian="diagonal")
                if not np.all(np.diag(Hj) > 0):
                    Hj = H * (n_rest / n_all)
                d = np.sqrt(np.diag(Hj) / np.diag(H))
                xj = x - np.linalg.solve(H * np.outer(d, d), g)
                _, Kj, dj, *_ = _bundle_at(fl, pts, size, flags, idx, xj, extent, (K, dist))
        except (cv2.error, ValueError):  # without this image the views do not fix the camera: not even a spread
            return {k: math.inf for k in names}
        est[j] = np.concatenate([np.concatenate([[Kj[0, 0], Kj[1, 1], Kj[0, 2], Kj[1, 2]], dj.ravel()])[kept], xj])
    spread = np.sqrt((n - 1) / n * np.sum((est - est.mean(axis=0)) ** 2, axis=0))
    return {k: float(v) for k, v in zip(names, spread)}


def overlay_calibration(image, points, projected, path, gain=50.0, labels=None) -> None:
    """Draw one calibration image's dots: measured centres (green), the calibrated projections (red),
    and their residuals magnified ``gain`` times (yellow), so a pattern in them shows; ``labels`` (the dots'
    ids), if given, beside them."""
    canvas = grey_canvas(image)
    S = 16  # subpixel drawing: coordinates in 1/16 px
    for k, (p, q) in enumerate(zip(np.asarray(points), np.asarray(projected))):
        if labels is not None:
            cv2.putText(canvas, str(labels[k]), (int(p[0]) + 4, int(p[1]) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                        (255, 255, 0), 1, cv2.LINE_AA)
        a = tuple(int(round(x * S)) for x in p)
        b = tuple(int(round(x * S)) for x in p + gain * (p - q))
        cv2.line(canvas, a, b, (0, 220, 255), 1, cv2.LINE_AA, 4)
        cv2.circle(canvas, tuple(int(round(x * S)) for x in q), 3 * S, (0, 0, 255), 1, cv2.LINE_AA, 4)
        cv2.drawMarker(canvas, tuple(int(round(x)) for x in p), (0, 200, 0), cv2.MARKER_CROSS, 5, 1)
    cv2.putText(canvas, f"residuals x{gain:g}", (8, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 220, 255), 1, cv2.LINE_AA)
    save_picture(canvas, path)


def aligned(points, reference):
    """``points`` (N, 3) moved by the similarity (rotation, translation, scale) that takes them nearest
    ``reference`` (N, 3) in least squares (Umeyama 1991): a card fitted in a gauge of its own, made
    comparable with the file's or the truth's."""
    a0, b0 = points - points.mean(axis=0), reference - reference.mean(axis=0)
    U, S, Vt = np.linalg.svd(b0.T @ a0)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])  # a rotation, not a reflection
    return np.trace(np.diag(S) @ D) / np.sum(a0 * a0) * a0 @ (U @ D @ Vt).T + reference.mean(axis=0)


def overlay_card(card, grid, path, size=640) -> None:
    """Draw how a fitted card (`released_bundle`'s ``card``, N x 3) departs from the file's ``grid`` (N x 3,
    planar) once `aligned` to it: each dot at its file place, an arrow to where it is in the card's plane
    (magnified so that the longest is a third of the dots' spacing) and its depth off the plane as the
    dot's colour (blue below, red above); written to ``path`` (raises OSError when it cannot)."""
    moved = aligned(card, grid) - grid
    lo, hi = grid[:, :2].min(axis=0), grid[:, :2].max(axis=0)
    margin, scale = 50, (size - 100) / max(float(np.max(hi - lo)), 1e-12)
    h = int(round((hi - lo)[1] * scale)) + 2 * margin + 30
    canvas = np.full((h, size, 3), 255, np.uint8)
    pitch = np.median(np.sort(np.linalg.norm(grid[:, None, :2] - grid[None, :, :2], axis=2), axis=1)[:, 1])
    shift = np.linalg.norm(moved[:, :2], axis=1)
    gain = pitch / 3 / max(float(shift.max()), 1e-12)
    depth = max(float(np.abs(moved[:, 2]).max()), 1e-12)
    S = 16  # subpixel drawing: coordinates in 1/16 px
    for g, m in zip(grid, moved):
        at = (g[:2] - lo) * scale + margin
        t = m[2] / depth  # -1 (blue) .. 1 (red), BGR
        colour = (int(255 * min(1, 1 - t)), int(255 * (1 - abs(t))), int(255 * min(1, 1 + t)))
        cv2.circle(canvas, tuple(int(round(x * S)) for x in at), int(0.15 * pitch * scale * S), colour, -1,
                   cv2.LINE_AA, 4)
        cv2.arrowedLine(canvas, tuple(int(round(x * S)) for x in at),
                        tuple(int(round(x * S)) for x in at + gain * m[:2] * scale), (0, 0, 0), 1, cv2.LINE_AA, 4,
                        0.2)
    cv2.putText(canvas, f"in-plane x{gain:.3g} (longest {shift.max():.3g}); depth -{depth:.3g} (blue) .. "
                f"+{depth:.3g} (red), target units, after the best similarity", (8, h - 12),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    save_picture(canvas, path)
