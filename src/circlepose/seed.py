"""The seed's Section V-A numerical examples: set-ups and printed results.

The set-ups are exact (from the paper's transforms); the printed values are
kept as the paper prints them, typos included, each noted where it is.
"""

from __future__ import annotations

import numpy as np

S3 = np.sqrt(3.0)

# Example 1 (Section V-A-1): camera-to-world transform T_w, circle x^2 + y^2 = 16
# on z_w = 0, focal 1, radius 4.
R_WORLD_FROM_CAM = np.array([[S3 / 4, S3 / 2, -0.25], [0.75, -0.5, -S3 / 4], [-0.5, 0.0, -S3 / 2]])
T1_WORLD_FROM_CAM = np.array([-10.0, 10.0, 30.0])
# Example 2: the camera moved 20 along its +z.
T2_WORLD_FROM_CAM = np.array([-15.0, 10.0 - 5 * S3, 30.0 - 10 * S3])
SHIFT = 20.0
RADIUS = 4.0
FOCAL = 1.0
# The circle in camera 1: world centre 0 and normal +z carried by R^T.
CENTER_CAM1 = -R_WORLD_FROM_CAM.T @ T1_WORLD_FROM_CAM
NORMAL_CAM1 = R_WORLD_FROM_CAM.T @ np.array([0.0, 0.0, 1.0])  # (-0.5, 0, -0.866): faces the camera

# As printed (3 decimals; the paper's ``177.45`` in the conic is its own
# cone's -177.452 rounded once more).
PRINTED_CONIC1 = np.array([204.024, -102.452, 225.000, -127.567, -177.452, 66.976])
PRINTED_CONIC2 = np.array([103.661, -173.205, 160.770, -37.062, -300.000, 267.904])
PRINTED_LAMBDAS1 = (274.281, 225.000, -3.281)
PRINTED_LAMBDAS2 = (378.363, 160.770, -6.799)
PRINTED_NORMALS1 = ((-0.5, 0.0, -0.866025), (-0.1511, -0.7382, -0.6574))
PRINTED_NORMALS2 = ((0.296545, 0.899389, -0.321185), (0.50, 0.0, 0.866025))  # signs as printed
PRINTED_CENTER1 = (11.830, 13.660, 27.811)
PRINTED_RADIUS2 = 4.000
PRINTED_CENTER2 = (11.830, 13.660, 27.810)

# Example 3 (Section V-A-3): sphere of radius 5 at (20, 25, 30), image plane z = 3.
SPHERE_CENTER = np.array([20.0, 25.0, 30.0])
SPHERE_RADIUS = 5.0
SPHERE_FOCAL = 3.0
PRINTED_SPHERE_CONIC = np.array([300.0, -200.0, 255.0, -720.0, -900.0, 1800.0])
# The paper's step b) lists the cone's b as 225: a typo, its own cone has 255 y^2
# (and (|c|^2 - r^2) - y_o^2 = 1900 - 625 = 1275 = 5 * 255).
PRINTED_SPHERE_LAMBDAS = (380.0, 380.0, -5.0)
PRINTED_SPHERE_DISTANCE = 43.875
PRINTED_SPHERE_CENTER = (20.000, 25.000, 30.000)
