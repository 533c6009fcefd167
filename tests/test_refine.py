"""The grey-level fit: clipped (saturated) backgrounds and crushed blacks, settled steps, the band of pixels."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from circlepose.ellipses import find_ellipses
from tests.scenes import match, seed_plate


def _axis_errors(found, truth):
    tc = np.array([c["ellipse_px"]["center"] for c in truth["circles"]])
    ta = np.array([c["ellipse_px"]["semi_axes"] for c in truth["circles"]])
    fc = np.array([f["center"] for f in found])
    k = match(fc, tc)
    return np.array([f["semi_axes"] for f in found]) - ta[k], np.linalg.norm(fc - tc[k], axis=1)


def test_a_clipped_background_constrains_only_from_below():
    # The light background would be 320 grey levels: the 8-bit image clips it at 255.
    img, truth = seed_plate(polarity="dark", noise=1.0, blur=0.8, seed=2, background=320, foreground=40, tilt_deg=30)
    assert img.dtype == np.uint8 and (img == 255).mean() > 0.5
    da, dc = _axis_errors(find_ellipses(img, polarity="dark"), truth)
    # Measured: mean |semi-axis error| 0.0045 px, centre 0.0011 px over three such frames.
    assert np.abs(da).mean() < 0.015 and dc.mean() < 0.005
    # As floats the clipping is unknown and the fitted edge moves by a quarter pixel.
    da_float, _ = _axis_errors(find_ellipses(img.astype(np.float32), polarity="dark"), truth)
    assert da_float.mean() < -0.1


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_crushed_blacks_constrain_only_from_above(polarity):
    # The dark side's light would be -60 grey levels: the 8-bit image clips it at 0 (a dark dot's
    # interior, or a bright dot's background).
    levels = {"background": 200, "foreground": -60} if polarity == "dark" else {"background": -60, "foreground": 200}
    img, truth = seed_plate(polarity=polarity, tilt_deg=20, **levels)
    assert (img == 0).mean() > 0.01
    da, dc = _axis_errors(find_ellipses(img, polarity=polarity), truth)
    # Measured: semi-axis bias 0.0021 (dark) and -0.0015 px (bright); 0.24 px if the clip is not modelled.
    assert abs(da.mean()) < 0.006 and dc.mean() < 0.005
    da_float, _ = _axis_errors(find_ellipses(img.astype(np.float32), polarity=polarity), truth)
    assert abs(da_float.mean()) > 0.1


def _against_converged(img, polarity, grow):
    """The image stage's grey-level fits from its seeds, each against Gauss-Newton on the same pixels with
    every step evaluated, to 1e-4 of a standard deviation: the largest differences of centre and
    semi-axes in (white-noise) standard deviations, and of their reported (sandwich) standard
    deviations, relative."""
    from circlepose.detect import DetectParams, detect_blobs
    from circlepose.edges import SIGMA_GRAD, disc_shift
    from circlepose.refine import _grey_eval, _grey_eval_exact, grey_band, grey_solve, needs_exact, robust_covariance

    light = img.astype(np.float32)
    found = find_ellipses(img, polarity=polarity, refine="none", correct_bias=False)
    worst = worst_std = 0.0
    compared = 0
    for cand, f in zip(detect_blobs(img, DetectParams(polarity=polarity)), found):
        if "error" in f:
            continue
        q5 = np.array([*f["center"], *f["semi_axes"], np.radians(f["angle_deg"])])
        if grow:  # the image stage's seed (`ellipses._gradient_chain`); the edges' blur adds the gradient filter's
            sigma = np.hypot(f["blur_px"], SIGMA_GRAD)
            q5[2:4] += [disc_shift(sigma, q5[3] ** 2 / q5[2]), disc_shift(sigma, q5[2] ** 2 / q5[3])]
        px, py, vals, q0, half, _ = grey_band(light, q5, cand.inside_level, cand.outside_level, f["blur_px"], 4.0,
                                              np.zeros((0, 5)))
        q, cov, _, status = grey_solve(px, py, vals, q0, 0.0, 255.0)
        if status:
            continue
        n = len(px)
        r, fc, fs, J = np.empty(n), np.empty(n), np.empty(n), np.empty((8, n))

        def evaluate(ref, exact):
            if exact:
                return _grey_eval_exact(px, py, vals, ref, r, J, 0.0, 255.0)
            return _grey_eval(px, py, vals, ref, fc, fs, True, r, J, fc, fs, 0.0, 255.0)

        # Gauss-Newton on the local model, then, where grey_solve goes on with the exact one, on that.
        ref, exact = q0.copy(), False
        for exact in (False, True):
            if exact and not needs_exact(ref, n):
                exact = False
                break
            for _ in range(30):
                cost = evaluate(ref, exact)
                H = J @ J.T
                step = np.linalg.lstsq(H, -J @ r, rcond=None)[0]
                ref += step
                if step @ H @ step < 1e-8 * cost / (n - 8):
                    break
            else:  # no reference (clutter, text: no ellipse to converge to)
                ref = None
                break
        if ref is None:
            continue
        cost = evaluate(ref, exact)
        H = J @ J.T
        white = np.sqrt(np.diag(np.linalg.pinv(H))[:5] * cost / (n - 8))  # the stopping rules' unit
        std = np.sqrt(np.diag(robust_covariance(J, H, r, n - 8)))  # what grey_solve reports
        if not (np.all(white[:4] > 0) and np.all(np.isfinite(std[:4]))):  # (an ellipse the pixels do not fix)
            continue
        if ref[2] < ref[3]:  # grey_solve's result is canonical (a >= b)
            ref[[2, 3]], white[[2, 3]], std[[2, 3]] = ref[[3, 2]], white[[3, 2]], std[[3, 2]]
        compared += 1
        worst = max(worst, np.max(np.abs(q[:4] - ref[:4]) / white[:4]))
        worst_std = max(worst_std, np.max(np.abs(np.sqrt(np.diag(cov)[:4]) / std[:4] - 1)))
    return worst, worst_std, compared


@pytest.mark.parametrize("tilt,blur,noise,grow", [(0.0, 0.7, 1.0, True), (45.0, 0.7, 1.0, True), (70.0, 0.6, 1.0, True),
                                                  (30.0, 1.5, 4.0, True), (30.0, 1.5, 1.0, False)])
def test_the_settled_first_step_stops_within_the_tolerance(tilt, blur, noise, grow):
    """The image stage's grey-level fit takes its first step unevaluated when it settles: it must end within
    1/20 of a standard deviation of the converged fit (measured: 0.017 at most), with the converged fit's
    covariance (it comes from before the step), also from a seed at the uncorrected edges (``grow``
    False), whose first steps must not settle."""
    img, _ = seed_plate(polarity="dark", tilt_deg=tilt, blur=blur, noise=noise, background=190, foreground=20)
    worst, worst_std, compared = _against_converged(img, "dark", grow)
    assert compared == 30
    assert worst <= 0.05, worst
    assert worst_std <= 0.02, worst_std


def test_real_photographs_fits_end_near_the_converged_fit():
    """The rct webcam's oblique photograph: its white paper clips, so no step settles there
    (`refine._grey_lm`), and with residuals far from white the fit ends within 0.08 standard deviations of
    the converged one (measured), its covariance within 3% (it is the last evaluated point's), but on a dot
    3 x 2 px across, whose sandwich changes fast with the pixels that clip: 9% off at 0.016 std from the
    converged fit (measured)."""
    import cv2

    from tests.shared_data import shared_path

    img = cv2.imread(str(shared_path("rct-10x10/images/6.png")), cv2.IMREAD_GRAYSCALE)
    worst, worst_std, compared = _against_converged(img, "dark", True)
    assert compared >= 95  # the grid's 100 dots, less those at the border
    assert worst <= 0.1, worst
    assert worst_std <= 0.12, worst_std


@settings(deadline=None)
@given(st.floats(2.0, 80.0), st.floats(0.05, 1.0), st.floats(-7.0, 7.0), st.floats(-0.05, 0.05),
       st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.booleans())
def test_a_fits_move_is_read_in_its_starts_axes(a, ratio, angle, da, db, turn, swapped_start):
    """`refine._move` gives the small move from a start to a canonical end (`fit.canonical`: a >= b, the
    angle in [0, pi)), which may have swapped the axes (near a circle) and turned the angle by pi / 2 or
    wrapped it by pi: in the start's own order of axes, whatever that is."""
    from circlepose.fit import canonical
    from circlepose.refine import _move

    q = np.array([10.0, -3.0, a, a * ratio, angle])
    if swapped_start:  # the same ellipse, axes the other way round
        q = np.array([10.0, -3.0, a * ratio, a, angle + np.pi / 2])
    move = np.array([0.01, -0.02, da, db, turn])
    end, _ = canonical(np.r_[q + move, 0.0, 1.0, 1.0], np.zeros((5, 5)))
    np.testing.assert_allclose(_move(q, end), move, atol=1e-9)


def test_the_ideal_fit_from_the_pixel_fits_end_ends_where_from_its_start():
    """`refine.grey_fit_ideal` from where the fit in pixels ended (``end``), on the rct webcam's oblique
    photograph through its calibrated camera (OpenCV's model): on the same band, each of the card's dots
    ends where the fit from the start does, as the stopping rules see it: at a cost no higher than a move
    of 1/10 standard deviation from there would raise it (``s^2 / 100``, ``s^2`` the cost per degree of
    freedom; measured: 0.008). On all 15 photographs, 99% of the ellipses within 0.1 std of the others, 12
    of the 15 of 1504 further at a lower cost; here the clutter's, poorly determined, up to 0.15 s^2 higher
    or 0.47 lower."""
    import cv2

    from circlepose import ellipses
    from circlepose.camera_file import camera_from_dict
    from circlepose.detect import DetectParams, detect_blobs
    from circlepose.edges import SIGMA_GRAD, gaussian_kernels
    from circlepose.refine import BAND_SIGMAS, clip_levels, grey_fit_ideal
    from tests.shared_data import shared_path
    from tests.test_location import RCT_CAMERA

    img = cv2.imread(str(shared_path("rct-10x10/images/6.png")), cv2.IMREAD_GRAYSCALE)
    m = camera_from_dict(RCT_CAMERA).ideal_map
    lo, hi = clip_levels(img)
    light = img.astype(np.float32)
    cands = detect_blobs(img, DetectParams())
    compared, worst = 0, -np.inf
    for cand, others in zip(cands, ellipses._neighbours(cands)):
        out = ellipses._gradient_chain(light, cand.roi, *gaussian_kernels(SIGMA_GRAD), cand.label_mask,
                                       1.0 if cand.polarity == "dark" else -1.0, cand.ellipse, cand.inside_level,
                                       cand.outside_level, True, True, lo, hi, others)
        blur, g, seed = out[6], out[8], out[13]
        q5 = ellipses._ideal_seed(m, seed)
        if out[0] or out[11] or not np.all(np.isfinite(q5)):
            continue
        fits = [grey_fit_ideal(light, m, q5, seed, cand.inside_level, cand.outside_level, blur, BAND_SIGMAS, lo, hi,
                               others, end) for end in (np.empty(0), g)]
        (q_start, cov, r_start, status_start), (q_end, _, r_end, status_end) = fits
        if status_start or status_end or abs(q_start[6]) < 100:  # (clutter in the dark corners: 12-40 levels)
            continue
        compared += 1
        s2 = r_start @ r_start / (len(r_start) - 8)
        worst = max(worst, (r_end @ r_end - r_start @ r_start) / s2)
    assert compared >= 95  # the grid's 100 dots, less those at the border
    assert worst <= 0.01, worst


@pytest.mark.parametrize("seed", [0, 3])
def test_the_ideal_fit_from_the_pixel_fits_end_converges_where_the_background_clips(seed):
    """A plate against a background clipped white, through Tsai's distortion: each fit in ideal pixels from
    where the fit in pixels ended (`refine.grey_fit_ideal`'s ``end``) stops where Gauss-Newton run on from
    there converges, within 1/20 (white-noise) std (measured: 0.007), not short of it. (Where pixels clip,
    the cost has kinks, and such points of one fit lie up to 0.5 std apart at costs within 0.3 s^2 of each
    other: the start picks one.)"""
    import math

    from circlepose import ellipses
    from circlepose.camera_file import camera_from_dict
    from circlepose.detect import DetectParams, detect_blobs
    from circlepose.edges import SIGMA_GRAD, gaussian_kernels
    from circlepose.fit import canonical
    from circlepose.refine import (BAND_SIGMAS, _grey_eval, _grey_eval_exact, clip_levels, grey_fit_ideal, ideal_band,
                                   needs_exact)

    img, truth = seed_plate(polarity="dark", noise=1.0, blur=0.8, seed=seed, background=320, foreground=40,
                            tilt_deg=30)
    m = camera_from_dict({**truth["camera"], "kappa1": 4e-4}).ideal_map
    lo, hi = clip_levels(img)
    light = img.astype(np.float32)
    cands = detect_blobs(img, DetectParams(polarity="dark"))
    compared, worst = 0, 0.0
    for cand, others in zip(cands, ellipses._neighbours(cands)):
        out = ellipses._gradient_chain(light, cand.roi, *gaussian_kernels(SIGMA_GRAD), cand.label_mask, 1.0,
                                       cand.ellipse, cand.inside_level, cand.outside_level, True, True, lo, hi, others)
        blur, g, start = out[6], out[8], out[13]
        q5 = ellipses._ideal_seed(m, start)
        q, _, _, status = grey_fit_ideal(light, m, q5, start, cand.inside_level, cand.outside_level, blur,
                                         BAND_SIGMAS, lo, hi, others, g)
        assert out[0] == out[11] == status == 0
        px, py, vals, *_ = ideal_band(light, m, q5, start, blur, BAND_SIGMAS, others)  # (its pixels)
        n = len(px)
        r, fc, fs, J = np.empty(n), np.empty(n), np.empty(n), np.empty((8, n))
        exact = needs_exact(q, n)

        def evaluate(p):
            if exact:
                return _grey_eval_exact(px, py, vals, p, r, J, lo, hi)
            return _grey_eval(px, py, vals, p, fc, fs, True, r, J, fc, fs, lo, hi)

        ref = q.copy()
        for _ in range(60):  # Gauss-Newton, halving a step that raises the cost
            cost = evaluate(ref)
            H = J @ J.T
            step = np.linalg.lstsq(H, -J @ r, rcond=None)[0]
            for _ in range(30):
                if evaluate(ref + step) <= cost:
                    break
                step /= 2
            ref = ref + step
            if step @ H @ step < 1e-10 * cost / (n - 8):
                break
        cost = evaluate(ref)
        white = np.sqrt(np.diag(np.linalg.pinv(J @ J.T))[:4] * cost / (n - 8))
        ref, _ = canonical(ref, np.zeros((5, 5)))
        compared += 1
        worst = max(worst, np.max(np.abs(q[:4] - ref[:4]) / white))
    assert compared == 30
    assert worst <= 0.05 and math.isfinite(worst), worst


def test_a_flat_minimum_ends_the_fit():
    """rct image 11's far dots, 7 px across, whose black cores clip at 0: two end at a flat minimum (a step
    leaves the cost unchanged to the last bit; they used to take such steps up to the cap, and were
    then taken as converged)."""
    import cv2

    from tests.shared_data import shared_path

    img = cv2.imread(str(shared_path("rct-10x10/images/11.png")), cv2.IMREAD_GRAYSCALE)
    found = find_ellipses(img)
    for uv in ((484.0, 58.0), (496.3, 145.1)):
        (f,) = [f for f in found if "center" in f and np.hypot(*np.subtract(f["center"], uv)) < 1]
        assert f["grey_rms"] is not None and "warning" not in f


def _rct_dot_band(image, uv, polarity):
    """The grey-level fit's pixels, levels, start and band's half width ``(px, py, vals, q0, half)`` for the
    blob near ``uv`` in an rct photograph, from the image stage's seed (`ellipses._gradient_chain`), its
    neighbours found with ``polarity`` kept out."""
    import cv2

    from circlepose.detect import DetectParams, detect_blobs
    from circlepose.edges import SIGMA_GRAD, gaussian_kernels
    from circlepose.ellipses import _gradient_chain, _neighbours
    from circlepose.refine import BAND_SIGMAS, grey_band
    from tests.shared_data import shared_path

    img = cv2.imread(str(shared_path(f"rct-10x10/images/{image}")), cv2.IMREAD_GRAYSCALE)
    light = img.astype(np.float32)
    cands = detect_blobs(img, DetectParams(polarity=polarity))
    ((cand, others),) = [(c, o) for c, o in zip(cands, _neighbours(cands)) if np.hypot(*(c.centroid - uv)) < 1.5]
    out = _gradient_chain(light, cand.roi, *gaussian_kernels(SIGMA_GRAD), cand.label_mask,
                          1.0 if cand.polarity == "dark" else -1.0, cand.ellipse,
                          cand.inside_level, cand.outside_level, True, True, 0.0, 255.0, others)
    px, py, vals, q0, half, _ = grey_band(light, out[13], cand.inside_level, cand.outside_level, out[6], BAND_SIGMAS,
                                          others)
    return px, py, vals, q0, half


def _counted(monkeypatch, model):
    """A list that gains an item at each evaluation of ``refine``'s ``model`` (``"_grey_eval"`` or
    ``"_grey_eval_exact"``) by the uncompiled fit's code (``refine._grey_lm.py_func``), and the compiled model."""
    from circlepose import refine

    evaluations, compiled = [], getattr(refine, model)

    def counted(*args):
        evaluations.append(1)
        return compiled(*args)

    monkeypatch.setattr(refine, model, counted)  # (seen by the uncompiled code only)
    return evaluations, compiled


def test_a_fit_creeping_along_a_clipped_valley_stops(monkeypatch):
    """rct image 11's dot at (508.2, 188.6), against paper clipped white: from the image stage's seed its
    Gauss-Newton steps failed and damped ones crept on by turns, 87 evaluations of the model. A step that
    lowers the cost by less than a move of 1/20 standard deviation from the minimum would raise it ends
    the fit (`refine._grey_lm`): 12 evaluations, within 0.012 standard deviations (5e-4 px) of where
    the crawl ends (measured)."""
    from circlepose import refine
    from circlepose.fit import covariance

    px, py, vals, q0, half = _rct_dot_band("11.png", (508.2, 188.6), "dark")
    assert vals.max() >= 255  # (the paper clips)
    evaluations, compiled = _counted(monkeypatch, "_grey_eval")
    q, r, J, H, converged = refine._grey_lm.py_func(px, py, vals, q0, 100, 0.0, 255.0, half)
    assert converged and len(evaluations) <= 20
    # The crawl's end: the fit run on from here as before, every damped step that lowers the cost taken.
    end, cost, lam = q, r @ r, 1e-3
    g = J @ r
    for _ in range(200):
        trial = end + refine.damped_step(H, g, lam)
        r2, J2 = np.empty_like(r), np.empty_like(J)
        c2 = compiled(px, py, vals, trial, np.empty(len(r)), np.empty(len(r)), True, r2, J2, np.empty(len(r)),
                      np.empty(len(r)), 0.0, 255.0)
        if c2 < cost:
            end, cost, H, g, lam = trial, c2, J2 @ J2.T, J2 @ r2, max(lam / 10, 1e-12)
        else:
            lam *= 10
    std = np.sqrt(np.diag(covariance(H, cost / (len(r) - 8)))[:4])
    assert np.all(np.abs(q[:4] - end[:4]) <= 0.05 * std), (q[:4] - end[:4]) / std


def test_a_fit_thinning_to_a_line_under_the_blur_stops(monkeypatch):
    """rct image 5's bright streak at (285.0, 52.3), 10 x 3.8 px: from the local model's fit the exact
    model's steps thinned it to a line under the blur, whose width and contrast show only as their
    product, and walked that valley to the cap (b from 3.5 to 0.23 px, C from 122 to 2360 levels, 100
    steps, 199 evaluations). A step to a minor semi-axis under `refine.LINE_SIGMAS` blur sigmas ends the fit
    unconverged: 69 evaluations (measured)."""
    from circlepose import refine

    px, py, vals, q0, half = _rct_dot_band("5.png", (285.0, 52.3), "auto")
    assert vals.min() <= 0 < 255 > vals.max()  # (the black clips, the top does not: `grey_solve`'s levels)
    q, *_, converged = refine._grey_lm(px, py, vals, q0, 100, 0.0, np.inf, half)
    assert converged and refine.needs_exact(q, len(px))  # (the local model's fit)
    evaluations, _ = _counted(monkeypatch, "_grey_eval_exact")
    q, *_, converged = refine._grey_lm.py_func(px, py, vals, q, 100, 0.0, np.inf, half, True)
    assert not converged and len(evaluations) <= 80
    assert min(q[2], q[3]) < refine.LINE_SIGMAS * q[7] < 3.5
    assert refine.grey_solve(px, py, vals, q0, 0.0, 255.0, half)[3] == refine.NOT_CONVERGED


def test_a_fit_whose_edge_steps_past_the_clip_stops_there(monkeypatch):
    """rct image 12's far dot at (474.5, 361.2), black core clipped: the fit's edge mid-level (B + C / 2)
    stepped under the black and the fit walked on along the clip's valley, converging after 52 evaluations
    with a contrast of 650 levels of 255, to be refused (`refine.CLIPPED_EDGE`). It stops at the step that
    goes there: 20 evaluations (measured), the same refusal."""
    from circlepose import refine

    px, py, vals, q0, half = _rct_dot_band("12.png", (474.5, 361.2), "auto")
    assert vals.min() <= 0 < 255 > vals.max()  # (the black clips)
    evaluations, _ = _counted(monkeypatch, "_grey_eval")
    q, *_, converged = refine._grey_lm.py_func(px, py, vals, q0, 100, 0.0, np.inf, half)
    assert not converged and q[5] + 0.5 * q[6] < 0 and len(evaluations) <= 30
    assert refine.grey_solve(px, py, vals, q0, 0.0, 255.0, half)[3] == refine.CLIPPED_EDGE


def test_the_cap_ends_a_fit_unconverged():
    """A fit still stepping at its cap is not converged (`grey_solve` then gives `NOT_CONVERGED`, which the
    record says, and the edge fit). rct image 10's dot at (418.2, 280.5), whose black core clips, crawled
    past the cap of 100 along the valley that the clip leaves (contrast and blur growing together, past
    900 levels of 255) from a seed grown by the first-order shift; from `edges.disc_shift`'s it converges
    in 5 steps, at its neighbours' contrast. Capped at 3 it is not converged."""
    from circlepose.refine import _grey_lm

    px, py, vals, q0, half = _rct_dot_band("10.png", (418.2, 280.5), "auto")
    assert vals.min() <= 0  # (the core clips)
    assert not _grey_lm(px, py, vals, q0, 3, 0.0, 255.0, half)[4]
    q, *_, converged = _grey_lm(px, py, vals, q0, 100, 0.0, 255.0, half)
    assert converged and 200 < -q[6] < 300


def test_a_blob_level_extrapolated_past_the_clip_is_said():
    """rct images 11 and 12's far dots whose black cores clip: two grey-level fits walk the valley that the
    clip leaves until the dot's own level is 120-150 levels under the black, with minor semi-axes 0.4-0.6 px
    under the edge fit's. Their records say so and give the edge fit; a dot beside them keeps its
    grey-level fit."""
    import cv2

    from circlepose.ellipses import EXTRAPOLATED_LEVEL
    from tests.shared_data import shared_path

    for name, uv, beside in (("11.png", (517.1, 63.9), (506.2, 61.9)), ("12.png", (474.2, 345.7), (485.6, 344.6))):
        img = cv2.imread(str(shared_path(f"rct-10x10/images/{name}")), cv2.IMREAD_GRAYSCALE)
        found, edge_fits = find_ellipses(img), find_ellipses(img, refine="none")
        near = [k for k, f in enumerate(edge_fits) if "center" in f and np.hypot(*np.subtract(f["center"], uv)) < 1]
        (k,) = near
        f, edge = found[k], edge_fits[k]
        assert f.get("warning") == EXTRAPOLATED_LEVEL and f["grey_rms"] is None, (name, f)
        assert f["center"] == edge["center"] and f["semi_axes"] == edge["semi_axes"] and f["semi_axes"][1] > 2.2
        (g,) = [g for g in found if "center" in g and np.hypot(*np.subtract(g["center"], beside)) < 1]
        assert g["grey_rms"] is not None and "warning" not in g


@given(st.floats(1, 60), st.one_of(st.floats(0.05, 1), st.just(1.0)), st.one_of(st.floats(0, np.pi), st.just(0.0),
       st.just(np.pi / 2)), st.floats(0.5, 8), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.booleans())
def test_the_band_is_every_pixel_the_test_keeps(a, ratio, angle, half, du, dv, neighbour):
    """`_image_band` looks only between two ellipses: the same pixels, in the same order, as the test on the
    whole box."""
    from circlepose.refine import _image_band
    q = np.array([100.0 + du, 100.0 + dv, a, a * ratio, angle])
    others = np.array([[100.0 + a, 100.0, 5.0, 3.0, 0.3]]) if neighbour else np.zeros((0, 5))
    reach = 2.0
    img = np.arange(200 * 200, dtype=np.float32).reshape(200, 200)
    r = int(a + half + 2)
    box = (100 - r, 100 + r, 100 - r, 100 + r)
    px, py, vals = _image_band(img, box, q, half, others, reach)
    yy, xx = np.mgrid[box[2]:box[3] + 1, box[0]:box[1] + 1]

    def sampson(x, y, e):
        c, s = np.cos(e[4]), np.sin(e[4])
        u, v = c * (x - e[0]) + s * (y - e[1]), -s * (x - e[0]) + c * (y - e[1])
        return u * u / e[2] ** 2 + v * v / e[3] ** 2 - 1, u * u / e[2] ** 4 + v * v / e[3] ** 4

    F, g2 = sampson(xx, yy, q)
    keep = F * F <= 4 * half * half * g2
    for o in others:
        Fo, go = sampson(xx, yy, o)
        keep &= ~((Fo <= 0) | (Fo * Fo <= 4 * reach * reach * go))
    # (float rounding may flip a pixel exactly on the test's boundary)
    assert abs(len(px) - keep.sum()) <= 2
    expected = set(zip(xx[keep].tolist(), yy[keep].tolist()))
    assert len(expected ^ set(zip(px.tolist(), py.tolist()))) <= 2
    assert np.array_equal(vals, img[py.astype(int), px.astype(int)])
    assert np.all(np.diff(py * 1000 + px) > 0)  # row by row, left to right


def test_a_fit_that_leaves_its_band_is_not_used():
    """A grey-level fit whose edge moves further from the edge fit than the band of pixels it is fitted to
    is off its data. The laparoscope's folded card (a background clipped white, a glow inside each dot's
    edge): contrast and blur grow together and the dot at (651, 265) came out 25.6 x 19.3 px, contrast
    1373 levels of 255; it is 19.1 x 14.5 px (now its fit stops sooner, where its edge's mid-level first
    steps past the white, `refine.CLIPPED_EDGE`). rct image 2's clutter (124 x 83 px) walked to semi-axes of
    thousands of pixels in 136 steps and was refused. Both records now give the edge fit (corrected for the
    blur, as ``refine="none"`` gives it), with a warning."""
    import cv2

    from circlepose.ellipses import CLIPPED, UNCONVERGED
    from tests.shared_data import shared_path

    for name, uv, a_max, warning in (("niftycal-laparoscope/noncoplanar/left.png", (651.1, 265.5), 20.0, CLIPPED),
                                     ("rct-10x10/images/2.png", (467.4, 231.1), 130.0, UNCONVERGED)):
        img = cv2.imread(str(shared_path(name)), cv2.IMREAD_GRAYSCALE)
        found, edge_fits = find_ellipses(img), find_ellipses(img, refine="none")
        (k,) = [k for k, f in enumerate(edge_fits) if "center" in f and np.hypot(*np.subtract(f["center"], uv)) < 1]
        f, edge = found[k], edge_fits[k]
        assert f.get("warning") == warning and f["grey_rms"] is None, (name, f)
        assert f["center"] == edge["center"] and f["semi_axes"] == edge["semi_axes"] and f["semi_axes"][0] < a_max


def test_an_edge_where_the_camera_clipped_is_not_placed_by_the_grey_levels():
    """rct image 12's far dots, 7 px across with black cores clipped at 0: where the fit lets contrast and
    blur grow together, its edge's mid-level sinks under the black and the edge is extrapolated. The dot
    at (474.4, 361.2) came out with a minor semi-axis of 1.54 px at a contrast of 655 levels of 255; its
    edge fit's is 2.56 px (2.41 uncorrected), its neighbours' 2.0-2.9. The record gives the edge fit, with a
    warning."""
    import cv2

    from circlepose.ellipses import CLIPPED
    from tests.shared_data import shared_path

    img = cv2.imread(str(shared_path("rct-10x10/images/12.png")), cv2.IMREAD_GRAYSCALE)
    found, edge_fits = find_ellipses(img), find_ellipses(img, refine="none")
    uv = (474.4, 361.2)
    (k,) = [k for k, f in enumerate(edge_fits) if "center" in f and np.hypot(*np.subtract(f["center"], uv)) < 1]
    f, edge = found[k], edge_fits[k]
    assert f.get("warning") == CLIPPED and f["grey_rms"] is None
    assert f["center"] == edge["center"] and f["semi_axes"] == edge["semi_axes"] and f["semi_axes"][1] > 2.2
    # The grid's other dots there keep their grey-level fits, which do see their edges.
    fitted = [g for g in found if "center" in g and g["grey_rms"] is not None and g["polarity"] == "dark"
              and np.hypot(*np.subtract(g["center"], uv)) < 40]
    assert len(fitted) >= 20 and all(2.0 < g["semi_axes"][1] < 3.0 for g in fitted)


def _exact(px, py, q):
    from circlepose.refine import _grey_eval_exact

    px, py = np.atleast_1d(np.asarray(px, float)), np.atleast_1d(np.asarray(py, float))
    r, J = np.empty(len(px)), np.empty((8, len(px)))
    _grey_eval_exact(px, py, np.zeros(len(px)), np.asarray(q, float), r, J, -np.inf, np.inf)
    return r, J


def test_the_exact_model_is_the_gaussian_integral_over_the_ellipse():
    """`refine._grey_eval_exact` against the blurred ellipse's light integrated directly (scipy's dblquad over
    the ellipse), on a dot 4 x 1.5 px at blur 1.3 (the local model is 0.1 px off on such dots): within 1e-7 of
    the contrast (2e-8 measured: the normal CDF's polynomial); its Jacobian against central differences."""
    from scipy import integrate

    q = np.array([10.3, 7.1, 4.0, 1.5, 0.4, 20.0, 150.0, 1.3])
    pts = np.array([[10.3, 7.1], [13.0, 9.0], [6.0, 6.0], [10.0, 9.5], [15.5, 9.0], [12.0, 5.0]])
    r, J = _exact(pts[:, 0], pts[:, 1], q)
    xc, yc, a, b, th, _, _, s = q
    for (u, v), model in zip(pts, r):
        def density(rho, t):
            x, y = a * rho * np.cos(t), b * rho * np.sin(t)
            dx = xc + np.cos(th) * x - np.sin(th) * y - u
            dy = yc + np.sin(th) * x + np.cos(th) * y - v
            return np.exp(-(dx * dx + dy * dy) / (2 * s * s)) / (2 * np.pi * s * s) * a * b * rho

        light = integrate.dblquad(density, 0, 2 * np.pi, 0, 1, epsabs=1e-12, epsrel=1e-11)[0]
        assert abs(model - (q[5] + q[6] * light)) < 1e-7 * q[6]
    for k in range(8):
        h = 1e-6 * max(1.0, abs(q[k]))
        dq = np.eye(8)[k] * h
        fd = (_exact(pts[:, 0], pts[:, 1], q + dq)[0] - _exact(pts[:, 0], pts[:, 1], q - dq)[0]) / (2 * h)
        np.testing.assert_allclose(J[k], fd, atol=2e-6 * np.abs(fd).max() + 1e-9)


@pytest.mark.parametrize("q", [[10.3, 7.1, 4.0, 1.5, 0.4, 20.0, 150.0, 1.3],
                               [-3.6, 12.2, 9.0, 8.0, 2.0, 200.0, -180.0, 0.6]])
def test_the_exact_model_on_pixel_centres_is_the_exact_model(q):
    """On the image's own pixels (integer centres) `refine._grey_eval_exact` forms each column's and row's
    exponentials once: the same light and Jacobian as node by node and pixel by pixel (forced here by one
    pixel off the grid), to rounding."""
    x, y = np.meshgrid(np.arange(-16.0, 25.0), np.arange(0.0, 21.0))
    px, py = x.ravel(), y.ravel()
    r, J = _exact(px, py, q)
    r_any, J_any = _exact(np.r_[px, 0.5], np.r_[py, 0.0], q)
    np.testing.assert_allclose(r, r_any[:-1], rtol=0, atol=1e-12 * abs(q[6]))
    np.testing.assert_allclose(J, J_any[:, :-1], rtol=0, atol=1e-12 * np.abs(J).max())


@given(st.floats(15, 60), st.floats(0.3, 1.0),
       st.one_of(st.floats(0, np.pi), st.sampled_from([0.0, np.pi / 4, np.pi / 2])), st.floats(0.5, 2.0),
       st.floats(-1, 1), st.floats(-1, 1))
def test_the_exact_model_meets_the_local_one_on_gentle_curves(a, ratio, angle, s, du, dv):
    """Where the radius of curvature is many blurs (at least 8 here), the local model (`refine._grey_eval`,
    exact to first order in ``s / rho``) and the exact one agree to within ``0.1 (s / rho)^2`` of the
    contrast, at any angle (0.067 measured over 3000 draws; the geometric rows of the Jacobians within 0.019
    of their largest): the exact model's orientation and parametrisation are the
    ellipse's, and its light the local model's limit."""
    from circlepose.refine import _grey_eval

    b = a * ratio
    rho_min = b * b / a
    if rho_min < 8 * s:
        return
    q = np.array([50.0 + du, 40.0 + dv, a, b, angle, 20.0, 150.0, s])
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    d = np.tile(np.linspace(-4 * s, 4 * s, 6), 10)  # pixels across the edge all round it
    u, v = (a + d) * np.cos(t), (b + d) * np.sin(t)
    px, py = q[0] + np.cos(angle) * u - np.sin(angle) * v, q[1] + np.sin(angle) * u + np.cos(angle) * v
    r_exact, J_exact = _exact(px, py, q)
    n = len(px)
    r, J, fc, fs = np.empty(n), np.empty((8, n)), np.empty(n), np.empty(n)
    _grey_eval(px, py, np.zeros(n), q, fc, fs, True, r, J, fc, fs, -np.inf, np.inf)
    assert np.abs(r_exact - r).max() <= 0.1 * (s / rho_min) ** 2 * q[6]
    np.testing.assert_allclose(J_exact[:5], J[:5], atol=0.05 * np.abs(J[:5]).max())


# (radius px, tilt degrees, PSF px): the local model's largest semi-axis error there, measured, 0.51, 0.096, 0.04,
# 0.21 and 0.04 px (benchmarks/bench_small_dots.py)
@pytest.mark.parametrize("radius,tilt,blur", [(3.5, 60.0, 1.6), (4.5, 60.0, 1.2), (4.7, 0.0, 1.5), (10.0, 75.0, 1.6),
                                              (3.5, 45.0, 1.2)])
def test_small_oblique_dots_come_out_their_true_size(radius, tilt, blur):
    """Dots a few blur sigmas across, or oblique enough that their sharpest curvature is (`refine.needs_exact`):
    the grey-level fit goes on with the exact blurred ellipse, and their semi-axes come out within 0.01 px
    (0.004 measured; the local model's, above) and the tilt read
    from them within 0.2 degrees when oblique (7.7 degrees with the local model on the first)."""
    from tests.scenes import oblique_dot

    for off in ((0.0, 0.0), (0.5, 0.25), (0.3, 0.7)):
        img, true = oblique_dot(radius, tilt, blur, off)
        (f,) = [f for f in find_ellipses(img) if "error" not in f]
        assert np.abs(np.array(f["semi_axes"]) - true[2:4]).max() < 0.01
        assert np.hypot(*(np.array(f["center"]) - true[:2])) < 0.005
        if tilt:  # (head-on, acos(b / a) turns a 1e-4 px difference into half a degree)
            tilt_from = [np.degrees(np.arccos(min(ax[1] / ax[0], 1.0))) for ax in (f["semi_axes"], true[2:4])]
            assert abs(tilt_from[0] - tilt_from[1]) < 0.2


@settings(max_examples=40)
@given(st.floats(np.log10(3.0), np.log10(30.0)).map(lambda e: 10.0 ** e),
       st.one_of(st.floats(0.0, 75.0), st.sampled_from([0.0, 60.0, 75.0])), st.floats(0.5, 1.8),
       st.one_of(st.floats(0.0, 1.0), st.sampled_from([0.0, 0.5])), st.floats(0.0, 1.0))
def test_any_dot_comes_out_its_true_size(radius, tilt, blur, du, dv):
    """Noise-free dots of any size (3-30 px in radius), obliquity (to 75 degrees), blur and subpixel place, each
    fitted by whichever grey-level model `refine.needs_exact` picks: within 0.01 px on the semi-axes and
    0.005 px on the centre (0.005 and 0.0013 px at most over 300 such dots, measured), no warning; minor
    semi-axes of 2 px or more (a 3 x 1.5 px dot is not detected)."""
    from tests.scenes import oblique_dot

    img, true = oblique_dot(radius, tilt, blur, (du, dv))
    assume(true[3] >= 2.0)
    (f,) = [f for f in find_ellipses(img) if "error" not in f]
    assert np.abs(np.array(f["semi_axes"]) - true[2:4]).max() < 0.01
    assert np.hypot(*(np.array(f["center"]) - true[:2])) < 0.005
    assert "warning" not in f
