"""The whole system (seed Section V-B): image + camera -> every circle's 3-D pose, camera and world frames.

Steps: the image stage (`ellipses.find_ellipses`: edge points undistorted to
the image plane before the fit, the seed's order), circle pose from each
image-plane conic (`pose.circle_pose`, both solutions), then the two-fold
ambiguity resolved when there is information to resolve it:

- ``coplanar``: all circles lie on one plane. Each solution's normal votes;
  the normal with most circles within ``COPLANAR_TOL_DEG`` of it wins, its
  mean over those circles is the plane's normal, and each circle takes its
  solution nearest to it. A circle with no solution within the tolerance,
  or whose centre lies off the common plane by more than ``PLANE_TOL`` of
  its radius, is reported as an outlier (``chosen: null``), not forced.
  Where another normal has as many votes (a single circle's two solutions
  tie), nothing is chosen and the result has a ``warning``.
- ``second`` image with ``shift``: the seed's two views (camera moved
  ``shift`` along its +z), which also gives each circle's radius
  (`pose.two_view_pose`); circles are matched between the views by their
  image centres, which move radially from the principal point.
- ``target``: the known layout (`_match_target`): ids, each circle's
  solution from the target's plane, and the target's pose, matched in the
  image, where small dots' own depths (a few percent off) do not enter. The
  target's normals face away from the camera unless ``handedness="front"``.
  A target of circles about one centre (a washer's or a rim's edges, a ring
  marker) is matched to nested ellipses instead (`_with_concentric`): the
  true solutions of concentric circles share the centre and the normal, the
  false ones do not quite (`pose.concentric`); its turn about the normal is
  not known.
- nothing: both solutions, ``chosen: null``.

Each single-view solution also carries how well the image fixes it:
``center_std`` (standard deviations of x, y, z in the camera frame) and
``normal_std_deg`` (the normal's RMS angular error), the image fit's
covariance carried through the pose (`pose.uncertainty`); measured on
rendered plates, the actual errors' RMS is within 10% of them.

``sphere=True`` locates spheres instead (`pose.sphere_center`).
World-frame poses use the camera file's ``R``, ``T`` (``X_cam = R X_world + T``).
"""

from __future__ import annotations

import math
import numbers

import cv2
import numba
import numpy as np

from ._csv import table
from .camera_file import as_camera
from .target import as_target
from .conics import conic_to_ellipse
from .ellipses import WARNING_COLOUR, draw_ellipse, find_ellipses, grey_canvas, save_picture
from .pose.uncertainty import angle_std_deg, pose_covariance
from .pose import circle_pose, sphere_center, two_view_pose
from .pose.cone import status_message

__all__ = ["COPLANAR_TOL_DEG", "locate"]

COPLANAR_TOL_DEG = 3.0
PLANE_TOL = 0.5  # of the radius


def _vec(a):
    return None if a is None else [float(x) for x in a]


def _choose_coplanar(normals, valid, centers, radius):
    """Common normal by voting; returns (chosen index or None per circle, plane normal, plane offset,
    ambiguous: whether another normal has as many votes, when nothing is chosen)."""
    cands = normals[valid]
    if not len(cands):
        return [None] * len(normals), None, None, False
    cos_tol = np.cos(np.radians(COPLANAR_TOL_DEG))
    # Each candidate's votes: the circles with a solution within the tolerance of it (the first of the most).
    votes = ((np.einsum("nja,ma->njm", normals, cands) > cos_tol) & valid[..., None]).any(axis=1).sum(axis=0)
    best = cands[np.argmax(votes)]
    if (cands[votes == votes.max()] @ best <= cos_tol).any():
        # Another plane as well supported: one circle (its two solutions tie), or the false solutions agreeing.
        return [None] * len(normals), None, None, True
    for _ in range(2):  # vote, then refine the common normal on its inliers
        dots = np.where(valid, normals @ best, -2.0)
        k = np.argmax(dots, axis=1)
        ok = dots[np.arange(len(k)), k] > cos_tol
        if not ok.any():
            return [None] * len(normals), None, None, False
        m = normals[np.arange(len(k)), k][ok].mean(axis=0)
        best = m / np.linalg.norm(m)
    chosen = [int(k[i]) if ok[i] else None for i in range(len(k))]
    pts = np.array([centers[i, c] for i, c in enumerate(chosen) if c is not None])
    offset = float(np.median(pts @ best))
    for i, c in enumerate(chosen):
        if c is not None and abs(centers[i, c] @ best - offset) > PLANE_TOL * radius:
            chosen[i] = None
    return chosen, best, offset, False


def _kabsch(src, dst):
    """R, t minimising |R src + t - dst| (rows are points, ``(..., N, 3)``: batched over the leading axes)."""
    cs, cd = src.mean(axis=-2, keepdims=True), dst.mean(axis=-2, keepdims=True)
    U, _, Vt = np.linalg.svd(np.swapaxes(src - cs, -1, -2) @ (dst - cd))
    V, Ut = np.swapaxes(Vt, -1, -2), np.swapaxes(U, -1, -2)
    V[..., :, 2] *= np.sign(np.linalg.det(V @ Ut))[..., None]  # V diag(1, 1, det) U^T: a rotation, not a reflection
    R = V @ Ut
    return R, (cd - cs @ np.swapaxes(R, -1, -2))[..., 0, :]


@numba.njit(cache=True, error_model="numpy")
def _triple_pose(src, dst):
    """R, t carrying each point triple ``src`` (m, 3, 3) (rows ``p0, p1, p2``) onto ``dst``'s: ``p0`` onto
    ``p0``, the direction to ``p1`` onto its, and the triple's plane onto its. Where the triples are
    congruent (a hypothesis of `_match_target` on a plane of the target) that is `_kabsch`'s exact fit,
    without a batched SVD's 3 us a triple; NaN where ``p0, p1, p2`` are collinear. Compiled: numpy's calls
    for the 8640 triples of an rct photograph took 2.8 ms, this 0.5."""
    m = src.shape[0]
    R, t = np.empty((m, 3, 3)), np.empty((m, 3))
    Fs, Fd = np.empty((3, 3)), np.empty((3, 3))
    for h in range(m):
        _triple_frame(src[h], Fs)
        _triple_frame(dst[h], Fd)
        for i in range(3):
            for j in range(3):
                R[h, i, j] = Fd[i, 0] * Fs[j, 0] + Fd[i, 1] * Fs[j, 1] + Fd[i, 2] * Fs[j, 2]
        for i in range(3):
            t[h, i] = dst[h, 0, i] - (R[h, i, 0] * src[h, 0, 0] + R[h, i, 1] * src[h, 0, 1]
                                      + R[h, i, 2] * src[h, 0, 2])
    return R, t


