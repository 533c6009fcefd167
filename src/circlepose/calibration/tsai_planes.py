"""Tsai's calibration of a folded target whose fold is not known: the camera and the plates' poses together.

Contract
--------
Input: a Tsai calibration made with the target's nominal geometry
(`tsai.calibrate_tsai`, non-coplanar), the world points ``(N, 3)``, their
pixels ``(N, 2)``, which plate each point is on (``plate``, integers) and
the sensor. The plate of ``reference`` fixes the world frame; every other
plate ``k`` gets a rigid correction about its nominal dots' centroid
``c_k``::

    X' = R(w_k) (X - c_k) + c_k + t_k

Output: the calibration refined over all of Tsai's parameters (``sx``
included) and every ``(w_k, t_k)`` at once, by least squares on the pixel
residuals of the exact projection, as `tsai.calibrate_tsai`'s last stage;
the corrected world points and each plate's rotation; standard deviations
of the camera's parameters and of the corrections, ``sqrt(diag(s^2 (J^T
J)^-1))``.

Why: a folded card is never folded at the angle its file says. On the
laparoscope's folded target (`../shared/data/niftycal-laparoscope/`) the
file's 90 degrees leave 7.3 px RMS; fitted, the second plate is turned 23
degrees from the file's (the same in both images of the stereo pair) and
the RMS is 1.96 px, what OpenCV's ``calibrateCamera`` gets with each plate a
view of its own and the same one-term distortion.

Preconditions: two plates at least, at a clear angle; three dots a plate at
least, off a line. With the aspect ratio ``sx`` unknown, as in Tsai's
non-coplanar method, plates whose common line (the fold) is parallel to an
image axis are Sturm and Maybank's critical configuration (1999): the turn
about the fold and ``sx f`` become nearly one unknown (rendered: the turn's
std 4.7 degrees with the fold along the image's y axis, 0.13 with the camera
rolled 30 degrees). The standard deviations say so; hold the camera so that
the fold runs across the image at a slant.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .._json import finite_or_none
from .tsai import _NAMES, CalibrationError, Sensor, TsaiCalibration, _camera, _residuals, _rms, camera_parameters

__all__ = ["PlatePose", "refine_plate_poses"]


@dataclass(frozen=True)
class PlatePose:
    """One plate's correction: ``X' = R (X - centroid) + centroid + translation`` (world frame, mm)."""
    plate: int
    centroid: np.ndarray  # (3,)
    rotvec: np.ndarray  # (3,) radians
    translation: np.ndarray  # (3,)
    rotvec_std: np.ndarray  # (3,) radians
    translation_std: np.ndarray  # (3,)
    normal_nominal: np.ndarray | None = None  # (3,) the target file's normal of the plate, when given
    reference_normal: np.ndarray | None = None  # (3,) and the reference plate's

    @property
    def R(self):
        return Rotation.from_rotvec(self.rotvec).as_matrix()

    def apply(self, X):
        return _moved(X, self.centroid, self.rotvec, self.translation)

    def to_dict(self) -> dict:
        n = {}
        if self.normal_nominal is not None:
            fitted = self.R @ self.normal_nominal
            n = {"normal_nominal": self.normal_nominal.tolist(), "normal": fitted.tolist()}
            if self.reference_normal is not None:  # the fold: the angle between the plates' normals
                n["angle_to_reference_deg"] = _angle_deg(fitted, self.reference_normal)
                n["angle_to_reference_nominal_deg"] = _angle_deg(self.normal_nominal, self.reference_normal)
        return {"plate": self.plate, **n, "rotation_deg": float(np.degrees(np.linalg.norm(self.rotvec))),
                "rotvec_deg": np.degrees(self.rotvec).tolist(),
                "rotvec_std_deg": [finite_or_none(v) for v in np.degrees(self.rotvec_std)],
                "translation": self.translation.tolist(),
                "translation_std": [finite_or_none(v) for v in self.translation_std],
                "about": self.centroid.tolist()}


def _moved(X, centroid, rotvec, translation):
    """The contract's ``X' = R(w) (X - c) + c + t``, rows of ``X`` (n, 3)."""
    return (np.asarray(X) - centroid) @ Rotation.from_rotvec(rotvec).as_matrix().T + centroid + translation


def _angle_deg(a, b):
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))


def refine_plate_poses(cal: TsaiCalibration, world, pixels, plate, sensor: Sensor, reference: int | None = None,
                       start: list[PlatePose] | None = None, normals=None):
    """The camera and the plates' corrections (see the module's contract); returns ``(calibration, world',
    poses)``, ``poses`` a `PlatePose` for each plate but the reference (default: the first point's), in plate
    order.

    ``start``: corrections to begin from (a previous call's); otherwise none. ``normals`` (N, 3): the points'
    nominal normals, which the poses then carry. Raises `CalibrationError`.
    """
    world, pixels, plate = np.asarray(world, float), np.asarray(pixels, float), np.asarray(plate)
    plates = np.unique(plate)
    reference = plate[0] if reference is None else reference
    moving = [k for k in plates if k != reference]
    if reference not in plates:  # then nothing would hold the world frame
        raise CalibrationError(f"the reference plate {reference} has no dots")
    if not moving:
        raise CalibrationError("fitting the plates' poses needs a target on two plates at least")
    for k in moving:
        P = world[plate == k]
        if len(P) < 3 or np.linalg.svd(P - P.mean(axis=0), compute_uv=False)[1] <= 1e-9 * np.ptp(P):
            raise CalibrationError(f"plate {int(k)} has too few dots off a line to fit its pose")
    centroids = {k: world[plate == k].mean(axis=0) for k in moving}
    first = {p.plate: np.concatenate([p.rotvec, p.translation]) for p in (start or [])}
    p0 = np.concatenate([camera_parameters(cal.camera), *[first.get(k, np.zeros(6)) for k in moving]])
    n_cam = 11

    def corrected(q):
        X = world.copy()
        for j, k in enumerate(moving):
            w = q[n_cam + 6 * j:n_cam + 6 * j + 6]
            X[plate == k] = _moved(X[plate == k], centroids[k], w[:3], w[3:])
        return X

    def fun(q):
        return _residuals(q[:n_cam], sensor, None, corrected(q), pixels)

    # Scaled by the Jacobian: the plates' turns and Tsai's parameters differ in scale by 1e5 (5x fewer steps).
    res = least_squares(fun, p0, x_scale="jac", method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=4000)
    q = res.x
    X = corrected(q)
    cam = _camera(q[:n_cam], sensor, None)
    resid = cam.project(X) - pixels
    if not np.isfinite(resid).all():
        raise CalibrationError("the refinement left points behind the camera or beyond the lens fold")
    dof = max(2 * len(world) - len(q), 1)
    try:
        sd = np.sqrt(np.maximum(np.diag(float(np.sum(resid**2)) / dof * np.linalg.inv(res.jac.T @ res.jac)), 0.0))
    except np.linalg.LinAlgError:
        sd = np.full(len(q), np.inf)
    std = {name: float(np.degrees(s)) if i < 3 else float(s) for i, (name, s) in enumerate(zip(_NAMES, sd))}
    poses = [PlatePose(int(k), centroids[k], q[n_cam + 6 * j:n_cam + 6 * j + 3].copy(),
                       q[n_cam + 6 * j + 3:n_cam + 6 * j + 6].copy(), sd[n_cam + 6 * j:n_cam + 6 * j + 3],
                       sd[n_cam + 6 * j + 3:n_cam + 6 * j + 6],
                       *([None, None] if normals is None else
                         [np.asarray(normals, float)[np.flatnonzero(plate == k)[0]],
                          np.asarray(normals, float)[np.flatnonzero(plate == reference)[0]]]))
             for j, k in enumerate(moving)]
    stage = {**cal.stage_rms_px, "plates": _rms(resid)}
    out = dataclasses.replace(cal, camera=cam, rms_px=_rms(resid), std=std, residuals_px=resid, method="noncoplanar",
                              stage_rms_px=stage)
    return out, X, poses
