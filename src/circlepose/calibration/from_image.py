"""Tsai's mono-view calibration from one image of a dot target: the seed's own procedure (its Section V-B).

Contract
--------
Input: a grey-level image of a target whose dots lie on one or more planes
(a flat plate: coplanar; a folded target, two plates at an angle:
non-coplanar), the target file, and the sensor (`tsai.Sensor`). Output: a
`tsai.TsaiCalibration` and which target id each dot was matched to.

Method
------
The target's circles are split into planes (by their normals) and each
plane's circles into a ``rows x cols`` lattice of ids. The image's dots
(`ellipses.find_ellipses`) are grown into lattices one plane at a time
(`grid.find_grid`, no marked origin, a few dots may be lost). Every
assignment of image lattices to target planes, with every corner of each
lattice as its origin, is calibrated, and the smallest RMS wins: a mirrored
labelling is no camera's view, so it does not fit. A symmetric layout
leaves labellings that fit equally (a flat grid turned 180 degrees, two
equal plates swapped): then the first, `find_grid`'s own orientation, is
taken, and ``runner_up_ratio`` (the next RMS over the best) near 1 says so.

Ellipse centres are not projected circle centres (opencv issue 7312): once
a calibration gives the poses, each dot's image-plane shift between the two
(`forward.ellipse_center_shift`, with each circle's own normal) is added to
its ellipse centre and the camera is calibrated again (``passes`` times).

A folded card is not folded at the angle its file says: with ``fit_plates``
each plate's pose but the first dot's is fitted with the camera
(`tsai_planes`), from the labelling the nominal fold found, and the centre
shifts use the fitted plates. Where the nominal fold gives no camera at all
(a card 25 degrees off), each labelling starts from its reference plate
alone (Tsai's coplanar method), and of those that fit alike the one that
moves the other plates least is taken. Without it, a target of several plates is
checked anyway: ``fold_suspect`` says when fitting them would fit far better
than chance (`_fold_test`).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np

from ..ellipses import find_ellipses
from ..forward import ellipse_center_shift, plane_axes
from ..grid import GridError, find_grid
from .multiview import GRID_PARAMS
from .tsai import CalibrationError, Sensor, TsaiCalibration, calibrate_tsai
from .tsai_planes import refine_plate_poses

__all__ = ["ImageCalibration", "calibrate_tsai_image", "plane_lattices"]


@dataclass(frozen=True, eq=False)
class ImageCalibration:
    calibration: TsaiCalibration
    ids: np.ndarray  # (M,) target ids of the matched dots
    pixels: np.ndarray  # (M, 2) their bias-corrected centres
    runner_up_ratio: float  # second-best hypothesis' RMS / the best's (inf when there was one)
    world: np.ndarray | None = None  # (M, 3) the matched dots' centres, with the plates' poses when fitted
    plates: tuple = ()  # `tsai_planes.PlatePose` of each plate but the reference, when fitted
    # Several plates, not fitted: the RMS with them fitted, and whether that fits significantly better (`_fold_test`)
    plates_fitted_rms_px: float | None = None
    fold_suspect: bool = False


FOLD_F = 20.0  # `_fold_test`'s limit


def _fold_test(cal, fitted, n_moving):
    """Whether fitting the plates' poses (``6 n_moving`` more parameters) lowers the squared residuals beyond
    what chance does: the F statistic ``((S0 - S1) / q) / (S1 / (2N - p - q))`` over `FOLD_F` (far beyond
    its 0.1% point, about 4, since a mild misfit of the camera model raises it too). Measured: 2.2-2.3 on
    rendered cards folded as their file says, 555 and 590 on the laparoscope's two images."""
    n, q = 2 * len(cal.residuals_px), 6 * n_moving
    s0, s1 = float(np.sum(cal.residuals_px**2)), float(np.sum(fitted.residuals_px**2))
    dof = n - 11 - q
    return dof > 0 and (s0 - s1) / q > FOLD_F * s1 / dof


def _steps(s):
    """Integer lattice indices of coordinates ``s`` that repeat on a regular step."""
    u = np.unique(np.round(s, 6))
    gaps = np.diff(u)
    step = gaps[gaps > 1e-6 * max(np.ptp(u), 1e-12)].min() if len(u) > 1 else 1.0
    return np.rint((s - s.min()) / step).astype(int)