@numba.njit(cache=True, error_model="numpy", inline="always")
def _triple_frame(p, F):
    """Into ``F``'s columns: ``e1`` toward ``p[1]`` from ``p[0]``, ``e2``, ``e3`` toward ``p[2]``, orthonormal
    and right-handed."""
    e1x, e1y, e1z = p[1, 0] - p[0, 0], p[1, 1] - p[0, 1], p[1, 2] - p[0, 2]
    k = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / k, e1y / k, e1z / k
    e3x, e3y, e3z = p[2, 0] - p[0, 0], p[2, 1] - p[0, 1], p[2, 2] - p[0, 2]
    d = e3x * e1x + e3y * e1y + e3z * e1z
    e3x, e3y, e3z = e3x - d * e1x, e3y - d * e1y, e3z - d * e1z
    k = math.sqrt(e3x * e3x + e3y * e3y + e3z * e3z)
    e3x, e3y, e3z = e3x / k, e3y / k, e3z / k
    F[0, 0], F[1, 0], F[2, 0] = e1x, e1y, e1z
    F[0, 1], F[1, 1], F[2, 1] = e3y * e1z - e3z * e1y, e3z * e1x - e3x * e1z, e3x * e1y - e3y * e1x
    F[0, 2], F[1, 2], F[2, 2] = e3x, e3y, e3z


_PNP_SCALE = np.diag([1000.0, 1000.0, 1.0])


