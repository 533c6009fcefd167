"""The seed's closed-form solvers, one per module."""

from .circle import CirclePose, circle_pose
from .cone import PoseStatus, status_message
from .sphere import sphere_center
from .two_view import TwoViewPose, two_view_pose

__all__ = ["CirclePose", "PoseStatus", "TwoViewPose", "circle_pose", "sphere_center", "status_message",
           "two_view_pose"]
