"""sphere_center: the seed's example, round trips, bad input."""

import numpy as np
import pytest
from hypothesis import given

from circlepose import seed, sphere_center
from circlepose.eig3 import eig_sym3
from circlepose.forward import sphere_conic
from circlepose.pose.cone import cone_matrix
from tests.geometry import EPS, azimuths, distances_in_radii, fields, focals, radii


def test_seed_example():
    lam, _, _ = eig_sym3(cone_matrix(seed.PRINTED_SPHERE_CONIC, seed.SPHERE_FOCAL)[None])
    np.testing.assert_allclose(lam[0], seed.PRINTED_SPHERE_LAMBDAS, atol=1e-9)
    c = sphere_center(seed.PRINTED_SPHERE_CONIC, seed.SPHERE_FOCAL, seed.SPHERE_RADIUS)
    np.testing.assert_allclose(c, seed.PRINTED_SPHERE_CENTER, atol=1e-12)
    assert round(float(np.linalg.norm(c)), 3) == seed.PRINTED_SPHERE_DISTANCE
    # The paper's cone (b = 255, printed 225) is our forward model's.
    np.testing.assert_allclose(sphere_conic(seed.SPHERE_CENTER, 5.0, 3.0) * 1800 / sphere_conic(
        seed.SPHERE_CENTER, 5.0, 3.0)[5], seed.PRINTED_SPHERE_CONIC, rtol=1e-13)


@given(fields, azimuths, distances_in_radii, radii, focals)
def test_round_trip(field, azimuth, distance, radius, focal):
    f, a = np.radians(field), np.radians(azimuth)
    center = distance * radius * np.array([np.sin(f) * np.cos(a), np.sin(f) * np.sin(a), np.cos(f)])
    got = sphere_center(sphere_conic(center, radius, focal), focal, radius)
    # Distance ~ 1/sin(half-angle): relative error ~ eps (D/r)^2, as for circles.
    tol = 1e-9 + 256 * EPS * distance**2
    assert np.linalg.norm(got - center) / np.linalg.norm(center) <= tol


def test_not_the_ellipse_centre():
    # Off-axis, the ellipse's centre is not the image of the sphere's centre;
    # the solver must not use it.
    center = np.array([30.0, 0.0, 40.0])
    conic = sphere_conic(center, 10.0, 1.0)
    np.testing.assert_allclose(sphere_center(conic, 1.0, 10.0), center, rtol=1e-12)
    from circlepose.conics import conic_to_ellipse
    assert abs(conic_to_ellipse(conic).center[0] - 30.0 / 40.0) > 0.01


@pytest.mark.parametrize("conic,f,r", [([1, 0, -1, 0, 0, -1], 1, 1), ([1, 0, 1, 0, 0, 1], 1, 1),
                                       ([1, 0, 1, np.nan, 0, -1], 1, 1), ([1, 0, 1, 0, 0, -1], 0, 1),
                                       ([1, 0, 1, 0, 0, -1], 1, -1), ([1, 0, 1, 0.1, 0, -1], 10, 1e308)])
def test_bad_input(conic, f, r):
    with pytest.raises(ValueError):
        sphere_center(conic, f, r)
    c, status = sphere_center(np.array([conic, [1, 0, 1, 0, 0, -0.01]], float), f, r, return_status=True)
    assert status[0] != 0 and np.isnan(c[0]).all()
