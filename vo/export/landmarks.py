"""The front-end's per-window landmarks merged into one map in the final world frame, for exports.

A track keeps one id across windows; its observations (one per frame) are collected from every window that
triangulated it, and its position is triangulated again from all of them with the final camera poses (linear
DLT, Hartley & Zisserman §12.2), so the map agrees with the exported cameras. Tracks behind a camera that sees
them are dropped. Colours come from the first window's first frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from vo.export.colmap import Landmarks
from vo.geometry import se3_inverse


def triangulate_dlt(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The point ``(3,)`` seen at pixels ``uv`` (O, 2) by cameras ``P`` (O, 3, 4) = K [R | t]_cam_from_world."""
    A = np.concatenate([uv[:, :1] * P[:, 2] - P[:, 0], uv[:, 1:] * P[:, 2] - P[:, 1]])  # (2O, 4)
    X = np.linalg.svd(A, full_matrices=False)[2][-1]
    return X[:3] / X[3]


def merge_window_landmarks(windows: Sequence[tuple[list[int], np.ndarray, object]],
                           T_world_from_cam: Mapping[int, np.ndarray], K: np.ndarray) -> Landmarks | None:
    """``windows``: ``(frame indices, T_win_from_cam (N, 4, 4), WindowLandmarks)`` of a run;
    ``T_world_from_cam`` {frame: (4, 4)} its final poses; ``K`` (3, 3) of the pixels the front-end tracked.
    None when no track is left."""
    color: dict[int, np.ndarray] = {}
    seen: dict[int, dict[int, np.ndarray]] = {}  # track id → {frame: pixel}
    for _, _, lm in windows:
        for tid, c in zip(lm.ids.tolist(), lm.colors, strict=True):
            color.setdefault(tid, c)
        for frame, (tids, pixels) in lm.observations.items():
            if int(frame) not in T_world_from_cam:
                continue
            for tid, uv in zip(tids.tolist(), pixels, strict=True):
                seen.setdefault(tid, {})[int(frame)] = np.asarray(uv, dtype=np.float64)
    P_of = {i: K @ se3_inverse(T)[:3] for i, T in T_world_from_cam.items()}
    positions, colors, obs = [], [], []
    for tid in sorted(seen):
        frames = sorted(seen[tid])
        if len(frames) < 2 or tid not in color:
            continue
        P = np.stack([P_of[f] for f in frames])
        uv = np.stack([seen[tid][f] for f in frames])
        X = triangulate_dlt(P, uv)
        depth = (P @ np.append(X, 1.0))[:, 2]
        if not (np.isfinite(X).all() and (depth > 0).all()):
            continue
        m = len(positions)
        positions.append(X)
        colors.append(color[tid])
        obs += [(m, f, *seen[tid][f]) for f in frames]
    if not positions:
        return None
    return Landmarks(np.stack(positions), np.stack(colors).astype(np.uint8), np.array(obs, dtype=np.float64))


def write_landmarks(path, landmarks: Landmarks):
    """``landmarks.npz``: ``positions`` (L, 3), ``colors`` (L, 3) uint8, ``observations`` (O, 4)."""
    from pathlib import Path

    from vo.atomic import atomic_output

    with atomic_output(path, suffix=".npz") as tmp:
        np.savez(tmp, positions=landmarks.positions, colors=landmarks.colors, observations=landmarks.observations)
    return Path(path)


def read_landmarks(path) -> Landmarks:
    from vo.errors import InputError

    try:
        with np.load(path) as d:
            return Landmarks(d["positions"], d["colors"], d["observations"])
    except (OSError, KeyError, ValueError) as e:
        raise InputError(f"malformed landmarks file ({e.__class__.__name__})", path) from None


def distort_observations(landmarks: Landmarks, K: np.ndarray, distortion) -> Landmarks:
    """Observations in undistorted pixels → the pixels of the distorted image files (OpenCV's model)."""
    import cv2

    obs = np.array(landmarks.observations, dtype=np.float64, copy=True)
    if len(obs):
        rays = np.linalg.solve(K, np.column_stack([obs[:, 2:4], np.ones(len(obs))]).T).T  # (O, 3), z = 1
        uv, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K,
                                  np.asarray(distortion, dtype=np.float64))
        obs[:, 2:4] = uv.reshape(-1, 2)
    return Landmarks(landmarks.positions, landmarks.colors, obs)
