"""Camera models: pixels <-> undistorted image plane, world <-> camera, projection.

Three models, each with a pose ``X_cam = R X_world + T`` (``docs/conventions.md``):

- `TsaiCamera`: Tsai's model with R. Willson's names (DESIGN.md). Pixels
  ``(u, v)`` to undistorted sensor millimetres on the image plane ``z = f``::

      dpx = dx Ncx / Nfx
      Xd = dpx (u - Cx) / sx,   Yd = dy (v - Cy),   r2 = Xd^2 + Yd^2
      Xu = Xd (1 + kappa1 r2),  Yu = Yd (1 + kappa1 r2)
      Xu = f xc / zc,           Yu = f yc / zc

  The inverse needs the distorted radius ``rd`` from the undistorted ``ru``:
  ``kappa1 rd^3 + rd - ru = 0``, solved by Newton's method, which is
  monotone from ``rd = ru`` for either sign of ``kappa1`` (the cubic is
  convex or concave on ``rd > 0``) and exact to rounding. Beyond the fold of
  a barrel lens (``kappa1 < 0``, ``ru > 2 / (3 sqrt(-3 kappa1))``) no pixel
  maps there: NaN.
- `OpenCVCamera`: OpenCV's pinhole with its whole distortion model (``k1, k2,
  p1, p2, k3``, and the rational, thin-prism and tilted-sensor terms); the image
  plane is normalised (``z = 1``, ``focal == 1``). Undistortion is a 2-D
  Newton solve with the analytic Jacobian to rounding (OpenCV's own
  ``undistortPoints`` stops after a few fixed-point steps); points that do
  not converge (beyond the model's fold) are NaN.

- `DivisionCamera`: HALCON's area-scan camera with the division model
  (``area_scan_division``, its names): pixels to the image plane ``z = Focus``::

      Xd = Sx (u - Cx),   Yd = Sy (v - Cy),   rd2 = Xd^2 + Yd^2
      Xu = Xd / (1 + Kappa rd2),  Yu = Yd / (1 + Kappa rd2)

  with the inverse in closed form, ``rd = 2 ru / (1 + sqrt(1 - 4 Kappa
  ru^2))``. Beyond the fold of a pincushion lens (``Kappa > 0``: ``ru >
  1 / (2 sqrt(Kappa))``, pixels past ``rd = 1 / sqrt(Kappa)``) and past the
  pole of a barrel one (``Kappa < 0``: ``rd >= 1 / sqrt(-Kappa)``) nothing
  maps: NaN. HALCON's pixel coordinates are these (the first pixel's centre
  at (0, 0), ``Cx`` a column).

Arrays are batched over a leading axis: ``(N, 2)`` image points, ``(N, 3)``
3-D points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import functools
import math

import numba
import numpy as np

__all__ = ["CAMERAS", "CameraError", "DIST_NAMES", "DivisionCamera", "OpenCVCamera", "TsaiCamera", "check_rotation",
           "ideal_pixels", "tilt_matrix"]


class CameraError(ValueError):
    """An invalid camera (bad parameter, not a rotation, ...)."""


def check_rotation(R, name: str = "R") -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise CameraError(f"{name} must be a 3x3 matrix, got shape {R.shape}")
    if not np.isfinite(R).all():
        raise CameraError(f"{name} has non-finite entries")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-6 or np.linalg.det(R) < 0:
        raise CameraError(f"{name} is not a rotation matrix (|R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.3g})")
    return R


def _points(p, dim: int, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.shape[-1:] != (dim,):
        raise ValueError(f"{name} must have shape (..., {dim}), got {a.shape}")
    return a


# The inverse distortions are per-point Newton loops: compiled, each point
# stops when it has converged (numpy would iterate all points as long as the
# slowest, with dozens of temporaries per step).


@numba.njit(cache=True, error_model="numpy")
def _tsai_undistorted_to_distorted_radius(ru, k, out):
    fold = 2.0 / (3.0 * math.sqrt(-3.0 * k)) if k < 0 else math.inf
    for i in range(ru.shape[0]):
        r = ru[i]
        if not (r <= fold):  # beyond the fold of a barrel lens (or NaN): no pixel maps there
            out[i] = math.nan
            continue
        rd = r
        for _ in range(60):  # monotone from rd = ru for either sign of k; quadratic near the root
            step = (k * rd * rd * rd + rd - r) / (3.0 * k * rd * rd + 1.0)
            rd -= step
            if abs(step) <= 1e-15 * rd:
                break
        out[i] = rd


@numba.njit(cache=True, error_model="numpy", inline="always")
def _plain_residual_jacobian(x, y, xd, yd, d):
    """OpenCV's ``k1, k2, p1, p2, k3`` distortion less ``(xd, yd)``, and its Jacobian ``(jxx, jxy, jyx, jyy)``."""
    k1, k2, p1, p2, k3 = d[0], d[1], d[2], d[3], d[4]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
    fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
    fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
    jxx = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
    jxy = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    jyy = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
    return fx, fy, jxx, jxy, jxy, jyy


