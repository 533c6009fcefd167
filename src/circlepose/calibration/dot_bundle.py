"""Bundle adjustment with each dot of the card free: the camera, every view's pose and the card, jointly.

Contract
--------
Minimises, over the intrinsics ``(fx, fy, cx, cy)`` (or those of them
asked for) and the fitted terms of OpenCV's distortion model, every view's
pose ``(rvec_i, tvec_i)`` and every dot ``X_j`` (N, 3) of the card::

    sum_i  sum_{j in rows_i}  || p_ij - project(K, dist, R(rvec_i) X_j + tvec_i) ||^2

where view ``i`` shows the dots ``rows_i``, any subset of the card (OpenCV's
release-object method, ``calibrateCameraRO``, Strobl and Hirzinger 2011,
needs every dot in every view). The gauge is that method's, so that the two
give the same card where both run: the first dot, the dot ``fixed`` and
the last dot's z stay where they start (a rotation, translation and scale
of the card and its poses leave the residuals as they are). A dot that
fewer than `MIN_VIEWS` views show (its image could be anywhere on its line
of sight) stays where it starts and its images are left out, unless it is
one of the gauge's two whole dots.

Preconditions: a start in the minimum's basin. Views that fix the camera
can still leave more than one minimum (`multiview.released_bundle` starts
from the flat card's calibration and from Zhang's, and keeps the lower).

Returns `DotBundle`: the camera, poses and card at the minimum, the RMS
(OpenCV's definition), each view's RMS and the formal standard deviations
of the intrinsics and the poses (white noise on each dot, the card free;
infinite where the views do not fix them), and whether it converged: views
that hardly fix the card and the camera together (all within about 0.1 rad
of head-on, on rendered 42-dot cards at 0.05 px of noise) leave a valley
too flat to reach the minimum of in `dot_bundle`'s ``max_iter`` steps.

Method
------
Levenberg-Marquardt on the normal equations, reduced to the camera and
poses by the Schur complement of the dots' 3 x 3 blocks (each residual
involves one dot): a 100-dot card in 15 views is a 190 x 190 system per
step however many dots. Written out because no library solves this
problem's structure: scipy's ``least_squares`` factors the whole
Jacobian (2 M x (10 + 6 V + 3 N)) each step, OpenCV's release-object fit
takes 10-30 s on the rct photographs (this, 0.1-0.2 s) and refuses views
with dots missing. The Jacobians are ``cv2.projectPoints``': a dot's is
the translation's times ``R(rvec_i)``, since it enters only through
``R X_j + t_i``. The damping follows Nielsen's rule (the step's gain over
its model's); it stops when a step lowers the squared residuals by under
``tol`` of their variance per degree of freedom.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["DotBundle", "MIN_VIEWS", "dot_bundle"]

MIN_VIEWS = 2


@dataclass(frozen=True, eq=False)
class DotBundle:
    rms_px: float
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (14,) OpenCV's layout; the unfitted terms as they started
    rvecs: list  # per view (3, 1)
    tvecs: list  # per view (3, 1)
    card: np.ndarray  # (N, 3)
    std_intrinsics: np.ndarray  # (18,) as calibrateCameraExtended's: fx, fy, cx, cy, 14 terms (0 where not fitted)
    std_poses: np.ndarray  # (V, 6) rvec, tvec
    per_view_rms_px: np.ndarray  # (V,)
    free: np.ndarray  # (N, 3) bool: which card coordinates moved
    left_out: int  # images of dots seen too rarely (`MIN_VIEWS`), not in the fit or its RMS
    iterations: int
    converged: bool  # False: stopped at max_iter (views that hardly fix the card and the camera together)


def _free_coordinates(rows, n, fixed):
    """``(free, entered)``: (N, 3) bool, the card's coordinates the fit moves (not the gauge's, nor those of
    dots seen too rarely), and (N,) bool, the dots whose images enter the fit."""
    seen = np.bincount(np.concatenate(rows), minlength=n) if rows else np.zeros(n, int)
    entered = seen >= MIN_VIEWS
    free = np.repeat(entered[:, None], 3, axis=1)
    free[0] = free[fixed] = False
    free[n - 1, 2] = False
    entered[[0, fixed]] = True
    return free, entered


_FOCAL_CENTRE = ((0, 0), (1, 1), (0, 2), (1, 2))  # fx, fy, cx, cy in K


def _linearise(rows, points, K, dist, rvecs, tvecs, card, intrinsics, terms):
    """The residuals and the normal equations' blocks: ``(cost, per_view_sse, A, B, C, g_cam, g_dot)``.

    Camera unknowns: the intrinsics (``len(intrinsics) + len(terms)``), then 6 per view.
    ``A`` (P, P) their block, ``B`` (P, N, 3) theirs with the dots', ``C``
    (N, 3, 3) the dots' own, ``g`` the gradient ``J^T e``, ``e = projected -
    measured``.
    """
    ni, V, n = len(intrinsics) + len(terms), len(rows), len(card)
    P = ni + 6 * V
    A, B = np.zeros((P, P)), np.zeros((P, n, 3))
    C, g_cam, g_dot = np.zeros((n, 3, 3)), np.zeros(P), np.zeros((n, 3))
    sse = np.zeros(V)
    cols = [*(6 + k for k in intrinsics), *(10 + k for k in terms)]  # projectPoints': rvec, tvec, f, c, 14 terms
    for i, (r, p) in enumerate(zip(rows, points)):
        proj, J = cv2.projectPoints(card[r], rvecs[i], tvecs[i], K, dist)
        e = (proj.reshape(-1, 2) - p).ravel()
        sse[i] = e @ e
        Jc = np.concatenate([J[:, cols], J[:, :6]], axis=1)  # intrinsics, then this view's pose
        Jx = (J[:, 3:6] @ cv2.Rodrigues(rvecs[i])[0]).reshape(-1, 2, 3)  # d(projection) / d(dot), per dot
        at = np.r_[0:ni, ni + 6 * i:ni + 6 * i + 6]
        A[np.ix_(at, at)] += Jc.T @ Jc
        g_cam[at] += Jc.T @ e
        Jc2 = Jc.reshape(-1, 2, Jc.shape[1])
        B[at[:, None], r[None, :]] += np.einsum("mkp,mkd->pmd", Jc2, Jx)  # (each dot once per view)
        C[r] += np.einsum("mkd,mke->mde", Jx, Jx)
        g_dot[r] += np.einsum("mkd,mk->md", Jx, e.reshape(-1, 2))
    return float(sse.sum()), sse, A, B, C, g_cam, g_dot


def _solve(A, B, C, g_cam, g_dot, free, lam):
    """The damped Gauss-Newton step ``(d_cam, d_dot)`` (``H d = -g``, ``H``'s diagonal times ``1 + lam``), the
    dots eliminated (Schur complement); held coordinates get no step. Also the reduction of the squared
    residuals' sum that the step's quadratic model predicts, and ``S^-1``, the camera block of ``H^-1``
    (undamped when ``lam = 0``)."""
    B = B * free[None]
    C = C * (free[:, :, None] & free[:, None, :]) + np.eye(3) * ~free[:, :, None]  # held: identity, no coupling
    g_dot = g_dot * free
    diag_A, diag_C = np.diag(A).copy(), np.diagonal(C, axis1=1, axis2=2) * free
    A = A + lam * np.diag(diag_A)
    C = C + lam * (C * np.eye(3))
    Cinv = np.linalg.inv(C)
    BCi = np.einsum("pnd,nde->pne", B, Cinv)
    S = A - np.einsum("pne,qne->pq", BCi, B)
    # Inverted with its diagonal scaled to 1: its unknowns' units (px, rad, mm) spread the diagonal over
    # decades. (On the views tried the steps came out the same unscaled.)
    s = 1.0 / np.sqrt(np.diag(S))
    S_inv = np.linalg.inv(S * np.outer(s, s)) * np.outer(s, s)
    d_cam = -S_inv @ (g_cam - np.einsum("pne,ne->p", BCi, g_dot))
    d_dot = -np.einsum("nde,ne->nd", Cinv, g_dot + np.einsum("pnd,p->nd", B, d_cam)) * free
    # (For F = e^T e: F(h) ~ F + 2 g^T h + h^T H h, and the damped step has H h = -g - lam diag(H) h.)
    predicted = -(g_cam @ d_cam + np.sum(g_dot * d_dot)) + lam * (diag_A @ d_cam**2 + np.sum(diag_C * d_dot**2))
    return d_cam, d_dot, predicted, S_inv


def _stepped(K, dist, rvecs, tvecs, card, d_cam, d_dot, intrinsics, terms):
    """The unknowns after the step ``(d_cam, d_dot)`` (`_solve`'s), as new arrays."""
    nk, ni = len(intrinsics), len(intrinsics) + len(terms)
    K, dist = K.copy(), dist.copy()
    for k, step in zip(intrinsics, d_cam):
        K[_FOCAL_CENTRE[k]] += step
    dist[terms] += d_cam[nk:ni]
    poses = d_cam[ni:].reshape(-1, 6)
    return (K, dist, [r + s[:3, None] for r, s in zip(rvecs, poses)], [t + s[3:, None] for t, s in zip(tvecs, poses)],
            card + d_dot)


def dot_bundle(rows, points, K, dist, rvecs, tvecs, card, terms, fixed, intrinsics=(0, 1, 2, 3), max_iter=300,
               tol=1e-6) -> DotBundle:
    """See the module's contract. ``rows``: per view, the indices (M_i,) of its dots in ``card`` (N, 3, the
    start); ``points`` (M_i, 2) their images; ``K, dist, rvecs, tvecs``: the start (``dist`` in any of
    OpenCV's layouts); ``terms``: which of its 14 distortion terms to fit; ``fixed``: the gauge's second dot
    (``1 <= fixed <= N - 2``); ``intrinsics``: which of ``(fx, fy, cx, cy)`` to fit (0-3; the others stay as
    ``K`` has them, and their deviations are 0). Stops when a step lowers the cost by less than ``tol`` of the
    residuals' variance per degree of freedom (the unknowns then within about ``sqrt(tol)`` of their
    deviations of the minimum)."""
    rows = [np.asarray(r, dtype=np.int64) for r in rows]
    points = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points]
    card = np.array(card, dtype=np.float64)
    n = len(card)
    if not 1 <= fixed <= n - 2:
        raise ValueError(f"the gauge's fixed dot must be in 1..{n - 2}, got {fixed}")
    if len(rows) != len(points) or any(len(r) != len(p) for r, p in zip(rows, points)):
        raise ValueError("each view needs one image point per dot it shows")
    terms, intrinsics = np.asarray(terms, dtype=np.int64), np.asarray(intrinsics, dtype=np.int64)
    K = np.array(K, dtype=np.float64)
    d = np.ravel(dist).astype(np.float64)
    dist = np.zeros(14)
    dist[:len(d)] = d
    rvecs = [np.asarray(r, dtype=np.float64).reshape(3, 1) for r in rvecs]
    tvecs = [np.asarray(t, dtype=np.float64).reshape(3, 1) for t in tvecs]
    free, entered = _free_coordinates(rows, n, fixed)
    keep = [entered[r] for r in rows]
    rows, points = [r[k] for r, k in zip(rows, keep)], [p[k] for p, k in zip(points, keep)]
    m = sum(len(r) for r in rows)
    dof = 2 * m - (len(intrinsics) + len(terms) + 6 * len(rows) + int(free.sum()))
    try:
        state, cost, sse, blocks, it, converged = _minimise(rows, points, (K, dist, rvecs, tvecs, card), intrinsics,
                                                            terms, free, max_iter, tol, max(dof, 1))
        *_, S_inv = _solve(*blocks, free, 0.0)
    except np.linalg.LinAlgError:
        raise ValueError("these views do not fix the camera and each dot (too few, or all alike?)") from None
    K, dist, rvecs, tvecs, card = state
    var = np.diag(S_inv) * (cost / dof if dof > 0 else np.inf)
    with np.errstate(invalid="ignore"):  # (a variance rounded below zero: views that hardly fix it, inf)
        std = np.where(var >= 0, np.sqrt(np.abs(var)), np.inf)
    nk, ni = len(intrinsics), len(intrinsics) + len(terms)
    std_int = np.zeros(18)
    std_int[intrinsics] = std[:nk]
    std_int[4 + terms] = std[nk:ni]
    return DotBundle(rms_px=float(np.sqrt(cost / m)), K=K, dist=dist, rvecs=rvecs, tvecs=tvecs, card=card,
                     std_intrinsics=std_int, std_poses=std[ni:].reshape(-1, 6),
                     per_view_rms_px=np.sqrt(sse / np.array([len(r) for r in rows])), free=free,
                     left_out=int(sum(len(k) - k.sum() for k in keep)), iterations=it,
                     converged=converged)


def _minimise(rows, points, state, intrinsics, terms, free, max_iter, tol, dof):
    """Levenberg-Marquardt from ``state``: ``(state, cost, per_view_sse, blocks, iterations, converged)`` at
    the end, ``blocks`` `_linearise`'s there; ``dof`` the residuals' degrees of freedom (`dot_bundle`'s stop)."""
    cost, sse, *blocks = _linearise(rows, points, *state, intrinsics, terms)
    floor = 1e-18 * sum(2 * len(r) for r in rows)  # residuals of 1e-9 px: exact data, at the minimum
    lam, nu = 1e-6, 2.0
    for it in range(1, max_iter + 1):
        d_cam, d_dot, predicted, _ = _solve(*blocks, free, lam)
        trial = _stepped(*state, d_cam, d_dot, intrinsics, terms)
        t_cost, t_sse, *t_blocks = _linearise(rows, points, *trial, intrinsics, terms)
        if t_cost < cost:
            done = cost - t_cost < tol * t_cost / dof or t_cost < floor
            # Nielsen's damping update, from how well the model predicted the step: with lam / 10 at each
            # success, steps alternately overshot and recovered along the nearly degenerate directions of
            # views seen almost head-on (100 steps, not converged, at 0.1 rad of tilt).
            rho = (cost - t_cost) / predicted if predicted > 0 else 1.0
            lam, nu = lam * max(1 / 3, 1 - (2 * rho - 1) ** 3), 2.0
            state, cost, sse, blocks = trial, t_cost, t_sse, t_blocks
            if done:
                return state, cost, sse, blocks, it, True
        else:
            lam, nu = lam * nu, 2 * nu
            if lam > 1e8:  # no step lowers it: at the minimum to rounding
                return state, cost, sse, blocks, it, True
    return state, cost, sse, blocks, max_iter, False
