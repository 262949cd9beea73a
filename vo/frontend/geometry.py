"""Robust two-view and absolute pose on pixel matches: PoseLib's LO-RANSAC (with its non-linear refinement) or
OpenCV's estimators, behind one interface so the two can be compared on the same matches.

Poses are ``T_b_from_a`` (4, 4): the second camera's pose in the first's frame, inverted (x_b = R x_a + t).
Relative translations have unit length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np

from vo.geometry import geodesic_angle_deg, se3_from_Rt, skew


class GeometrySolver(StrEnum):
    POSELIB = "poselib"
    OPENCV = "opencv"


@dataclass
class PoseFit:
    T_b_from_a: np.ndarray  # (4, 4)
    inliers: np.ndarray  # (M,) bool


def _camera(K: np.ndarray, width: int, height: int) -> dict:
    return {"model": "PINHOLE", "width": int(width), "height": int(height),
            "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}


def relative_pose(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray, size: tuple[int, int],
                  solver: GeometrySolver = GeometrySolver.POSELIB, threshold_px: float = 1.0,
                  min_iterations: int = 1000, max_iterations: int = 100_000) -> PoseFit | None:
    """Relative pose from ``(M, 2)`` pixel matches, or None (fewer than 8 inliers, degenerate samples).

    PoseLib's LO-RANSAC runs between ``min_iterations`` and ``max_iterations`` (its defaults), stopping by its
    confidence test in between; OpenCV's estimators keep their own settings."""
    if len(pts_a) < 8:
        return None
    if solver is GeometrySolver.POSELIB:
        import poselib

        cam = _camera(K, *size)
        ransac = {"max_epipolar_error": threshold_px, "max_iterations": max_iterations,
                  "min_iterations": min_iterations}
        pose, info = poselib.estimate_relative_pose(pts_a, pts_b, cam, cam, ransac, {})
        inl = np.asarray(info["inliers"], bool)
        if inl.sum() < 8:
            return None
        return PoseFit(se3_from_Rt(pose.R, pose.t / max(np.linalg.norm(pose.t), 1e-12)), inl)
    for method in (cv2.USAC_MAGSAC, cv2.RANSAC):
        try:  # OpenCV's 5-point solver can throw on degenerate samples
            E, mask = cv2.findEssentialMat(pts_a, pts_b, K, method, 0.999, threshold_px)
        except cv2.error:
            continue
        if E is None or E.shape != (3, 3) or mask is None or int(mask.sum()) < 8:
            continue
        _, R, t, mask = cv2.recoverPose(E, pts_a, pts_b, K, mask=mask.copy())
        inl = mask.reshape(-1) > 0
        if inl.sum() >= 8:
            return PoseFit(se3_from_Rt(R, t.reshape(3)), inl)
    return None


def refine_relative(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray, size: tuple[int, int],
                    T_b_from_a: np.ndarray) -> np.ndarray:
    """PoseLib's non-linear refinement of a relative pose on inlier matches (unit translation)."""
    import poselib

    cam = _camera(K, *size)
    init = poselib.CameraPose()
    init.R, init.t = T_b_from_a[:3, :3], T_b_from_a[:3, 3]
    pose, _ = poselib.refine_relative_pose(pts_a, pts_b, init, cam, cam, {})
    return se3_from_Rt(pose.R, pose.t / max(np.linalg.norm(pose.t), 1e-12))


def absolute_pose(pts: np.ndarray, points_3d: np.ndarray, K: np.ndarray, size: tuple[int, int],
                  solver: GeometrySolver = GeometrySolver.POSELIB, threshold_px: float = 2.0,
                  min_iterations: int = 1000, max_iterations: int = 100_000) -> PoseFit | None:
    """``T_cam_from_ref`` of a camera seeing ``points_3d`` ``(M, 3)`` (reference frame) at ``pts`` ``(M, 2)``."""
    if len(pts) < 6:
        return None
    if solver is GeometrySolver.POSELIB:
        import poselib

        pose, info = poselib.estimate_absolute_pose(pts, points_3d, _camera(K, *size),
                                                    {"max_reproj_error": threshold_px,
                                                     "max_iterations": max_iterations,
                                                     "min_iterations": min_iterations},
                                                    {})
        inl = np.asarray(info["inliers"], bool)
        return PoseFit(se3_from_Rt(pose.R, pose.t), inl) if inl.sum() >= 6 else None
    ok, rvec, tvec, idx = cv2.solvePnPRansac(points_3d, pts, K, None, reprojectionError=threshold_px,
                                             iterationsCount=200, flags=cv2.SOLVEPNP_EPNP)
    if not ok or idx is None or len(idx) < 6:
        return None
    idx = idx.reshape(-1)
    _, rvec, tvec = cv2.solvePnP(points_3d[idx], pts[idx], K, None, rvec, tvec, useExtrinsicGuess=True,
                                 flags=cv2.SOLVEPNP_ITERATIVE)
    inl = np.zeros(len(pts), bool)
    inl[idx] = True
    return PoseFit(se3_from_Rt(cv2.Rodrigues(rvec)[0], tvec.reshape(3)), inl)


