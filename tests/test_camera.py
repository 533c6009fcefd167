"""Camera models: round trips across the frame, projection, world <-> camera."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from circlepose.camera import CameraError, DivisionCamera, OpenCVCamera, TsaiCamera

SEED_LIKE = dict(width=640, height=480, f=25.0, sx=1.02, Cx=321.3, Cy=238.7, dx=0.017255, dy=0.013415, Ncx=510,
                 Nfx=640)
HALCON_LIKE = dict(width=640, height=480, Focus=0.025, Sx=1.375e-5, Sy=1.3415e-5, Cx=321.3, Cy=238.7)


def frame_grid(cam, n=120):
    u, v = np.meshgrid(np.linspace(-0.5, cam.width - 0.5, n), np.linspace(-0.5, cam.height - 0.5, n))
    return np.stack([u.ravel(), v.ravel()], axis=1)


@pytest.mark.parametrize("kappa1", [0.0, 4e-4, -4e-4, 5e-3, -1.5e-3])
def test_tsai_round_trip_whole_frame(kappa1):
    cam = TsaiCamera(kappa1=kappa1, **SEED_LIKE)
    uv = frame_grid(cam)
    back = cam.image_to_pixel(cam.pixel_to_image(uv))
    assert np.abs(back - uv).max() < 1e-9
    # And the other way round, image plane -> pixel -> image plane, to 1e-12 relative.
    xy = cam.pixel_to_image(uv)
    again = cam.pixel_to_image(cam.image_to_pixel(xy))
    assert np.all(np.abs(again - xy) <= 1e-12 * np.maximum(np.abs(xy), 1e-3))


@pytest.mark.parametrize("cam", [TsaiCamera(kappa1=4e-4, **SEED_LIKE), TsaiCamera(kappa1=-1.5e-3, **SEED_LIKE),
                                 DivisionCamera(Kappa=-3000.0, **HALCON_LIKE),
                                 DivisionCamera(Kappa=2000.0, **HALCON_LIKE),
                                 OpenCVCamera(K=np.array([[530.0, 0.3, 320.0], [0, 528.0, 240.0], [0, 0, 1]]),
                                              dist=np.array([-0.2, 0.05, 0.001, -0.001, 0.01])),
                                 OpenCVCamera(K=np.array([[530.0, 0.3, 320.0], [0, 528.0, 240.0], [0, 0, 1]]),
                                              dist=np.array([-0.2, 0.05, 0.001, -0.001, 0.01, 0.02, -0.01, 0.003,
                                                             0.001, -5e-4, 8e-4, 2e-4, 0.01, -0.02]))])
def test_ideal_pixels_are_the_image_plane_in_pixels(cam):
    uv = frame_grid(cam)
    H = cam.H_px_from_image
    xy = cam.pixel_to_image(uv)
    np.testing.assert_allclose(cam.pixel_to_ideal(uv), xy @ H[:2, :2].T + H[:2, 2], rtol=0, atol=1e-9)
    assert cam.pixel_to_ideal(uv.reshape(3, -1, 2)).shape == (3, uv.shape[0] // 3, 2)


def test_tsai_equations_as_design_says():
    cam = TsaiCamera(kappa1=4e-4, **SEED_LIKE)
    u, v = 100.0, 50.0
    dpx = 0.017255 * 510 / 640
    Xd, Yd = dpx * (u - 321.3) / 1.02, 0.013415 * (v - 238.7)
    k = 1 + 4e-4 * (Xd * Xd + Yd * Yd)
    np.testing.assert_allclose(cam.pixel_to_image([u, v]), [Xd * k, Yd * k], rtol=1e-15)


def test_tsai_beyond_fold_is_nan():
    cam = TsaiCamera(kappa1=-0.05, **SEED_LIKE)
    out = cam.image_to_pixel(np.array([[0.1, 0.0], [100.0, 0.0]]))
    assert np.isfinite(out[0]).all() and np.isnan(out[1]).all()


# The frame's corner at 5.5 mm from the centre: Kappa rd^2 there from -0.27 (barrel) to +0.24 (pincushion).
@pytest.mark.parametrize("kappa", [0.0, -1500.0, 1500.0, -9000.0, 8000.0])
def test_division_round_trip_whole_frame(kappa):
    cam = DivisionCamera(Kappa=kappa, **HALCON_LIKE)
    uv = frame_grid(cam)
    assert np.abs(cam.image_to_pixel(cam.pixel_to_image(uv)) - uv).max() < 1e-9
    xy = cam.pixel_to_image(uv)
    assert np.all(np.abs(cam.pixel_to_image(cam.image_to_pixel(xy)) - xy) <= 1e-12 * np.maximum(np.abs(xy), 1e-6))


def test_division_equations_as_halcon_documents():
    cam = DivisionCamera(Kappa=-1500.0, **HALCON_LIKE)
    u, v = 100.0, 50.0
    Xd, Yd = 1.375e-5 * (u - 321.3), 1.3415e-5 * (v - 238.7)
    g = 1 / (1 - 1500.0 * (Xd * Xd + Yd * Yd))
    np.testing.assert_allclose(cam.pixel_to_image([u, v]), [Xd * g, Yd * g], rtol=1e-15)


def test_division_beyond_the_fold_and_the_pole_is_nan():
    pincushion = DivisionCamera(Kappa=1e5, **HALCON_LIKE)  # the fold at rd = 1 / sqrt(Kappa) = 3.2 mm, ru = 1.6 mm
    out = pincushion.image_to_pixel(np.array([[1.5e-3, 0.0], [1.7e-3, 0.0]]))
    assert np.isfinite(out[0]).all() and np.isnan(out[1]).all()
    past_fold = [321.3 + 3.3e-3 / 1.375e-5, 238.7]
    assert np.isnan(pincushion.pixel_to_image([[321.3 + 3.1e-3 / 1.375e-5, 238.7], past_fold])[1]).all()
    barrel = DivisionCamera(Kappa=-1e5, **HALCON_LIKE)  # the pole at rd = 3.2 mm: beyond it, no ray
    xy = barrel.pixel_to_image([[321.3 + 3.1e-3 / 1.375e-5, 238.7], past_fold])
    assert np.isfinite(xy[0]).all() and np.isnan(xy[1]).all()
    np.testing.assert_allclose(barrel.image_to_pixel(xy[:1]), [[321.3 + 3.1e-3 / 1.375e-5, 238.7]], rtol=1e-12)


@given(st.floats(-0.4, 0.4), st.floats(-0.2, 0.2), st.floats(-2e-3, 2e-3), st.floats(-2e-3, 2e-3), st.floats(-0.05, 0.05))
def test_opencv_round_trip_whole_frame(k1, k2, p1, p2, k3):
    _assert_round_trip([k1, k2, p1, p2, k3], 60)


def _assert_round_trip(dist, n):
    cam = OpenCVCamera(K=[[520.0, 0.3, 318.0], [0, 515.0, 243.0], [0, 0, 1]], dist=dist)
    uv = frame_grid(cam, n)
    xy = cam.pixel_to_image(uv)
    ok = np.isfinite(xy).all(axis=1)
    # A model can fold over inside the frame for strong barrel coefficients;
    # where it does not, undistortion inverts distortion to rounding (Newton stops without checking its
    # last step where it converges quadratically: `camera._quadratic`), and so do the ideal pixels, the
    # image stage's path.
    assert ok.mean() > 0.5
    assert np.abs(cam.image_to_pixel(xy[ok]) - uv[ok]).max() < 2e-12
    ideal = cam.pixel_to_ideal(uv)
    np.testing.assert_array_equal(np.isfinite(ideal).all(axis=1), ok)
    back = np.linalg.solve(cam.K, np.c_[ideal[ok], np.ones(ok.sum())].T).T[:, :2]
    assert np.abs(cam.image_to_pixel(back) - uv[ok]).max() < 2e-12


@pytest.mark.parametrize("dist", [[-0.4, 0.2, 1e-3, -2e-3, -0.05], [-0.4, 0.2, 1e-3, -2e-3, -0.05, 0.1, 0.02, -0.01]])
def test_opencv_vector_undistortion_is_the_point_newton(dist):
    """`camera._undistort_many`'s passes (three Newton steps for all, three more, the per-point Newton) give
    each point's `_undistort_point` to rounding, and fail where it fails: on a strong lens's whole frame,
    where most points need the later passes and a fifth to a third lie beyond the fold."""
    from circlepose.camera import _three_steps, _undistort_point

    cam = OpenCVCamera(K=[[350.0, 0.3, 318.0], [0, 350.0, 243.0], [0, 0, 1]], dist=dist)
    uv = frame_grid(cam, 40)
    yd = (uv[:, 1] - cam.K[1, 2]) / cam.K[1, 1]
    xd = (uv[:, 0] - cam.K[0, 2] - cam.K[0, 1] * yd) / cam.K[0, 0]
    full = len(dist) > 5
    c = tuple(float(v) for v in cam._d14[:12])
    first = np.array([_three_steps(a, b, a, b, c, cam.r2_fold, full)[2] for a, b in zip(xd, yd)])
    assert np.mean(~first) > 1 / 8  # (so the second pass runs)
    ref = np.array([_undistort_point(a, b, cam._d14, cam.r2_fold, full) for a, b in zip(xd, yd)])
    out = cam.undistort(np.stack([xd, yd], axis=1))
    ok = np.isfinite(ref).all(axis=1)
    assert 0.5 < ok.mean() < 0.85
    np.testing.assert_array_equal(np.isfinite(out).all(axis=1), ok)
    assert np.all(np.abs(out[ok] - ref[ok]) <= 1e-14 * (1 + np.abs(ref[ok])))


def test_opencv_typical_full_frame():
    cam = OpenCVCamera(K=[[600.0, 0, 320.0], [0, 610.0, 240.0], [0, 0, 1]], dist=[-0.3, 0.12, 0.001, -0.0005, -0.02])
    uv = frame_grid(cam)
    xy = cam.pixel_to_image(uv)
    assert np.isfinite(xy).all()
    assert np.abs(cam.image_to_pixel(xy) - uv).max() < 1e-9


FULL_DIST = [-0.3, 0.12, 0.001, -0.0005, -0.02, 0.1, 0.02, -0.01, 0.003, -0.001, 0.002, 0.0005, 0.01, -0.02]


@pytest.mark.parametrize("n", [5, 8, 12, 14])
def test_opencv_models_match_opencv(n):
    """Every layout of OpenCV's distortion vector (plain, rational, thin prism, tilted sensor) projects as
    ``cv2.projectPoints`` does, and undistortion inverts it to rounding over the whole frame."""
    import cv2

    K = np.array([[600.0, 0, 320.0], [0, 610.0, 240.0], [0, 0, 1]])
    cam = OpenCVCamera(K=K, dist=FULL_DIST[:n])
    xy = np.random.default_rng(n).uniform(-0.6, 0.6, (400, 2))
    ref = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), K, np.array(FULL_DIST[:n]))[0]
    np.testing.assert_allclose(cam.image_to_pixel(xy), ref.reshape(-1, 2), rtol=0, atol=1e-9)
    uv = frame_grid(cam, 60)
    back = cam.image_to_pixel(cam.pixel_to_image(uv))
    assert np.abs(back - uv).max() < 1e-9
    assert cam.to_dict()["dist"] == FULL_DIST[:n]


@given(st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3), st.lists(st.floats(-5e-3, 5e-3), min_size=4,
                                                                          max_size=4),
       st.floats(-0.05, 0.05), st.floats(-0.05, 0.05))
def test_opencv_full_model_round_trip(rational, prism, tau_x, tau_y):
    _assert_round_trip([-0.25, 0.08, 1e-3, -1e-3, -0.01, *rational, *prism, tau_x, tau_y], 40)


def test_rational_fold_is_nan():
    """The rational model's radial map r radial(r) turns back at its fold: no pixel maps beyond it."""
    cam = OpenCVCamera(dist=[-0.5, 0, 0, 0, 0, 0.2, 0, 0])
    s = cam.r2_fold
    r = np.sqrt(s) + np.array([-1e-4, 0.0, 1e-4])
    rd = cam.distort(np.stack([r, 0 * r], axis=1))[:, 0]
    assert rd[1] > rd[0] and rd[1] > rd[2]  # the distorted radius peaks there
    # Beyond the fold a point's image is also an inner point's: undistortion gives the inner one; a
    # distorted radius beyond the peak is no point's image.
    out = cam.undistort(np.vstack([cam.distort([[1.2 * np.sqrt(s), 0.0]]), [[1.01 * rd[1], 0.0]]]))
    assert np.sum(out[0] ** 2) < s and np.isnan(out[1]).all()
    np.testing.assert_allclose(cam.distort(out[:1]), cam.distort([[1.2 * np.sqrt(s), 0.0]]), atol=1e-14)


