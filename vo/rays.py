"""Plücker rays of image patches, and the classical conversion of rays back to cameras ("ray regression").

A camera is represented by the rays through its G×G patch centres (paper §3.1, RayDiffusion): each ray is the
6-vector ``(d, m)`` with ``d`` the unit direction in the world frame and ``m = c × d`` its moment about the world
origin (``c`` the camera centre). ``d × m`` is the point of the line closest to the origin.

Layouts: rays are ``(..., P, 6)`` with ``P = G·G`` patches in row-major order (row 0 at the top of the image,
column 0 at the left), the token order of the network. :func:`ray_grid_from_tokens` gives RayDiffusion's image
layout ``(..., 6, G, G)``.

All functions are batched torch and differentiable where closed-form; numpy inputs are accepted (returned as
numpy float64).
"""

from __future__ import annotations

import numpy as np
import torch

from vo.geometry import _numpy_in_torch, check_finite, check_rotation, check_shape, se3_from_Rt


def patch_centres_px(grid_size: int, width: int, height: int | None = None) -> np.ndarray:
    """Pixel coordinates ``(G·G, 2)`` (u, v) of the centres of a G×G patch grid over a ``width`` × ``height`` image.

    Half-pixel offset: patch j spans [j·W/G, (j+1)·W/G) in edge coordinates, its centre is at
    ``(j + 0.5)·W/G − 0.5`` in pixel-centre coordinates. For a square image this is RayDiffusion's NDC grid
    ``±(1 − 1/G)``, mirrored into OpenCV axes.
    """
    if grid_size < 1:
        raise ValueError(f"grid_size must be ≥ 1, got {grid_size}")
    height = width if height is None else height
    u = (np.arange(grid_size) + 0.5) * (width / grid_size) - 0.5
    v = (np.arange(grid_size) + 0.5) * (height / grid_size) - 0.5
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return np.stack([uu.reshape(-1), vv.reshape(-1)], axis=-1)


def patch_centres_ndc(grid_size: int) -> np.ndarray:
    """The same grid in the model's NDC input coordinates ``(G·G, 2)``: x right, y down, in [−1, 1] edge-to-edge."""
    g = (np.arange(grid_size) + 0.5) * (2.0 / grid_size) - 1.0
    yy, xx = np.meshgrid(g, g, indexing="ij")
    return np.stack([xx.reshape(-1), yy.reshape(-1)], axis=-1)


def ray_grid_from_tokens(rays: torch.Tensor, grid_size: int) -> torch.Tensor:
    """``(..., P, 6)`` → ``(..., 6, G, G)``."""
    return rays.transpose(-1, -2).reshape(*rays.shape[:-2], 6, grid_size, grid_size)


def tokens_from_ray_grid(grid: torch.Tensor) -> torch.Tensor:
    """``(..., 6, G, G)`` → ``(..., P, 6)``."""
    return grid.reshape(*grid.shape[:-2], -1).transpose(-1, -2)