@numba.njit(cache=True, error_model="numpy", inline="always")
def _full_residual_jacobian(x, y, xd, yd, d):
    """The same with the rational and thin-prism terms (``d``: the 14 coefficients, see `OpenCVCamera`)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], d[8], d[9], \
        d[10], d[11]
    r2 = x * x + y * y
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = num / den
    dradial = ((k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)) * den - num * (k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2))) / (den * den)
    dpx, dpy = s1 + 2.0 * s2 * r2, s3 + 2.0 * s4 * r2  # the thin prism's d / d r2
    fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + r2 * (s1 + s2 * r2) - xd
    fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + r2 * (s3 + s4 * r2) - yd
    cross = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
    jxx = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x + 2.0 * x * dpx
    jyy = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x + 2.0 * y * dpy
    return fx, fy, jxx, cross + 2.0 * y * dpx, cross + 2.0 * x * dpy, jyy


@numba.njit(cache=True, error_model="numpy", inline="always")
def _residual_jacobian(x, y, xd, yd, d, full):
    """`_full_residual_jacobian` or, for the plain model (``full`` False), `_plain_residual_jacobian`."""
    if full:
        return _full_residual_jacobian(x, y, xd, yd, d)
    return _plain_residual_jacobian(x, y, xd, yd, d)


@numba.njit(cache=True, inline="always")
def _quadratic(x, y, step, res, det, scale):
    """Whether a Newton step to ``(x, y)``, ``step`` its largest component and ``res`` the residual's it
    started from (``scale``: one plus the distorted point's coordinates' sizes), is in the quadratic regime
    away from the fold (``det J > 1/4``): under 1e-9 from under 1e-8, so that the error left, of the order
    of its square, is rounding."""
    return (step <= 1e-9 * (1.0 + abs(x) + abs(y))) & (det > 0.25) & (res <= 1e-8 * scale)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _newton_step(x, y, xd, yd, d, full):
    """One Newton step toward the undistorted point of ``(xd, yd)`` from ``(x, y)``: the new point, the
    step's and the residual's largest component, and the Jacobian's determinant."""
    fx, fy, jxx, jxy, jyx, jyy = _residual_jacobian(x, y, xd, yd, d, full)
    det = jxx * jyy - jxy * jyx
    idet = 1.0 / det
    sx = (jyy * fx - jxy * fy) * idet
    sy = (jxx * fy - jyx * fx) * idet
    return x - sx, y - sy, max(abs(sx), abs(sy)), max(abs(fx), abs(fy)), det


@numba.njit(cache=True, error_model="numpy", inline="always")
def _undistort_point(xd, yd, d, r2_fold, full):
    """Newton from a distorted point on the full model or the plain one; NaN where it fails.

    It stops at a step of rounding size, or at one in the quadratic regime (`_quadratic`), whose
    confirming evaluation is then skipped.
    """
    x, y = xd, yd
    scale = 1.0 + abs(xd) + abs(yd)
    for _ in range(60):
        x, y, step, res, det = _newton_step(x, y, xd, yd, d, full)
        if _quadratic(x, y, step, res, det, scale):
            return (x, y) if x * x + y * y < r2_fold else (math.nan, math.nan)
        if not step > 1e-15 * (1.0 + abs(x) + abs(y)):  # (NaN too)
            break
    # Accept only a true root on the model's own sheet, inside the first fold
    # of the radial map (strong coefficients have far roots on outer branches).
    fx, fy, jxx, jxy, jyx, jyy = _residual_jacobian(x, y, xd, yd, d, full)
    good = (max(abs(fx), abs(fy)) <= 1e-12 * scale and x * x + y * y < r2_fold
            and jxx * jyy - jxy * jyx > 0.0)
    return (x, y) if good else (math.nan, math.nan)


