"""The image stage: from a grey-level image to fitted ellipses (DESIGN.md, `circlepose ellipses`).

In the seed's order (its Section V-B-1): candidate blobs (`detect`),
subpixel edge points (`edges`), pixels to the undistorted image plane when
a camera is given (`camera`), ellipse fitting (`fit`), with the blur and
curvature bias of the edge points removed once a first fit gives the
curvature. One failed fit never stops the others; an image with no circles
gives an empty list.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import os
import threading

import numba
import numpy as np

from .detect import DetectParams, detect_blobs
from .edges import (BAND, CORRELATION_PX, MIN_FRACTION, SIGMA_GRAD, blur_from_widths, blur_on_curve, curvature_shift,
                    disc_shift, gaussian_kernels, gradient_edge_core, gradient_edges, gradient_roi,
                    image_blur, image_gradient, moment_arc_correction, moment_edges, normal_and_curvature,
                    shift_out, unique_pixels)
from .conics import ellipse_params_to_conic, ellipse_to_conic, node_count, transform_conic
from ._json import finite_or_none
from ._csv import table
from ._threads import thread_count, thread_map
from .camera import ideal_pixels
from .camera_file import as_camera
from .detector_fit import SPACING, detector_fit
from .fit import (MIN_POINTS, _sandwich, algebraic_start, canonical, correlated_covariance, covariance, ellipse_move,
                  fit_core, fit_ellipse, fit_ok)
from .refine import (BAND_SIGMAS, CLIPPED_EDGE, EXTRAPOLATED, NEIGHBOUR_SIGMAS, NO_START, NOT_CONVERGED, clip_levels,
                     grey_fit_ideal, grey_fit_image, refine_grey)

__all__ = ["ImageError", "as_grey_image", "draw_ellipse", "find_ellipses", "grey_canvas", "linear_image", "overlay",
           "read_image", "save_picture"]


class ImageError(ValueError):
    pass


def as_grey_image(image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype.kind not in "uif" or a.dtype == np.bool_:
        raise ImageError(f"image must be numeric, got dtype {a.dtype}")
    if a.ndim != 2:
        # (Which channels make the grey is the caller's to say: OpenCV's BGR and others' RGB weigh them apart.)
        hint = (" (a colour image: convert it first, e.g. cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))"
                if a.ndim == 3 and a.shape[2] in (3, 4) else "")
        raise ImageError(f"image must be 2-D (grey levels), got shape {a.shape}{hint}")
    if a.size == 0:
        raise ImageError("image is empty")
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float32: inf, refused just below
        f = a.astype(np.float32)
    if a.dtype.kind == "f" and not np.isfinite(f).all():  # integers always are
        raise ImageError("image has non-finite values (or beyond float32's range)")
    if a.max() == a.min():
        raise ImageError("image is constant: nothing to detect")
    return f


def linear_image(img, gamma, clip):
    """Stored grey levels to light, ``top (img / top) ** gamma`` (``clip = (black, top)``, `refine.clip_levels`:
    where the camera clips).

    The blurred-step model of the edges and the grey-level fit holds for
    light, not for gamma-encoded levels: a dark dot's edge in an sRGB image
    sits about ``0.8 sigma`` inside its true edge (the encoded half-level is
    a quarter of the light's range), so its ellipse comes out small.
    """
    if gamma == 1.0:
        return img
    if not (gamma > 0 and math.isfinite(gamma)):
        raise ImageError(f"gamma must be a positive number, got {gamma!r}")
    black, top = clip
    if not math.isfinite(top):  # a float image: levels in [0, 1]
        if img.min() < 0 or img.max() > 1:
            raise ImageError("a float image with a gamma other than 1 must hold levels in [0, 1]")
        top = 1.0
    elif black < 0:  # (an integer image's black is 0 unless it goes below: `refine.clip_levels`)
        raise ImageError("an image with levels below 0 has no tone curve to decode: give gamma 1")
    return (top * (img / top) ** gamma).astype(np.float32)


_QUIET_LOCK = threading.Lock()
_quiet = {"readers": 0, "level": None}  # `_opencv_quiet`'s: how many read now, and OpenCV's level before the first


@contextlib.contextmanager
def _opencv_quiet():
    """OpenCV's logging silenced while images are read, in any number of threads at once, and put back after
    the last (each reader saving and restoring the level itself could leave it silenced)."""
    import cv2

    with _QUIET_LOCK:
        if _quiet["readers"] == 0:
            _quiet["level"] = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        _quiet["readers"] += 1
    try:
        yield
    finally:
        with _QUIET_LOCK:
            _quiet["readers"] -= 1
            if _quiet["readers"] == 0:
                cv2.utils.logging.setLogLevel(_quiet["level"])


def read_image(path) -> np.ndarray:
    """Read an image file as grey levels (colour is converted); raises `ImageError`."""
    import cv2

    if not os.path.isfile(path):
        raise ImageError(f"cannot read image {path}: " + ("not a file" if os.path.exists(path) else "no such file"))
    with _opencv_quiet():  # (its decoders' complaints on stderr: the error below says it once, in one line)
        img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ImageError(f"cannot read image {path}: not an image file or corrupt")
        try:
            pages = cv2.imcount(os.fspath(path))
        except cv2.error:
            pages = 1
    if pages > 1:  # (imread gives the first page alone, and a stack's other frames would be left out unsaid)
        raise ImageError(f"image {path} has {pages} pages: give one page a file (e.g. cv2.imreadmulti, then "
                         "cv2.imwrite each)")
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    return img


def _std_or_none(variances):
    """Standard deviations for JSON: None where the covariance is singular (never NaN)."""
    return [math.sqrt(v) if math.isfinite(v) and v >= 0 else None for v in map(float, variances)]


def _image_plane_fit(img, camera, px, py, q_px, seed, end, cand, blur_px, sigma, refine, correct, clip, others,
                     correlation_px):
    """The conic on the image plane, in the seed's order: undistort, then fit (`_ideal_chain`), from the edge
    points ``(px, py)``, their own fit ``q_px`` in pixels (not the grey-level fit's: `edges.disc_shift`
    wants the points' curve), the grey-level fit's start there, ``seed`` (NaN: none), and its end, ``end``
    (8 parameters; NaN: none).

    The fit happens in "ideal pixels", ``H_px_from_image`` applied to the
    undistorted image plane, where the image of a circle is an exact ellipse
    and the pixel-sized noise and blur of the grey-level model still hold;
    ``H^-1`` carries the result to the image plane.
    """
    status, n, q, cov, grey_status = _ideal_chain(img, camera.ideal_map, px, py, q_px, seed, end, cand.inside_level,
                                                  cand.outside_level, blur_px, sigma, refine == "grey", correct,
                                                  *clip, others, correlation_px)
    if status:
        return {"error_image": f"need at least {MIN_POINTS} points, got {n}" if status == 1 else "the fit diverged"}
    warning = GREY_WARNINGS.get(grey_status)
    return {**_ideal_record(q, cov), **({"warning": warning} if warning else {})}


def _ideal_record(q, cov):
    """A record's ``ellipse_ideal`` (and the place of its ``conic_image``, `_image_conics`') from the ellipse
    ``q`` in ideal pixels and its covariance."""
    return {"conic_image": None,
            "ellipse_ideal": {"center": q[:2].tolist(), "semi_axes": q[2:4].tolist(), "angle_deg": math.degrees(q[4]),
                              "cov": np.where(np.isfinite(cov), cov, -1.0).tolist()}}


SEED_SAMPLES = 24  # points of an ellipse in pixels that `_ideal_seed` undistorts


@numba.njit(cache=True, nogil=True)
def _ideal_chain(light, m, px, py, q_px, seed, end, inside, outside, blur_px, sigma, grey, correct, lo, hi, others,
                 correlation_px):
    """`_image_plane_fit`'s arithmetic, compiled (as numpy calls it cost twice the fits).

    With ``grey`` and the grey-level fit's start in pixels (``seed``), `refine.grey_fit_ideal` fits the band
    round that start carried to ideal pixels (`_ideal_seed`; the same blur sets its width), starting where
    the fit in pixels ended (``end``; NaN where it failed: then from the start, its levels and blur), so
    that where the distortion vanishes it ends where the fit in pixels did (within the fits' stopping
    tolerance, 1/20 std). Its fallback, and the result without it: the edge
    points (corrected by the pixel chain where its edge fit was the result; else, with ``correct``,
    `edges.curvature_shift` with ``sigma`` and a refit in pixels), through the camera's ``m``
    (`camera.ideal_pixels`; those where it fails left out), `fit.fit_core` from ``q_px``, then (``grey``
    with no ``seed``) `refine.grey_fit_ideal` from it, or the edge fit's covariance with the points'
    correlation. Returns ``(status, n, q, cov, grey_status)``: ``status`` 0, or 1 (``n`` points, too
    few) or 2 (the edge fit diverged); ``grey_status`` the grey-level fit's (`refine._REASONS`).
    """
    grey_status = 0
    seeded = grey and np.all(np.isfinite(seed))
    if seeded:
        q5 = _ideal_seed(m, seed)
        grey_status = NO_START
        if fit_ok(q5):
            g, g_cov, _, grey_status = grey_fit_ideal(light, m, q5, seed, inside, outside, blur_px, BAND_SIGMAS, lo,
                                                      hi, others, end)
            if grey_status == 0:
                return 0, px.shape[0], g[:5].copy(), g_cov, 0
    if correct and math.isfinite(sigma) and fit_ok(q_px):
        px, py = px.copy(), py.copy()
        curvature_shift(px, py, q_px, sigma)
        q_px, _, _, _ = fit_core(px, py, q_px, False, 50, 0.0)
        if not fit_ok(q_px):
            return 2, px.shape[0], q_px, np.full((5, 5), np.nan), 0
    x, y = ideal_pixels(m, px, py)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if x.shape[0] < MIN_POINTS:
        return 1, x.shape[0], q_px, np.full((5, 5), np.nan), 0
    q, cov, d, w = fit_core(x, y, q_px, False, 50, 0.0)  # (all arguments: an omitted one compiles it again)
    if not fit_ok(q):
        return 2, x.shape[0], q, cov, 0
    if grey and not seeded:
        g, g_cov, _, grey_status = grey_fit_ideal(light, m, q, q_px, inside, outside, blur_px, BAND_SIGMAS, lo, hi,
                                                  others, np.empty(0))
        if grey_status == 0:
            return 0, x.shape[0], g[:5].copy(), g_cov, 0
    if correlation_px > 0:  # (at the final ellipse: `fit_core`'s own is at its last step's start)
        cov = correlated_covariance(x, y, q, d, w, correlation_px)
    return 0, x.shape[0], q, cov, grey_status


@numba.njit(cache=True, nogil=True)
def _ideal_seed(m, q):
    """The ellipse ``q`` in pixels carried to ideal pixels: the ellipse through `SEED_SAMPLES` of its points
    undistorted (`camera.ideal_pixels`; NaN where one's undistortion fails). The image of an ellipse is an
    ellipse only to second order in its size; it is a start, and where the grey-level fit's band lies.

    The algebraic fit (`fit.algebraic_start`), not the orthogonal-distance one, which it is within 1.4e-4
    px of on an rct photograph's dots through their camera (median 1e-6), at 1/5 of the cost (2 us, not 11).
    """
    t = np.arange(SEED_SAMPLES) * (2.0 * math.pi / SEED_SAMPLES)
    ct, st = math.cos(q[4]), math.sin(q[4])
    cu, su = q[2] * np.cos(t), q[3] * np.sin(t)
    x, y = ideal_pixels(m, q[0] + cu * ct - su * st, q[1] + cu * st + su * ct)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        return np.full(5, np.nan)
    return algebraic_start(x, y)


def find_ellipses(image, camera=None, polarity: str = "auto", params: DetectParams | None = None,
                  correct_bias: bool = True, refine: str = "grey", edges: str = "gradient",
                  gamma: float | None = None, threads: int = 1) -> list[dict]:
    """Detect and fit the ellipses of circular features in a grey-level image.

    Returns a list of dicts: ``center`` (u, v), ``semi_axes`` (a >= b),
    ``angle_deg``, ``conic_px``, ``edge_points``, ``fit_rms_px`` (the edge
    points' RMS distance to the edge fit), ``grey_rms`` (grey levels, when refined),
    ``center_std_px`` (from the final fit's covariance: the grey-level fit's
    sandwich, or the edge fit's with its points' correlation, `fit.correlated_covariance`;
    ``edges="moment"`` takes its points as independent, which on rendered
    frames is 0.8-2.6x off: no model gives its errors' correlation, and the
    residuals' own (tried) are 3-5x optimistic on dots 10 px across),
    ``polarity``, ``contrast``, ``blur_px`` (the edge's total blur, optics
    and pixel), and with a
    camera ``conic_image`` (fitted to the undistorted image-plane points)
    and ``ellipse_ideal``, the same ellipse in the camera's ideal pixels
    (``H_px_from_image`` of the image plane) with ``cov``, the covariance of
    ``(xc, yc, a, b, angle_rad)`` (-1 where it is unknown; a camera without
    distortion has ideal pixels that are the pixels, and the pixel fit's);
    a candidate whose fit failed has ``error`` instead of the geometry, and
    one whose grey-level and edge fits disagree beyond their errors
    (`_fits_apart`), or whose grey levels misfit the model (`MISFIT_RMS`),
    or whose grey-level fit did not converge or put the edge where the
    camera clipped (the edge fit is then given),
    has a ``warning``: the edge is not the model's blurred step.

    ``camera``: a camera, or a camera file's dict or path (`camera_file.as_camera`). ``params``: the blob
    detection's limits (`detect.DetectParams`), into which ``polarity``, unless "auto", goes.

    A float image whose levels lie in [0, 1] is taken as such (the
    detection's ``min_contrast`` is in levels of 255).

    ``gamma``: the image's tone curve (`linear_image`; default: the camera's,
    else 1, linear). Blobs are detected on the stored levels and fitted on
    the light; ``contrast`` is then in light units.

    ``threads``: how many threads fit the blobs (0: one per CPU core); the
    records are the same whatever the number. ``image`` may also be an image file's path (`read_image`).
    """
    stored = read_image(image) if isinstance(image, (str, os.PathLike)) else np.asarray(image)
    if stored.ndim == 3 and stored.shape[2] == 1:  # (one channel, as OpenCV's and others' pipelines hand it on)
        stored = stored[..., 0]
    img = as_grey_image(stored)
    camera = None if camera is None else as_camera(camera)
    if camera is not None and img.shape != (camera.height, camera.width):
        # (The calibration holds for its own frame: a crop or a resize moves the principal point and scale.)
        raise ImageError(f"image is {img.shape[1]} x {img.shape[0]} but the camera is {camera.width} x "
                         f"{camera.height}: a cropped or resized image needs its own camera")
    # Where an integer image clips (the grey-level fit treats its black and top as "at most" and "at least"):
    # known before the conversion to floats.
    clip = clip_levels(stored)
    if refine not in ("grey", "none") or edges not in ("gradient", "moment"):
        raise ValueError(f"refine must be 'grey' or 'none' and edges 'gradient' or 'moment', got {refine!r}, {edges!r}")
    if params is None:
        params = DetectParams(polarity=polarity)
    elif polarity != "auto":  # (the call's polarity was ignored for the params')
        if params.polarity not in ("auto", polarity):
            raise ValueError(f"polarity {polarity!r} and params.polarity {params.polarity!r} disagree")
        params = dataclasses.replace(params, polarity=polarity)
    if stored.dtype.kind == "f" and img.min() >= 0 and img.max() <= 1:
        # Levels in [0, 1] (scikit-image's convention for floats): the contrast limit is in 8-bit levels.
        params = dataclasses.replace(params, min_contrast=params.min_contrast / 255)
    if gamma is None:
        gamma = camera.gamma if camera is not None else 1.0
    light = linear_image(img, gamma, clip)
    thread_count(threads)  # (refused before the work)
    cands = detect_blobs(stored if stored.dtype in (np.uint8, np.uint16) else img, params)

    def one(cand_others):
        cand, others = cand_others
        if light is not img:
            inside, outside = linear_image(np.array([cand.inside_level, cand.outside_level]), gamma, clip)
            cand = dataclasses.replace(cand, inside_level=float(inside), outside_level=float(outside))
        try:
            return _one_candidate(light, cand, camera, correct_bias, refine, edges, clip, others)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:  # one bad blob never stops the rest
            return {"polarity": cand.polarity, "contrast": cand.contrast, "edge_points": 0,
                    "error": f"fit failed: {e}"}

    # (Only the grey-level fit needs the neighbours.)
    out = thread_map(one, zip(cands, _neighbours(cands) if refine == "grey" else [np.zeros((0, 5))] * len(cands)),
                     threads)
    if camera is not None:
        _image_conics(out, camera)
    return out


def _image_conics(out, camera):
    """Each record's ``conic_image``, its ``ellipse_ideal`` on the image plane: all in one batch, since
    the numpy calls for one conic cost 70 us, a third of the camera's share of the image stage."""
    recs = [r for r in out if "ellipse_ideal" in r]
    if recs:
        e = [r["ellipse_ideal"] for r in recs]
        conics = transform_conic(ellipse_to_conic([x["center"] for x in e], [x["semi_axes"] for x in e],
                                                  [x["angle_deg"] for x in e]), np.linalg.inv(camera.H_px_from_image))
        for r, c in zip(recs, conics.tolist()):
            r["conic_image"] = c


NEIGHBOUR_GAP_PX = 20.0  # the least gap (between moments ellipses) at which blobs keep out of each other's fit


def _neighbours(cands):
    """For each candidate, the moments ellipses (m, 5) of the others near it and not round it: the grey-level
    fit leaves their light out (`refine.refine_grey`, which keeps those its band reaches).
    A dense grid's dots (gaps under the band's width) otherwise pull each other's edges: on 9 px dots 4 px
    apart the semi-axes came out 0.06 px short.

    Near: a gap (centres less major semi-axes) under `NEIGHBOUR_GAP_PX` or under the band and a neighbour's
    light (`refine.BAND_SIGMAS` + `refine.NEIGHBOUR_SIGMAS` blur sigmas, 1 px) at a blur of the blob's minor
    semi-axis: the blur is not measured yet, and a blurrier dot has no core left. (With 20 px alone, dots
    40 px across 20 px apart at blur 3.5 px came out 0.011 px off, 0.003 with all; at blur 5, 0.23 px.)"""
    if not cands:
        return []
    q = np.array([c.ellipse for c in cands])
    flat, ends = _near(q, *_pairs_to_test(q))
    return [flat[i:j] for i, j in zip([0, *ends[:-1].tolist()], ends.tolist())]


ALL_PAIRS_UP_TO = 1000  # blobs; beyond, `_pairs_to_test` asks a KD-tree (the two cost alike there: 6.4, 7.4 ms)


def _pairs_to_test(q):
    """The pairs ``(I, J)`` of the moments ellipses ``q`` (n, 5) that may be near (`_near`), sorted by ``I``
    then ``J``: all of them for a few blobs; for many, those within the reach of the pair's blob of larger
    major semi-axis ``a`` (a near pair's gap is under max(20, 7 b + 1) + a + a', with b <= a and a' <= a),
    each blob's found by a KD-tree search of its own reach (all pairs cost n^2 bytes and a third of the
    image stage at 20000 blobs)."""
    n = len(q)
    if n <= ALL_PAIRS_UP_TO:
        return np.repeat(np.arange(n), n), np.tile(np.arange(n), n)
    from scipy.spatial import cKDTree

    radius = (np.maximum(NEIGHBOUR_GAP_PX, (BAND_SIGMAS + NEIGHBOUR_SIGMAS) * q[:, 2] + 1.0) + 2 * q[:, 2]) * (1 + 1e-9)
    found = cKDTree(q[:, :2]).query_ball_point(q[:, :2], radius)
    counts = np.fromiter(map(len, found), np.int64, n)
    a, b = np.repeat(np.arange(n), counts), np.fromiter(itertools.chain.from_iterable(found), np.int64, counts.sum())
    pairs = np.unique(np.concatenate([a * n + b, b * n + a]))  # both ways round
    return pairs // n, pairs % n


@numba.njit(cache=True)
def _near(q, I, J):
    """`_neighbours`' test of the pairs ``(I[k], J[k])`` of the moments ellipses ``q`` (n, 5), sorted by ``I``:
    the rows of ``q`` near each blob, one after another (``flat``), and where each one's end (``ends``, n)."""
    n = q.shape[0]
    flat = np.empty((I.shape[0], 5))
    ends = np.empty(n, np.int64)
    m = k = 0
    for i in range(n):
        reach = max(NEIGHBOUR_GAP_PX, (BAND_SIGMAS + NEIGHBOUR_SIGMAS) * q[i, 3] + 1.0)
        while k < I.shape[0] and I[k] == i:
            j = J[k]
            k += 1
            dx, dy = q[i, 0] - q[j, 0], q[i, 1] - q[j, 1]  # from j's centre to i's
            if j == i or not (dx * dx + dy * dy < (reach + q[i, 2] + q[j, 2]) ** 2):
                continue
            # A blob round this one (the card a dot is printed on) is its background, not a neighbour.
            c, s = math.cos(q[j, 4]), math.sin(q[j, 4])
            if not (((c * dx + s * dy) / q[j, 2]) ** 2 + ((c * dy - s * dx) / q[j, 3]) ** 2 <= 1 and q[j, 2] > q[i, 2]):
                flat[m] = q[j]
                m += 1
        ends[i] = m
    return flat[:m], ends


@numba.njit(cache=True, nogil=True)
def _like_the_blob(q, blob):
    """Whether a fitted ellipse ``q = (xc, yc, a, b, ...)`` is the blob's, whose moments ellipse is ``blob``
    (`detect.Candidate.ellipse`): centre within the blob's major semi-axis (+3 px) of its centroid, major
    semi-axis at most twice the blob's (+3 px), minor at least half the blob's (-3 px).
    A border-cut half disc passes (its moments give its circle's radius as the major semi-axis, 0.53 of
    it as the minor, and a centroid 0.42 radii off the centre); a few edge points on a nearly straight
    or ragged boundary (text, clutter), which can fit an ellipse many times the image, do not."""
    a, b = blob[2], blob[3]
    return math.hypot(q[0] - blob[0], q[1] - blob[1]) <= a + 3 and q[2] <= 2 * a + 3 and q[3] >= 0.5 * b - 3


@numba.njit(cache=True, nogil=True)
def _gradient_chain(light, roi, g0, g1, mask, sign, start, inside, outside, correct, grey, lo, hi, others):
    """One blob's gradient (`edges.gradient_roi` over ``roi`` with the kernels ``g0, g1``), gradient edges,
    edge fit, curvature correction and refit (``correct``; with ``grey``, only where the grey-level fit fails)
    and grey-level fit (``grey``), compiled, since
    per-blob Python calls cost more than their arithmetic: `edges.gradient_edges`, `fit.fit_ellipse` from
    the points' `fit.algebraic_start` (or the blob's moments ellipse ``start``), `edges.curvature_correction`,
    `refine.refine_grey`.

    Returns ``(status, q, cov, conic, px, py, blur_px, edge_rms, q_grey, grey_rms, apart, grey_status,
    sigma, seed, q_points)``:
    ``status`` 0, or 1 (too few edge points) or 2 (the edge fit diverged); ``q, cov`` the final fit's (the
    grey-level fit's unless it failed, and then ``q_grey`` and ``grey_rms`` are NaN, and ``grey_status``
    says why: `refine._REASONS`) and ``conic`` its (`conics.ellipse_params_to_conic`); ``(px, py)`` the
    edge points in the image (corrected where the edge fit is the result: without ``grey``, or where the
    grey-level fit failed); ``blur_px`` the edges'
    (`edges.EdgePoints.image_blur_px`); ``apart`` `_fits_apart`'s (NaN without a grey-level fit);
    ``sigma`` the edges' total blur, the gradient filter's with it (`edges.blur_on_curve`, once an edge
    fit gives the curvature); ``seed`` the grey-level fit's start (NaN: none was tried); ``q_points`` the
    edge fit of ``(px, py)`` as returned (whose curve `edges.disc_shift` wants).
    """
    v0, v1, u0, u1 = roi
    gx, gy = gradient_roi(light, v0, v1, u0, u1, g0, g1)
    pts, _, _, widths = gradient_edge_core(gx, gy, mask, sign, BAND, MIN_FRACTION)
    sigma = blur_from_widths(widths)
    blur = image_blur(sigma, SIGMA_GRAD)
    px, py = pts[:, 0] + u0, pts[:, 1] + v0
    nan, nan5 = np.full(8, np.nan), np.full(5, np.nan)
    apart = (np.nan, np.nan)
    if px.shape[0] < MIN_POINTS:
        return (1, start, np.full((5, 5), np.nan), nan[:6], px, py, blur, np.nan, nan, np.nan, apart, 0, sigma, nan5,
                nan5)
    smoothing = 0.0 if grey else CORRELATION_PX  # (the edge fit's covariance is only needed without the grey one)
    # The grey-level fit models the blur itself: with it, the edges are corrected only where it fails.
    refit = correct and not grey and math.isfinite(sigma)
    # From the points' own algebraic ellipse, where it is one like the blob's: the fit then settles at its first
    # step (one evaluation, where the moments ellipse, a few hundredths of a pixel off, takes two).
    q0 = algebraic_start(px, py)
    q, cov, d, _ = fit_core(px, py, q0 if fit_ok(q0) and _like_the_blob(q0, start) else start, False, 50,
                            0.0 if refit else smoothing)
    nx, ny, rho = np.empty(0), np.empty(0), np.empty(0)
    if fit_ok(q) and math.isfinite(sigma):  # (with an ellipse, the widths' curvature is known)
        nx, ny, rho = normal_and_curvature(px, py, q)
        sigma = blur_on_curve(widths, rho)
        blur = image_blur(sigma, SIGMA_GRAD)
    if refit and fit_ok(q):
        q, cov, d, sigma = _refit_shifted(px, py, nx, ny, rho, sigma, widths, q, smoothing)
        blur = image_blur(sigma, SIGMA_GRAD)
    if not fit_ok(q):
        return 2, q, cov, nan[:6], px, py, blur, np.nan, nan, np.nan, apart, 0, sigma, nan5, nan5
    q_points = q
    edge_rms = math.sqrt(d @ d / d.shape[0])
    # An edge fit unlike the blob is refused (`_one_candidate`), so no grey-level fit on its band: on the rct
    # photographs' clutter such fits are hundreds of pixels across, and their bands cost two thirds of the stage.
    grey_status = 0
    seed = nan5
    if grey and _like_the_blob(q, start):
        seed = q.copy()
        if math.isfinite(sigma):
            # The uncorrected edges lie about sigma^2 / (2 rho) inside (`edges.disc_shift`): grow the seed by that
            # much at the vertices (rho = b^2 / a, a^2 / b), which brings it close enough for the grey-level fit's
            # first step to settle (`refine._settled_step`; every circle of bench_ellipses.py's frames): one
            # model evaluation, where a seed at the uncorrected edges, or grown by a mean rho, needs two.
            seed[2] += disc_shift(sigma, q[3] * q[3] / q[2])
            seed[3] += disc_shift(sigma, q[2] * q[2] / q[3])
        g, g_cov, r, grey_status = grey_fit_image(light, seed, inside, outside, blur, BAND_SIGMAS, lo, hi, others)
        if grey_status == 0:
            return (0, g[:5].copy(), g_cov, ellipse_params_to_conic(g), px, py, blur, edge_rms, g,
                    math.sqrt(r @ r / r.shape[0]), _fits_apart(px, py, q, cov, d, g, g_cov), 0, sigma, seed, q_points)
        if correct and math.isfinite(sigma):  # the edge fit stands in: corrected, as without the grey-level fit
            q, cov, d, sigma = _refit_shifted(px, py, nx, ny, rho, sigma, widths, q, CORRELATION_PX)
            blur = image_blur(sigma, SIGMA_GRAD)
            if not fit_ok(q):
                return 2, q, cov, nan[:6], px, py, blur, np.nan, nan, np.nan, apart, 0, sigma, nan5, q_points
            edge_rms = math.sqrt(d @ d / d.shape[0])
            q_points = q
        else:
            cov = correlated_covariance(px, py, q, d, np.ones(d.shape[0]), CORRELATION_PX)
    return (0, q, cov, ellipse_params_to_conic(q), px, py, blur, edge_rms, nan, np.nan, apart, grey_status, sigma,
            seed, q_points)


EDGE_EXACT_RHO = 4.0  # `_refit_shifted` goes on with `detector_fit` where b^2 / a is under this many blurs
# Points x `detector_fit`'s nodes at most: about 19 ns each, 1.3 ms at the cap (1.1 ms measured on 225 points of
# a 120 x 28 px ellipse, 262 nodes); a clutter blob's edge fit, thousands of pixels across, keeps the disc's shift.
EDGE_EXACT_WORK = 7e4


@numba.njit(cache=True)
def _exact_edges(q, sigma, n):
    """Whether `_refit_shifted` goes on with `detector_fit` from the fit ``q`` of ``n`` points."""
    a, b = max(q[2], q[3]), min(q[2], q[3])
    return fit_ok(q) and b * b < EDGE_EXACT_RHO * sigma * a and node_count(a, sigma, SPACING) * n <= EDGE_EXACT_WORK


@numba.njit(cache=True)
def _refit_shifted(px, py, nx, ny, rho, sigma, widths, q, smoothing):
    """The edge points ``(px, py)`` of the fit ``q`` corrected in place for the blur (`edges.shift_out`, with
    their normals and radii of curvature there) and fitted again from ``q``: ``(q, cov, d, sigma)``. Where the
    corrected ellipse's sharpest radius of curvature is under `EDGE_EXACT_RHO` blurs, the disc's shift misses
    its ends, and on dots under two blurs wide the widths' blur (``sigma``) is low: there the ellipse and the
    blur are the ones whose exact blurred image gives the detector these points and ``widths``
    (`detector_fit`), and the points are moved onto it by what the detector adds; ``d`` are then that fit's
    residuals and ``cov`` from its Jacobian. Measured on 200 rendered dots 3-30 px in radius, 0-75 degrees
    oblique, PSF 0.5-1.8 px (`benchmarks/bench_small_dots.py`'s sweep): see there."""
    n = px.shape[0]
    exact = _exact_edges(q, sigma, n)
    raw_x, raw_y = (px.copy(), py.copy()) if exact else (px, py)
    shift_out(px, py, nx, ny, rho, sigma)
    # (The correlated covariance, `smoothing`, costs more than the fit: not where `detector_fit` gives its own.)
    q0 = q
    q, cov, d, w = fit_core(px, py, q, False, 50, 0.0 if exact else smoothing)
    if exact and _exact_edges(q, sigma, n):
        q2, s2, x, y, r, J, ok = detector_fit(raw_x, raw_y, widths, q, sigma)
        if ok and ellipse_move(q0, q2 - q0) < 3.0 * sigma:  # (else the disc's shift stands)
            px[:], py[:] = x, y
            H = np.ascontiguousarray(J.T) @ J
            cost = r @ r
            cov = (_sandwich(px, py, q2, J, np.ones(n), H, cost, smoothing) if smoothing > 0 else
                   covariance(H, cost / max(n - 5, 1)))
            q2, cov = canonical(q2, cov)
            return q2, cov, r, s2
    if exact and smoothing > 0 and fit_ok(q):
        cov = correlated_covariance(px, py, q, d, w, smoothing)
    return q, cov, d, sigma


FITS_APART_STD = 4.0  # `_fits_apart`'s limit for a warning
UNCONVERGED = ("the grey-level fit did not converge (clutter, or a circle under glare?): the geometry and "
               "center_std_px are the edge fit's")
CLIPPED = ("the grey-level fit put the edge at a level where the camera clipped, so it did not see it (a "
           "background clipped white, a dot's black core?): the geometry and center_std_px are the edge fit's")
EXTRAPOLATED_LEVEL = ("the grey-level fit put the blob's own level far past where the camera clipped (a dot's core "
                      "clipped black: contrast, blur and size trade off there): the geometry and center_std_px are "
                      "the edge fit's")
GREY_WARNINGS = {NOT_CONVERGED: UNCONVERGED, CLIPPED_EDGE: CLIPPED,  # the grey-level fits' statuses that are said
                 EXTRAPOLATED: EXTRAPOLATED_LEVEL}
# A grey-level fit's RMS residual over its contrast (or the blob's levels', if less) beyond which the record has
# a warning. Measured: rendered frames (noise 0.3-4 levels) at most 0.023; the rct dots 0.043 median, 0.08 at
# 99%; the laparoscope's dots, under glare, at most 0.18. Beyond 0.25 on those photographs: 27 blobs, all
# clutter (text, carpet, the card); over the levels' contrast, three more, all bright clutter.
MISFIT_RMS = 0.25


@numba.njit(cache=True)
def _fits_apart(px, py, q, cov, d, g, g_cov):
    """How far the grey-level fit's centre ``g`` lies from the edge fit's ``q``: ``(px, in standard
    deviations)``, the two fits' errors taken as independent. The edge fit's centre is unbiased without its
    curvature correction (the shift is symmetric about the centre), so where the edge's profile is the
    model's blurred step the two agree (measured: at most 1.6 std on bench_ellipses.py's 300 circles, 3.0
    on rendered plates at noise 0.3-4 and blur 0.4-3 px, 2.8 on the 1503 rct dots). On the laparoscope's
    (a background clipped at 255, a sharp edge with a glow inside) they are 2.4-7.9 std apart, median,
    0.46-1.19 px: the grey-level model misfits there, and its std says nothing of that.
    ``cov``: the edge fit's for independent points, which is cheap and smaller than the correlated one
    (`fit.correlated_covariance`), which is computed only when that decides."""
    dx, dy = g[0] - q[0], g[1] - q[1]
    dist = math.hypot(dx, dy)
    grey_var = g_cov[0, 0] + g_cov[1, 1]
    if dist * dist <= FITS_APART_STD ** 2 * (grey_var + cov[0, 0] + cov[1, 1]):
        return dist, dist / math.sqrt(grey_var + cov[0, 0] + cov[1, 1])  # (at least the true ratio: below the limit)
    c = correlated_covariance(px, py, q, d, np.ones(d.shape[0]), CORRELATION_PX)
    return dist, dist / math.sqrt(grey_var + c[0, 0] + c[1, 1])


def _one_candidate(img, cand, camera, correct_bias, refine, edges, clip, others):
    """One blob to one ellipse record (see `find_ellipses`)."""
    v0, v1, u0, u1 = cand.roi
    start = cand.ellipse
    rec = {"polarity": cand.polarity, "contrast": cand.contrast}
    grey_status = 0
    undistort = camera is not None and not camera.distortion_free  # (else the pixel fit is the ideal one)
    grey_rms = None
    if edges == "moment":  # the seed's kind, at the gradient maxima's pixels
        e = gradient_edges(img[v0:v1, u0:u1], cand.label_mask, cand.polarity,
                           gradient=image_gradient(img, roi=cand.roi))
        blur = edge_blur = e.image_blur_px
        at = unique_pixels(e.points)
        pts = moment_edges(img[v0:v1, u0:u1], at).points + [u0, v0]
        n_edges = len(pts)
        fit = fit_ellipse(pts, initial=start)
        if fit and correct_bias:
            pts = moment_arc_correction(pts, fit, at + [u0, v0])
            fit = fit_ellipse(pts, initial=fit.params)
        edge_rms = fit.rms if fit else None
        if fit and refine == "grey" and _like_the_blob(fit.params, start):
            grey, extra = refine_grey(img, fit, cand.inside_level, cand.outside_level, blur, clip=clip, others=others)
            if grey:
                fit, grey_rms, blur, rec["contrast"] = grey, grey.rms, extra["blur_px"], abs(extra["contrast"])
            grey_status = extra.get("status", 0)
        reason, cov = fit.reason, fit.cov
        if fit:
            q = [*fit.center.tolist(), *fit.semi_axes.tolist()]
            geometry = (q[:2], q[2:], fit.angle_deg, fit.conic.tolist())
            px, py, q_px = pts[:, 0], pts[:, 1], fit.params
            q_points = q_px
        seed, g, sigma, correct_ideal = np.full(5, np.nan), np.full(8, np.nan), np.nan, False  # (points corrected)
    else:
        # The grey-level fit models the blur itself: the corrected edge fit is only needed without it, or where
        # it fails (in ideal pixels too, where `_ideal_chain` fits the band round this one's start, from its end,
        # and where it falls back to the edges, corrects them itself unless they came back corrected).
        (status, q, cov, conic, px, py, edge_blur, edge_rms, g, g_rms, (apart_px, apart_std), grey_status, sigma,
         seed, q_points) = (
            _gradient_chain(img, cand.roi, *gaussian_kernels(SIGMA_GRAD), cand.label_mask,
                            1.0 if cand.polarity == "dark" else -1.0, start, cand.inside_level, cand.outside_level,
                            correct_bias, refine == "grey", *clip, others))
        correct_ideal = correct_bias and refine == "grey" and grey_status == 0
        n_edges = len(px)
        # No `EllipseFit` unless the camera's fit needs one: it costs more than the record.
        reason = ("" if status == 0 else f"need at least {MIN_POINTS} points, got {n_edges}" if status == 1
                  else "the fit diverged")
        edge_rms, blur = finite_or_none(edge_rms), edge_blur
        if not math.isnan(g_rms):
            grey_rms, blur, rec["contrast"] = g_rms, float(g[7]), float(abs(g[6]))
            if apart_std > FITS_APART_STD:
                rec["warning"] = (f"the grey-level fit's centre is {apart_px:.2g} px ({apart_std:.2g} std) from the "
                                  "edge fit's: the edge is not a blurred step (glare, texture?), and center_std_px "
                                  "understates the error")
        if not reason:
            xc, yc, a, b, t = q[:5].tolist()
            geometry = ([xc, yc], [a, b], math.degrees(t), conic.tolist())
            q_px = q
    rec["edge_points"] = n_edges
    if not reason and not _like_the_blob(q_px, start):
        reason = (f"the edge points do not close an ellipse like the blob's (fitted {q[2]:.3g} x {q[3]:.3g} px, "
                  f"the blob {cand.axes[0]:.3g} x {cand.axes[1]:.3g} px)")
    if reason:
        rec["error"] = reason
        return rec
    if grey_status in GREY_WARNINGS:  # (the first warning found stands)
        rec["warning"] = GREY_WARNINGS[grey_status]
    # Over the contrast the fit found, or the blob's levels show, whichever is less: on a sliver under a blur
    # wide, contrast and width trade off, and a fit that makes it thinner and darker also makes its misfit look
    # smaller (rct photograph 1's bright 3.6 x 0.8 px carpet fibre: 0.27 of the levels' 62, 0.15 of the fit's 114).
    shown = min(rec["contrast"], abs(cand.outside_level - cand.inside_level))
    if grey_rms is not None and grey_rms > MISFIT_RMS * shown and "warning" not in rec:
        share = grey_rms / shown
        rec["warning"] = (f"the grey levels misfit a blurred ellipse's edge (RMS residual {share:.2g} of the "
                          "contrast): clutter, or a circle under glare; center_std_px understates the error")
    rec.update(zip(("center", "semi_axes", "angle_deg", "conic_px"), geometry))
    rec.update({"fit_rms_px": edge_rms, "grey_rms": grey_rms, "center_std_px": _std_or_none((cov[0, 0], cov[1, 1])),
                "blur_px": finite_or_none(blur)})
    if undistort:
        ideal = _image_plane_fit(img, camera, np.ascontiguousarray(px), np.ascontiguousarray(py), q_points, seed, g,
                                 cand, edge_blur, sigma, refine, correct_ideal, clip, others,
                                 0.0 if edges == "moment" else CORRELATION_PX)
        if "warning" in rec:  # (the first one found stands)
            ideal.pop("warning", None)
        rec.update(ideal)
    elif camera is not None:  # ideal pixels are the pixels: the fit there would be this one again
        rec.update(_ideal_record(q_px, cov))
    return rec


CSV_COLUMNS = ["index", "u", "v", "a", "b", "angle_deg", "edge_points", "fit_rms_px", "grey_rms", "u_std", "v_std",
               "contrast", "blur_px", "polarity", "u_ideal", "v_ideal", "a_ideal", "b_ideal", "angle_ideal_deg", "note"]


def to_csv(result) -> str:
    """`circlepose ellipses`' records as one row each (``note``: the warning or error; ``*_ideal``: the ellipse
    in the camera's ideal pixels, with ``--camera``); several images' one after another (`_csv.table`)."""
    def rows(r):
        for k, e in enumerate(r["ellipses"]):
            ideal = e.get("ellipse_ideal")
            geometry = [*e["center"], *e["semi_axes"], e["angle_deg"]] if "center" in e else [""] * 5
            yield ([k, *geometry, e.get("edge_points", ""), e.get("fit_rms_px", ""), e.get("grey_rms", ""),
                    *(e.get("center_std_px") or ["", ""]), e.get("contrast", ""), e.get("blur_px", ""),
                    e.get("polarity", ""),
                    *([*ideal["center"], *ideal["semi_axes"], ideal["angle_deg"]] if ideal else [""] * 5),
                    e.get("warning", e.get("error", ""))])

    return table(result, CSV_COLUMNS, rows)


def grey_canvas(image) -> np.ndarray:
    """A BGR 8-bit copy of an image to draw on (other types stretched to 0-255)."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = cv2.normalize(img.astype(np.float64), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()


def draw_ellipse(canvas, center, semi_axes, angle_deg, colour=(0, 200, 0), label=None) -> None:
    """An ellipse (drawn at 1/16 px), a cross at its centre and an optional label, on ``canvas`` in place."""
    import cv2

    S = 16
    cv2.ellipse(canvas, tuple(int(round(x * S)) for x in center), tuple(int(round(x * S)) for x in semi_axes),
                angle_deg, 0, 360, colour, 1, cv2.LINE_AA, 4)
    cv2.drawMarker(canvas, tuple(int(round(x)) for x in center), (0, 0, 255), cv2.MARKER_CROSS, 6, 1)
    if label is not None:
        r = 0.8 * semi_axes[0]
        cv2.putText(canvas, str(label), (int(center[0] + r), int(center[1] - r)), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (255, 255, 0), 1, cv2.LINE_AA)


WARNING_COLOUR = (255, 0, 255)  # magenta (BGR): an ellipse whose record has a ``warning``


def overlay(image, found, path) -> None:
    """Draw what `find_ellipses` found (each fitted ellipse, green, or magenta where its record has a
    ``warning``, its centre and its index in the list) and write it to ``path``; raises OSError when it
    cannot."""
    canvas = grey_canvas(image)
    for k, e in enumerate(found):
        if "error" not in e:
            draw_ellipse(canvas, e["center"], e["semi_axes"], e["angle_deg"], label=k,
                         **({"colour": WARNING_COLOUR} if "warning" in e else {}))
    save_picture(canvas, path)


def check_picture_path(path, folder_made=False) -> None:
    """An OSError where OpenCV has no picture format for ``path``'s extension (its `imwrite` raises there), or
    its folder does not exist (unless the caller makes it: ``folder_made``): `save_picture`'s check, which the
    command line makes before the work."""
    import cv2

    if not cv2.haveImageWriter(str(path)):
        raise OSError(f"cannot write {path}: no picture format for its extension (.png or .jpg, say)")
    folder = os.path.dirname(os.path.abspath(path))
    if not folder_made and not os.path.isdir(folder):  # (imwrite says only False, after the work)
        raise OSError(f"cannot write {path}: no folder {folder}")


def save_picture(canvas, path) -> None:
    """Write a drawing to ``path`` (its extension says the format); raises OSError when it cannot."""
    import cv2

    check_picture_path(path)
    if not cv2.imwrite(str(path), canvas):
        raise OSError(f"cannot write {path}")
