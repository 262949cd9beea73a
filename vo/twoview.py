"""Two-view relative-pose evaluation in the format of the two-view matching literature (SuperGlue's pairs files).

One line per pair: ``name0 name1 rot0 rot1``, then K0 (9 numbers, row-major), K1 (9), and ``T_0to1`` (16,
row-major 4×4) that maps camera-0 coordinates to camera-1 coordinates (``T_cam1_from_cam0``). ``rot0``/``rot1``
are EXIF-style quarter turns: image k is shown turned ``rot_k`` times by 90° counter-clockwise
(``np.rot90(image, rot_k)``), with its intrinsics and pose turned with it (:func:`rotated_pair`).

Pose error of a pair (degrees): the maximum of the rotation error (the angle of ``R_predᵀ R_gt``) and the
translation-direction error (the angle between the predicted and the true translation, folded to [0°, 90°]
as in SuperGlue's evaluation, since an essential matrix fixes the direction only up to sign; a pair whose true
translation is zero is scored on its rotation). AUC at a threshold t: the area under the recall-vs-error curve
from 0 to t (trapezoids between the sorted errors), divided by t; failed pairs count with an infinite error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo.errors import InputError
from vo.geometry import se3_inverse

THRESHOLDS_DEG = (5.0, 10.0, 20.0)
PAIR_FIELDS = 4 + 9 + 9 + 16


@dataclass(frozen=True)
class Pair:
    """One line of a pairs file (as written: before any quarter turn)."""

    name0: str
    name1: str
    rot0: int
    rot1: int
    K0: np.ndarray  # (3, 3)
    K1: np.ndarray  # (3, 3)
    T_cam1_from_cam0: np.ndarray  # (4, 4)
    lineno: int


def read_pairs(path: str | Path) -> list[Pair]:
    """Every pair of a pairs file; an InputError names the line of a malformed one."""
    from vo.trajio import read_rows

    path = Path(path)
    rows = read_rows(path)
    if not rows:
        raise InputError("no pairs in file", path)
    pairs = []
    for lineno, f in rows:
        if len(f) != PAIR_FIELDS:
            raise InputError(f"line {lineno}: expected {PAIR_FIELDS} fields (name0 name1 rot0 rot1, K0 (9), K1 (9), "
                             f"T_0to1 (16)), got {len(f)}", path)
        try:
            rot0, rot1 = int(f[2]), int(f[3])
            values = np.array([float(v) for v in f[4:]])
        except ValueError:
            raise InputError(f"line {lineno}: rot0 rot1 must be integers and the rest numbers", path) from None
        if not np.isfinite(values).all():
            raise InputError(f"line {lineno}: NaN or inf", path)
        if not (0 <= rot0 <= 3 and 0 <= rot1 <= 3):
            raise InputError(f"line {lineno}: rot0 and rot1 are quarter turns 0…3, got {rot0} {rot1}", path)
        K0, K1, T = values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:].reshape(4, 4)
        for name, K in (("K0", K0), ("K1", K1)):
            if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
                raise InputError(f"line {lineno}: {name} is not a calibration matrix", path)
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0 or not np.allclose(T[3], [0, 0, 0, 1]):
            raise InputError(f"line {lineno}: T_0to1 is not a rigid transform", path)
        U, _, Vt = np.linalg.svd(R)
        T = T.copy()
        T[:3, :3] = U @ Vt
        pairs.append(Pair(f[0], f[1], rot0, rot1, K0, K1, T, lineno))
    return pairs


# --------------------------------------------------------------------------------------------- quarter turns


def inplane_rotation(rot: int) -> np.ndarray:
    """``T_turned_from_cam`` (4, 4): the camera frame of an image turned ``rot`` × 90° counter-clockwise.

    Turning the image CCW turns the camera about its optical axis by −90° per step: x' = y, y' = −x for one step.
    """
    angle = -0.5 * math.pi * (rot % 4)
    c, s = round(math.cos(angle)), round(math.sin(angle))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def rotate_intrinsics(K: np.ndarray, width: int, height: int, rot: int) -> np.ndarray:
    """K of an image of ``width`` × ``height`` (before turning) after ``np.rot90(image, rot)``.

    One CCW step maps pixel (u, v) to (v, W − 1 − u); the camera frame follows :func:`inplane_rotation`.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    rot %= 4
    if rot == 0:
        return np.array(K, dtype=np.float64)
    if rot == 1:
        return np.array([[fy, 0.0, cy], [0.0, fx, width - 1 - cx], [0.0, 0.0, 1.0]])
    if rot == 2:
        return np.array([[fx, 0.0, width - 1 - cx], [0.0, fy, height - 1 - cy], [0.0, 0.0, 1.0]])
    return np.array([[fy, 0.0, height - 1 - cy], [0.0, fx, cx], [0.0, 0.0, 1.0]])


