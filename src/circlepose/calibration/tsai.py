"""Tsai's mono-view camera calibration, non-coplanar and coplanar (R. Y. Tsai, 1987).

Contract
--------
Input: world points ``(N, 3)`` and their pixels ``(N, 2)`` (R. Willson's
``xw yw zw Xf Yf`` files, `read_willson_points`), the sensor (``dx, dy, Ncx,
Nfx``, frame size, nominal image centre ``Cx, Cy``) and, for the coplanar
case, the scale factor ``sx``. Output: a `TsaiCamera` (``f, kappa1, sx, Cx,
Cy, R, T``; ``X_cam = R X_world + T``), the reprojection RMS in pixels
(square root of the mean squared residual length), and a standard deviation
for every estimated parameter.

Method (Tsai 1987, Sections III-IV; the seed's ref. [16])
------
1. Linear stage with the nominal centre (the radial alignment constraint):
   non-coplanar, 7 unknowns ``sx r1/Ty, sx r2/Ty, sx r3/Ty, sx Tx/Ty,
   r4/Ty, r5/Ty, r6/Ty`` (eq. 15), giving ``|Ty|`` and ``sx``; coplanar
   (``zw = const``), 5 unknowns ``r1/Ty, r2/Ty, Tx/Ty, r4/Ty, r5/Ty``
   (eq. 9), ``Ty^2`` from its closed form. The sign of ``Ty`` from a point
   far from the centre; ``R`` completed and made orthonormal; ``f`` and
   ``Tz`` by linear least squares ignoring distortion (eq. 17), the mirror
   solution flipped when ``f < 0``.
2. Nonlinear refinement of ``f, Tz, kappa1`` (``kappa1 = 0`` to start).
3. Full refinement of every parameter (rotation vector, ``T``, ``f``,
   ``kappa1``, ``Cx``, ``Cy`` and, non-coplanar only, ``sx``) on the pixel
   residuals of the exact projection (`TsaiCamera.project`), by
   ``scipy.optimize.least_squares``.

Standard deviations are ``sqrt(diag(s^2 (J^T J)^-1))`` at the solution,
``s^2`` the residual variance with ``2N - p`` degrees of freedom.

Degenerate input
----------------
Raises `CalibrationError` (a ``ValueError``) with the reason: fewer than 8
points, non-finite values, coplanar points for the non-coplanar method (use
the coplanar one), a coplanar set that is not on a plane ``zw = const``,
points collinear or seen edge-on, points behind the camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .._json import finite_or_none
from ..camera import TsaiCamera

__all__ = ["CalibrationError", "Sensor", "TsaiCalibration", "calibrate_tsai", "read_willson_points"]

MIN_POINTS = 8


class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class Sensor:
    """What the camera's data sheet and frame grabber give (Willson's names)."""

    width: int
    height: int
    dx: float  # centre-to-centre sensor element spacing along x, mm
    dy: float
    Ncx: float  # sensor elements along x
    Nfx: float  # pixels per line in the frame grabber
    Cx: float | None = None  # nominal image centre (default: the frame's centre)
    Cy: float | None = None
    sx: float = 1.0  # uncertainty scale factor, used as known by the coplanar method

    @classmethod
    def from_dict(cls, d: dict) -> "Sensor":
        keys = ("width", "height", "dx", "dy", "Ncx", "Nfx", "Cx", "Cy", "sx")
        # Other keys may be there (a Tsai camera file serves as a sensor file), but one of these in other
        # letters is a slip: OpenCV's "cx" was ignored, and the centre taken at the image's.
        for k in d:
            like = [known for known in keys if str(k).lower() == known.lower() and k != known]
            if like:
                raise CalibrationError(f"sensor: key {k!r} should be {like[0]!r} (the names are Willson's)")
        missing = [k for k in ("width", "height", "dx", "dy", "Ncx", "Nfx") if k not in d]
        if missing:
            raise CalibrationError(f"sensor: missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))}")
        vals = {}
        for k in keys:
            if k in d:
                v = d[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise CalibrationError(f"sensor: '{k}' must be a finite number, got {v!r}")
                if k not in ("Cx", "Cy") and v <= 0:
                    raise CalibrationError(f"sensor: '{k}' must be > 0, got {v!r}")
                vals[k] = v
        return cls(**vals)

    @property
    def centre(self):
        return (self.Cx if self.Cx is not None else (self.width - 1) / 2,
                self.Cy if self.Cy is not None else (self.height - 1) / 2)


@dataclass(frozen=True)
class TsaiCalibration:
    camera: TsaiCamera
    rms_px: float
    std: dict = field(default_factory=dict)  # parameter -> standard deviation (rotation in degrees)
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    method: str = "noncoplanar"
    stage_rms_px: dict = field(default_factory=dict)  # rms after each stage

    def to_dict(self) -> dict:
        return {**self.camera.to_dict(), "rms_px": self.rms_px, "method": self.method,
                "std": {k: finite_or_none(v) for k, v in self.std.items()}, "stage_rms_px": self.stage_rms_px,
                "n_points": len(self.residuals_px)}


def read_willson_points(path):
    """World ``(N, 3)`` and pixel ``(N, 2)`` points of a ``xw yw zw Xf Yf`` text file (or the same columns
    between commas or semicolons)."""
    try:
        rows = []
        with open(path, encoding="utf-8-sig") as fh:  # (a spreadsheet's byte-order mark)
            for line_no, line in enumerate(fh, start=1):
                parts = line.split("#")[0].replace(",", " ").replace(";", " ").split()  # (or a CSV's)
                if not parts:
                    continue
                if len(parts) != 5:
                    raise CalibrationError(f"{path}, line {line_no}: expected 5 numbers 'xw yw zw Xf Yf', "
                                           f"got {len(parts)}")
                try:
                    rows.append([float(x) for x in parts])
                except ValueError:
                    raise CalibrationError(f"{path}, line {line_no}: not a number in {line.strip()!r}") from None
                if not np.isfinite(rows[-1]).all():
                    raise CalibrationError(f"{path}, line {line_no}: not a finite number in {line.strip()!r}")
    except OSError as e:
        raise CalibrationError(f"cannot read {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{path} is not a text file") from None
    if not rows:
        raise CalibrationError(f"{path} holds no points")
    a = np.array(rows)
    return a[:, :3], a[:, 3:]


def _nearest_rotation(M):
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return R


def _f_tz(R, Ty, Tx, world, Xu, Yu):
    """``f`` and ``Tz`` by least squares, distortion ignored (Tsai eq. 17, both axes)."""
    x = world @ R[0] + Tx
    y = world @ R[1] + Ty
    w = world @ R[2]
    A = np.concatenate([np.stack([x, -Xu], 1), np.stack([y, -Yu], 1)])
    b = np.concatenate([w * Xu, w * Yu])
    (f, Tz), *_ = np.linalg.lstsq(A, b, rcond=None)
    return f, Tz


def _sign_ty(Ty, Xd, Yd, xy_of):
    """Tsai's sign test on the point farthest from the centre."""
    k = np.argmax(Xd * Xd + Yd * Yd)
    x, y = xy_of(Ty, k)
    return Ty if (np.sign(x) == np.sign(Xd[k]) and np.sign(y) == np.sign(Yd[k])) else -Ty


