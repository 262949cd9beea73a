"""Normalisation of a camera set into a canonical frame, before computing its rays.

Two variants, both returning the normalised poses and the :class:`~vo.geometry.Sim3` that maps the input world
frame into the normalised one (so predictions can be mapped back with its inverse):

* :func:`normalize_object` — RayDiffusion's, for object-centric sets (CO3D): origin at the least-squares point
  nearest all optical axes, axes of camera 0 (its rotation becomes identity), camera 0 at distance 1.
* :func:`normalize_sequence` — for VO windows, whose optical axes are near-parallel so the point above is
  ill-posed: camera 0 becomes the identity at the origin, and the farthest camera from it sits at distance 1.
"""

from __future__ import annotations

import logging
from enum import StrEnum

import numpy as np

from vo.errors import DegenerateGeometryError
from vo.geometry import Sim3, check_pose
from vo.rays import camera_centre_from_rays

log = logging.getLogger(__name__)

# Smallest eigenvalue of Σ(I − zzᵀ) per camera below which the optical axes count as parallel (≈ 2° spread).
PARALLEL_AXES_TOL = 1e-3
MIN_EXTENT = 1e-9


class Normalization(StrEnum):
    OBJECT = "object"
    SEQUENCE = "sequence"


def optical_axes_focus(T_world_from_cam: np.ndarray) -> np.ndarray:
    """Least-squares point ``(3,)`` nearest the optical axes (z axes through the centres) of ``(N, 4, 4)`` cameras.

    Raises :class:`DegenerateGeometryError` when the axes are (nearly) parallel.
    """
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    c = T[:, :3, 3]
    z = T[:, :3, 2]
    A = (np.eye(3) - z[:, :, None] * z[:, None, :]).sum(0) / len(T)
    if np.linalg.eigvalsh(A)[0] < PARALLEL_AXES_TOL:
        raise DegenerateGeometryError(
            "optical axes are (nearly) parallel: the object normalisation is ill-posed; use the sequence normalisation"
        )
    rays = np.concatenate([z, np.cross(c, z)], axis=-1)
    return camera_centre_from_rays(rays)


def normalize_object(T_world_from_cam: np.ndarray) -> tuple[np.ndarray, Sim3]:
    """RayDiffusion's normalisation of ``(N, 4, 4)`` cameras: ``(T_normalised (N, 4, 4), world_to_normalised)``.

    ``c' = R₀ᵀ (c − p*) / ‖p* − c₀‖`` and ``R' = R₀ᵀ R`` (column form).
    """
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    check_pose(T, "T_world_from_cam")
    if T.ndim != 3 or len(T) < 2:
        raise ValueError(f"T_world_from_cam must be (N ≥ 2, 4, 4), got {T.shape}")
    p = optical_axes_focus(T)
    dist = float(np.linalg.norm(p - T[0, :3, 3]))
    if dist < MIN_EXTENT:
        raise DegenerateGeometryError("camera 0 sits on the optical-axes focus: the object scale is undefined")
    R0t = T[0, :3, :3].T
    sim = Sim3(1.0 / dist, R0t, -(R0t @ p) / dist)
    return sim.apply_to_poses(T), sim


def normalize_sequence(T_world_from_cam: np.ndarray) -> tuple[np.ndarray, Sim3]:
    """Sequence normalisation of ``(N, 4, 4)`` cameras: camera 0 → identity, farthest centre at distance 1.

    Pure rotation (all centres coincide) leaves the scale undefined: the documented fallback keeps scale 1.
    """
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    check_pose(T, "T_world_from_cam")
    if T.ndim != 3 or len(T) < 1:
        raise ValueError(f"T_world_from_cam must be (N, 4, 4), got {T.shape}")
    c = T[:, :3, 3]
    extent = float(np.linalg.norm(c - c[0], axis=-1).max())
    if extent < MIN_EXTENT:
        log.debug("normalize_sequence: coincident camera centres, keeping scale 1")
        extent = 1.0
    R0t = T[0, :3, :3].T
    sim = Sim3(1.0 / extent, R0t, -(R0t @ c[0]) / extent)
    return sim.apply_to_poses(T), sim


def normalize_cameras(T_world_from_cam: np.ndarray, mode: Normalization) -> tuple[np.ndarray, Sim3]:
    """Dispatch on ``mode``."""
    if Normalization(mode) is Normalization.OBJECT:
        return normalize_object(T_world_from_cam)
    return normalize_sequence(T_world_from_cam)