def test_projection_and_pose():
    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)
    cam = TsaiCamera(kappa1=3e-4, R=R, T=[10.0, -5.0, 800.0], **SEED_LIKE)
    Xw = rng.uniform(-100, 100, (50, 3))
    Xc = cam.world_to_camera(Xw)
    np.testing.assert_allclose(cam.camera_to_world(Xc), Xw, atol=1e-10)
    uv = cam.project(Xw)
    ray = cam.pixel_to_image(uv)
    np.testing.assert_allclose(ray, cam.f * Xc[:, :2] / Xc[:, 2:], rtol=1e-10, atol=1e-12)
    behind = cam.camera_to_world(np.array([[0.0, 0.0, -5.0]]))
    assert np.isnan(cam.project(behind)).all()


@pytest.mark.parametrize("kw,msg", [
    (dict(f=0.0), "f must be > 0"), (dict(f=np.nan), "finite"), (dict(sx=-1.0), "sx"),
    (dict(R=np.diag([1, 1, -1.0])), "rotation"), (dict(R=2 * np.eye(3)), "rotation"), (dict(T=[0, 0]), "T"),
    (dict(width=0), "width"),
])
def test_tsai_validation(kw, msg):
    with pytest.raises(CameraError, match=msg):
        TsaiCamera(**{**SEED_LIKE, **kw})


@pytest.mark.parametrize("kw,msg", [(dict(Focus=0.0), "Focus must be > 0"),
                                    (dict(Kappa=np.inf), "Kappa must be finite"),
                                    (dict(Sy=-1e-5), "Sy must be > 0"), (dict(height=1.5), "height")])
def test_division_validation(kw, msg):
    with pytest.raises(CameraError, match=msg):
        DivisionCamera(**{**HALCON_LIKE, **kw})


def test_opencv_validation():
    with pytest.raises(CameraError, match="K"):
        OpenCVCamera(K=[[0, 0, 1], [0, 1, 1], [0, 0, 1]])
    for bad in ([0, 0, 0], [0] * 6, [0] * 13, [0, 0, 0, 0, np.nan]):
        with pytest.raises(CameraError, match="dist must be 4, 5, 8, 12 or 14"):
            OpenCVCamera(dist=bad)
    with pytest.raises(CameraError, match="tilt"):
        OpenCVCamera(dist=[0] * 12 + [2.0, 0])