def plane_lattices(target):
    """The target's circles as planar lattices: a list of ``(normal, table)``, ``table[row, col]`` = index into
    the target, rows along the plane's shorter side. Raises `CalibrationError` for another layout."""
    normals = np.round(target.normal, 6)
    out = []
    for n in np.unique(normals, axis=0):
        members = np.flatnonzero((normals == n).all(axis=1))
        P = target.center[members] - target.center[members].mean(axis=0)
        # In-plane axes: a lattice step (to the first dot's nearest neighbour) and the normal across it.
        d = np.linalg.norm(P - P[0], axis=1)
        d[0] = np.inf
        e1 = (P[np.argmin(d)] - P[0]) / d.min()
        e2 = np.cross(n / np.linalg.norm(n), e1)
        ij = np.stack([_steps(P @ e1), _steps(P @ e2)], axis=1)
        if ij[:, 0].max() < ij[:, 1].max():
            ij = ij[:, ::-1]
        cols, rows = ij.max(axis=0) + 1
        table = np.full((rows, cols), -1)
        table[ij[:, 1], ij[:, 0]] = members
        if rows * cols != len(members) or (table < 0).any():
            raise CalibrationError(f"target plane with normal {n.tolist()} is not a full rectangular grid of dots")
        out.append((n, table))
    return out


def _image_lattices(ellipses, shapes, image_shape, min_fraction):
    """One image lattice per target plane, grown one after another from the dots not yet taken.

    Each is the lattice `find_grid` grows from its seed, whichever plane that is:
    it is tried against each plane shape not yet found.
    """
    free = [k for k, e in enumerate(ellipses) if "center" in e]
    todo, found = list(shapes), []
    while todo:
        sub = [ellipses[k] for k in free]
        for rows, cols in todo:
            try:
                g = find_grid(sub, rows, cols, image_shape, min_fraction=min_fraction, marked=False)
                break
            except GridError as e:
                error = e
        else:
            raise error
        todo.remove((rows, cols))
        table = np.array([free[i] if i >= 0 else -1 for i in g.index]).reshape(rows, cols)
        found.append(table)
        taken = set(table[table >= 0].tolist())
        free = [k for k in free if k not in taken]
    return found


def _orientations(table):
    """The lattice read from each of its corners, both ways round when it is square: its 4 or 8 labellings."""
    out = [table, table[::-1], table[:, ::-1], table[::-1, ::-1]]
    return out + [t.T for t in out] if table.shape[0] == table.shape[1] else out


def _correspondences(target, lattices, image_tables, ellipses):
    """World points, ellipse centres, ids, normals, radii and plates (the lattice's index) of the dots matched
    by one labelling."""
    t_idx = np.concatenate([t[i >= 0] for (_, t), i in zip(lattices, image_tables)])
    plate = np.concatenate([np.full(np.count_nonzero(i >= 0), k) for k, i in enumerate(image_tables)])
    e_idx = np.concatenate([i[i >= 0] for i in image_tables])
    pixels = np.array([ellipses[k]["center"] for k in e_idx])
    return target.center[t_idx], pixels, target.ids[t_idx], target.normal[t_idx], target.radius[t_idx], plate


def _reference_plate_camera(world, pixels, on_plate, normals, sensor):
    """Tsai's coplanar calibration (``sx`` the sensor's) from one plate's dots, posed in the target's frame."""
    X, n = world[on_plate], normals[on_plate][:1] / np.linalg.norm(normals[on_plate][0])
    R_target_from_plate = np.concatenate([*plane_axes(n), n]).T
    o = X.mean(axis=0)
    local = (X - o) @ R_target_from_plate
    local[:, 2] = 0.0
    cal = calibrate_tsai(local, pixels[on_plate], sensor, method="coplanar")
    R = cal.camera.R @ R_target_from_plate.T
    return dataclasses.replace(cal, camera=dataclasses.replace(cal.camera, R=R, T=cal.camera.T - R @ o))


