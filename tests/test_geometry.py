"""Identities of the SO(3)/SE(3)/Sim(3) helpers, in numpy and torch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vo.geometry import (
    Sim3,
    canonical_quat_wxyz,
    check_pose,
    check_rotation,
    geodesic_angle_deg,
    quat_wxyz_from_rotmat,
    quat_wxyz_from_xyzw,
    quat_xyzw_from_rotmat,
    quat_xyzw_from_wxyz,
    relative_pose,
    rotation_angle,
    rotmat_from_quat_wxyz,
    se3_exp,
    se3_from_Rt,
    se3_inverse,
    se3_log,
    so3_exp,
    so3_log,
    transform_points,
    umeyama_alignment,
)


def random_rotations(rng, n):
    return so3_exp(rng.normal(size=(n, 3)))


def test_quaternion_round_trip_and_sign(rng):
    R = random_rotations(rng, 200)
    q = quat_wxyz_from_rotmat(R)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1)
    assert (q[:, 0] >= 0).all()
    assert np.abs(rotmat_from_quat_wxyz(q) - R).max() < 1e-12
    assert np.abs(rotmat_from_quat_wxyz(-q) - R).max() < 1e-12  # q ≡ −q
    assert np.array_equal(canonical_quat_wxyz(-q), q)
    assert np.array_equal(quat_wxyz_from_xyzw(quat_xyzw_from_wxyz(q)), q)
    assert np.allclose(quat_xyzw_from_rotmat(R)[:, 3], q[:, 0])


def test_quaternion_near_pi_rotations():
    # 180° about each axis: w = 0, Shepperd pivot must pick x, y or z.
    for axis in np.eye(3):
        R = so3_exp(axis * math.pi)
        q = quat_wxyz_from_rotmat(R)
        assert abs(q[0]) < 1e-12 and np.allclose(np.abs(q[1:]), axis)
        assert np.abs(rotmat_from_quat_wxyz(q) - R).max() < 1e-12


def test_known_rotation_values():
    R = so3_exp(np.array([0.0, 0.0, math.pi / 2]))
    assert np.allclose(R @ np.array([1.0, 0, 0]), [0, 1, 0])
    q = quat_wxyz_from_rotmat(R)
    assert np.allclose(q, [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])


def test_so3_log_exp_and_small_angles(rng):
    w = rng.normal(size=(100, 3))
    w *= (rng.uniform(0, 3.0, size=100) / np.linalg.norm(w, axis=-1))[:, None]  # angles < π
    assert np.abs(so3_log(so3_exp(w)) - w).max() < 1e-10
    tiny = np.array([[1e-9, -2e-9, 3e-9]])
    assert np.abs(so3_log(so3_exp(tiny)) - tiny).max() < 1e-18
    assert abs(rotation_angle(so3_exp(np.array([0, 1e-7, 0])))) - 1e-7 < 1e-15


def test_geodesic_angle_degrees(rng):
    R = random_rotations(rng, 10)
    dR = so3_exp(np.array([0.0, 0.0, math.radians(14.0)]))
    assert np.allclose(geodesic_angle_deg(R, R @ dR), 14.0, atol=1e-9)
    assert np.allclose(geodesic_angle_deg(R, R), 0.0, atol=1e-6)


def test_se3_identities(rng):
    T = se3_exp(rng.normal(size=(50, 6)))
    eye = np.eye(4)
    assert np.abs(T @ se3_inverse(T) - eye).max() < 1e-12
    assert np.abs(se3_exp(se3_log(T)) - T).max() < 1e-10
    assert np.abs(relative_pose(T[:-1], T[1:]) - se3_inverse(T[:-1]) @ T[1:]).max() < 1e-12
    p = rng.normal(size=(50, 7, 3))
    back = transform_points(se3_inverse(T), transform_points(T, p))
    assert np.abs(back - p).max() < 1e-12


def test_torch_float64_and_float32_agree_with_numpy(rng):
    w = rng.normal(size=(20, 3))
    R_np = so3_exp(w)
    R_64 = so3_exp(torch.tensor(w))
    assert R_64.dtype == torch.float64
    assert np.abs(R_64.numpy() - R_np).max() < 1e-15
    R_32 = so3_exp(torch.tensor(w, dtype=torch.float32))
    assert R_32.dtype == torch.float32 and np.abs(R_32.numpy() - R_np).max() < 1e-5
    q = quat_wxyz_from_rotmat(torch.tensor(R_np))
    assert np.abs(q.numpy() - quat_wxyz_from_rotmat(R_np)).max() < 1e-15


def test_sim3_compose_inverse_and_umeyama(rng):
    R = random_rotations(rng, 1)[0]
    s = Sim3(2.5, R, np.array([1.0, -2.0, 0.5]))
    p = rng.normal(size=(30, 3))
    assert np.abs(s.inverse().apply_to_points(s.apply_to_points(p)) - p).max() < 1e-12
    assert np.abs(s.compose(s.inverse()).matrix() - np.eye(4)).max() < 1e-12
    est = umeyama_alignment(p, s.apply_to_points(p))
    assert abs(est.scale - 2.5) < 1e-12 and np.abs(est.R - R).max() < 1e-12 and np.abs(est.t - s.t).max() < 1e-12
    rigid = umeyama_alignment(p, s.apply_to_points(p), with_scale=False)
    assert rigid.scale == 1.0 and np.abs(rigid.R - R).max() < 1e-10
    T = se3_from_Rt(random_rotations(rng, 4), rng.normal(size=(4, 3)))
    mapped = s.apply_to_poses(T)
    check_pose(mapped)
    assert np.abs(mapped[:, :3, 3] - s.apply_to_points(T[:, :3, 3])).max() < 1e-12


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.diag([1.0, 1.0, -1.0]), "determinant"),
        (np.eye(3) * 1.1, "orthonormal"),
        (np.full((3, 3), np.nan), "NaN"),
        (np.eye(4), "shape"),
        (np.eye(3, dtype=np.int64), "floating"),
    ],
)
def test_bad_rotations_raise_naming_the_argument(bad, message):
    with pytest.raises(ValueError, match=message) as e:
        check_rotation(bad, "R_world_from_cam")
    assert "R_world_from_cam" in str(e.value)


def test_bad_quaternion_and_umeyama_input():
    with pytest.raises(ValueError, match="zero length"):
        rotmat_from_quat_wxyz(np.zeros(4))
    with pytest.raises(ValueError, match="coincide"):
        umeyama_alignment(np.ones((3, 3)), np.ones((3, 3)))
