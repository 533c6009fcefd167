"""eig3: the closed-form symmetric eigensolver against LAPACK, near-degenerate sweeps."""

import numpy as np
import pytest

from circlepose.eig3 import eig_sym3

EPS = np.finfo(float).eps


def _check(Q, lam, V, tol):
    np.testing.assert_allclose(np.einsum("nij,nj->ni", Q, V[:, :, 0]), lam[:, :1] * V[:, :, 0], atol=tol)
    for k in range(3):
        np.testing.assert_allclose(Q @ V[:, :, k:k + 1], lam[:, k, None, None] * V[:, :, k:k + 1], atol=tol)
    np.testing.assert_allclose(np.swapaxes(V, 1, 2) @ V, np.broadcast_to(np.eye(3), V.shape), atol=tol)
    np.testing.assert_allclose(np.linalg.det(V), 1.0, atol=tol)
    assert (V[:, 2, 2] >= 0).all()


def test_random_against_lapack():
    rng = np.random.default_rng(0)
    Q = rng.uniform(-1, 1, (20000, 3, 3))
    Q = 0.5 * (Q + np.swapaxes(Q, 1, 2))
    lam, V, ok = eig_sym3(Q)
    assert ok.all()
    np.testing.assert_allclose(lam, np.linalg.eigvalsh(Q)[:, ::-1], atol=8 * EPS)
    _check(Q, lam, V, 64 * EPS)


@pytest.mark.parametrize("offset", [0.0, 1e-14, 1e-10, 1e-6, 1e-3])
@pytest.mark.parametrize("which", ["top", "bottom"])
def test_near_double_eigenvalue(offset, which):
    # Rotated diag(1, 1 - offset, -0.3) (head-on cone) or diag(1, 1e-3, 1e-3 - offset) (edge-on).
    rng = np.random.default_rng(1)
    Rm, _ = np.linalg.qr(rng.normal(size=(200, 3, 3)))
    d = [1.0, 1.0 - offset, -0.3] if which == "top" else [1.0, 1e-3, 1e-3 - offset]
    Q = Rm @ np.diag(d) @ np.swapaxes(Rm, 1, 2)
    lam, V, ok = eig_sym3(Q)
    assert ok.all()
    np.testing.assert_allclose(lam, np.broadcast_to(d, lam.shape), atol=8 * EPS)
    # The gap of the close pair is right to rounding, not to sqrt(eps).
    gap = lam[:, 0] - lam[:, 1] if which == "top" else lam[:, 1] - lam[:, 2]
    np.testing.assert_allclose(gap, offset, atol=16 * EPS)
    _check(Q, lam, V, 64 * EPS)


def test_special_matrices():
    lam, V, ok = eig_sym3(np.array([np.eye(3), 2 * np.eye(3), np.zeros((3, 3)), np.diag([1.0, 0, 0])]))
    assert ok.tolist() == [True, True, False, True]
    np.testing.assert_allclose(lam[1], [2, 2, 2])
    np.testing.assert_allclose(lam[3], [1, 0, 0], atol=1e-16)
    with pytest.raises(ValueError):
        eig_sym3(np.zeros((3, 3)))