@numba.njit(cache=True, error_model="numpy", inline="always")
def _three_steps(xd, yd, x, y, c, r2_fold, full):
    """Three Newton steps from ``(x, y)`` toward the undistorted point of ``(xd, yd)``, and whether the last
    is in the quadratic regime (`_quadratic`) inside the fold: the point then undistorted to rounding."""
    x, y, _, _, _ = _newton_step(x, y, xd, yd, c, full)
    x, y, _, _, _ = _newton_step(x, y, xd, yd, c, full)
    x, y, step, res, det = _newton_step(x, y, xd, yd, c, full)
    return x, y, _quadratic(x, y, step, res, det, 1.0 + abs(xd) + abs(yd)) & (x * x + y * y < r2_fold)


@numba.njit(cache=True, error_model="numpy")
def _vector_pass(xd, yd, c, r2_fold, full, x, y, done):
    """In place: three Newton steps (`_three_steps`) from ``(x, y)`` for each point not ``done``, branch-free
    (every point steps; those done keep their values), so that the loop runs on the CPU's vector lanes."""
    for i in range(xd.shape[0]):
        u, v, ok = _three_steps(xd[i], yd[i], x[i], y[i], c, r2_fold, full)
        keep = done[i]
        x[i] = x[i] if keep else u
        y[i] = y[i] if keep else v
        done[i] = keep | ok


@numba.njit(cache=True, error_model="numpy")
def _undistort_many_model(xd, yd, d, c, r2_fold, full, x, y):
    """`_undistort_many` for one model (``full`` a constant; ``c``: ``d``'s first 12 as a tuple). Its two passes
    are one compiled loop (`_vector_pass`): 6 s of compiling, where the loops inlined took 11."""
    n = xd.shape[0]
    done = np.zeros(n, np.bool_)
    for i in range(n):
        x[i], y[i] = xd[i], yd[i]
    _vector_pass(xd, yd, c, r2_fold, full, x, y, done)
    if 8 * (n - np.count_nonzero(done)) > n:  # many points far out on a strong lens: three more steps
        _vector_pass(xd, yd, c, r2_fold, full, x, y, done)
    for i in range(n):
        if not done[i]:
            x[i], y[i] = _undistort_point(xd[i], yd[i], d, r2_fold, full)


@numba.njit(cache=True, error_model="numpy")
def _undistort_many(xd, yd, d, r2_fold, x, y):
    """In place: ``(x, y)``, the undistorted points of ``(xd, yd)`` (NaN where that fails).

    Every point first takes three Newton steps from itself (`_vector_pass`); where the third is in the
    quadratic regime (`_quadratic`) the point is done; where many are not, all take three more (those
    done keep theirs), and those still not done go through `_undistort_point` (the fold's
    neighbourhood). The coefficients go in as a tuple: loads from ``d`` in the loop might alias ``x, y``
    and keep it scalar. Measured on 10^6 points: 5 ns a point through a webcam-like lens, 10 over a
    strong lens's whole frame (15 with three rational terms), where `_undistort_point` point by point
    takes 26-37.
    """
    c = (d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], d[8], d[9], d[10], d[11])
    if np.any(d[5:12] != 0.0):  # (one loop per model, each with a constant ``full``)
        _undistort_many_model(xd, yd, d, c, r2_fold, True, x, y)
    else:
        _undistort_many_model(xd, yd, d, c, r2_fold, False, x, y)


@numba.njit(cache=True, error_model="numpy")
def _opencv_distort(xy, d, out):
    """The distortion (before the tilt) of each point: the models' residuals at ``(xd, yd) = 0``."""
    if np.any(d[5:12] != 0.0):
        for i in range(xy.shape[0]):
            out[i, 0], out[i, 1], _, _, _, _ = _residual_jacobian(xy[i, 0], xy[i, 1], 0.0, 0.0, d, True)
    else:
        for i in range(xy.shape[0]):
            out[i, 0], out[i, 1], _, _, _, _ = _residual_jacobian(xy[i, 0], xy[i, 1], 0.0, 0.0, d, False)


_TSAI, _OPENCV, _DIVISION = 0.0, 1.0, 2.0  # `ideal_map`'s first number