def _uv_like(uv, ref: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(uv, dtype=ref.dtype, device=ref.device)


def _camera_directions(K: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Unit directions in the camera frame ``(..., P, 3)`` of pixels ``uv`` ``(P, 2)`` under ``K`` ``(..., 3, 3)``."""
    ones = torch.ones_like(uv[..., :1])
    x = torch.cat([uv, ones], dim=-1)  # (P, 3) homogeneous pixels
    d = x @ torch.linalg.inv(K).transpose(-1, -2)  # (..., P, 3)
    return d / d.norm(dim=-1, keepdim=True)


@_numpy_in_torch
def camera_directions(K, uv):
    """Unit camera-frame directions ``(..., P, 3)`` of pixels ``uv`` under intrinsics ``K`` ``(..., 3, 3)``."""
    check_shape(K, (3, 3), "K")
    return _camera_directions(K, _uv_like(uv, K))


@_numpy_in_torch
def rays_from_cameras(K, T_world_from_cam, uv, validate: bool = True):
    """Plücker rays ``(..., P, 6)`` of pixels ``uv`` ``(P, 2)`` for cameras ``T_world_from_cam`` ``(..., 4, 4)``.

    ``K`` is ``(..., 3, 3)`` (broadcast against the poses). Directions are unit vectors in the world frame,
    moments ``m = c × d``.
    """
    if validate:
        check_shape(K, (3, 3), "K")
        check_shape(T_world_from_cam, (4, 4), "T_world_from_cam")
        check_finite(K, "K")
        check_rotation(T_world_from_cam[..., :3, :3].detach(), "T_world_from_cam rotation")
    uv = _uv_like(uv, T_world_from_cam)
    d_cam = _camera_directions(K.to(T_world_from_cam), uv)  # (..., P, 3)
    R = T_world_from_cam[..., None, :3, :3]
    c = T_world_from_cam[..., None, :3, 3]  # (..., 1, 3)
    d = (R @ d_cam[..., None])[..., 0]
    m = torch.cross(c.expand_as(d), d, dim=-1)
    return torch.cat([d, m], dim=-1)


def _unit_directions(rays: torch.Tensor, name: str = "rays") -> torch.Tensor:
    d = rays[..., :3]
    n = d.norm(dim=-1, keepdim=True)
    if n.numel() and float(n.detach().amin()) < 1e-12:
        raise ValueError(f"{name} contains zero-length directions")
    return d / n


@_numpy_in_torch
def camera_centre_from_rays(rays, weights=None):
    """Least-squares point nearest to all rays: ``(..., 3)`` from rays ``(..., P, 6)`` (paper eq. 1).

    Solves ``[Σ w (I − ddᵀ)] c = Σ w (I − ddᵀ) p`` with ``p = d × m``. Directions are normalised first. When all
    rays are parallel the centre is undetermined along them; the pseudo-inverse then returns the solution
    nearest the origin (a documented fallback, never NaN).
    """
    check_shape(rays, (6,), "rays")
    check_finite(rays, "rays")
    d = _unit_directions(rays)
    p = torch.cross(d, rays[..., 3:], dim=-1)  # point on each line nearest the origin
    eye = torch.eye(3, dtype=rays.dtype, device=rays.device)
    proj = eye - d[..., :, None] * d[..., None, :]  # (..., P, 3, 3)
    if weights is not None:
        w = torch.as_tensor(weights, dtype=rays.dtype, device=rays.device)[..., None, None]
        proj = proj * w
    A = proj.sum(dim=-3)  # (..., 3, 3)
    b = (proj @ p[..., None]).sum(dim=-3)  # (..., 3, 1)
    # Rank-deficient A (parallel rays): eigenvalues relative to the trace tell.
    eig = torch.linalg.eigvalsh(A.detach())
    degenerate = eig[..., 0] <= 1e-9 * eig.sum(-1).clamp_min(1e-30)
    if bool(degenerate.any()):
        return (torch.linalg.pinv(A, hermitian=True) @ b)[..., 0]
    return torch.linalg.solve(A, b)[..., 0]


def procrustes(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Rotation R ``(..., 3, 3)`` minimising Σ‖aᵢ − R bᵢ‖² for point sets ``(..., P, 3)``."""
    H = A.transpose(-1, -2) @ B  # Σ a bᵀ, (..., 3, 3)
    U, _, Vh = torch.linalg.svd(H)
    s = torch.sign(torch.linalg.det(U @ Vh))
    s = torch.where(s == 0, torch.ones_like(s), s)
    D = torch.diag_embed(torch.stack([torch.ones_like(s), torch.ones_like(s), s], dim=-1))
    return U @ D @ Vh


@_numpy_in_torch
def rotation_from_rays(dirs_world, K, uv):
    """Camera rotation ``R_world_from_cam`` ``(..., 3, 3)`` from world directions ``(..., P, 3)`` and known ``K``.

    Orthogonal Procrustes between the camera-frame directions of the patch grid under ``K`` and the (normalised)
    world directions: with ``H = Σ dᵢ bᵢᵀ = UΣVᵀ``, ``R = U·diag(1, 1, det(UVᵀ))·Vᵀ``.
    """
    check_shape(dirs_world, (3,), "dirs_world")
    check_shape(K, (3, 3), "K")
    check_finite(dirs_world, "dirs_world")
    a = _unit_directions(dirs_world, "dirs_world")
    b = _camera_directions(K.to(a), _uv_like(uv, a))
    return procrustes(a, b.expand_as(a))


@_numpy_in_torch
def cameras_from_rays(rays, K, uv, weights=None):
    """Classical conversion with known intrinsics: ``T_world_from_cam`` ``(..., 4, 4)`` from rays ``(..., P, 6)``.

    Rotation by Procrustes (:func:`rotation_from_rays`), centre by least squares (:func:`camera_centre_from_rays`).
    """
    R = rotation_from_rays(rays[..., :3], K, uv)
    c = camera_centre_from_rays(rays, weights)
    return se3_from_Rt(R, c)


def _dlt_matrix(x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Rows of the DLT system for ``d × (M x) = 0``: ``(..., 3P, 9)`` acting on ``M`` flattened row-major."""
    # (M x)_r = Σ_c M[r, c] x_c  ⇒  M x = (I₃ ⊗ xᵀ) vec(M).
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    Ax = (eye[:, :, None] * x[..., None, None, :]).reshape(*x.shape[:-1], 3, 9)  # (..., P, 3, 9)
    dx, dy, dz = d.unbind(-1)
    o = torch.zeros_like(dx)
    skew = torch.stack([o, -dz, dy, dz, o, -dx, -dy, dx, o], dim=-1).reshape(*d.shape[:-1], 3, 3)
    rows = skew @ Ax  # (..., P, 3, 9)
    return rows.reshape(*rows.shape[:-3], -1, 9)


def _fit_direction_homography(x: torch.Tensor, d: torch.Tensor, w: torch.Tensor | None = None) -> torch.Tensor:
    """``M`` ``(..., 3, 3)`` with ``d ∝ M x`` by DLT (smallest singular vector); ``w`` ``(..., P)`` weights rows."""
    A = _dlt_matrix(x, d)
    if w is not None:
        A = A * w.repeat_interleave(3, dim=-1)[..., None]
    _, _, Vh = torch.linalg.svd(A, full_matrices=False)
    return Vh[..., -1, :].reshape(*A.shape[:-2], 3, 3)


def _direction_residual(M: torch.Tensor, x: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Sine of the angle between ``d`` and ``±M x`` per point, ``(..., P)``."""
    y = x @ M.transpose(-1, -2)
    y = y / y.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    return torch.cross(y, d, dim=-1).norm(dim=-1)


def _rq_direction_homography(M: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Split ``M ∝ R K⁻¹`` into a rotation and an upper-triangular K with positive focal lengths (QR, not QL)."""
    Q, U = torch.linalg.qr(M)
    sign = torch.sign(torch.diagonal(U, dim1=-2, dim2=-1))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    Q = Q * sign[..., None, :]
    U = U * sign[..., :, None]
    # M is known up to sign: choose the sign that makes Q a proper rotation (U keeps its positive diagonal).
    det = torch.linalg.det(Q)
    Q = Q * torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det))[..., None, None]
    K = torch.linalg.inv(U)
    K = K / K[..., 2:3, 2:3]
    return Q, K


@_numpy_in_torch
def camera_from_rays_homography(
    rays, uv, ransac_iterations: int = 256, threshold: float = 0.02, seed: int = 0
):
    """Rotation **and** intrinsics from rays: ``(R_world_from_cam (..., 3, 3), K (..., 3, 3))`` (RayDiffusion's demo path).

    Fits ``d ∝ M x`` with ``M = R K⁻¹`` between homogeneous pixels ``x = (u, v, 1)`` and the ray directions by
    a Hartley-normalised DLT inside RANSAC (4-point samples; inliers have ``sin∠(d, Mx) < threshold``), refits on
    the inliers, then a QR decomposition gives ``R`` (orthogonal) and ``K⁻¹`` (upper triangular). The original
    RayDiffusion code uses a QL variant that returns 1/f and is correct only for a principal point near 0.
    """
    check_shape(rays, (6,), "rays")
    check_finite(rays, "rays")
    d = _unit_directions(rays)
    uv_t = _uv_like(uv, d)
    P = uv_t.shape[-2]
    if P < 4:
        raise ValueError(f"camera_from_rays_homography needs at least 4 rays, got {P}")
    # Hartley normalisation of the pixels: x' = N x, so M = M' N.
    mean = uv_t.mean(dim=-2, keepdim=True)
    scale = (2.0**0.5) / (uv_t - mean).norm(dim=-1).mean(dim=-1).clamp_min(1e-12)
    N = torch.zeros(*uv_t.shape[:-2], 3, 3, dtype=d.dtype, device=d.device)
    N[..., 0, 0] = scale
    N[..., 1, 1] = scale
    N[..., :2, 2] = -scale[..., None] * mean[..., 0, :]
    N[..., 2, 2] = 1
    xn = torch.cat([(uv_t - mean) * scale[..., None, None], torch.ones_like(uv_t[..., :1])], dim=-1)
    xn = xn.expand(*d.shape[:-1], 3)  # (..., P, 3)

    gen = torch.Generator(device="cpu").manual_seed(seed)
    batch = d.shape[:-2]
    idx = torch.stack([torch.randperm(P, generator=gen)[:4] for _ in range(ransac_iterations)]).to(d.device)  # (H, 4)
    xs = xn[..., idx, :]  # (..., H, 4, 3)
    ds = d[..., idx, :]
    M_h = _fit_direction_homography(xs, ds)  # (..., H, 3, 3)
    res = _direction_residual(M_h, xn[..., None, :, :], d[..., None, :, :])  # (..., H, P)
    inliers = res < threshold
    best = inliers.sum(-1).argmax(-1)  # (...)
    best_inliers = torch.gather(inliers, -2, best[..., None, None].expand(*batch, 1, P)).squeeze(-2)
    w = best_inliers.to(d.dtype)
    # Fewer than 4 inliers (very noisy rays): fall back to all rays rather than an underdetermined fit.
    few = best_inliers.sum(-1) < 4
    w = torch.where(few[..., None], torch.ones_like(w), w)
    M = _fit_direction_homography(xn, d, w) @ N
    return _rq_direction_homography(M)


def transform_rays(rays: np.ndarray, scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rays ``(..., 6)`` mapped by the similarity ``x ↦ s R x + t`` (numpy): ``d' = R d``, ``m' = p' × d'``."""
    rays = np.asarray(rays, dtype=np.float64)
    d = rays[..., :3] / np.linalg.norm(rays[..., :3], axis=-1, keepdims=True).clip(1e-30)
    p = np.cross(d, rays[..., 3:])
    d2 = d @ R.T
    p2 = scale * p @ R.T + t
    return np.concatenate([d2, np.cross(p2, d2)], axis=-1)
