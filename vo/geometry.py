"""SO(3) / SE(3) / Sim(3) helpers, batched, for numpy arrays and torch tensors alike.

Every function takes arrays with any leading batch shape. One implementation serves both libraries: numpy
inputs are computed in torch float64 and handed back as numpy float64; torch inputs keep their dtype and
device (use float64 where precision matters, e.g. Procrustes on nearly identical rotations).

Names carry conventions:

* ``R`` is a rotation matrix ``(..., 3, 3)``; ``T_a_from_b`` a rigid transform ``(..., 4, 4)`` mapping
  b-coordinates to a-coordinates.
* ``quat_wxyz`` / ``quat_xyzw``: unit Hamilton quaternions with the order in the name.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import wraps
from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)

ORTHONORMAL_TOL = 1e-4


def _numpy_in_torch(fn: Callable) -> Callable:
    """Run a torch implementation on numpy inputs and return numpy outputs.

    All-numpy calls compute in float64 and return numpy; a call with any tensor converts the numpy arguments to
    that tensor's dtype and device and returns tensors.
    """

    @wraps(fn)
    def wrapper(*args, **kwargs):
        if not any(isinstance(a, np.ndarray) for a in args):
            return fn(*args, **kwargs)
        ref = next((a for a in args if isinstance(a, torch.Tensor)), None)
        if ref is not None:
            targs = [torch.as_tensor(a, dtype=ref.dtype, device=ref.device) if isinstance(a, np.ndarray) else a
                     for a in args]
            return fn(*targs, **kwargs)
        targs = [torch.from_numpy(np.asarray(a, dtype=np.float64)) if isinstance(a, np.ndarray) else a for a in args]
        return _to_numpy(fn(*targs, **kwargs))

    return wrapper


def _to_numpy(out):
    if isinstance(out, torch.Tensor):
        return out.detach().cpu().numpy()
    if isinstance(out, tuple):
        return tuple(_to_numpy(o) for o in out)
    return out


# --------------------------------------------------------------------------------------------- validation


def check_finite(x: Array, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` if ``x`` holds NaN or inf."""
    ok = bool(torch.isfinite(x).all()) if isinstance(x, torch.Tensor) else bool(np.isfinite(x).all())
    if not ok:
        raise ValueError(f"{name} contains NaN or inf")