@numba.njit(cache=True, error_model="numpy")
def ideal_pixels(m, u, v):
    """Pixels ``(u, v)`` to ideal pixels (`_Posed.pixel_to_ideal`) by a camera's ``m = ideal_map``; NaN where
    the undistortion fails. Compiled, so that the image stage's per-blob chain can call it."""
    n = u.shape[0]
    x, y = np.empty(n), np.empty(n)
    if m[0] == _TSAI:
        cx, cy, sx, sy, k = m[1], m[2], m[3], m[4], m[5]
        for i in range(n):
            du, dv = u[i] - cx, v[i] - cy
            xd, yd = du * sx, dv * sy
            g = 1.0 + k * (xd * xd + yd * yd)
            x[i], y[i] = cx + du * g, cy + dv * g
        return x, y
    if m[0] == _DIVISION:
        cx, cy, sx, sy, k = m[1], m[2], m[3], m[4], m[5]
        for i in range(n):
            du, dv = u[i] - cx, v[i] - cy
            k_r2 = k * ((du * sx) ** 2 + (dv * sy) ** 2)
            if not (-1.0 < k_r2 <= 1.0):  # past the fold (Kappa > 0) or the pole (Kappa < 0), or NaN
                x[i] = y[i] = math.nan
                continue
            g = 1.0 / (1.0 + k_r2)
            x[i], y[i] = cx + du * g, cy + dv * g
        return x, y
    _opencv_pixels_to_image(m, u, v, x, y)
    fx, s, cx, fy, cy = m[1], m[2], m[3], m[4], m[5]
    for i in range(n):
        x[i], y[i] = fx * x[i] + s * y[i] + cx, fy * y[i] + cy
    return x, y


@numba.njit(cache=True, error_model="numpy")
def _opencv_pixels_to_image(m, u, v, x, y):
    """In place: ``(x, y)``, the undistorted normalised image-plane points of the pixels ``(u, v)`` through
    OpenCV's model (``m``: its `ideal_map`): ``K^-1``, the sensor's tilt undone exactly, `_undistort_many`."""
    n = u.shape[0]
    fx, s, cx, fy, cy = m[1], m[2], m[3], m[4], m[5]
    ifx, ify = 1.0 / fx, 1.0 / fy  # (a division costs more than the rest of a point's arithmetic here)
    xd, yd = np.empty(n), np.empty(n)
    for i in range(n):
        yd[i] = (v[i] - cy) * ify
        xd[i] = (u[i] - cx - s * yd[i]) * ifx
    _opencv_undistort(m, xd, yd, x, y)


@numba.njit(cache=True, error_model="numpy")
def _opencv_undistort(m, xd, yd, x, y):
    """In place: ``(x, y)``, the undistorted normalised points of the distorted ones ``(xd, yd)`` (which the
    sensor's tilt, undone exactly first, overwrites) through OpenCV's model (``m``: its `ideal_map`)."""
    if m[8]:
        t0, t1, t2, t3, t4, t5, t6, t7, t8 = m[23], m[24], m[25], m[26], m[27], m[28], m[29], m[30], m[31]
        for i in range(xd.shape[0]):
            w = t6 * xd[i] + t7 * yd[i] + t8
            xd[i], yd[i] = (t0 * xd[i] + t1 * yd[i] + t2) / w, (t3 * xd[i] + t4 * yd[i] + t5) / w
    _undistort_many(xd, yd, m[9:23], m[6], x, y)


def _homography(M, xy):
    """Points ``(..., 2)`` through the homography ``M``: ``[x', y', 1] ~ M [x, y, 1]``."""
    h = xy @ M[:, :2].T + M[:, 2]
    return h[..., :2] / h[..., 2:]


def tilt_matrix(tau_x, tau_y) -> np.ndarray:
    """OpenCV's sensor-tilt homography (``computeTiltProjectionMatrix``): distorted normalised points
    ``[x, y, 1]`` to the tilted sensor's, ``~ M [x, y, 1]``."""
    cx, sx, cy, sy = math.cos(tau_x), math.sin(tau_x), math.cos(tau_y), math.sin(tau_y)
    R = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]]) @ np.array([[1, 0, 0], [0, cx, sx], [0, -sx, cx]])
    return np.array([[R[2, 2], 0, -R[0, 2]], [0, R[2, 2], -R[1, 2]], [0, 0, 1]]) @ R


