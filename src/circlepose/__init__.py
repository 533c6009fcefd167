"""circlepose: 3-D location of circular features and spheres from camera images.

The system of Safaee-Rad, Tchoukanov, Smith and Benhabib, "Three-dimensional
location estimation of circular features for machine vision", IEEE Trans.
Robotics and Automation 8(5), 1992. Conventions: ``docs/conventions.md``.
"""

from . import conics, forward
from .camera import OpenCVCamera, TsaiCamera
from .camera_file import load_camera, save_camera
from .ellipses import find_ellipses
from .pose import CirclePose, PoseStatus, TwoViewPose, circle_pose, sphere_center, two_view_pose

__version__ = "0.1.0"

__all__ = ["CirclePose", "OpenCVCamera", "PoseStatus", "TsaiCamera", "TwoViewPose", "circle_pose", "conics",
           "find_ellipses", "forward", "load_camera", "save_camera", "sphere_center", "two_view_pose"]
