"""Visual odometry around the Camera Ray Token pose network.

Conventions used throughout (see :mod:`vo.geometry` and :mod:`vo.conventions`):

* Poses are named by their frames: ``T_world_from_cam`` maps camera coordinates to world coordinates.
  They are ``(..., 4, 4)`` float64 arrays unless stated otherwise.
* Camera axes are OpenCV's: x right, y down, z forward. Pixel centres sit at integer coordinates.
* Quaternion order is in the name: ``quat_wxyz`` (GTSAM, EuRoC) or ``quat_xyzw`` (TUM, Rerun, SciPy).
"""

import logging

from vo.errors import VOError

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["VOError"]