@dataclass(frozen=True, eq=False)  # arrays inside: compare to_dict() instead
class _Posed:
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    T: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # The image's tone curve: light = top (stored / top) ** gamma (1: linear; sRGB webcams are about 2.2).
    gamma: float = 1.0

    def _check_pose(self):
        g = self.gamma
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not (0 < g < np.inf):
            raise CameraError(f"gamma must be a positive number, got {g!r}")
        object.__setattr__(self, "gamma", float(g))
        object.__setattr__(self, "R", check_rotation(self.R))
        T = np.asarray(self.T, dtype=float)
        if T.shape != (3,) or not np.isfinite(T).all():
            raise CameraError(f"T must be 3 finite numbers, got {self.T!r}")
        object.__setattr__(self, "T", T)

    def _tone(self) -> dict:
        """The camera file's optional ``gamma`` (written only when the images are not linear)."""
        return {"gamma": self.gamma} if self.gamma != 1.0 else {}

    def world_to_camera(self, X_world) -> np.ndarray:
        return _points(X_world, 3, "X_world") @ self.R.T + self.T

    def camera_to_world(self, X_cam) -> np.ndarray:
        return (_points(X_cam, 3, "X_cam") - self.T) @ self.R

    def project(self, X_world) -> np.ndarray:
        """Pixels ``(N, 2)`` of world points; NaN for points not in front of the camera."""
        Xc = self.world_to_camera(X_world)
        z = Xc[..., 2:3]
        front = z > 0
        xy = self.focal * Xc[..., :2] / np.where(front, z, 1.0)
        return np.where(front, self.image_to_pixel(xy), np.nan)

    def pixel_to_ideal(self, uv) -> np.ndarray:
        """Pixels to "ideal pixels": `H_px_from_image` of the undistorted image plane (`pixel_to_image`), where
        the image of a circle is an exact ellipse in pixel-sized units (`ideal_pixels` of `ideal_map`)."""
        uv = _points(uv, 2, "pixels")
        flat = uv.reshape(-1, 2)
        x, y = ideal_pixels(self.ideal_map, np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1]))
        return np.stack([x, y], axis=-1).reshape(uv.shape)

    # Subclasses define ``focal`` (the image plane's z), pixel_to_image, image_to_pixel, H_px_from_image,
    # ideal_map, distortion_free (no distortion: ideal pixels are the pixels).


def _finite_fields(cam, names, positive):
    """The camera's ``names`` as floats, refused unless finite (and, for ``positive``, > 0); ``width`` and
    ``height`` positive integers."""
    for name in names:
        v = getattr(cam, name)
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise CameraError(f"{name} must be a number, got {v!r}") from None
        if not np.isfinite(v):
            raise CameraError(f"{name} must be finite, got {v!r}")
        object.__setattr__(cam, name, v)
    for name in positive:
        if getattr(cam, name) <= 0:
            raise CameraError(f"{name} must be > 0, got {getattr(cam, name)!r}")
    for name in ("width", "height"):
        if int(getattr(cam, name)) != getattr(cam, name) or getattr(cam, name) <= 0:
            raise CameraError(f"{name} must be a positive integer, got {getattr(cam, name)!r}")