def _pnp(X, rays, R, t):
    """The pose ``(R, t)`` refined (``cv2.solvePnP``, from ``R, t``) so that the points ``X`` project on their
    ``rays`` (``(x / z, y / z)``); None where it fails.

    The rays go in scaled to pixel-like units (``_PNP_SCALE`` as the camera matrix): solvePnP's
    Levenberg-Marquardt stops on tolerances meant for pixels, and on the rays themselves (an identity
    camera matrix) it stopped with a rendered plate's pose 0.46 mm and 0.1 degrees short of its least-squares
    minimum at 864 mm (cost 2e-8 against 1.2e-11; any scale from 100 up reaches the minimum).
    """
    ok, rvec, tvec = cv2.solvePnP(X, rays * _PNP_SCALE[0, 0], _PNP_SCALE, None, cv2.Rodrigues(R)[0],
                                  np.array(t, dtype=float), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    return (cv2.Rodrigues(rvec)[0], tvec.ravel()) if ok else None


def _grow(tc, rays, R, t, spacing, rounds=10):
    """Refine a target pose hypothesis on every circle it explains, in the image.

    A hypothesis from one pair and one circle's normal is only as good as
    that normal and those two depths: on real 9 px dots the normal is a few
    degrees off and a dot's own distance a few percent, which puts the far
    side of a grid a whole spacing from its dots. Each round pairs the target
    circles whose projection falls within ``0.4 spacing`` of a detected
    circle's (``rays`` (n, 2): each detected circle's ``(x / z, y / z)``) and refits
    the pose to those image positions (``cv2.solvePnP`` from the current
    pose), so the match grows outward from the pair and no circle's noisy
    depth enters.
    """
    pairs = None
    for _ in range(rounds):
        pred = tc @ R.T + t
        if not np.all(pred[:, 2] > 0):
            break
        d, k = _nearest_within(rays, np.ascontiguousarray(pred[:, :2] / pred[:, 2:]), 0.4 * spacing / pred[:, 2])
        near = np.isfinite(d)
        if near.sum() < 4:
            break
        last, pairs = pairs, np.where(near, k, -1)
        if last is not None and np.array_equal(pairs, last):
            break  # the same pairs as the last refit's, whose minimum this is
        refit = _pnp(tc[near], rays[k[near]], R, t)
        if refit is None:
            break
        R2, t2 = refit
        # np.allclose's test (its rtol 1e-5 decides), written out: the call cost a tenth of the target search.
        done = bool(np.all(np.abs(R2 - R) <= 1e-10 + 1e-5 * np.abs(R))
                    and np.all(np.abs(t2 - t) <= 1e-10 * np.linalg.norm(t) + 1e-5 * np.abs(t)))
        R, t = R2, t2
        if done:
            break
    return R, t


def _refit_pose(X_target, c_cam, R, t):
    """The target's pose from its matched circles' centres: in 3-D (`_kabsch`), or to their directions alone
    (``cv2.solvePnP`` from ``R, t``) where the 3-D fit misses them in the image by over twice as much.

    A circle's depth comes from its own size: on rendered plates it is as good
    as its direction and pins the tilt of a head-on plate, which directions
    alone hardly do; on real 9 px dots it is a few percent off, and the 3-D fit
    then tilts the target by degrees.
    """
    def miss(R, t):  # RMS angle between the circles' directions and the pose's
        p = X_target @ R.T + t
        return np.sqrt(np.mean(np.sum((p[:, :2] / p[:, 2:] - c_cam[:, :2] / c_cam[:, 2:]) ** 2, axis=1)))

    R3, t3 = _kabsch(X_target, c_cam)
    refit = _pnp(X_target, c_cam[:, :2] / c_cam[:, 2:], R, t)
    if refit is None:
        return R3, t3
    return (R3, t3) if miss(R3, t3) <= 2 * miss(*refit) else refit


@numba.njit(cache=True)
def _cell_grid(pts, reach):
    """The points ``pts`` (n, 2), n > 0, sorted into square cells twice a typical query's ``reach`` wide (so that
    such a query looks in 1 to 2 x 2 of them; at most a million cells), row by row:
    ``(x0, y0, per_cell, nx, ny, order, start)``, cell ``c`` holding ``order[start[c]:start[c + 1]]``; a
    point's cell is ``int((x - x0) * per_cell)`` across (rows alike).

    By multiplication, here and in `_nearest_in`: the target search's queries (270 000 on an rct photograph)
    spent about a sixth of their time in divisions (0.77-0.95 of it without them). Both sides round the same
    monotone way, so a query's cells still hold every point within its reach."""
    n = pts.shape[0]
    x0, y0 = pts[:, 0].min(), pts[:, 1].min()
    span = max(pts[:, 0].max() - x0, pts[:, 1].max() - y0)
    per_cell = 1.0 / max(2.0 * reach, span / 1000.0, 1e-300)
    nx, ny = int((pts[:, 0].max() - x0) * per_cell) + 1, int((pts[:, 1].max() - y0) * per_cell) + 1
    cid = np.empty(n, np.int64)
    for i in range(n):
        cid[i] = int((pts[i, 1] - y0) * per_cell) * nx + int((pts[i, 0] - x0) * per_cell)
    order = np.argsort(cid, kind="mergesort")
    start = np.zeros(nx * ny + 1, np.int64)
    for i in range(n):
        start[cid[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    return x0, y0, per_cell, nx, ny, order, start


@numba.njit(cache=True, inline="always")
def _nearest_in(grid, pts, x, y, reach):
    """The nearest of ``pts`` to ``(x, y)`` if within ``reach``: ``(squared distance, index)``, or
    ``(reach^2, n)``; from the cells of ``grid`` (`_cell_grid`) that the square of side ``2 reach`` round it
    meets."""
    x0, y0, per_cell, nx, ny, order, start = grid
    best, bi = reach * reach, pts.shape[0]
    lo_x, hi_x = (x - reach - x0) * per_cell, (x + reach - x0) * per_cell
    lo_y, hi_y = (y - reach - y0) * per_cell, (y + reach - y0) * per_cell
    if not (hi_x >= 0 and lo_x < nx and hi_y >= 0 and lo_y < ny):  # off the grid (NaN too)
        return best, bi
    gx0, gx1 = int(lo_x) if lo_x > 0 else 0, int(hi_x) if hi_x < nx else nx - 1
    gy0, gy1 = int(lo_y) if lo_y > 0 else 0, int(hi_y) if hi_y < ny else ny - 1
    for gy in range(gy0, gy1 + 1):
        for o in range(start[gy * nx + gx0], start[gy * nx + gx1 + 1]):  # (a row's cells are consecutive)
            i = order[o]
            dx, dy = pts[i, 0] - x, pts[i, 1] - y
            d2 = dx * dx + dy * dy
            if d2 < best:
                best, bi = d2, i
    return best, bi


@numba.njit(cache=True)
def _nearest_within(pts, q, reach):
    """For each query point ``q[m]`` (m, 2), the nearest of ``pts`` (n, 2) if it lies within ``reach[m]``:
    ``(distance, index)``, ``(inf, n)`` where none does.

    By a grid of cells (`_cell_grid`, `_nearest_in`), written out: scipy's KD-tree answers in 250 ns a query,
    which the target search (`_score_poses`) asks about a million times an image.
    """
    n, m = pts.shape[0], q.shape[0]
    dist, idx = np.full(m, np.inf), np.full(m, n)
    if n == 0 or m == 0:
        return dist, idx
    grid = _cell_grid(pts, np.median(reach))
    for j in range(m):
        d2, i = _nearest_in(grid, pts, q[j, 0], q[j, 1], reach[j])
        if i < n:
            dist[j], idx[j] = math.sqrt(d2), i
    return dist, idx


SIZE_TOL = 1.3  # `_score_poses`: a projected circle's size within 30% of the detected one's


@numba.njit(cache=True)
def _score_poses(R, t, spacing, pts, radius, rays, sizes):
    """How many of the target circles ``pts`` (k, 3) of ``radius`` (k,) project within a quarter ``spacing``
    of a detected circle's ray (``rays`` (n, 2)), the nearest one, and within 30% of its angular size
    (``sizes`` (n,); none: empty), for each pose ``R`` (m, 3, 3), ``t`` (m, 3) at ``spacing`` (m,); -1 where
    some target circle is behind the camera. Compiled, with no (m, k) arrays: numpy's took 100 bytes per
    projection, in blocks, and 4x the time."""
    m, k, n = R.shape[0], pts.shape[0], rays.shape[0]
    out = np.zeros(m, np.int64)
    u, v, z = np.empty(k), np.empty(k), np.empty(k)
    last = np.full(n, -1)  # the last pose that counted each ray: each counts once a pose
    ahead = t[:, 2] > 0  # (a typical reach: at the depth of the target's origin)
    grid = _cell_grid(rays if n else np.zeros((1, 2)), np.median(0.25 * spacing[ahead] / t[ahead, 2]) if ahead.any()
                      else 1.0)
    for h in range(m):
        front = True
        for c in range(k):
            p0, p1, p2 = pts[c, 0], pts[c, 1], pts[c, 2]
            zc = R[h, 2, 0] * p0 + R[h, 2, 1] * p1 + R[h, 2, 2] * p2 + t[h, 2]
            if not zc > 0:
                front = False
                break
            z[c] = zc
            u[c] = (R[h, 0, 0] * p0 + R[h, 0, 1] * p1 + R[h, 0, 2] * p2 + t[h, 0]) / zc
            v[c] = (R[h, 1, 0] * p0 + R[h, 1, 1] * p1 + R[h, 1, 2] * p2 + t[h, 1]) / zc
        if not front:
            out[h] = -1
            continue
        if n == 0:
            continue
        count = 0
        for c in range(k):
            reach = 0.25 * spacing[h] / z[c]
            d2, i = _nearest_in(grid, rays, u[c], v[c], reach)
            if i < n and last[i] != h:
                ratio = sizes[i] * z[c] / radius[c] if sizes.shape[0] else 1.0
                if 1.0 / SIZE_TOL < ratio < SIZE_TOL:
                    last[i] = h
                    count += 1
        out[h] = count
    return out


# Targets with more circles score each pose hypothesis first on this many of them, then the `SAMPLE_BEST` best
# in full. 20 (was 100): the rct photographs' 8640 hypotheses a 10 x 10 card took 18 ms to score in full, 7 ms
# so; the same ids and poses on all 15, every id right on the big grids of bench_locate.py, in half the time.
SAMPLE_CIRCLES = 20
SAMPLE_BEST = 1000
BLOCK = 2**18  # distances between detected and projected target circles formed at a time (`_match_target`)
GROWN = 12  # `_match_target`'s distinct best hypotheses, each grown to all it explains


def _spread(points, k):
    """Indices of ``k`` of ``points`` (n, 3) spread over them: farthest-point sampling, from the point farthest
    from the first, so that the layout's extremes are in (where a labelling shifted by a step differs)."""
    d = np.linalg.norm(points - points[0], axis=1)
    chosen = [int(np.argmax(d))]
    d = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


def _concentric(target) -> bool:
    return len(target) > 1 and np.ptp(target.center, axis=0).max() == 0


def check_matchable(target):
    """``target``, or a ValueError where it cannot be matched: `_match_target` needs 3 of the layout's circles,
    and pairs of them apart; `_with_concentric`, 2 or more about one centre, on one plane, of other radii.
    (Such targets said "matches none of the circles: check its pitch and radii".)"""
    if _concentric(target):
        if np.ptp(target.normal, axis=0).max() > 1e-9 or len(np.unique(target.radius)) < len(target):
            raise ValueError("a target's concentric circles must share the normal and have radii of their own")
    elif len(target) < 3:
        raise ValueError(f"a target is matched by 3 or more of its circles, or by 2 or more about one centre (this "
                         f"one has {len(target)} circle{'s' * (len(target) > 1)} apart): locate such circles with "
                         "their radius instead")
    return target


def _match_target(target, centers, normals, valid, prefer=None, sizes=None, facing=-1.0):
    """Ids of the detected circles from the target's layout, with no pose known.

    Every pair (detected circle, its nearest detected neighbour) against every
    target pair at the same distance gives, with each of the two solutions of
    the first circle, a hypothesis for the target's pose (`_triple_pose`); the
    one that puts the most target circles on detected ones, each detected one
    counted once, wins (ties, e.g. a symmetric
    grid's 180-degree turn, go to the smallest ``prefer(R, t)``, e.g. the
    distance to the pose that the camera file's world frame implies), and
    grows to every circle it explains (`_grow`). A detected circle takes the
    id of the target circle projected nearest it, within that circle's
    projected radius, and of its two
    solutions the one whose normal is nearer the target's. ``sizes``: each
    detected circle's angular radius (its radius over its distance), if
    known; then a target circle counts only where its projected size is
    within 30% of it, which tells a grid's turns apart by its odd-sized
    circles (the big origin dot). Returns ``(ids per detected circle or -1,
    chosen solution per circle, R, t, ambiguous)``, ``ambiguous`` when another
    labelling explains as many circles. ``facing``: -1 where the target's
    normals face away from the camera, +1 where they face it.
    """
    n = len(centers)
    tc, tn = target.center, target.normal
    if n < 3:
        return [-1] * n, [None] * n, None, None, False
    # Each detected circle's ray: its solutions' centres differ along it by a few percent at most.
    ok = valid.any(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ray = centers[:, :, :2] / centers[:, :, 2:]  # (n, 2 solutions, 2)
    # The valid solutions' mean; far from everything where none is valid.
    rays = np.where(valid.all(axis=1)[:, None], (ray[:, 0] + ray[:, 1]) / 2,
                    np.where(valid[:, :1], ray[:, 0], ray[:, 1]))
    rays[~ok] = 1e9
    rays_ok = np.ascontiguousarray(rays[ok])
    size_ok = np.zeros(0) if sizes is None else np.ascontiguousarray(np.asarray(sizes, dtype=float)[ok])

    def scores(R, t, spacing, subset=None):
        """`_score_poses` of the poses ``R`` (m, 3, 3), ``t`` (m, 3) at spacings (m,), on the target's circles
        (``subset`` (k,): only those)."""
        pts, radius = (tc, target.radius) if subset is None else (tc[subset], target.radius[subset])
        return _score_poses(np.ascontiguousarray(R, dtype=float), np.ascontiguousarray(t, dtype=float),
                            np.asarray(spacing, dtype=float), np.ascontiguousarray(pts, dtype=float),
                            np.asarray(radius, dtype=float), rays_ok, size_ok)

    rays3 = np.c_[rays, np.ones(n)]
    t_dist = np.linalg.norm(tc[:, None] - tc[None], axis=2)
    # Seeds: the circles nearest the middle of the detected ones, which have neighbours on every side; a
    # dozen is plenty (each is tried against every target pair) and keeps the search to a fraction of a second.
    middle = np.median(rays[ok], axis=0)
    seeds = [i for i in np.argsort(np.linalg.norm(rays - middle, axis=1)) if ok[i]][:12]
    srcs, dsts, spacings = [], [], []  # each hypothesis' point triples and the pair's spacing
    for i in seeds:
        for si in range(2):
            if not valid[i, si]:
                continue
            ci, ni = centers[i, si], normals[i, si]
            # The other circles' rays met with this solution's plane: their own depths (a few percent off
            # on small dots) would make the pair's spacing too uncertain to look up.
            with np.errstate(divide="ignore", invalid="ignore"):
                on_plane = rays3 * ((ni @ ci) / (rays3 @ ni))[:, None]
            gap = np.linalg.norm(on_plane - ci, axis=1)
            gap[i] = np.inf
            gap[~np.isfinite(gap) | (on_plane[:, 2] <= 0)] = np.inf
            j = int(np.argmin(gap))
            dist = gap[j]
            if not np.isfinite(dist):
                continue
            a, b = np.nonzero(np.abs(t_dist - dist) <= 0.15 * dist)
            if not len(a):
                continue
            # Pose from the two centres and the normal, the detected ones scaled (along their rays, so
            # that the image stays) to the target pair's spacing: depths from small dots' sizes are
            # some percent off, which a rigid fit would turn into a rotation.
            L = t_dist[a, b][:, None, None]
            srcs.append(np.stack([tc[a], tc[b], tc[a] + tn[a] * L[:, 0]], axis=1))
            dsts.append(np.array([ci, on_plane[j], ci + facing * ni * dist]) * (L / dist))
            spacings.append(np.full(len(a), dist))
    full = np.zeros(0, np.int64)  # each hypothesis' score
    if srcs:
        R_all, t_all = _triple_pose(np.concatenate(srcs), np.concatenate(dsts))
        dist_all = np.concatenate(spacings)
        if len(tc) > SAMPLE_CIRCLES:
            # Many circles: every hypothesis scored first on circles spread over the whole target (on a
            # periodic grid, a hypothesis shifted by a step differs from the right one only at the target's
            # edges: a sample of the circles round its pair cannot tell them apart), and the best in full.
            first = scores(R_all, t_all, dist_all, _spread(tc, SAMPLE_CIRCLES))
            full = np.full(len(first), -1)
            leaders = np.argsort(-first, kind="stable")[:SAMPLE_BEST]
            full[leaders] = scores(R_all[leaders], t_all[leaders], dist_all[leaders])
        else:
            full = scores(R_all, t_all, dist_all)
    # The best dozen distinct hypotheses, each grown to all it explains and scored again: a hypothesis
    # from one pair sees only the circles near it, where a symmetric grid's turns look alike.
    grown, seen = [], np.empty((GROWN, len(tc), 3))  # (the layouts of those grown, as their hypotheses put them)
    for h in np.argsort(-full, kind="stable").tolist():
        if full[h] < 3 or len(grown) == GROWN:
            break
        R, t, dist = R_all[h], t_all[h], float(dist_all[h])
        pred = tc @ R.T + t
        if grown and np.min(np.mean(np.linalg.norm(pred - seen[:len(grown)], axis=2), axis=1)) < 0.5 * dist:
            continue
        seen[len(grown)] = pred
        R, t = _grow(tc, rays_ok, R, t, dist)
        grown.append((int(scores(R[None], t[None], [dist])[0]), R, t, dist))
    if not grown:
        return [-1] * n, [None] * n, None, None, False
    top = max(g[0] for g in grown)
    best = [g for g in grown if g[0] == top]
    if prefer is not None:
        best.sort(key=lambda g: prefer(g[1], g[2]))
    _, R, t, dist = best[0]
    pred = tc @ R.T + t
    # Another labelling as good (a symmetric target whose odd circles were not seen): the ids are a guess.
    ambiguous = any(np.mean(np.linalg.norm(tc @ g[1].T + g[2] - pred, axis=1)) > 0.5 * dist for g in best[1:])
    ids, chosen = [-1] * n, [None] * n
    if not np.all(pred[:, 2] > 0):
        return ids, chosen, R, t, ambiguous
    # Each detected circle's nearest projected target circle, taken within its own projected radius (the
    # nearer of two detected circles keeps it); of the circle's two solutions, the one whose normal is
    # nearer the target's there.
    proj = pred[:, :2] / pred[:, 2:]
    near, d_near = np.empty(n, np.int64), np.empty(n)
    # Rays a block at a time: all n x k distances at once raised bench_locate.py's 30 x 40 grid's peak from 92 to
    # 108 MB, and grow as n k.
    step = max(1, BLOCK // len(tc))
    for i0 in range(0, n, step):
        d = np.linalg.norm(proj - rays[i0:i0 + step, None], axis=2)
        near[i0:i0 + step] = np.argmin(d, axis=1)
        d_near[i0:i0 + step] = d[np.arange(len(d)), near[i0:i0 + step]]
    alignment = np.abs(np.einsum("nsa,na->ns", normals, tn[near] @ R.T))  # (n, 2 solutions)
    taken = {}
    for i in np.nonzero(ok)[0].tolist():
        k = int(near[i])
        if d_near[i] * pred[k, 2] >= target.radius[k] or (k in taken and taken[k][0] <= d_near[i]):
            continue
        if sizes is not None and abs(np.log(sizes[i] * pred[k, 2] / target.radius[k])) >= np.log(1.5):
            continue
        if k in taken:
            ids[taken[k][1]], chosen[taken[k][1]] = -1, None
        taken[k] = (d_near[i], i)
        ids[i], chosen[i] = int(target.ids[k]), max((s for s in range(2) if valid[i, s]),
                                                     key=lambda s: alignment[i, s])
    return ids, chosen, R, t, ambiguous


def _positive(x) -> bool:
    """Whether ``x`` is one finite real number > 0."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def locate(image, camera, radius=None, *, coplanar=False, second=None, shift=None, sphere=False,
           polarity="auto", target=None, handedness="back", threads=1, params=None) -> dict:
    """Locate every circle (or sphere) in an image; the `circlepose locate` result as a dict.

    ``target`` (a `target.Target`, or a target file's dict or path) matches the circles to its ids, chooses each
    one's solution from the layout, and adds the target's pose
    (``R_cam_from_target``, ``t_cam_from_target``; with the camera's pose also
    ``R_world_from_target``, ``t_world_from_target``). Each circle's own radius
    from the target is used; ``radius`` (which may be None) is then the size of the circles that the layout
    does not have. A target of circles about one centre (a washer's edges) is matched to nested ellipses
    (`_with_concentric`), each copy of it in view (``target_poses``, and each circle's ``instance``); a pose's
    turn about the normal is not known (``turn_about_normal: None``).
    ``handedness``: whether
    the target's normals (its +z) point toward the camera (``"front"``, as
    `calibrate images` has it by default) or away (``"back"``, the default);
    it decides how a mirror-symmetric layout is labelled. ``threads`` and ``params`` (the blob detection's
    `detect.DetectParams`, whose polarity then holds): `ellipses.find_ellipses`'.
    ``camera``: a camera, or a camera file's dict or path (`camera_file.as_camera`); ``image`` and ``second``:
    arrays, or image files' paths.
    """
    if handedness not in ("front", "back"):
        raise ValueError(f"handedness must be 'front' or 'back', got {handedness!r}")
    # (Each of these was taken silently, the one ignored.)
    if sphere and (coplanar or second is not None or target is not None):
        raise ValueError("sphere=True does not combine with coplanar, second or target")
    if (second is None) != (shift is None):
        raise ValueError("second and shift go together: the second image, and the camera's move along its +z")
    if shift is not None and not (isinstance(shift, numbers.Real) and math.isfinite(shift) and shift != 0):
        raise ValueError(f"shift must be a finite number other than 0, got {shift!r}")
    if target is not None and coplanar:  # (coplanar was ignored)
        raise ValueError("target does not combine with coplanar: the layout chooses the solutions")
    if second is not None and (target is not None or coplanar):
        raise ValueError("second does not combine with target or coplanar: the two views choose the solutions")
    if second is not None and radius is not None:  # (it was ignored)
        raise ValueError("radius does not combine with second: the two views measure each circle's radius")
    if camera is None:  # (without one no ellipse has an image-plane conic: the result would be empty)
        raise TypeError("locate needs the camera (a TsaiCamera, OpenCVCamera or DivisionCamera, a camera file's dict "
                        "or its path)")
    camera = as_camera(camera)
    target = None if target is None else check_matchable(as_target(target))
    if (radius is not None or target is None and (second is None or sphere)) and not _positive(radius):
        # (Every circle's pose would carry the same error: the call's, not theirs. Two views measure the radius.)
        raise ValueError(f"radius must be a finite number > 0 (or give a target, whose circles have theirs), "
                         f"got {radius!r}")
    found = [f for f in find_ellipses(image, camera=camera, polarity=polarity, params=params, threads=threads)
             if "conic_image" in f]
    out = []
    if sphere:
        if not found:
            return {"spheres": []}
        centers, status = sphere_center(np.array([f["conic_image"] for f in found]), camera.focal, radius,
                                        return_status=True)
        for f, c, s in zip(found, centers, status):
            rec = _ellipse_part(f)
            ok = s == 0
            rec["center"] = _vec(c) if ok else None
            rec["center_world"] = _vec(camera.camera_to_world(c)) if ok else None
            if not ok:
                rec["error"] = status_message(s)
            out.append(rec)
        return {"spheres": out}
    if not found:
        return {"circles": []}
    conics = np.array([f["conic_image"] for f in found])
    if target is not None:
        facing = 1.0 if handedness == "front" else -1.0
        if _concentric(target):
            return _with_concentric(found, conics, camera, target, radius, facing)
        return _with_target(found, conics, camera, target, radius, facing)
    if second is not None:
        return {"circles": _two_view(found, conics, camera, second, shift, polarity, params, threads)}
    pose = circle_pose(conics, camera.focal, radius)
    std = _pose_std(found, camera, radius, pose)
    chosen = [None] * len(found)
    plane = None
    ambiguous = False
    if coplanar:
        chosen, n_plane, d_plane, ambiguous = _choose_coplanar(pose.normal, pose.valid, pose.center, radius)
        if n_plane is not None:
            plane = {"normal": _vec(n_plane), "offset": d_plane,
                     "normal_world": _vec(camera.R.T @ n_plane)}
    for i, f in enumerate(found):
        rec = _ellipse_part(f)
        rec["solutions"] = sols = _solutions(pose, i, std)
        k = chosen[i]
        if len(sols) == 1 and not coplanar:
            k = 0  # head-on: nothing to choose
        rec["chosen"] = k
        if coplanar and k is None and not ambiguous:
            rec["outlier"] = True
        if k is not None and pose.valid[i, k]:
            rec["center_world"] = _vec(camera.camera_to_world(pose.center[i, k]))
            rec["normal_world"] = _vec(camera.R.T @ pose.normal[i, k])
        else:
            rec["center_world"] = rec["normal_world"] = None
        if pose.status[i] != 0:
            rec["error"] = pose.reasons[i]
        out.append(rec)
    result = {"circles": out}
    if plane is not None:
        result["plane"] = plane
    if ambiguous:
        result["warning"] = ("--coplanar cannot choose: two planes fit the circles' solutions equally well (one "
                             "circle, or circles whose false solutions agree); no solution is chosen")
    return result


def _pose_std(found, camera, radius, pose):
    """Per circle and solution: the centre's standard deviations (camera frame) and the normal's RMS angle,
    from the image-plane fit's covariance (`pose.uncertainty`); None where it is unknown."""
    q = np.array([[*f["ellipse_ideal"]["center"], *f["ellipse_ideal"]["semi_axes"],
                   np.radians(f["ellipse_ideal"]["angle_deg"])] for f in found])
    cov = np.array([f["ellipse_ideal"]["cov"] for f in found])
    known = (np.diagonal(cov, axis1=1, axis2=2) >= 0).all(axis=1)
    cc, nc = pose_covariance(q, np.where(known[:, None, None], cov, 0.0), np.linalg.inv(camera.H_px_from_image),
                             camera.focal, radius, nominal=pose)
    c_std = np.sqrt(np.clip(np.diagonal(cc, axis1=2, axis2=3), 0, None))
    n_std = angle_std_deg(nc)
    return ([[_vec(c_std[i, j]) if known[i] else None for j in range(2)] for i in range(len(found))],
            [[float(n_std[i, j]) if known[i] else None for j in range(2)] for i in range(len(found))])


def _solutions(pose, i, std, scale=1.0):
    """Circle ``i``'s valid solutions with their deviations (`_pose_std`'s ``std``), its centres and their
    deviations scaled by ``scale`` (a target circle's radius over the one the poses were solved for)."""
    return [{"center": _vec(scale * pose.center[i, j]), "normal": _vec(pose.normal[i, j]),
             "center_std": None if std[0][i][j] is None else [scale * s for s in std[0][i][j]],
             "normal_std_deg": std[1][i][j]} for j in range(2) if pose.valid[i, j]]


def _ellipse_part(f):
    return {"ellipse": {"center": f["center"], "semi_axes": f["semi_axes"], "angle_deg": f["angle_deg"]},
            "conic_px": f["conic_px"], "edge_points": f["edge_points"], "fit_rms_px": f["fit_rms_px"],
            **({"warning": f["warning"]} if "warning" in f else {})}


def _two_view(found, conics, camera, second, shift, polarity, params, threads):
    found2 = [f for f in find_ellipses(second, camera=camera, polarity=polarity, params=params, threads=threads)
              if "conic_image" in f]
    out = []
    if not found2:
        for f in found:
            rec = _ellipse_part(f)
            rec.update({"solutions": [], "chosen": None, "center_world": None, "normal_world": None,
                        "radius": None, "error": "not found in the second image"})
            out.append(rec)
        return out
    # Image centres move radially from the principal point when the camera moves along z:
    # match by direction from the principal point (and then distance).
    c1 = conic_to_ellipse(conics).center
    c2 = conic_to_ellipse(np.array([f["conic_image"] for f in found2])).center
    ang1, ang2 = np.arctan2(c1[:, 1], c1[:, 0]), np.arctan2(c2[:, 1], c2[:, 0])
    r1, r2 = np.linalg.norm(c1, axis=1), np.linalg.norm(c2, axis=1)
    pairs = []
    for i in range(len(c1)):
        dang = np.abs(np.angle(np.exp(1j * (ang2 - ang1[i])))) * np.maximum(r1[i], 1e-9)
        cost = dang + 0.1 * np.abs(r2 - r1[i])
        pairs.append(int(np.argmin(cost)))
    k2 = np.array([found2[j]["conic_image"] for j in pairs])
    p = two_view_pose(conics, k2, camera.focal, shift=shift)
    single = circle_pose(conics, camera.focal, np.where(p.valid, p.radius, 1.0))
    for i, f in enumerate(found):
        rec = _ellipse_part(f)
        sols = [{"center": _vec(single.center[i, j]), "normal": _vec(single.normal[i, j])}
                for j in range(2) if single.valid[i, j]]
        rec["solutions"] = sols
        if p.valid[i]:
            dots = [abs(np.dot(single.normal[i, j], p.normal[i])) if single.valid[i, j] else -1 for j in range(2)]
            k = int(np.argmax(dots))
            rec["chosen"] = k if len(sols) > 1 else 0
            rec["radius"] = float(p.radius[i])
            rec["center_world"] = _vec(camera.camera_to_world(p.center[i]))
            rec["normal_world"] = _vec(camera.R.T @ p.normal[i])
            rec["two_view"] = {"center": _vec(p.center[i]), "normal": _vec(p.normal[i]),
                               "normal_angle_deg": float(p.normal_angle_deg[i]),
                               "center_residual": float(p.center_residual[i])}
        else:
            rec.update({"chosen": None, "radius": None, "center_world": None, "normal_world": None,
                        "error": "the two views do not agree on this circle"})
        out.append(rec)
    return out


def overlay(image, camera, result, path) -> None:
    """Draw what `locate` found: ellipses (magenta where a record has a ``warning``), centres, chosen normals
    as arrows, ids, and each target pose's axes."""
    canvas = grey_canvas(image)
    S = 16  # subpixel drawing: coordinates in 1/16 px

    def px(p_cam):
        uv = camera.image_to_pixel(camera.focal * np.asarray(p_cam[:2]) / p_cam[2])
        return tuple(int(round(x * S)) for x in uv)

    items = result.get("circles", result.get("spheres", []))
    for k, c in enumerate(items):
        e = c["ellipse"]
        draw_ellipse(canvas, e["center"], e["semi_axes"], e["angle_deg"], label=c.get("id", k),
                     **({"colour": WARNING_COLOUR} if "warning" in c else {}))
        sols = c.get("solutions", [])
        for j, sol in enumerate(sols):
            chosen = c.get("chosen") == j
            colour = (0, 140, 255) if chosen else (160, 160, 160)
            if c.get("chosen") is not None and not chosen:
                continue
            ctr = np.array(sol["center"])
            tip = ctr + 2.0 * np.linalg.norm(ctr) * 0.02 * np.array(sol["normal"])
            if tip[2] > 0:
                cv2.arrowedLine(canvas, px(ctr), px(tip), colour, 1, cv2.LINE_AA, 4, 0.2)
    poses = result.get("target_poses", [result["target_pose"]] if "target_pose" in result else [])
    for pose in filter(None, poses):
        # Its axes as cv2.drawFrameAxes draws them (x red, y green, z blue), a tenth of its distance long; only
        # z where its turn about the normal is not known.
        R, t = np.array(pose["R_cam_from_target"]), np.array(pose["t_cam_from_target"])
        axes = [2] if "turn_about_normal" in pose else [0, 1, 2]
        for a in axes:
            tip = t + 0.1 * np.linalg.norm(t) * R[:, a]
            if t[2] > 0 and tip[2] > 0:
                cv2.arrowedLine(canvas, px(t), px(tip), AXIS_COLOURS[a], 2, cv2.LINE_AA, 4, 0.1)
    save_picture(canvas, path)


AXIS_COLOURS = ((0, 0, 255), (0, 200, 0), (255, 0, 0))  # BGR: x red, y green, z blue


# ``id``: the target's id with --target (empty where a circle matched none), else the circle's place in the list;
# ``circle``: always that place; ``outlier``: 1 where --target or --coplanar left the circle out; ``note``: the
# circle's warning or error (a CSV has no other place for them); ``instance``: which copy of a concentric target
# in view (`_with_concentric`).
CSV_COLUMNS = ["id", "u", "v", "a", "b", "angle_deg", "solution", "chosen", "x", "y", "z", "nx", "ny", "nz",
               "xw", "yw", "zw", "nxw", "nyw", "nzw", "radius", "x_std", "y_std", "z_std", "normal_std_deg", "circle",
               "outlier", "note", "instance"]


def to_csv(result) -> str:
    """One row per solution (and one empty row for a circle without any); several images' one after another
    (`_csv.table`)."""
    return table(result, CSV_COLUMNS, _csv_rows)


def _csv_rows(result):
    items = result.get("circles", result.get("spheres", []))
    for k, c in enumerate(items):
        e = c["ellipse"]
        # (With a target the id is its, which the list's order is not: the rows used to give the place.)
        head = [("" if c["id"] is None else c["id"]) if "id" in c else k, *e["center"], *e["semi_axes"],
                e["angle_deg"]]
        tail = [k, int(c.get("outlier", False)), "; ".join(c[n] for n in ("error", "warning") if c.get(n)),
                "" if c.get("instance") is None else c["instance"]]
        if "solutions" not in c:  # a sphere
            yield (head + [0, 1] + (c["center"] or [""] * 3) + [""] * 3 + (c["center_world"] or [""] * 3)
                   + [""] * 8 + tail)
            continue
        if not c["solutions"]:
            yield head + [""] * (len(CSV_COLUMNS) - len(head) - len(tail)) + tail
        for j, sol in enumerate(c["solutions"]):
            chosen = c["chosen"] == j
            world = (c["center_world"] or [""] * 3) + (c["normal_world"] or [""] * 3) if chosen else [""] * 6
            std = (sol.get("center_std") or [""] * 3) + [sol.get("normal_std_deg", "") or ""]
            yield head + [j, int(chosen)] + sol["center"] + sol["normal"] + world + [c.get("radius", "")] + std + tail


def _target_pose(camera, R, t, matched, ambiguous):
    """The result's ``target_pose`` of ``X_cam = R X_target + t``, in the camera's and the world's frames."""
    return {"R_cam_from_target": R.tolist(), "t_cam_from_target": _vec(t),
            "R_world_from_target": (camera.R.T @ R).tolist(), "t_world_from_target": _vec(camera.R.T @ (t - camera.T)),
            "matched": matched, "ids_ambiguous": bool(ambiguous)}


def _with_target(found, conics, camera, target, radius, facing):
    # The layout's own radii size the hypotheses: a call's radius that differs (a diameter given for a radius)
    # matched nothing. It sizes only the circles that the layout does not have.
    r = float(np.median(target.radius))
    pose = circle_pose(conics, camera.focal, r)
    has_pose = not (np.allclose(camera.R, np.eye(3)) and np.allclose(camera.T, 0))

    def prefer(R, t):  # the camera file's world frame is the target's: target pose ~ camera pose
        return np.linalg.norm(R - camera.R) + np.linalg.norm(t - camera.T) / max(np.linalg.norm(camera.T), 1.0)

    with np.errstate(invalid="ignore"):  # angular radii (NaN where no solution is valid: never matched)
        sizes = r / np.linalg.norm(np.where(pose.valid[..., None], pose.center, np.nan), axis=2).max(axis=1)
    ids, chosen, R, t, ambiguous = _match_target(target, pose.center, pose.normal, pose.valid,
                                                 prefer=prefer if has_pose else None, sizes=sizes, facing=facing)
    row_of = {int(k): i for i, k in enumerate(target.ids)}
    std = _pose_std(found, camera, r, pose)
    out, matched = [], []  # matched: (target row, chosen centre) per matched circle
    for i, f in enumerate(found):
        rec = _ellipse_part(f)
        rec["id"] = ids[i] if ids[i] >= 0 else None
        k = chosen[i]
        # A matched circle's poses scale with its own radius from the layout.
        scale = (float(target.radius[row_of[ids[i]]]) if k is not None and ids[i] >= 0 else radius or r) / r
        rec["solutions"] = _solutions(pose, i, std, scale)
        if k is not None and ids[i] >= 0:
            rec["chosen"] = int(pose.valid[i, :k].sum())  # its place among the valid solutions listed
            matched.append((row_of[ids[i]], scale * pose.center[i, k]))
            rec["center_world"] = _vec(camera.camera_to_world(matched[-1][1]))
            rec["normal_world"] = _vec(camera.R.T @ pose.normal[i, k])
        else:
            rec.update({"chosen": None, "center_world": None, "normal_world": None, "outlier": True})
        out.append(rec)
    result = {"circles": out}
    if R is not None:
        if len(matched) >= 4:  # refit on every matched circle's chosen centre
            R, t = _refit_pose(target.center[[a for a, _ in matched]], np.array([b for _, b in matched]), R, t)
        result["target_pose"] = _target_pose(camera, R, t, len(matched), ambiguous)
    elif len(out) < 3:
        result["warning"] = (f"{len(out)} circle{'s' * (len(out) != 1)} found: the target's layout is matched by 3 "
                             "or more")
    else:  # (every circle an outlier, and nothing said why)
        result["warning"] = ("the target's layout matches none of the circles found: check its pitch and radii "
                             "against the printed target (and --handedness)")
    return result


CONCENTRIC_OFFSET = 0.6  # nested ellipses about one centre: theirs within this many of the inner's minor semi-axis
CONCENTRIC_MISFIT = 1000.0  # chi2 per degree of freedom beyond which nested circles are not the target's


def _nested_groups(found):
    """Each detected ellipse with those nested in it about its centre (`CONCENTRIC_OFFSET` of the inner one's
    minor semi-axis, + 1 px: perspective moves concentric circles' image centres apart, to half of it at
    80 degrees from 150 mm), as lists of indices, largest first, of two or more."""
    c = np.array([f["center"] for f in found])
    ab = np.array([f["semi_axes"] for f in found])
    t = np.radians([f["angle_deg"] for f in found])
    groups = []
    for o in range(len(found)):
        d = c - c[o]
        u, v = d[:, 0] * np.cos(t[o]) + d[:, 1] * np.sin(t[o]), d[:, 1] * np.cos(t[o]) - d[:, 0] * np.sin(t[o])
        inside = (u / ab[o, 0]) ** 2 + (v / ab[o, 1]) ** 2 < 1
        near = np.linalg.norm(d, axis=1) <= CONCENTRIC_OFFSET * ab[:, 1] + 1.0
        nested = np.nonzero((ab[:, 0] < ab[o, 0]) & inside & near)[0]
        if len(nested):
            groups.append([o, *nested[np.argsort(-ab[nested, 0], kind="stable")].tolist()])
    return groups


def _with_concentric(found, conics, camera, target, radius, facing):
    """A target of circles about one centre (`pose.concentric`): in each set of nested ellipses, those that,
    given the layout's radii in order of size, agree best on one pose. Each set is one of the target's copies
    in view (several washers, several ring markers), in order of the most circles, then the least chi2, none
    sharing an ellipse: ``target_poses`` (None for a copy whose two poses fit alike), ``target_pose`` the
    first's, and each matched circle's ``instance`` its place there. A pose's turn about the normal is not
    known."""
    from itertools import combinations

    from .pose.concentric import concentric_choice, degrees_of_freedom, shared_pose

    pose = circle_pose(conics, camera.focal, 1.0)  # (a circle's poses scale with its radius)
    std = _pose_std(found, camera, 1.0, pose)
    known = [std[0][i][0] is not None for i in range(len(found))]  # (deviations unknown: no chi2)
    c_std = np.maximum([[[1.0] * 3 if s is None else s for s in row] for row in std[0]], 1e-12)
    n_std = np.maximum([[1.0 if s is None else s for s in row] for row in std[1]], 1e-12)
    rows = np.argsort(-target.radius)  # the layout's circles, largest first
    sets = []  # each nested group's best (members, their target rows, choice, chi2): the most circles, least chi2
    for group in _nested_groups(found):
        group, best = [i for i in group if known[i]], None
        for s in range(min(len(group), len(target)), 1, -1):
            if best is not None and s < len(best[0]):
                break
            for members in combinations(group, s):
                for picked in combinations(rows, s):
                    m, r = list(members), target.radius[list(picked)]
                    choice, chi2, _ = concentric_choice(pose.center[m], pose.normal[m], pose.valid[m], c_std[m],
                                                        n_std[m], r)
                    fits = chi2 <= CONCENTRIC_MISFIT * degrees_of_freedom(s)
                    if fits and (best is None or s > len(best[0]) or chi2 < best[3]):
                        best = (m, list(picked), choice, chi2)
        if best is not None:
            sets.append(best)
    copies, taken = [], set()  # (nested groups overlap: a three-band marker's inner pair is one under its outer)
    for c in sorted(sets, key=lambda b: (-len(b[0]), b[3])):
        if taken.isdisjoint(c[0]):
            copies.append(c)
            taken.update(c[0])
    where = {i: (k, j) for k, c in enumerate(copies) for j, i in enumerate(c[0])}  # circle -> (copy, member)
    out = []
    for i, f in enumerate(found):
        rec = _ellipse_part(f)
        k, j = where.get(i, (None, None))
        row = None if k is None else copies[k][1][j]
        rec["id"] = None if row is None else int(target.ids[row])
        r = float(target.radius[row]) if row is not None else radius or float(np.median(target.radius))
        rec["solutions"] = _solutions(pose, i, std, r)
        s = None if k is None or copies[k][2] is None else copies[k][2][j]
        rec["chosen"] = None if s is None else int(pose.valid[i, :s].sum())
        rec["center_world"] = None if s is None else _vec(camera.camera_to_world(r * pose.center[i, s]))
        rec["normal_world"] = None if s is None else _vec(camera.R.T @ pose.normal[i, s])
        rec["instance"] = k
        if row is None:
            rec["outlier"] = True
        out.append(rec)
    result = {"circles": out}
    poses = []
    for members, picked, choice, _ in copies:
        if choice is None:
            poses.append(None)
            continue
        r = target.radius[picked][:, None]
        center, normal = shared_pose(r * pose.center[members, choice], pose.normal[members, choice],
                                     r * c_std[members, choice], n_std[members, choice])
        z = facing * normal
        # Its turn about the normal is not known: x is the camera's x (y, where the normal is nearly x) on its plane.
        x = np.eye(3)[int(abs(z[0]) > 0.9)]
        x = x - (x @ z) * z
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], axis=1)
        t = center - R @ target.center[0]
        poses.append({**_target_pose(camera, R, t, len(members), False), "turn_about_normal": None})
    result["target_poses"] = poses
    if poses and poses[0] is not None:
        result["target_pose"] = poses[0]
    if not copies:
        result["warning"] = (f"no nested circles found that agree on one pose with the target's radii (its "
                             f"{len(target)} circles about one centre choose their pose together): check the radii")
    elif None in poses:
        which = "" if len(poses) == 1 else f" (copies {', '.join(str(k) for k, p in enumerate(poses) if p is None)})"
        result["warning"] = ("the concentric circles' two poses fit them alike (too far or too head-on for "
                             f"perspective to tell them apart){which}: no solution is chosen")
    return result
