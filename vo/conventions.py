"""The project's camera conventions, and converters at the boundary to other libraries' conventions.

This project (everywhere inside ``vo`` and ``models``):

* camera axes are OpenCV's: x right, y down, z forward;
* pixel coordinates have pixel centres at integers, the image spanning [−0.5, W − 0.5] × [−0.5, H − 0.5];
* poses are named by frames, ``T_world_from_cam`` (camera-to-world), column vectors: ``x_world = R x_cam + t``;
* quaternions carry their order in the name (``quat_wxyz``, ``quat_xyzw``).

Others, converted here and nowhere else:

* OpenGL / Blender / NeRF / instant-ngp: camera x right, y up, z backward; ``transform_matrix`` is camera-to-world.
  ``T_world_from_cam_opencv = T_world_from_cam_opengl · diag(1, −1, −1, 1)``.
* PyTorch3D (CO3D, RayDiffusion): row vectors ``X_cam = X_world · R + T``; camera x left, y up, z forward;
  NDC with +x left, +y up, the shorter image side spanning [−1, 1] between the image *edges*;
  ``x_ndc = f · X/Z + p``.
* TUM and KITTI files: camera-to-world with OpenCV camera axes (see :mod:`vo.trajio`).
"""

from __future__ import annotations

import numpy as np

from vo.geometry import check_pose, se3_from_Rt

# Flips y and z: the same matrix maps OpenGL camera axes to OpenCV's and back.
FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])
# Flips x and y: PyTorch3D camera axes (x left, y up) to OpenCV's (x right, y down), and back.
FLIP_XY_3 = np.diag([-1.0, -1.0, 1.0])


def opencv_from_opengl_pose(T_world_from_cam_opengl: np.ndarray) -> np.ndarray:
    """Camera-to-world pose with OpenGL camera axes → the same camera with OpenCV axes. ``(..., 4, 4)``."""
    return np.asarray(T_world_from_cam_opengl, dtype=np.float64) @ FLIP_YZ


def opengl_from_opencv_pose(T_world_from_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opencv_from_opengl_pose` (the flip is its own inverse)."""
    return np.asarray(T_world_from_cam, dtype=np.float64) @ FLIP_YZ


def opencv_from_pytorch3d(
    R: np.ndarray, T: np.ndarray, focal_ndc: np.ndarray, principal_ndc: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """PyTorch3D NDC camera(s) → ``(T_world_from_cam (..., 4, 4), K (..., 3, 3))`` in OpenCV pixels.

    ``R`` (..., 3, 3) and ``T`` (..., 3) are PyTorch3D's row-vector world-to-view transform, ``focal_ndc`` (..., 2)
    and ``principal_ndc`` (..., 2) its NDC intrinsics for an image of ``width`` × ``height`` pixels.
    """
    R = np.asarray(R, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    f = np.asarray(focal_ndc, dtype=np.float64)
    p = np.asarray(principal_ndc, dtype=np.float64)
    # Column form of X_cam = X_world R + T is X_cam = Rᵀ X_world + T; then flip x, y to OpenCV axes.
    R_cam_from_world = FLIP_XY_3 @ np.swapaxes(R, -1, -2)
    t_cam_from_world = T @ FLIP_XY_3
    R_world_from_cam = np.swapaxes(R_cam_from_world, -1, -2)
    c = -(R_world_from_cam @ t_cam_from_world[..., None])[..., 0]
    s = min(width, height) / 2.0
    K = np.zeros((*f.shape[:-1], 3, 3))
    K[..., 0, 0] = f[..., 0] * s
    K[..., 1, 1] = f[..., 1] * s
    # NDC +x left / +y up with ±1 on the edges; OpenCV centres sit half a pixel inside the edges.
    K[..., 0, 2] = width / 2.0 - p[..., 0] * s - 0.5
    K[..., 1, 2] = height / 2.0 - p[..., 1] * s - 0.5
    K[..., 2, 2] = 1.0
    return se3_from_Rt(R_world_from_cam, c), K


def pytorch3d_from_opencv(
    T_world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`opencv_from_pytorch3d`: ``(R, T, focal_ndc, principal_ndc)`` in PyTorch3D's convention."""
    T_world_from_cam = np.asarray(T_world_from_cam, dtype=np.float64)
    check_pose(T_world_from_cam, "T_world_from_cam")
    K = np.asarray(K, dtype=np.float64)
    R_wc = T_world_from_cam[..., :3, :3]
    c = T_world_from_cam[..., :3, 3]
    R_cam_from_world = np.swapaxes(R_wc, -1, -2)
    t_cam_from_world = -(R_cam_from_world @ c[..., None])[..., 0]
    R = np.swapaxes(FLIP_XY_3 @ R_cam_from_world, -1, -2)
    T = t_cam_from_world @ FLIP_XY_3
    s = min(width, height) / 2.0
    focal = np.stack([K[..., 0, 0] / s, K[..., 1, 1] / s], axis=-1)
    principal = np.stack([(width / 2.0 - 0.5 - K[..., 0, 2]) / s, (height / 2.0 - 0.5 - K[..., 1, 2]) / s], axis=-1)
    return R, T, focal, principal