def _linear_noncoplanar(world, Xd, Yd):
    xw, yw, zw = world.T
    A = np.stack([Yd * xw, Yd * yw, Yd * zw, Yd, -Xd * xw, -Xd * yw, -Xd * zw], axis=1)
    a, *_ = np.linalg.lstsq(A, Xd, rcond=None)
    Ty = 1.0 / np.linalg.norm(a[4:7])
    sx = Ty * np.linalg.norm(a[:3])

    def xy_of(ty, k):
        r123, tx, r456 = a[:3] * ty / sx, a[3] * ty / sx, a[4:7] * ty
        return world[k] @ r123 + tx, world[k] @ r456 + ty

    Ty = _sign_ty(Ty, Xd, Yd, xy_of)
    r1, r2 = a[:3] * Ty / sx, a[4:7] * Ty
    R = _nearest_rotation(np.stack([r1, r2, np.cross(r1, r2)]))
    return R, a[3] * Ty / sx, Ty, sx


def _linear_coplanar(world, Xd, Yd):
    xw, yw = world[:, 0], world[:, 1]
    A = np.stack([Yd * xw, Yd * yw, Yd, -Xd * xw, -Xd * yw], axis=1)
    a, *_ = np.linalg.lstsq(A, Xd, rcond=None)
    a1, a2, a3, a4, a5 = a
    det = a1 * a5 - a4 * a2
    Sr = a1 * a1 + a2 * a2 + a4 * a4 + a5 * a5
    if abs(det) > 1e-12 * Sr:
        Ty2 = (Sr - np.sqrt(max(Sr * Sr - 4 * det * det, 0.0))) / (2 * det * det)
    else:  # a row or column of [[a1, a2], [a4, a5]] vanishes
        nz = max([(a1, a2), (a4, a5), (a1, a4), (a2, a5)], key=lambda p: p[0] ** 2 + p[1] ** 2)
        Ty2 = 1.0 / (nz[0] ** 2 + nz[1] ** 2)
    Ty = np.sqrt(Ty2)

    def xy_of(ty, k):
        return a1 * ty * xw[k] + a2 * ty * yw[k] + a3 * ty, a4 * ty * xw[k] + a5 * ty * yw[k] + ty

    Ty = _sign_ty(Ty, Xd, Yd, xy_of)
    r1, r2, r4, r5 = a1 * Ty, a2 * Ty, a4 * Ty, a5 * Ty
    r3 = np.sqrt(max(1 - r1 * r1 - r2 * r2, 0.0))
    r6 = -np.sign(r1 * r4 + r2 * r5) * np.sqrt(max(1 - r4 * r4 - r5 * r5, 0.0))
    row1, row2 = np.array([r1, r2, r3]), np.array([r4, r5, r6])
    R = _nearest_rotation(np.stack([row1, row2, np.cross(row1, row2)]))
    return R, a3 * Ty, Ty


