"""Converters between this project's OpenCV convention and OpenGL / PyTorch3D cameras."""

from __future__ import annotations

import numpy as np

from vo.conventions import (
    opencv_from_opengl_pose,
    opencv_from_pytorch3d,
    opengl_from_opencv_pose,
    pytorch3d_from_opencv,
)
from vo.geometry import se3_from_Rt, se3_inverse, so3_exp, transform_points


def test_opengl_round_trip_and_axes(rng):
    T_cv = se3_from_Rt(so3_exp(rng.normal(size=(5, 3))), rng.normal(size=(5, 3)))
    T_gl = opengl_from_opencv_pose(T_cv)
    assert np.abs(opencv_from_opengl_pose(T_gl) - T_cv).max() < 1e-15
    # A point in front of an OpenCV camera (z > 0) is behind the OpenGL −z view direction, i.e. z_gl < 0.
    p_world = transform_points(T_cv, np.array([[0.3, -0.2, 2.0]]))
    p_gl = transform_points(se3_inverse(T_gl), p_world)
    assert np.allclose(p_gl[:, 0, :], [[0.3, 0.2, -2.0]] * 5)


def test_pytorch3d_projection_matches_opencv(rng):
    W, H = 640, 480
    n = 6
    R = so3_exp(rng.normal(size=(n, 3)))  # PyTorch3D row-vector world-to-view rotation
    T = rng.normal(size=(n, 3)) + [0, 0, 6]
    focal = rng.uniform(1.5, 3.0, size=(n, 2))
    principal = rng.uniform(-0.2, 0.2, size=(n, 2))
    T_world_from_cam, K = opencv_from_pytorch3d(R, T, focal, principal, W, H)
    X = rng.normal(size=(n, 20, 3))
    # PyTorch3D: X_view = X R + T; x_ndc = f X/Z + p with +x left, +y up, ±1 at the shorter side's edges.
    Xv = X @ R + T[:, None, :]
    ndc = focal[:, None, :] * Xv[..., :2] / Xv[..., 2:] + principal[:, None, :]
    s = min(W, H) / 2
    u_p3d = W / 2 - ndc[..., 0] * s - 0.5
    v_p3d = H / 2 - ndc[..., 1] * s - 0.5
    Xc = transform_points(se3_inverse(T_world_from_cam), X)
    uv = Xc @ np.swapaxes(K, -1, -2)
    assert np.abs(uv[..., 0] / uv[..., 2] - u_p3d).max() < 1e-9
    assert np.abs(uv[..., 1] / uv[..., 2] - v_p3d).max() < 1e-9
    assert (Xc[..., 2] * Xv[..., 2] > 0).all()  # same side of the camera


def test_pytorch3d_round_trip(rng):
    W, H = 300, 400
    R = so3_exp(rng.normal(size=(4, 3)))
    T = rng.normal(size=(4, 3))
    f = rng.uniform(1, 3, size=(4, 2))
    p = rng.uniform(-0.1, 0.1, size=(4, 2))
    R2, T2, f2, p2 = pytorch3d_from_opencv(*opencv_from_pytorch3d(R, T, f, p, W, H), W, H)
    assert max(np.abs(R2 - R).max(), np.abs(T2 - T).max(), np.abs(f2 - f).max(), np.abs(p2 - p).max()) < 1e-12