@dataclass(frozen=True, eq=False)  # arrays inside: compare to_dict() instead
class TsaiCamera(_Posed):
    """Tsai's camera model (DESIGN.md's camera file, ``"model": "tsai"``)."""

    width: int = 640
    height: int = 480
    f: float = 1.0
    kappa1: float = 0.0
    sx: float = 1.0
    Cx: float = 320.0
    Cy: float = 240.0
    dx: float = 1.0
    dy: float = 1.0
    Ncx: float = 640.0
    Nfx: float = 640.0

    def __post_init__(self):
        _finite_fields(self, ("f", "kappa1", "sx", "Cx", "Cy", "dx", "dy", "Ncx", "Nfx"),
                       ("f", "sx", "dx", "dy", "Ncx", "Nfx"))
        self._check_pose()

    @property
    def focal(self) -> float:
        return self.f

    @property
    def dpx(self) -> float:
        return self.dx * self.Ncx / self.Nfx

    @property
    def distortion_free(self) -> bool:
        return self.kappa1 == 0.0

    def pixel_to_distorted(self, uv) -> np.ndarray:
        """Distorted sensor coordinates ``(Xd, Yd)`` in mm."""
        uv = _points(uv, 2, "pixels")
        return np.stack([self.dpx * (uv[..., 0] - self.Cx) / self.sx, self.dy * (uv[..., 1] - self.Cy)], axis=-1)

    def distorted_to_pixel(self, XYd) -> np.ndarray:
        XYd = _points(XYd, 2, "sensor points")
        return np.stack([XYd[..., 0] * self.sx / self.dpx + self.Cx, XYd[..., 1] / self.dy + self.Cy], axis=-1)

    @property
    def H_px_from_image(self) -> np.ndarray:
        """The distortion-free part of the pixel map: ``[u, v, 1] ~ H [Xu, Yu, 1]``."""
        return np.array([[self.sx / self.dpx, 0.0, self.Cx], [0.0, 1.0 / self.dy, self.Cy], [0.0, 0.0, 1.0]])

    def pixel_to_image(self, uv) -> np.ndarray:
        """Undistorted image-plane coordinates (mm, plane ``z = f``) of pixels."""
        d = self.pixel_to_distorted(uv)
        x, y = d[..., :1], d[..., 1:]
        return d * (1.0 + self.kappa1 * (x * x + y * y))  # (np.sum over the last axis of 2 is 3x slower)

    @functools.cached_property
    def ideal_map(self) -> np.ndarray:
        """`ideal_pixels`' parameters: the distortion is radial about ``(Cx, Cy)`` in the sensor's units, and
        `H_px_from_image` is their scaling to pixels, so the ideal pixel is ``C + (uv - C) (1 + kappa1 r^2)``."""
        return np.array([_TSAI, self.Cx, self.Cy, self.dpx / self.sx, self.dy, self.kappa1])

    def image_to_distorted(self, XYu) -> np.ndarray:
        XYu = _points(XYu, 2, "image points")
        if self.kappa1 == 0.0:
            return XYu.copy()
        ru = np.linalg.norm(XYu, axis=-1)
        rd = np.empty(ru.size)
        _tsai_undistorted_to_distorted_radius(np.ascontiguousarray(ru.ravel()), self.kappa1, rd)
        rd = rd.reshape(ru.shape)
        scale = np.where(ru > 0, rd / np.where(ru > 0, ru, 1.0), 1.0)
        return XYu * scale[..., None]

    def image_to_pixel(self, XYu) -> np.ndarray:
        """Pixels of undistorted image-plane points (the inverse of `pixel_to_image`)."""
        return self.distorted_to_pixel(self.image_to_distorted(XYu))

    def to_dict(self) -> dict:
        return {"model": "tsai", "width": int(self.width), "height": int(self.height), "f": self.f,
                "kappa1": self.kappa1, "sx": self.sx, "Cx": self.Cx, "Cy": self.Cy, "dx": self.dx, "dy": self.dy,
                "Ncx": self.Ncx, "Nfx": self.Nfx, "R": self.R.tolist(), "T": self.T.tolist(), **self._tone()}