def _flip_mirror(R):
    """Tsai's fix when f < 0: the mirror solution r3, r6, r7, r8 -> -r3, -r6, -r7, -r8."""
    R = R.copy()
    R[0, 2], R[1, 2], R[2, 0], R[2, 1] = -R[0, 2], -R[1, 2], -R[2, 0], -R[2, 1]
    return R


_NAMES = ["rx", "ry", "rz", "Tx", "Ty", "Tz", "f", "kappa1", "Cx", "Cy", "sx"]


def _camera(p, sensor, sx_fixed):
    sx = p[10] if sx_fixed is None else sx_fixed
    R = Rotation.from_rotvec(p[:3]).as_matrix()
    return TsaiCamera(width=sensor.width, height=sensor.height, f=p[6], kappa1=p[7], sx=sx, Cx=p[8], Cy=p[9],
                      dx=sensor.dx, dy=sensor.dy, Ncx=sensor.Ncx, Nfx=sensor.Nfx, R=R, T=p[3:6])


def camera_parameters(cam) -> np.ndarray:
    """`_camera`'s inverse: the parameter vector (`_NAMES`) of a `TsaiCamera`."""
    return np.concatenate([Rotation.from_matrix(cam.R).as_rotvec(), cam.T, [cam.f, cam.kappa1, cam.Cx, cam.Cy, cam.sx]])


def _residuals(p, sensor, sx_fixed, world, pixels):
    if p[6] <= 0 or not np.all(np.isfinite(p)) or (sx_fixed is None and p[10] <= 0):
        return np.full(pixels.size, 1e6)
    r = (_camera(p, sensor, sx_fixed).project(world) - pixels).ravel()
    return np.where(np.isfinite(r), r, 1e6)  # beyond the lens fold or behind: a large, finite penalty


def _rms(res):
    return float(np.sqrt(np.mean(np.sum(res.reshape(-1, 2) ** 2, axis=1))))


