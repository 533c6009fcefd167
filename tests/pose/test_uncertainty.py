"""pose_covariance: first-order propagation against Monte Carlo, and against real errors on rendered plates."""

import numpy as np

from circlepose.camera_file import camera_from_dict
from circlepose.conics import ellipse_to_conic, transform_conic
from circlepose.location import locate
from circlepose.pose import circle_pose
from circlepose.pose.uncertainty import angle_std_deg, pose_covariance
from tests.scenes import seed_plate


def test_monte_carlo_agrees_with_the_propagated_covariance():
    rng = np.random.default_rng(0)
    Hinv = np.diag([0.01, 0.012, 1.0])  # ideal pixels -> image plane
    Hinv[:2, 2] = [-3.2, -2.9]
    for q0, focal, radius in [((400.0, 250.0, 30.0, 24.0, 0.4), 8.0, 12.5), ((300.0, 200.0, 18.0, 17.5, 1.2), 25.0, 5.0)]:
        q0 = np.array(q0)
        cov = np.diag([2e-3, 3e-3, 1.5e-3, 2.5e-3, 1e-4]) ** 2
        cov[2, 3] = cov[3, 2] = 0.5 * np.sqrt(cov[2, 2] * cov[3, 3])
        cc, nc = pose_covariance(q0, cov, Hinv, focal, radius)
        qs = rng.multivariate_normal(q0, cov, 4000)
        p0 = circle_pose(transform_conic(ellipse_to_conic(q0[:2], q0[2:4], np.degrees(q0[4])), Hinv), focal, radius)
        ps = circle_pose(transform_conic(ellipse_to_conic(qs[:, :2], qs[:, 2:4], np.degrees(qs[:, 4])), Hinv),
                         focal, radius)
        for j in range(2):
            # Each sample's solution nearest to nominal solution j.
            k = np.argmax(np.abs(ps.normal @ p0.normal[j]), axis=1)
            n = ps.normal[np.arange(len(qs)), k]
            c = ps.center[np.arange(len(qs)), k]
            np.testing.assert_allclose(np.cov(c.T), cc[0, j], rtol=0.1, atol=1e-3 * np.abs(cc[0, j]).max())
            ang = np.degrees(np.arccos(np.clip(n @ p0.normal[j], -1, 1)))
            np.testing.assert_allclose(np.sqrt(np.mean(ang**2)), angle_std_deg(nc[0, j]), rtol=0.1)


def test_predicted_errors_match_rendered_plates():
    errs, preds = [], []
    for polarity in ("bright", "dark"):
        img, truth = seed_plate(kappa1=4e-4, sx=1.02, polarity=polarity, noise=1.0, blur=0.6, seed=5)
        res = locate(img, camera_from_dict(truth["camera"]), 12.5, coplanar=True)
        true_c = np.array([c["center_cam"] for c in truth["circles"]])
        for c in res["circles"]:
            s = c["solutions"][c["chosen"]]
            k = np.argmin(np.linalg.norm(true_c - s["center"], axis=1))
            errs.append(np.array(s["center"]) - true_c[k])
            preds.append(s["center_std"])
    # The centre's depth is its least certain coordinate; the predicted spread must match the actual one.
    rms, pred = np.sqrt(np.mean(np.square(errs), axis=0)), np.sqrt(np.mean(np.square(preds), axis=0))
    # Measured: within 5% on each axis over 360 circles; 60 circles leave 10% of sampling scatter.
    np.testing.assert_allclose(rms / pred, 1.0, atol=0.3)
