"""Camera models: round trips across the frame, projection, world <-> camera."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from circlepose.camera import CameraError, OpenCVCamera, TsaiCamera

SEED_LIKE = dict(width=640, height=480, f=25.0, sx=1.02, Cx=321.3, Cy=238.7, dx=0.017255, dy=0.013415, Ncx=510,
                 Nfx=640)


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


@given(st.floats(-0.4, 0.4), st.floats(-0.2, 0.2), st.floats(-2e-3, 2e-3), st.floats(-2e-3, 2e-3), st.floats(-0.05, 0.05))
def test_opencv_round_trip_whole_frame(k1, k2, p1, p2, k3):
    cam = OpenCVCamera(K=[[520.0, 0.3, 318.0], [0, 515.0, 243.0], [0, 0, 1]], dist=[k1, k2, p1, p2, k3])
    uv = frame_grid(cam, 60)
    xy = cam.pixel_to_image(uv)
    ok = np.isfinite(xy).all(axis=1)
    # A model can fold over inside the frame for strong barrel coefficients;
    # where it does not, undistortion inverts distortion exactly.
    assert ok.mean() > 0.5
    assert np.abs(cam.image_to_pixel(xy[ok]) - uv[ok]).max() < 1e-9


def test_opencv_typical_full_frame():
    cam = OpenCVCamera(K=[[600.0, 0, 320.0], [0, 610.0, 240.0], [0, 0, 1]], dist=[-0.3, 0.12, 0.001, -0.0005, -0.02])
    uv = frame_grid(cam)
    xy = cam.pixel_to_image(uv)
    assert np.isfinite(xy).all()
    assert np.abs(cam.image_to_pixel(xy) - uv).max() < 1e-9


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


def test_opencv_validation():
    with pytest.raises(CameraError, match="K"):
        OpenCVCamera(K=[[0, 0, 1], [0, 1, 1], [0, 0, 1]])
    with pytest.raises(CameraError, match="dist"):
        OpenCVCamera(dist=[0, 0, 0])