def calibrate_tsai_image(image, target, sensor: Sensor, method: str = "auto", passes: int = 2,
                         min_fraction: float = 0.95, gamma: float = 1.0, fit_plates: bool = False) -> ImageCalibration:
    """Calibrate from one image of the target (see the module's contract); raises `CalibrationError`.

    ``gamma``: the image's tone curve (`ellipses.linear_image`); the camera carries it.
    ``fit_plates``: a folded target's fold is not known; the pose of each plate but the first dot's is fitted
    with the camera (`tsai_planes.refine_plate_poses`), after the labelling found with the nominal one.
    """
    lattices = plane_lattices(target)
    if fit_plates and len(lattices) < 2:
        raise CalibrationError("fitting the plates' poses needs a target on two plates at least")
    ellipses = find_ellipses(image, params=GRID_PARAMS, gamma=gamma)
    shapes = [t.shape for _, t in lattices]
    try:
        tables = _image_lattices(ellipses, shapes, np.asarray(image).shape, min_fraction)
    except GridError as e:
        raise CalibrationError(f"the target's dots were not found as lattices: {e}") from None
    hypotheses = []
    for perm in itertools.permutations(range(len(tables))):
        if any(tables[p].shape != shapes[k] for k, p in enumerate(perm)):
            continue
        hypotheses += [list(flips) for flips in itertools.product(*[_orientations(tables[p]) for p in perm])]
    reference = next(k for k, (_, t) in enumerate(lattices) if (t == 0).any())  # the target's first dot's plate

    def fit(h, from_plate):
        """One labelling's ``(rms, cal, world, pixels, ids, normals, radii, plate, moved_mm, poses)``, or None.

        ``from_plate``: a fold far from the file's (25 degrees) leaves no camera in front of all the dots;
        start from the reference plate alone, with the plates fitted. The other plates' poses being free,
        every labelling of them fits alike, moved elsewhere or turned half round (no fold does that: over 90
        degrees is refused), and ``moved_mm`` (the plates' mean move) picks among them."""
        world, pixels, ids, normals, radii, plate = _correspondences(target, lattices, h, ellipses)
        try:
            if not from_plate:
                cal = calibrate_tsai(world, pixels, sensor, method=method)
                return cal.rms_px, cal, world, pixels, ids, normals, radii, plate, 0.0, []
            cal = _reference_plate_camera(world, pixels, plate == reference, normals, sensor)
            cal, moved, poses = refine_plate_poses(cal, world, pixels, plate, sensor, reference, normals=normals)
        except CalibrationError:
            return None
        if any(np.linalg.norm(p.rotvec) >= np.pi / 2 for p in poses):
            return None
        moved_mm = float(np.mean(np.linalg.norm(moved - world, axis=1)))
        return cal.rms_px, cal, world, pixels, ids, normals, radii, plate, moved_mm, poses

    results = [r for h in hypotheses if (r := fit(h, False)) is not None]
    if not results and fit_plates:
        results = [r for h in hypotheses if (r := fit(h, True)) is not None]
    if not results:
        hint = (" (is the card folded otherwise than its file says? --fit-plates)"
                if len(lattices) > 1 and not fit_plates else "")
        raise CalibrationError(f"no assignment of the image's dots to the target gives a calibration{hint}")
    rms = np.array([r[0] for r in results])
    # Among equally good labellings (a symmetric target), the one that moves the plates least (with them
    # fitted from the reference plate), else the first: find_grid's own orientation.
    ties = np.flatnonzero(rms <= rms.min() * (1 + 1e-6))
    best = int(ties[np.argmin([results[k][8] for k in ties])])
    _, cal, world, pixels, ids, normals, radii, plate, _, poses = results[best]
    others = np.delete(rms, best)
    runner_up = float(others.min() / rms[best]) if len(others) else np.inf
    measured = pixels
    fitted_world, fitted_normals = world, normals
    for k in range(passes + 1):  # pass 0: the ellipse centres, calibrated above unless the plates are fitted
        if k:
            pixels = measured + ellipse_center_shift(cal.camera.project, fitted_world, radii, normals=fitted_normals)
            if not fit_plates:
                cal = calibrate_tsai(world, pixels, sensor, method=method)
        if fit_plates:
            cal, fitted_world, poses = refine_plate_poses(cal, world, pixels, plate, sensor, reference, poses, normals)
            fitted_normals = normals.copy()
            for p in poses:
                fitted_normals[plate == p.plate] = normals[plate == p.plate] @ p.R.T
    cal = dataclasses.replace(cal, camera=dataclasses.replace(cal.camera, gamma=gamma))
    alt, suspect = None, False
    if not fit_plates and len(lattices) > 1 and cal.method == "noncoplanar":
        try:
            fitted, _, fitted_poses = refine_plate_poses(cal, world, pixels, plate, sensor, reference)
            alt, suspect = fitted.rms_px, _fold_test(cal, fitted, len(fitted_poses))
        except CalibrationError:
            pass
    return ImageCalibration(cal, ids, pixels, runner_up, fitted_world, tuple(poses), alt, suspect)