def rotated_pair(pair: Pair, size0: tuple[int, int], size1: tuple[int, int]) -> tuple[np.ndarray, np.ndarray,
                                                                                       np.ndarray]:
    """``(K0', K1', T_cam1'_from_cam0')`` of the turned images; ``size0``, ``size1`` (width, height) as stored."""
    K0 = rotate_intrinsics(pair.K0, *size0, pair.rot0)
    K1 = rotate_intrinsics(pair.K1, *size1, pair.rot1)
    T = inplane_rotation(pair.rot1) @ pair.T_cam1_from_cam0 @ se3_inverse(inplane_rotation(pair.rot0))
    return K0, K1, T


# --------------------------------------------------------------------------------------------- errors, AUC


def _angle_deg(cos: np.ndarray) -> np.ndarray:
    return np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))


def pose_errors_deg(T_pred: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rotation error, translation-direction error)`` in degrees of relative poses ``(..., 4, 4)``
    (``T_cam1_from_cam0``); the translation error is folded to [0°, 90°] and 0 where the true translation is."""
    T_pred = np.asarray(T_pred, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    R_rel = np.swapaxes(T_pred[..., :3, :3], -1, -2) @ T_gt[..., :3, :3]
    err_R = _angle_deg((np.trace(R_rel, axis1=-2, axis2=-1) - 1.0) / 2.0)
    t_p, t_g = T_pred[..., :3, 3], T_gt[..., :3, 3]
    n_p, n_g = np.linalg.norm(t_p, axis=-1), np.linalg.norm(t_g, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        err_t = _angle_deg(np.sum(t_p * t_g, axis=-1) / (n_p * n_g))
    err_t = np.minimum(err_t, 180.0 - err_t)
    err_t = np.where(n_g == 0, 0.0, np.where(n_p == 0, 90.0, err_t))  # no predicted direction: worst case
    return err_R, err_t


def pose_error_deg(T_pred: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """max(rotation error, translation-direction error), degrees (see :func:`pose_errors_deg`)."""
    err_R, err_t = pose_errors_deg(T_pred, T_gt)
    return np.maximum(err_R, err_t)


def pose_auc(errors: Sequence[float] | np.ndarray, thresholds: Sequence[float] = THRESHOLDS_DEG) -> list[float]:
    """Area under the recall curve up to each threshold, over the threshold (in [0, 1])."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    if len(e) == 0:
        raise ValueError("pose_auc needs at least one error")
    recall = np.arange(1, len(e) + 1) / len(e)
    e = np.concatenate([[0.0], e])
    recall = np.concatenate([[0.0], recall])
    out = []
    for t in thresholds:
        k = int(np.searchsorted(e, t))  # errors below t: e[:k]
        x = np.concatenate([e[:k], [t]])
        y = np.concatenate([recall[:k], [recall[k - 1]]])
        out.append(float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)) / t))
    return out


# --------------------------------------------------------------------------------------------- writing


def pairs_from_poses(names: Sequence[str], K: np.ndarray, T_world_from_cam: np.ndarray, gap: int,
                     step: int = 1) -> list[Pair]:
    """Pairs (k, k + gap) for k = 0, step, 2·step, … of one camera's images ``names`` with poses
    ``T_world_from_cam`` (M, 4, 4): a pairs benchmark from any sequence with ground truth."""
    if gap < 1 or step < 1:
        raise ValueError(f"gap and step must be >= 1, got {gap}, {step}")
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    return [Pair(names[a], names[a + gap], 0, 0, np.asarray(K, dtype=np.float64), np.asarray(K, dtype=np.float64),
                 se3_inverse(T[a + gap]) @ T[a], k + 1)
            for k, a in enumerate(range(0, len(names) - gap, step))]


def write_pairs(path: str | Path, pairs: Sequence[Pair]) -> Path:
    """A pairs file that :func:`read_pairs` reads back exactly (17 significant digits)."""
    lines = []
    for p in pairs:
        values = [*p.K0.reshape(-1), *p.K1.reshape(-1), *p.T_cam1_from_cam0.reshape(-1)]
        lines.append(f"{p.name0} {p.name1} {p.rot0} {p.rot1} " + " ".join(repr(float(v)) for v in values))
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path
