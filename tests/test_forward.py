"""forward: points of the 3-D circle and the sphere's contour lie on the predicted conics."""

import numpy as np

from circlepose.forward import circle_conic, sphere_conic
from tests.geometry import circle_scene, unit


def _on_conic(conic, x, y):
    A, B, C, D, E, F = conic
    return A * x * x + B * x * y + C * y * y + D * x + E * y + F


def test_circle_points_project_onto_conic():
    rng = np.random.default_rng(2)
    for _ in range(50):
        center, normal = circle_scene(rng.uniform(0, 60), rng.uniform(0, 360), rng.uniform(3, 100),
                                      rng.uniform(0, 85), rng.uniform(0, 360))
        r, f = rng.uniform(0.2, 2), rng.uniform(0.5, 50)
        u = unit(np.cross(normal, [0.3, 0.5, 0.7]))
        v = np.cross(normal, u)
        t = np.linspace(0, 2 * np.pi, 16)[:, None]
        P = center + r * (np.cos(t) * u + np.sin(t) * v)
        x, y = f * P[:, 0] / P[:, 2], f * P[:, 1] / P[:, 2]
        conic = circle_conic(center, normal, r, f)
        scale = 1 + np.abs(x).max() + np.abs(y).max()
        assert np.abs(_on_conic(conic, x, y)).max() < 1e-11 * scale**2


def test_sphere_contour_projects_onto_conic():
    c, r, f = np.array([3.0, -4.0, 20.0]), 2.0, 4.0
    d = np.linalg.norm(c)
    axis = c / d
    u = unit(np.cross(axis, [1.0, 0, 0]))
    v = np.cross(axis, u)
    # Tangent points: on the sphere, at angle asin(r/d) from the axis as seen from the origin.
    rho = r * np.sqrt(d * d - r * r) / d
    back = r * r / d
    t = np.linspace(0, 2 * np.pi, 12)[:, None]
    P = c - back * axis + rho * (np.cos(t) * u + np.sin(t) * v)
    np.testing.assert_allclose(np.linalg.norm(P - c, axis=1), r)
    x, y = f * P[:, 0] / P[:, 2], f * P[:, 1] / P[:, 2]
    assert np.abs(_on_conic(sphere_conic(c, r, f), x, y)).max() < 1e-12


def test_batched():
    centers = np.array([[0, 0, 10.0], [1, 2, 30.0]])
    normals = np.array([[0, 0, -1.0], [0.1, 0.2, -1.0]])
    batch = circle_conic(centers, normals, np.array([1.0, 2.0]), 2.0)
    for i in range(2):
        np.testing.assert_allclose(batch[i], circle_conic(centers[i], normals[i], [1.0, 2.0][i], 2.0))
    # One focal length per row, as `circle_pose` takes them.
    focals = np.array([2.0, 700.0])
    for got, want in ((circle_conic(centers, normals, 1.5, focals), [circle_conic(c, n, 1.5, f) for c, n, f in
                                                                      zip(centers, normals, focals)]),
                      (sphere_conic(centers, 1.5, focals), [sphere_conic(c, 1.5, f) for c, f in zip(centers, focals)])):
        assert got.shape == (2, 6)
        np.testing.assert_allclose(got, want, rtol=1e-14)