def check_shape(x: Array, tail: tuple[int, ...], name: str) -> None:
    """Raise ``ValueError`` unless ``x`` is a float array whose trailing dimensions are ``tail``."""
    if not isinstance(x, np.ndarray | torch.Tensor):
        raise ValueError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")
    floating = x.is_floating_point() if isinstance(x, torch.Tensor) else np.issubdtype(x.dtype, np.floating)
    if not floating:
        raise ValueError(f"{name} must have a floating dtype, got {x.dtype}")
    if tuple(x.shape[len(x.shape) - len(tail) :]) != tail or len(x.shape) < len(tail):
        want = "(..., " + ", ".join(map(str, tail)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def check_rotation(R: Array, name: str = "R", tol: float = ORTHONORMAL_TOL) -> None:
    """Raise ``ValueError`` unless ``R`` is a batch of proper rotations (orthonormal, det +1)."""
    check_shape(R, (3, 3), name)
    check_finite(R, name)
    Rt = torch.as_tensor(R, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    err = (Rt.transpose(-1, -2) @ Rt - eye).abs().amax() if Rt.numel() else torch.tensor(0.0)
    if float(err) > tol:
        raise ValueError(f"{name} is not orthonormal (max |RᵀR − I| = {float(err):.2e})")
    if Rt.numel() and float(torch.linalg.det(Rt).amin()) < 0:
        raise ValueError(f"{name} has determinant −1 (a reflection, not a rotation)")


def check_pose(T: Array, name: str = "T") -> None:
    """Raise ``ValueError`` unless ``T`` is a batch of rigid 4×4 transforms."""
    check_shape(T, (4, 4), name)
    check_finite(T, name)
    check_rotation(T[..., :3, :3], f"{name}[..., :3, :3]")
    bottom = torch.as_tensor(T[..., 3, :], dtype=torch.float64)
    if bottom.numel() and float((bottom - bottom.new_tensor([0, 0, 0, 1])).abs().amax()) > 1e-9:
        raise ValueError(f"{name} last row must be [0, 0, 0, 1]")


# --------------------------------------------------------------------------------------------- SO(3)


def _skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


skew = _numpy_in_torch(_skew)


@_numpy_in_torch
def so3_exp(omega: Array) -> Array:
    """Rotation matrices ``(..., 3, 3)`` from axis-angle vectors ``(..., 3)`` (radians), Rodrigues."""
    check_shape(omega, (3,), "omega")
    theta = omega.norm(dim=-1, keepdim=True)[..., None]  # (..., 1, 1)
    K = _skew(omega)
    small = theta < 1e-6
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta**2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta**2 / 24, (1 - torch.cos(safe)) / safe**2)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + a * K + b * (K @ K)


@_numpy_in_torch
def so3_log(R: Array) -> Array:
    """Axis-angle vectors ``(..., 3)`` of rotations ``(..., 3, 3)``; stable near 0 and π (via quaternions)."""
    q = _quat_wxyz_from_rotmat(R)
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    s = v.norm(dim=-1)
    theta = 2 * torch.atan2(s, w)
    scale = torch.where(s < 1e-12, 2 / w.clamp_min(1e-12), theta / s.clamp_min(1e-12))
    return v * scale[..., None]


@_numpy_in_torch
def rotation_angle(R: Array) -> Array:
    """Rotation angle in radians of ``R`` (..., 3, 3), in [0, π]; precise for small angles."""
    return so3_log(R).norm(dim=-1)


@_numpy_in_torch
def geodesic_angle(R_a: Array, R_b: Array) -> Array:
    """Geodesic distance in radians between rotations: the angle of ``R_aᵀ R_b``."""
    return rotation_angle(R_a.transpose(-1, -2) @ R_b)


def geodesic_angle_deg(R_a: Array, R_b: Array) -> Array:
    """:func:`geodesic_angle` in degrees."""
    return geodesic_angle(R_a, R_b) * (180.0 / math.pi)


# --------------------------------------------------------------------------------------------- quaternions


def rotmat_from_unit_quat_wxyz(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` (w, x, y, z), torch only.

    No host-side checks, so it runs inside a forward pass on any device (``meta`` included); callers
    guarantee unit length.
    """
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)  # fmt: skip


@_numpy_in_torch
def rotmat_from_quat_wxyz(quat_wxyz: Array) -> Array:
    """Rotation matrices ``(..., 3, 3)`` from quaternions ``(..., 4)`` in w, x, y, z order (normalised first)."""
    check_shape(quat_wxyz, (4,), "quat_wxyz")
    n = quat_wxyz.norm(dim=-1, keepdim=True)
    if n.numel() and float(n.amin()) < 1e-12:
        raise ValueError("quat_wxyz has zero length")
    if n.numel() and not bool(torch.isfinite(n).all()):  # |q|² overflowed: scale by the largest entry first
        q = quat_wxyz / quat_wxyz.abs().amax(dim=-1, keepdim=True)
        return rotmat_from_unit_quat_wxyz(q / q.norm(dim=-1, keepdim=True))
    return rotmat_from_unit_quat_wxyz(quat_wxyz / n)


def _quat_wxyz_from_rotmat(R: torch.Tensor) -> torch.Tensor:
    # Shepperd's method: pick the largest of 4w², 4x², 4y², 4z² as the pivot, so no division by ~0.
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack(
        [
            torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr], -1),
        ],
        dim=-2,
    )  # (..., 4, 4): row k is 4·q_k·q
    pivot = torch.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr, 1 + 2 * m[..., 2, 2] - tr], -1)
    k = pivot.argmax(dim=-1)
    q = torch.gather(cands, -2, k[..., None, None].expand(*k.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return canonical_quat_wxyz(q)


@_numpy_in_torch
def quat_wxyz_from_rotmat(R: Array) -> Array:
    """Unit quaternions ``(..., 4)`` (w, x, y, z; w ≥ 0) of rotations ``(..., 3, 3)``."""
    check_shape(R, (3, 3), "R")
    return _quat_wxyz_from_rotmat(R)


def canonical_quat_wxyz(quat_wxyz: Array) -> Array:
    """Resolve q ≡ −q: flip each quaternion so that w ≥ 0 (ties broken by the first non-zero of x, y, z)."""
    q = quat_wxyz
    lib = torch if isinstance(q, torch.Tensor) else np
    # A lexicographic sign: the first component whose magnitude exceeds a tiny epsilon decides.
    eps = 1e-12
    sign = lib.ones_like(q[..., 0])
    decided = lib.zeros_like(q[..., 0]) > 1
    for i in range(4):
        c = q[..., i]
        here = (~decided) & (lib.abs(c) > eps)
        sign = lib.where(here & (c < 0), -lib.ones_like(sign), sign)
        decided = decided | here
    return q * sign[..., None]


def quat_multiply_wxyz(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a ⊗ b`` of ``(..., 4)`` wxyz quaternions: the rotation of ``R(a) @ R(b)``."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def quat_xyzw_from_wxyz(quat_wxyz: Array) -> Array:
    """Reorder (w, x, y, z) → (x, y, z, w)."""
    return quat_wxyz[..., [1, 2, 3, 0]]


def quat_wxyz_from_xyzw(quat_xyzw: Array) -> Array:
    """Reorder (x, y, z, w) → (w, x, y, z)."""
    return quat_xyzw[..., [3, 0, 1, 2]]


def rotmat_from_quat_xyzw(quat_xyzw: Array) -> Array:
    return rotmat_from_quat_wxyz(quat_wxyz_from_xyzw(quat_xyzw))


def quat_xyzw_from_rotmat(R: Array) -> Array:
    return quat_xyzw_from_wxyz(quat_wxyz_from_rotmat(R))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest ``M`` ``(..., 3, 3)`` in the Frobenius norm (SVD projection with det = +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.ones(U.shape[:-1])
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def orthonormalised_pose(T: np.ndarray) -> np.ndarray:
    """``T`` ``(..., 4, 4)`` with its rotation block replaced by the nearest rotation."""
    return se3_from_Rt(nearest_rotation(T[..., :3, :3]), T[..., :3, 3])


# --------------------------------------------------------------------------------------------- SE(3)


def se3_from_Rt(R: Array, t: Array) -> Array:
    """Assemble ``(..., 4, 4)`` transforms from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    if isinstance(R, torch.Tensor):
        T = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    else:
        T = np.zeros((*R.shape[:-2], 4, 4), dtype=np.result_type(R, t, np.float64))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def se3_inverse(T: Array) -> Array:
    """Inverse of rigid transforms ``(..., 4, 4)`` (exact, via Rᵀ)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = R.swapaxes(-1, -2) if isinstance(R, np.ndarray) else R.transpose(-1, -2)
    return se3_from_Rt(Rt, -(Rt @ t[..., None])[..., 0])


def transform_points(T_a_from_b: Array, points_b: Array) -> Array:
    """Map points ``(..., M, 3)`` in frame b to frame a with ``T_a_from_b`` ``(..., 4, 4)``."""
    R = T_a_from_b[..., :3, :3]
    t = T_a_from_b[..., None, :3, 3]
    return points_b @ (R.swapaxes(-1, -2) if isinstance(R, np.ndarray) else R.transpose(-1, -2)) + t


def relative_pose(T_world_from_a: Array, T_world_from_b: Array) -> Array:
    """``T_a_from_b = T_world_from_a⁻¹ · T_world_from_b``."""
    return se3_inverse(T_world_from_a) @ T_world_from_b


@_numpy_in_torch
def se3_log(T: Array) -> Array:
    """Tangent vectors ``(..., 6)`` in GTSAM's order [rotation ω, translation ρ] of rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    omega = so3_log(R)
    theta = omega.norm(dim=-1, keepdim=True)[..., None]
    K = _skew(omega)
    small = theta < 1e-6
    safe = torch.where(small, torch.ones_like(theta), theta)
    # V⁻¹ = I − K/2 + (1/θ² − (1+cos θ)/(2θ sin θ)) K²
    c = torch.where(small, 1.0 / 12 + theta**2 / 720, 1 / safe**2 - (1 + torch.cos(safe)) / (2 * safe * torch.sin(safe)))
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    V_inv = eye - 0.5 * K + c * (K @ K)
    rho = (V_inv @ t[..., None])[..., 0]
    return torch.cat([omega, rho], dim=-1)


@_numpy_in_torch
def se3_exp(xi: Array) -> Array:
    """Rigid transforms from tangent vectors ``(..., 6)`` [ω, ρ] (inverse of :func:`se3_log`)."""
    check_shape(xi, (6,), "xi")
    omega, rho = xi[..., :3], xi[..., 3:]
    R = so3_exp(omega)
    theta = omega.norm(dim=-1, keepdim=True)[..., None]
    K = _skew(omega)
    small = theta < 1e-6
    safe = torch.where(small, torch.ones_like(theta), theta)
    b = torch.where(small, 0.5 - theta**2 / 24, (1 - torch.cos(safe)) / safe**2)
    c = torch.where(small, 1.0 / 6 - theta**2 / 120, (safe - torch.sin(safe)) / safe**3)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    V = eye + b * K + c * (K @ K)
    return se3_from_Rt(R, (V @ rho[..., None])[..., 0])


# --------------------------------------------------------------------------------------------- Sim(3)


@dataclass(frozen=True)
class Sim3:
    """A similarity ``x ↦ s·R·x + t`` (numpy float64). ``apply_to_pose`` maps poses into the new frame."""

    scale: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    @staticmethod
    def identity() -> Sim3:
        return Sim3(1.0, np.eye(3), np.zeros(3))

    def apply_to_points(self, points: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` → ``s R p + t``."""
        return self.scale * points @ self.R.T + self.t

    def apply_to_poses(self, T_world_from_cam: np.ndarray) -> np.ndarray:
        """Poses ``(..., 4, 4)`` expressed in the new world frame (rotation composed, centre mapped)."""
        out = np.array(T_world_from_cam, dtype=np.float64, copy=True)
        out[..., :3, :3] = self.R @ out[..., :3, :3]
        out[..., :3, 3] = self.apply_to_points(out[..., :3, 3])
        return out

    def inverse(self) -> Sim3:
        R_inv = self.R.T
        return Sim3(1.0 / self.scale, R_inv, -(R_inv @ self.t) / self.scale)

    def compose(self, other: Sim3) -> Sim3:
        """``self ∘ other``: apply ``other`` first."""
        return Sim3(self.scale * other.scale, self.R @ other.R, self.scale * self.R @ other.t + self.t)

    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.scale * self.R
        M[:3, 3] = self.t
        return M


# --------------------------------------------------------------------------------------------- alignment


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity (or rigid, ``with_scale=False``) ``dst ≈ s R src + t`` (Umeyama 1991).

    ``src``, ``dst``: ``(M, 3)`` corresponding points. Raises ``ValueError`` when fewer than 2 points (rigid: 1)
    are given or the source points coincide (scale undefined).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama_alignment needs two (M, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    m = src.shape[0]
    if m < 1:
        raise ValueError("umeyama_alignment needs at least one point pair")
    mu_src, mu_dst = src.mean(0), dst.mean(0)  # eq. (34), (35)
    xs, xd = src - mu_src, dst - mu_dst
    var_src = (xs**2).sum() / m  # eq. (36)
    cov = xd.T @ xs / m  # eq. (38)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # eq. (39)
        S[2, 2] = -1
    R = U @ S @ Vt  # eq. (40)
    if with_scale:
        if var_src < 1e-18:
            raise ValueError("umeyama_alignment: source points coincide, scale is undefined")
        s = float(np.trace(np.diag(D) @ S) / var_src)  # eq. (42)
    else:
        s = 1.0
    t = mu_dst - s * R @ mu_src  # eq. (41)
    return Sim3(s, R, t)
