"""Dot-grid detection and ordering in real photographs (the first step of issue 6's calibration).

Contract
--------
Input: the ellipses of an image (`ellipses.find_ellipses`) and the grid's
``rows`` x ``cols`` (ids row by row, x along columns, y along rows, as the
target file says). Output: a `Grid`: for each id the index of its ellipse,
or a `GridError` saying why the grid was not found.

Method
------
Text, clutter and the card's edges make blobs too, so the grid is grown as
a lattice rather than sorted: a seed dot whose neighbours repeat two steps on
both sides starts it (steps of one cell: no dot halfway along them or in the
middle of their cell); each dot's neighbours are
looked for where its own neighbours' steps predict them (the steps follow
the perspective as the lattice grows), within a third of a step. Blobs the
lattice does not reach are not dots of the target. A lattice grown in a
sheared basis (seen close and at a slant, a diagonal can be shorter than a
column) is re-indexed and grown again in the grid's steps. The lattice's
extent must be ``rows`` x ``cols`` (either way round).

Which corner is the origin, and which edge from it is x: x has ``cols``
dots; a marked origin (a dot at least twice the median area, the rct
target's big dot) is (0, 0); else the corner nearest ``origin_hint``
(pixels; default the image's bottom-left). A marked origin cut by the
image border leaves one corner of the lattice empty: that corner is the
origin, and its id has no ellipse (index -1). With the marked origin in
view, ``min_fraction < 1`` accepts a lattice with some dots lost (index -1).
``marked=False`` says the target has no marked origin (dots that grow with
perspective are not one; then ``min_fraction`` applies as well), ``True``
requires one, ``None`` (default) decides by the sizes. For a square grid the
handedness decides x from y: ``"front"`` makes the target's +z
(x cross y) point toward the camera, ``"back"`` away; for a rectangle it is
fixed by the counts and only the origin is chosen.

OpenCV's asymmetric grid (``asymmetric=True``; `target`'s layout: ``cols``
dots a row, odd rows shifted by half a step) is a square lattice turned 45
degrees, its steps the diagonals. In ``(u, v) = (p + q, p - q)`` of a
diagonal basis ``(p, q)`` its dots are one colour of a ``2 cols`` x ``rows``
checkerboard, ``u + v`` even (`_checkerboard`). Of the box's turns and flips
that keep that colour, two are left: mirror images of each other where
``rows`` is odd (OpenCV's 4 x 11), which the handedness decides, and a half
turn apart where it is even, which the origin's corner decides (the one
nearest ``origin_hint``). Dots may be missing (``min_fraction``) where the
box is whole.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

__all__ = ["Grid", "GridError", "find_grid"]


class GridError(ValueError):
    pass


@dataclass(frozen=True, eq=False)
class Grid:
    index: np.ndarray  # (rows * cols,) index into the ellipses, by id; -1 for a marked origin out of reach
    centers: np.ndarray  # (rows * cols, 2) their centres, by id (NaN where index is -1)
    marked_origin: bool


def _lattice_steps(centres, tree, i, k=9):
    """The two shortest non-parallel steps at dot ``i`` that its neighbours repeat on both sides, or None.

    A step with a dot halfway along it on either side is two steps of a finer lattice, not one: beside a
    fold or a gap (two plates' columns) a double step can repeat as well as the lattice's own. Likewise two
    steps whose cell has a dot in its middle span two cells (at a plate's last column, seen obliquely, the
    step to its row's neighbour is missing, and a diagonal across two columns can pair up over the gap).
    """
    d, nn = tree.query(centres[i], k=min(k, len(centres)))
    vecs = centres[nn[1:]] - centres[i]
    dd = d[1:]
    cos = vecs @ vecs.T / np.outer(dd, dd)
    halfway, _ = tree.query(centres[i] + 0.5 * vecs)
    whole = halfway > 0.25 * dd
    pairs = sorted(((max(dd[a], dd[b]), a, b) for a in range(len(dd)) for b in range(a + 1, len(dd))
                    if cos[a, b] < -0.95 and max(dd[a], dd[b]) < 1.3 * min(dd[a], dd[b]) and whole[a] and whole[b]))
    if not pairs:
        return None
    _, a, b = pairs[0]
    e1 = vecs[a]
    for _, a2, b2 in pairs[1:]:
        if abs(vecs[a2] @ e1) / (dd[a2] * np.linalg.norm(e1)) < 0.8:  # not parallel to e1
            middles, _ = tree.query(centres[i] + 0.5 * np.array([e1 + vecs[a2], e1 - vecs[a2]]))
            if np.all(middles > 0.25 * min(dd[a], dd[a2])):
                return e1, vecs[a2], max(dd[a] / dd[b], dd[b] / dd[a], dd[a2] / dd[b2], dd[b2] / dd[a2])
    return None


def _seed(centres, tree):
    """The dot whose lattice steps are the most symmetric, with those steps.

    Within a pair the steps agree (perspective changes them slowly); across
    pairs they may not (interlaced sensors have pixels twice as tall as wide),
    so the two directions are found among the nine nearest neighbours.
    """
    best, best_score = None, np.inf
    for i in range(len(centres)):
        st = _lattice_steps(centres, tree, i)
        if st is not None and st[2] < best_score:
            best, best_score = (i, st[0], st[1]), st[2]
    return best


def _grow(c, tree, area, s, e1, e2):
    """The lattice grown from dot ``s`` with the steps ``e1, e2``: ``{(i, j): dot}``. Each dot found predicts
    its neighbours by the steps that reached it (the perspective changes them slowly), within a third of a
    step."""
    coord = {s: (0, 0)}
    taken = {(0, 0): s}
    steps = {s: (e1, e2)}
    queue = [s]
    while queue:
        i = queue.pop(0)
        a, b = steps[i]
        ci, cj = coord[i]
        for (di, dj), step in (((1, 0), a), ((-1, 0), -a), ((0, 1), b), ((0, -1), -b)):
            key = (ci + di, cj + dj)
            if key in taken:
                continue
            dist, j = tree.query(c[i] + step)
            if dist > 0.33 * np.linalg.norm(step) or j in coord:
                continue
            # The size must agree with the lattice's (text and clutter rarely do).
            if not (0.3 < area[j] / area[i] < 6.0):
                continue
            coord[j] = key
            taken[key] = j
            new = c[j] - c[i]
            steps[j] = (new * np.sign(di) if di else a, new * np.sign(dj) if dj else b)
            queue.append(j)
    return taken


def _unsheared(ij):
    """Lattice indices ``(n, 2)`` in the basis where the dots fill the smallest box, from the origin, and the
    integer matrix ``M`` that takes them there (``ij_new = ij M^T`` less the offset).

    The seed's two steps are a reduced basis of the lattice in the image, not always the grid's own: seen
    at 57 degrees, rows 25 px apart and columns 57, the diagonal to the next row's dot one column over
    (50 px) is shorter than a column, and the grid comes out sheared. Shears by whole steps, one axis at
    a time, while the box shrinks, undo it.
    """
    def box(t):
        return int(np.prod(np.ptp(t, axis=0) + 1))

    shears = [np.array(m) for k in (-1, 1) for m in ([[1, 0], [k, 1]], [[1, k], [0, 1]])]
    M = np.eye(2, dtype=int)
    for _ in range(8):
        m = min(shears, key=lambda m: box(ij @ m.T))
        if box(ij @ m.T) >= box(ij):
            break
        ij, M = ij @ m.T, m @ M
    return ij - ij.min(axis=0), M


# Unimodular changes of basis with entries in {-1, 0, 1}: from the seed's two steps to a diagonal basis of an
# asymmetric grid (seen at a slant, a row's step can be shorter than a diagonal and taken for one). Signed
# permutations, which only relabel, first; then the shears.
_BASES = sorted((np.array(m).reshape(2, 2) - 1 for m in np.ndindex(3, 3, 3, 3)), key=lambda m: np.abs(m).sum())
_BASES = [m for m in _BASES if abs(round(np.linalg.det(m))) == 1]


def _checkerboard(ab, rows, cols):
    """The grown lattice's indices ``ab`` (n, 2) as an asymmetric grid's checkerboard cells ``(u, v)`` (n, 2), in
    a box of ``2 cols`` x ``rows`` from 0; or None where no basis in `_BASES` gives that box."""
    for m in _BASES:
        pq = ab @ m.T
        uv = np.stack([pq[:, 0] + pq[:, 1], pq[:, 0] - pq[:, 1]], axis=1)
        uv -= uv.min(axis=0)
        extent = tuple(uv.max(axis=0) + 1)
        if extent == (rows, 2 * cols):
            uv = uv[:, ::-1]
        if tuple(uv.max(axis=0) + 1) == (2 * cols, rows):
            return uv
    return None


def _asymmetric_index(uv, members, c, rows, cols, origin_hint, image_shape, handedness):
    """Each id's dot (-1: none) from the checkerboard cells ``uv`` of the dots ``members`` (centres ``c``):
    the box's flip that puts its dots on OpenCV's layout (``u = 2 j + i % 2``, ``v = i``), chosen by the
    handedness (an odd number of rows) or by the origin nearest ``origin_hint`` (an even number)."""
    w, h = 2 * cols, rows

    def flipped(cells, fu, fv):  # (its own inverse)
        return np.stack([w - 1 - cells[:, 0] if fu else cells[:, 0], h - 1 - cells[:, 1] if fv else cells[:, 1]],
                        axis=1)

    flips = [f for f in ((False, False), (True, False), (False, True), (True, True))
             if np.all(flipped(uv, *f).sum(axis=1) % 2 == 0)]
    H = cv2.findHomography(uv.astype(np.float64), c[members].astype(np.float64), 0)[0]

    def image_of(layout_cells, f):  # where cells of the layout lie in the image, were the dots flipped by f
        p = np.c_[flipped(np.array(layout_cells, dtype=float), *f), np.ones(len(layout_cells))] @ H.T
        return p[:, :2] / p[:, 2:]

    if rows % 2:
        def wrong_hand(f):  # +z toward the camera ("front") needs cross(x, y) < 0 in the image (v down)
            o, x, y = image_of([(0, 0), (1, 0), (0, 1)], f)
            (ax, ay), (bx, by) = x - o, y - o
            return (ax * by - ay * bx < 0) != (handedness == "front")
        f = min(flips, key=wrong_hand)
    else:
        hint = np.asarray(origin_hint if origin_hint is not None else
                          [0.0, image_shape[0] if image_shape else c[members, 1].max()], dtype=float)
        f = min(flips, key=lambda f: np.linalg.norm(image_of([(0, 0)], f)[0] - hint))
    cells = flipped(uv, *f)
    index = np.full(rows * cols, -1, dtype=int)
    i = cells[:, 1]
    index[i * cols + (cells[:, 0] - i % 2) // 2] = members
    return index


def find_grid(ellipses, rows: int, cols: int, image_shape=None, origin_hint=None, handedness="front",
              min_fraction: float = 1.0, marked: bool | None = None, asymmetric: bool = False) -> Grid:
    good = [k for k, e in enumerate(ellipses) if "center" in e]
    if len(good) < min_fraction * rows * cols:
        raise GridError(f"found {len(good)} blobs, fewer than the grid's {rows * cols} dots")
    c = np.array([ellipses[k]["center"] for k in good])
    area = np.array([np.pi * ellipses[k]["semi_axes"][0] * ellipses[k]["semi_axes"][1] for k in good])
    tree = cKDTree(c)
    seed = _seed(c, tree)
    if seed is None:
        raise GridError("no dot has four neighbours in a lattice: is the grid in view?")
    s, e1, e2 = seed
    taken = _grow(c, tree, area, s, e1, e2)
    if asymmetric:
        uv = _checkerboard(np.array(list(taken.keys())), rows, cols)
        if uv is None or len(uv) < min_fraction * rows * cols:
            what = (f"does not fill an asymmetric {cols} x {rows} grid's {2 * cols} x {rows} checkerboard"
                    if uv is None else f"has too few of an asymmetric {cols} x {rows} grid's {rows * cols} dots")
            raise GridError(f"the lattice found ({len(taken)} dots) {what} (occluded or cut by the image border?)")
        members = np.array(list(taken.values()))
        at = _asymmetric_index(uv, members, c, rows, cols, origin_hint, image_shape, handedness)
        return _grid(ellipses, np.where(at >= 0, np.array(good)[np.maximum(at, 0)], -1), False)
    ij, M = _unsheared(np.array(list(taken.keys())))
    if not np.array_equal(M, np.eye(2)):  # grown in a sheared basis: again in the grid's, whose steps predict better
        E = np.stack([e1, e2], axis=1) @ np.linalg.inv(M)
        again = _grow(c, tree, area, s, E[:, 0], E[:, 1])
        if len(again) >= len(taken):
            taken = again
            ij, _ = _unsheared(np.array(list(taken.keys())))
    n_i, n_j = ij.max(axis=0) + 1
    # A marked origin dot cut by the border or merged with clutter leaves one corner empty.
    missing_corner = None
    if marked is not False and {n_i, n_j} == {rows, cols} and len(ij) == rows * cols - 1:
        have = {tuple(k) for k in ij}
        empty = [k for k in [(0, 0), (n_i - 1, 0), (0, n_j - 1), (n_i - 1, n_j - 1)] if k not in have]
        if len(empty) == 1:
            missing_corner = empty[0]
    members = np.array(list(taken.values()))
    big = members[np.argmax(area[members])]
    big_in_view = marked is not False and area[big] > 2.0 * np.median(area[members])
    # With a marked origin in view, or none to look for, dots lost to glare or clutter may be
    # missing (``min_fraction`` < 1): the lattice's extent still fixes every id.
    partial_ok = (big_in_view or marked is False) and len(ij) >= min_fraction * rows * cols
    if {n_i, n_j} != {rows, cols} or (len(ij) != rows * cols and missing_corner is None and not partial_ok):
        raise GridError(f"the lattice found is {n_i} x {n_j} with {len(ij)} dots, not {cols} x {rows} "
                        f"(occluded or cut by the image border?)")
    centres = c[members]
    # Grid axes in the image: along i and along j.
    lat = {tuple(k): m for k, m in zip(ij, members)}

    # A missing dot's position: the lattice-to-image homography of the dots found.
    H_img_from_ij = cv2.findHomography(np.array(list(lat.keys()), dtype=np.float64),
                                       c[np.array(list(lat.values()))].astype(np.float64), 0)[0]

    def pos(i, j):
        if (i, j) in lat:
            return c[lat[(i, j)]]
        p = H_img_from_ij @ [i, j, 1.0]
        return p[:2] / p[2]

    corners = [(0, 0), (n_i - 1, 0), (0, n_j - 1), (n_i - 1, n_j - 1)]
    if marked is None:
        marked = big_in_view or missing_corner is not None
    elif marked and not (big_in_view or missing_corner is not None):
        raise GridError("no marked origin (a dot twice the median area) in the lattice")
    if missing_corner is not None:
        origin = missing_corner
    elif marked:
        origin = tuple(ij[list(members).index(big)])
        if origin not in corners:
            raise GridError("the big dot is not at a corner of the grid")
    else:
        if origin_hint is None:
            h = np.array([0.0, image_shape[0] if image_shape else centres[:, 1].max()])
        else:
            h = np.asarray(origin_hint, dtype=float)
        origin = min(corners, key=lambda k: np.linalg.norm(pos(*k) - h))
    oi, oj = origin
    si, sj = (1 if oi == 0 else -1), (1 if oj == 0 else -1)
    # x is the axis with cols dots; on a square grid the handedness picks it.
    vi = pos(oi + si, oj) - pos(oi, oj)
    vj = pos(oi, oj + sj) - pos(oi, oj)
    if rows != cols:
        x_is_i = n_i == cols
    else:
        cross_ij = vi[0] * vj[1] - vi[1] * vj[0]  # image coordinates, v down
        # +z toward the camera ("front") needs cross(x, y) < 0 in the image.
        x_is_i = (cross_ij < 0) == (handedness == "front")
    index = np.full(rows * cols, -1, dtype=int)
    for (i, j), m in lat.items():
        a, b = (i - oi) * si, (j - oj) * sj
        x, y = (a, b) if x_is_i else (b, a)
        index[y * cols + x] = good[m]
    return _grid(ellipses, index, bool(marked))


def _grid(ellipses, index, marked):
    """The `Grid` of the ellipses' ``index`` by id (-1: none)."""
    centers = np.array([ellipses[k]["center"] if k >= 0 else [np.nan, np.nan] for k in index])
    return Grid(index=index, centers=centers, marked_origin=marked)