@dataclass(frozen=True, eq=False)  # arrays inside: compare to_dict() instead
class DivisionCamera(_Posed):
    """HALCON's area-scan camera with the division model (``"model": "halcon_division"``; HALCON's
    ``read_cam_par`` files: `camera_file.load_camera`). Lengths in HALCON's unit, metres: ``Focus``,
    ``Sx``, ``Sy`` (a pixel's width and height on the sensor), ``Kappa`` per square metre."""

    width: int = 640
    height: int = 480
    Focus: float = 0.008
    Kappa: float = 0.0
    Sx: float = 1e-5
    Sy: float = 1e-5
    Cx: float = 320.0
    Cy: float = 240.0

    def __post_init__(self):
        _finite_fields(self, ("Focus", "Kappa", "Sx", "Sy", "Cx", "Cy"), ("Focus", "Sx", "Sy"))
        self._check_pose()

    @property
    def focal(self) -> float:
        return self.Focus

    @property
    def distortion_free(self) -> bool:
        return self.Kappa == 0.0

    @property
    def H_px_from_image(self) -> np.ndarray:
        """The distortion-free part of the pixel map: ``[u, v, 1] ~ H [Xu, Yu, 1]``."""
        return np.array([[1.0 / self.Sx, 0.0, self.Cx], [0.0, 1.0 / self.Sy, self.Cy], [0.0, 0.0, 1.0]])

    @functools.cached_property
    def ideal_map(self) -> np.ndarray:
        """`ideal_pixels`' parameters: the ideal pixel is ``C + (uv - C) / (1 + Kappa rd^2)``."""
        return np.array([_DIVISION, self.Cx, self.Cy, self.Sx, self.Sy, self.Kappa])

    def pixel_to_image(self, uv) -> np.ndarray:
        """Undistorted image-plane coordinates (plane ``z = Focus``) of pixels; NaN where nothing maps."""
        return (self.pixel_to_ideal(uv) - [self.Cx, self.Cy]) * [self.Sx, self.Sy]

    def image_to_pixel(self, XYu) -> np.ndarray:
        """Pixels of undistorted image-plane points; NaN beyond a pincushion lens's fold."""
        XYu = _points(XYu, 2, "image points")
        disc = 1.0 - 4.0 * self.Kappa * np.sum(XYu * XYu, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore"):
            d = 2.0 * XYu / (1.0 + np.sqrt(disc))  # (no cancellation: the root is near 1)
        return np.stack([d[..., 0] / self.Sx + self.Cx, d[..., 1] / self.Sy + self.Cy], axis=-1)

    def to_dict(self) -> dict:
        return {"model": "halcon_division", "width": int(self.width), "height": int(self.height),
                "Focus": self.Focus, "Kappa": self.Kappa, "Sx": self.Sx, "Sy": self.Sy, "Cx": self.Cx, "Cy": self.Cy,
                "R": self.R.tolist(), "T": self.T.tolist(), **self._tone()}


_DIST_SIZES = (4, 5, 8, 12, 14)
DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")


@dataclass(frozen=True, eq=False)  # arrays inside: compare to_dict() instead
class OpenCVCamera(_Posed):
    """OpenCV's pinhole camera (``"model": "opencv"``) with its distortion vector in OpenCV's order,
    ``dist = [k1, k2, p1, p2, k3[, k4, k5, k6[, s1, s2, s3, s4[, tau_x, tau_y]]]]`` (4, 5, 8, 12 or 14
    numbers: the plain, rational, thin-prism and tilted-sensor models)::

        r2 = x^2 + y^2
        radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3)
        x' = x radial + 2 p1 x y + p2 (r2 + 2 x^2) + s1 r2 + s2 r2^2
        y' = y radial + p1 (r2 + 2 y^2) + 2 p2 x y + s3 r2 + s4 r2^2
        [x'', y'', 1] ~ tilt_matrix(tau_x, tau_y) [x', y', 1],   [u, v, 1] = K [x'', y'', 1]
    """

    width: int = 640
    height: int = 480
    K: np.ndarray = field(default_factory=lambda: np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]))
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise CameraError(f"K must be a finite 3x3 matrix, got {self.K!r}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or np.any(K[2] != [0, 0, 1]):
            raise CameraError("K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        d = np.asarray(self.dist, dtype=float).ravel()
        if d.size not in _DIST_SIZES or not np.isfinite(d).all():
            raise CameraError(f"dist must be 4, 5, 8, 12 or 14 finite numbers in OpenCV's order "
                              f"[k1, k2, p1, p2, k3, k4, ...], got {self.dist!r}")
        if d.size == 14 and max(abs(d[12]), abs(d[13])) >= math.pi / 2:
            raise CameraError(f"the sensor tilt (tau_x, tau_y) must be under 90 degrees, got {d[12:].tolist()}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", np.pad(d, (0, max(5 - d.size, 0))))
        for name in ("width", "height"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) <= 0:
                raise CameraError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        self._check_pose()

    focal = 1.0

    @property
    def distortion_free(self) -> bool:
        return not np.any(self.dist)  # (the sensor's tilt is in it too)

    # Derived once (the camera is frozen): undistortion needs all three on every call.
    @functools.cached_property
    def _d14(self) -> np.ndarray:
        return np.pad(self.dist, (0, 14 - self.dist.size))

    @functools.cached_property
    def _tilt(self):
        """The tilt homography and its inverse, or None for an untilted sensor."""
        d = self._d14
        if not (d[12] or d[13]):
            return None
        M = tilt_matrix(d[12], d[13])
        return M, np.linalg.inv(M)

    @functools.cached_property
    def r2_fold(self) -> float:
        """Squared radius of the radial model's first fold, d(r radial(r))/dr = 0, or of its first pole
        (inf if neither).

        With ``radial = N(s) / D(s)`` in ``s = r^2``, the fold is the smallest positive root of
        ``N D + 2 s (N' D - N D')`` (``1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3`` when ``D = 1``).
        """
        P = np.polynomial.polynomial
        d = self._d14
        N, D = np.r_[1.0, d[0], d[1], d[4]], np.r_[1.0, d[5], d[6], d[7]]
        fold = P.polyadd(P.polymul(N, D), P.polymulx(2 * P.polysub(P.polymul(P.polyder(N), D),
                                                                    P.polymul(N, P.polyder(D)))))
        out = math.inf
        for c in (fold, D):
            c = list(c)
            # Leading terms too small to matter at any radius the model is used at (r^2 < 1e3)
            # only make the companion matrix ill-conditioned: drop them.
            while len(c) > 1 and abs(c[-1]) * 1e3 ** (len(c) - 1) < 1e-9:
                c.pop()
            roots = P.polyroots(c) if len(c) > 1 else []
            real = [r.real for r in roots if abs(r.imag) <= 1e-12 * abs(r) and r.real > 0]
            out = min([out, *real])
        return float(out)

    def distort(self, xy) -> np.ndarray:
        """Distorted normalised coordinates of undistorted ones (the tilted sensor's, if it is)."""
        xy = _points(xy, 2, "image points")
        flat = np.ascontiguousarray(xy.reshape(-1, 2), dtype=np.float64)
        out = np.empty_like(flat)
        _opencv_distort(flat, self._d14, out)
        if self._tilt is not None:
            out = _homography(self._tilt[0], out)
        return out.reshape(xy.shape)

    def undistort(self, xyd) -> np.ndarray:
        """Undistorted normalised coordinates: the tilt undone exactly, then 2-D Newton on the rest of
        `distort`; NaN where it fails."""
        xyd = _points(xyd, 2, "image points")
        if not np.any(self.dist):
            return xyd.copy()
        flat = xyd.reshape(-1, 2)
        x, y = np.empty(len(flat)), np.empty(len(flat))
        _opencv_undistort(self.ideal_map, flat[:, 0].copy(), flat[:, 1].copy(), x, y)
        return np.stack([x, y], axis=-1).reshape(xyd.shape)

    @functools.cached_property
    def ideal_map(self) -> np.ndarray:
        """`ideal_pixels`' parameters: ``K``, the fold, the model, the 14 coefficients, the inverse tilt."""
        d, K = self._d14, self.K
        tilt = np.eye(3) if self._tilt is None else self._tilt[1]
        return np.concatenate([[_OPENCV, K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2], self.r2_fold,
                                float(np.any(d[5:12] != 0.0)), float(self._tilt is not None)], d, tilt.ravel()])

    @property
    def H_px_from_image(self) -> np.ndarray:
        """The distortion-free part of the pixel map: ``[u, v, 1] ~ K [x, y, 1]``."""
        return self.K.copy()

    def pixel_to_image(self, uv) -> np.ndarray:
        """Undistorted normalised image-plane coordinates (plane ``z = 1``) of pixels."""
        uv = _points(uv, 2, "pixels")
        flat = uv.reshape(-1, 2)
        x, y = np.empty(len(flat)), np.empty(len(flat))
        # Compiled whole: numpy's K^-1 and copies took twice the undistortion's time.
        _opencv_pixels_to_image(self.ideal_map, np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1]),
                                x, y)
        return np.stack([x, y], axis=-1).reshape(uv.shape)

    def image_to_pixel(self, xy) -> np.ndarray:
        d = self.distort(xy)
        K = self.K
        return np.stack([K[0, 0] * d[..., 0] + K[0, 1] * d[..., 1] + K[0, 2], K[1, 1] * d[..., 1] + K[1, 2]], axis=-1)

    def to_dict(self) -> dict:
        return {"model": "opencv", "width": int(self.width), "height": int(self.height), "K": self.K.tolist(),
                "dist": self.dist.tolist(), "R": self.R.tolist(), "T": self.T.tolist(), **self._tone()}


CAMERAS = (TsaiCamera, OpenCVCamera, DivisionCamera)  # what a camera may be