def rival_share(pts_a: np.ndarray, pts_b: np.ndarray, R_b_from_a: np.ndarray, threshold: float,
                away_deg: float = 15.0, samples: int = 500, seed: int = 0) -> float:
    """How well a rotation at least ``away_deg`` from ``R_b_from_a`` explains the matches, as a share of how
    well one near it does (within a third of ``away_deg``): the most inliers of any five-point hypothesis away
    over the most of any near, on ``samples`` random minimal samples of the ``(M, 2)`` matches in unit-focal
    coordinates (PoseLib's five-point solver; Sampson error under ``threshold`` counts). 1 or more: the matches
    do not tell the rotation apart from another; infinite when no hypothesis comes near it (nothing vouches for
    it), 0 when none is away.

    Why: a robust solve keeps the most supported hypothesis however close the runner-up is. Forward motion along
    a road seen through a narrow field of view gives essential matrices 15–95° off whose support equals the true
    pose's (on kitti_seq1's LighterGlue matches, a rival 15° from each of the 27 solves of ≥ 80 inliers 15° or
    more off holds 0.92–1.33 of its support; from the right ones, 0.77 at the median), so a lone solve is
    trusted only when it has no rival."""
    import poselib

    if len(pts_a) < 5:
        return math.inf
    rng = np.random.default_rng(seed)
    a, b = np.c_[pts_a, np.ones(len(pts_a))], np.c_[pts_b, np.ones(len(pts_b))]
    a_unit = a / np.linalg.norm(a, axis=1, keepdims=True)
    b_unit = b / np.linalg.norm(b, axis=1, keepdims=True)
    picks = [rng.choice(len(a), 5, replace=False) for _ in range(samples)]
    poses = [pose for pick in picks for pose in poselib.relpose_5pt(a_unit[pick], b_unit[pick])]
    if not poses:
        return math.inf
    R_hyp = np.stack([pose.R for pose in poses])  # (H, 3, 3)
    t_hyp = np.stack([pose.t for pose in poses])
    E = skew(t_hyp / np.maximum(np.linalg.norm(t_hyp, axis=1, keepdims=True), 1e-12)) @ R_hyp
    Ea = E @ a.T  # (H, 3, M)
    Etb = np.swapaxes(E, 1, 2) @ b.T
    residual = np.einsum("mi,him->hm", b, Ea) ** 2
    norm = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
    support = (residual < threshold ** 2 * norm).sum(axis=1)  # Sampson error under the threshold
    angle = geodesic_angle_deg(R_b_from_a, R_hyp)
    near, away = angle < away_deg / 3.0, angle >= away_deg
    if not near.any():
        return math.inf
    return float(support[away].max() / max(support[near].max(), 1)) if away.any() else 0.0


def rotation_from_homography(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray,
                             threshold_px: float = 2.0) -> tuple[np.ndarray, np.ndarray] | None:
    """``R_b_from_a`` (3, 3) of a pure rotation (H ∝ K R K⁻¹, the nearest rotation) and the inlier mask."""
    if len(pts_a) < 8:
        return None
    H, mask = cv2.findHomography(pts_a, pts_b, cv2.RANSAC, threshold_px)
    if H is None:
        return None
    M = np.linalg.inv(K) @ H @ K
    M /= np.cbrt(np.linalg.det(M))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return R, mask.reshape(-1) > 0


def rotation_compensated_parallax(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray, R_b_from_a: np.ndarray):
    """Pixel distances ``(M,)`` between b's points and a's points rotated into b (the parallax translation makes)."""
    Hr = K @ R_b_from_a @ np.linalg.inv(K)
    x = np.c_[pts_a, np.ones(len(pts_a))] @ Hr.T
    return np.linalg.norm(x[:, :2] / x[:, 2:] - pts_b, axis=1)


def triangulate(K: np.ndarray, T_b_from_a: np.ndarray, pts_a: np.ndarray, pts_b: np.ndarray,
                min_angle_deg: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(M, 3)`` in frame a and the mask of those in front of both cameras with enough ray angle."""
    X = cv2.triangulatePoints(K @ np.eye(4)[:3], K @ T_b_from_a[:3], pts_a.T, pts_b.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (X[:3] / X[3:]).T
    z_a = X[:, 2]
    X_b = X @ T_b_from_a[:3, :3].T + T_b_from_a[:3, 3]
    c_b = -T_b_from_a[:3, :3].T @ T_b_from_a[:3, 3]  # centre of b in frame a
    ra, rb = X, X - c_b
    cos = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
    ok = (np.isfinite(X).all(1) & (z_a > 0) & (X_b[:, 2] > 0)
          & (cos < np.cos(np.deg2rad(min_angle_deg))))
    return X, ok