def calibrate_tsai(world, pixels, sensor: Sensor, method: str = "auto") -> TsaiCalibration:
    """Calibrate a camera by Tsai's method from world points and their pixels.

    Parameters
    ----------
    world : (N, 3) array, pixels : (N, 2) array
    sensor : Sensor
    method : "auto", "noncoplanar" or "coplanar"
        "auto" takes the coplanar method when the points are on a plane.

    Returns
    -------
    TsaiCalibration

    Raises
    ------
    CalibrationError
        On degenerate input (see the module's contract).
    """
    world = np.asarray(world, dtype=float)
    pixels = np.asarray(pixels, dtype=float)
    if world.ndim != 2 or world.shape[1] != 3 or pixels.shape != (len(world), 2):
        raise CalibrationError(f"need world points (N, 3) and pixels (N, 2), got {world.shape} and {pixels.shape}")
    if len(world) < MIN_POINTS:
        raise CalibrationError(f"need at least {MIN_POINTS} points, got {len(world)}")
    if not (np.isfinite(world).all() and np.isfinite(pixels).all()):
        raise CalibrationError("points must be finite numbers")
    if method not in ("auto", "noncoplanar", "coplanar"):
        raise CalibrationError(f"method must be 'auto', 'noncoplanar' or 'coplanar', got {method!r}")

    centred = world - world.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] <= 1e-9 * sv[0]:
        raise CalibrationError("the points are collinear (or all the same): no calibration is possible")
    planar = sv[2] <= 1e-9 * sv[0]
    if method == "auto":
        method = "coplanar" if planar else "noncoplanar"
    if method == "noncoplanar" and planar:
        raise CalibrationError("the points are coplanar: the non-coplanar method cannot solve them; "
                               "use the coplanar method (with sx known)")
    z0 = 0.0
    if method == "coplanar":
        if np.ptp(world[:, 2]) > 1e-9 * sv[0]:
            raise CalibrationError("the coplanar method needs the points on a plane zw = const of the world frame")
        z0 = float(world[0, 2])

    Cx, Cy = sensor.centre
    dpx = sensor.dx * sensor.Ncx / sensor.Nfx
    Yd = sensor.dy * (pixels[:, 1] - Cy)
    w0 = world - [0.0, 0.0, z0]
    with np.errstate(all="raise"):
        try:
            if method == "noncoplanar":
                Xd = dpx * (pixels[:, 0] - Cx)
                R, Tx, Ty, sx = _linear_noncoplanar(w0, Xd, Yd)
            else:
                sx = sensor.sx
                Xd = dpx * (pixels[:, 0] - Cx) / sx
                R, Tx, Ty = _linear_coplanar(w0, Xd, Yd)
        except (FloatingPointError, np.linalg.LinAlgError):
            raise CalibrationError("the points are degenerate for Tsai's linear stage "
                                   "(seen edge-on or through the image centre)") from None
    Xu = Xd if method == "coplanar" else Xd / sx
    f, Tz = _f_tz(R, Ty, Tx, w0, Xu, Yd)
    if f < 0:
        R = _flip_mirror(R)
        f, Tz = _f_tz(R, Ty, Tx, w0, Xu, Yd)
    T = np.array([Tx, Ty, Tz]) - z0 * R[:, 2]  # undo the shift to zw = 0
    if not (f > 0 and np.isfinite(f)):
        raise CalibrationError("the linear stage found no camera in front of the points: check the correspondences")
    behind = int(np.sum(world @ R[2] + T[2] <= 0))
    if behind:
        raise CalibrationError(f"{behind} points are behind the camera: check the correspondences and units")

    sx_fixed = sensor.sx if method == "coplanar" else None
    p = np.concatenate([Rotation.from_matrix(R).as_rotvec(), T, [f, 0.0, Cx, Cy, sx]])
    stage = {"linear": _rms(_residuals(p, sensor, sx_fixed, world, pixels))}

    def solve(free):
        def fun(q):
            full = p.copy()
            full[free] = q
            return _residuals(full, sensor, sx_fixed, world, pixels)

        x_scale = np.maximum(np.abs(p[free]), 1e-3)
        x_scale[[i for i, k in enumerate(free) if k == 7]] = 1e-4  # kappa1 per mm^2
        return least_squares(fun, p[free], x_scale=x_scale, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                             max_nfev=2000)

    free2 = [5, 6, 7]  # Tz, f, kappa1
    p[free2] = solve(free2).x
    stage["f_kappa1_Tz"] = _rms(_residuals(p, sensor, sx_fixed, world, pixels))
    free3 = list(range(10)) + ([10] if sx_fixed is None else [])
    res = solve(free3)
    p[free3] = res.x
    cam = _camera(p, sensor, sx_fixed)
    resid = (cam.project(world) - pixels)
    if not np.isfinite(resid).all():
        raise CalibrationError("the refinement left points behind the camera or beyond the lens fold")
    stage["full"] = _rms(resid)

    dof = max(2 * len(world) - len(free3), 1)
    s2 = float(np.sum(resid**2)) / dof
    J = res.jac
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sd = np.full(len(free3), np.inf)
    std = {}
    for k, s in zip(free3, sd):
        std[_NAMES[k]] = float(np.degrees(s)) if k < 3 else float(s)
    return TsaiCalibration(camera=cam, rms_px=stage["full"], std=std, residuals_px=resid, method=method,
                           stage_rms_px=stage)
