"""Cameras → Plücker rays → cameras, through both classical conversion paths."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vo.geometry import geodesic_angle_deg, se3_from_Rt, so3_exp
from vo.rays import (
    camera_centre_from_rays,
    camera_from_rays_homography,
    cameras_from_rays,
    patch_centres_ndc,
    patch_centres_px,
    ray_grid_from_tokens,
    rays_from_cameras,
    rotation_from_rays,
    tokens_from_ray_grid,
)


def random_cameras(rng, n):
    R = so3_exp(rng.normal(size=(n, 3)))
    c = rng.normal(size=(n, 3)) * 3
    return se3_from_Rt(R, c)


def random_K(rng, n, size=224):
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = rng.uniform(0.7, 2.0, n) * size
    K[:, 1, 1] = K[:, 0, 0] * rng.uniform(0.9, 1.1, n)
    K[:, 0, 2] = size / 2 + rng.uniform(-0.2, 0.2, n) * size  # principal point well off-centre
    K[:, 1, 2] = size / 2 + rng.uniform(-0.2, 0.2, n) * size
    K[:, 2, 2] = 1
    return K


def test_patch_grid_matches_raydiffusion_ndc():
    uv = patch_centres_px(16, 224)
    assert uv.shape == (256, 2)
    # Row-major: index row·G + col; first centre at half a patch from the top-left corner.
    assert np.allclose(uv[0], [6.5, 6.5]) and np.allclose(uv[1], [20.5, 6.5]) and np.allclose(uv[16], [6.5, 20.5])
    # RayDiffusion's NDC grid runs from +(1 − 1/G) to −(1 − 1/G) with +x left; ours mirrors it into OpenCV axes.
    ndc_edges = (uv + 0.5) / 224 * 2 - 1
    assert np.allclose(ndc_edges[:16, 0], np.linspace(-(1 - 1 / 16), 1 - 1 / 16, 16))
    assert np.allclose(patch_centres_ndc(16), ndc_edges)
    assert patch_centres_px(8, 128, 96)[-1].tolist() == [119.5, 89.5]


def test_rays_are_unit_directions_with_moments(rng):
    T = random_cameras(rng, 4)
    K = random_K(rng, 4)
    rays = rays_from_cameras(K, T, patch_centres_px(16, 224))  # (4, 256, 6)
    d, m = rays[..., :3], rays[..., 3:]
    assert np.allclose(np.linalg.norm(d, axis=-1), 1)
    assert np.abs((d * m).sum(-1)).max() < 1e-12  # Plücker constraint d·m = 0
    # The principal point's ray is the optical axis.
    pp = rays_from_cameras(K[0], T[0], K[0, :2, 2][None])
    assert np.allclose(pp[0, :3], T[0, :3, 2])
    # d × m is a point on the line: the camera centre lies on it.
    p = np.cross(d, m)
    off = p - T[:, None, :3, 3]
    assert np.abs(np.cross(off, d)).max() < 1e-12
    grid = ray_grid_from_tokens(torch.tensor(rays), 16)
    assert grid.shape == (4, 6, 16, 16) and torch.equal(tokens_from_ray_grid(grid), torch.tensor(rays))


def test_procrustes_path_recovers_cameras(rng):
    T = random_cameras(rng, 64)
    K = random_K(rng, 64)
    uv = patch_centres_px(16, 224)
    T_back = cameras_from_rays(rays_from_cameras(K, T, uv), K, uv)
    assert geodesic_angle_deg(T_back[:, :3, :3], T[:, :3, :3]).max() < 1e-4
    rel = np.linalg.norm(T_back[:, :3, 3] - T[:, :3, 3], axis=-1) / np.linalg.norm(T[:, :3, 3], axis=-1)
    assert rel.max() < 1e-6


def test_homography_path_recovers_rotation_and_intrinsics(rng):
    T = random_cameras(rng, 32)
    K = random_K(rng, 32)
    uv = patch_centres_px(16, 224)
    R, K_est = camera_from_rays_homography(rays_from_cameras(K, T, uv), uv)
    assert geodesic_angle_deg(R, T[:, :3, :3]).max() < 1e-4
    for (i, j) in [(0, 0), (1, 1), (0, 2), (1, 2)]:
        assert (np.abs(K_est[:, i, j] - K[:, i, j]) / K[:, i, j]).max() < 1e-4, (i, j)
    assert np.abs(K_est[:, 0, 1]).max() < 1e-6 * K[:, 0, 0].max()


def test_homography_ransac_rejects_outlier_rays(rng):
    T = random_cameras(rng, 1)
    K = random_K(rng, 1)
    uv = patch_centres_px(16, 224)
    rays = rays_from_cameras(K, T, uv)
    bad = rng.choice(256, size=40, replace=False)
    rays[0, bad, :3] = rng.normal(size=(40, 3))  # 15 % wild directions
    R, K_est = camera_from_rays_homography(rays, uv)
    assert geodesic_angle_deg(R, T[:, :3, :3]).max() < 1e-3
    assert abs(K_est[0, 0, 0] / K[0, 0, 0] - 1) < 1e-4


def test_weighted_centre_ignores_zero_weight_rays(rng):
    T = random_cameras(rng, 1)
    K = random_K(rng, 1)
    uv = patch_centres_px(8, 128)
    rays = rays_from_cameras(K, T, uv)
    rays[0, :10, 3:] += 5.0  # corrupt ten moments
    w = np.ones((1, 64))
    w[0, :10] = 0
    assert np.abs(camera_centre_from_rays(rays, w) - T[:, :3, 3]).max() < 1e-9
    assert np.abs(camera_centre_from_rays(rays) - T[:, :3, 3]).max() > 1e-2


def test_parallel_rays_fall_back_to_nearest_point():
    d = np.tile([0.0, 0.0, 1.0], (5, 1))
    points = np.array([[1.0, 2.0, 0.0]] * 5)
    rays = np.concatenate([d, np.cross(points, d)], axis=-1)
    c = camera_centre_from_rays(rays)
    assert np.isfinite(c).all() and np.allclose(c, [1.0, 2.0, 0.0])


def test_differentiable_in_torch(rng):
    T = torch.tensor(random_cameras(rng, 2), requires_grad=False)
    K = torch.tensor(random_K(rng, 2))
    uv = patch_centres_px(8, 224)
    rays = rays_from_cameras(K, T, uv).clone().requires_grad_(True)
    out = cameras_from_rays(rays, K, uv)
    out[..., :3, :].sum().backward()
    assert rays.grad is not None and torch.isfinite(rays.grad).all() and rays.grad.abs().sum() > 0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), sigma=st.floats(1e-5, 3e-2))
def test_noisy_rays_error_grows_smoothly(seed, sigma):
    rng = np.random.default_rng(seed)
    T = random_cameras(rng, 1)
    K = random_K(rng, 1)
    uv = patch_centres_px(16, 224)
    rays = rays_from_cameras(K, T, uv)
    noise = rng.normal(size=rays.shape)
    errors = []
    for s in (sigma / 4, sigma / 2, sigma):
        T_est = cameras_from_rays(rays + s * noise, K, uv)
        errors.append(
            (float(geodesic_angle_deg(T_est[:, :3, :3], T[:, :3, :3])[0]),
             float(np.linalg.norm(T_est[0, :3, 3] - T[0, :3, 3])))
        )
    rot = np.array([e[0] for e in errors])
    cen = np.array([e[1] for e in errors])
    levels = np.array([sigma / 4, sigma / 2, sigma])
    # First order in the noise at every level: bounded by a constant times the noise, vanishing with it.
    assert (rot < 100 * levels * 57.3 / 16).all()  # σ over 256 rays averages down by ≈ 1/16
    assert (cen < 60 * levels * (1 + np.linalg.norm(T[0, :3, 3]))).all()
    assert rot[-1] > 0 and cen[-1] > 0


@pytest.mark.parametrize(
    "fn, args, message",
    [
        (rays_from_cameras, (np.eye(3), np.eye(4) * 2, patch_centres_px(4, 32)), "orthonormal"),
        (rays_from_cameras, (np.eye(3)[:2], np.eye(4), patch_centres_px(4, 32)), "K must have shape"),
        (camera_centre_from_rays, (np.zeros((4, 6)),), "zero-length"),
        (camera_centre_from_rays, (np.full((4, 6), np.nan),), "NaN"),
        (rotation_from_rays, (np.ones((4, 4)), np.eye(3), patch_centres_px(2, 8)), "dirs_world must have shape"),
    ],
)
def test_bad_input_names_the_argument(fn, args, message):
    with pytest.raises(ValueError, match=message):
        fn(*args)
