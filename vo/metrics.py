"""Trajectory metrics (ATE, RPE, as evo defines them) and the camera-set metrics of the pose-estimation protocol.

Pure numpy maths: no file I/O, no plotting (see :mod:`vo.export.plots` and ``vo compare``). No function modifies the
arrays passed to it.

Trajectory metrics follow evo (Grupp, github.com/MichaelGrupp/evo) to the last digit, so numbers computed here
can be compared with published ones:

* association: nearest timestamp within ``max_diff``, searched from the shorter trajectory;
* alignment: Umeyama on the associated positions, applied to the estimate (``Alignment``);
* ATE: RMSE (and other statistics) of ``‖p_est_aligned − p_gt‖``;
* RPE: ``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)`` for the pairs (i, j) a delta apart (Q ground truth, P estimate);
  translation error ``‖t(E)‖``, rotation error ``angle(E)``.

Camera-set metrics (RelPose++ / RayDiffusion protocol): relative-rotation accuracy over all ordered pairs and
camera-centre accuracy after a Sim(3) alignment, in units of the scene scale.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from vo.errors import ConfigError, DegenerateGeometryError, InputError
from vo.geometry import (
    Sim3,
    check_finite,
    check_shape,
    geodesic_angle,
    rotation_angle,
    se3_inverse,
    umeyama_alignment,
)

logger = logging.getLogger(__name__)

DEFAULT_MAX_DIFF_S = 0.02


class Alignment(Enum):
    """How the estimate is aligned to the ground truth before scoring (Umeyama on the positions)."""

    SIM3 = "sim3"  # rotation, translation and scale (monocular)
    SE3 = "se3"  # rotation and translation
    SCALE = "scale"  # scale only, about the origin (evo's --correct_scale without --align)
    NONE = "none"


class DeltaUnit(Enum):
    """Unit of the RPE pair distance."""

    FRAMES = "frames"
    METERS = "m"  # metres travelled along the path (evo's --delta_unit m)


# --------------------------------------------------------------------------------------------- helpers


@dataclass(frozen=True)
class ErrorStats:
    """Summary statistics of a vector of errors (evo's definitions: ``std`` is the population std)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    count: int

    @staticmethod
    def of(errors: np.ndarray) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64)
        if e.size == 0:
            raise ValueError("errors is empty")
        return ErrorStats(
            rmse=math.sqrt(float(np.mean(e**2))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            count=int(e.size),
        )

    def to_dict(self) -> dict[str, float | int]:
        return {k: getattr(self, k) for k in ("rmse", "mean", "median", "std", "min", "max", "count")}


def _check_trajectory_pair(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    for T, name in ((T_est, "T_est"), (T_gt, "T_gt")):
        check_shape(T, (4, 4), name)
        check_finite(T, name)
        if T.ndim != 3:
            raise ValueError(f"{name} must have shape (M, 4, 4), got {T.shape}")
    if len(T_est) != len(T_gt):
        raise ValueError(
            f"T_est and T_gt must have the same length (associate first), got {len(T_est)} and {len(T_gt)}"
        )
    if len(T_est) == 0:
        raise ValueError("T_est and T_gt are empty")
    return np.asarray(T_est, dtype=np.float64), np.asarray(T_gt, dtype=np.float64)


def path_length(positions: np.ndarray) -> float:
    """Length of the polyline through ``positions`` (M, 3)."""
    p = np.asarray(positions, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _sim3_dict(S: Sim3) -> dict[str, Any]:
    return {"scale": float(S.scale), "R": S.R.tolist(), "t": S.t.tolist()}


# --------------------------------------------------------------------------------------------- association


def associate(
    t_est: np.ndarray, t_gt: np.ndarray, max_diff: float = DEFAULT_MAX_DIFF_S
) -> tuple[np.ndarray, np.ndarray]:
    """Pair estimated and ground-truth poses by nearest timestamp: ``(idx_est (K,), idx_gt (K,))`` int64.

    As evo's ``associate_trajectories`` (nearest time): each stamp of the shorter trajectory (the estimate when
    the lengths are equal) takes the nearest stamp of the other if it lies within ``max_diff`` seconds (a tie
    goes to the earlier stamp). Pairs are one-to-one: where two stamps would take the same partner, only the
    closer pair is kept (evo would keep both). Pairs come in the order of the shorter trajectory.
    """
    t_est = np.asarray(t_est, dtype=np.float64)
    t_gt = np.asarray(t_gt, dtype=np.float64)
    if t_est.ndim != 1 or t_gt.ndim != 1:
        raise ValueError(f"t_est and t_gt must be 1-D, got shapes {t_est.shape} and {t_gt.shape}")
    check_finite(t_est, "t_est")
    check_finite(t_gt, "t_gt")
    if not max_diff >= 0:
        raise ValueError(f"max_diff must be >= 0, got {max_diff}")
    empty = np.zeros(0, dtype=np.int64)
    if len(t_est) == 0 or len(t_gt) == 0:
        return empty, empty.copy()

    est_is_short = not len(t_est) > len(t_gt)
    short, long_ = (t_est, t_gt) if est_is_short else (t_gt, t_est)

    order = np.argsort(long_, kind="stable")
    long_sorted = long_[order]
    k = np.searchsorted(long_sorted, short, side="right")
    upper = np.clip(k, 0, len(long_sorted) - 1)
    lower = np.clip(k - 1, 0, len(long_sorted) - 1)
    d_upper = np.abs(long_sorted[upper] - short)
    d_lower = np.abs(long_sorted[lower] - short)
    take_upper = d_upper < d_lower
    nearest = np.where(take_upper, upper, lower)
    diff = np.where(take_upper, d_upper, d_lower)
    idx_short = np.flatnonzero(diff <= max_diff)
    idx_long = order[nearest[idx_short]]
    diff = diff[idx_short]

    # One-to-one: for each partner index keep the closest stamp (the first on ties).
    by_partner = np.lexsort((idx_short, diff, idx_long))
    first = np.ones(len(by_partner), dtype=bool)
    first[1:] = idx_long[by_partner][1:] != idx_long[by_partner][:-1]
    keep = np.sort(by_partner[first])
    idx_short, idx_long = idx_short[keep].astype(np.int64), idx_long[keep].astype(np.int64)
    return (idx_short, idx_long) if est_is_short else (idx_long, idx_short)


# --------------------------------------------------------------------------------------------- alignment


def align_trajectory(
    T_est: np.ndarray, T_gt: np.ndarray, alignment: Alignment = Alignment.SIM3
) -> tuple[np.ndarray, Sim3]:
    """Align associated poses ``T_est`` (M, 4, 4) to ``T_gt`` (M, 4, 4): ``(T_est_aligned (M, 4, 4), S)``.

    ``S`` maps estimate-world coordinates to ground-truth-world coordinates (``T_est_aligned = S · T_est`` with
    rotation composed and centres mapped). Raises :class:`DegenerateGeometryError` when the estimated positions
    all coincide and the alignment needs a scale.
    """
    T_est, T_gt = _check_trajectory_pair(T_est, T_gt)
    alignment = Alignment(alignment)
    p_est, p_gt = T_est[:, :3, 3], T_gt[:, :3, 3]
    if alignment is Alignment.NONE:
        S = Sim3.identity()
    else:
        with_scale = alignment in (Alignment.SIM3, Alignment.SCALE)
        try:
            S = umeyama_alignment(p_est, p_gt, with_scale=with_scale)
        except ValueError as e:
            raise DegenerateGeometryError(f"cannot align the trajectory ({alignment.value}): {e}") from None
        if alignment is Alignment.SCALE:
            S = Sim3(S.scale, np.eye(3), np.zeros(3))
    return S.apply_to_poses(T_est), S


# --------------------------------------------------------------------------------------------- ATE


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error (translation, metres) after ``alignment``."""

    alignment: Alignment
    transform: Sim3  # estimate world → ground-truth world, as used
    stats: ErrorStats
    errors: np.ndarray  # (M,) per-pose position error
    path_length: float  # of the (associated) ground truth
    percent_of_path: float  # rmse / path_length · 100 (nan for a zero-length path)

    @property
    def rmse(self) -> float:
        return self.stats.rmse

    @property
    def mean(self) -> float:
        return self.stats.mean

    @property
    def median(self) -> float:
        return self.stats.median

    @property
    def max(self) -> float:
        return self.stats.max

    @property
    def std(self) -> float:
        return self.stats.std

    def to_dict(self, with_errors: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "alignment": self.alignment.value,
            **self.stats.to_dict(),
            "path_length_m": self.path_length,
            "percent_of_path": _finite_or_none(self.percent_of_path),
            "transform": _sim3_dict(self.transform),
        }
        if with_errors:
            out["errors"] = self.errors.tolist()
        return out


def ate(T_est: np.ndarray, T_gt: np.ndarray, alignment: Alignment = Alignment.SIM3) -> AteResult:
    """ATE of associated poses ``T_est``, ``T_gt`` (M, 4, 4) (evo ``ape`` with the translation part)."""
    T_aligned, S = align_trajectory(T_est, T_gt, alignment)
    p_gt = np.asarray(T_gt, dtype=np.float64)[:, :3, 3]
    errors = np.linalg.norm(T_aligned[:, :3, 3] - p_gt, axis=1)
    stats = ErrorStats.of(errors)
    length = path_length(p_gt)
    percent = stats.rmse / length * 100.0 if length > 0 else float("nan")
    return AteResult(Alignment(alignment), S, stats, errors, length, percent)


# --------------------------------------------------------------------------------------------- RPE


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over pairs ``delta`` apart: translation (m) and rotation (degrees)."""

    delta: float
    delta_unit: DeltaUnit
    all_pairs: bool
    pairs_from_reference: bool
    alignment: Alignment
    transform: Sim3
    pairs: np.ndarray  # (K, 2) int64 indices (i, j) into the associated poses
    trans_errors: np.ndarray  # (K,) metres
    rot_errors_deg: np.ndarray  # (K,) degrees
    trans: ErrorStats
    rot_deg: ErrorStats

    def to_dict(self, with_errors: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {
            "delta": self.delta,
            "delta_unit": self.delta_unit.value,
            "all_pairs": self.all_pairs,
            "pairs_from_reference": self.pairs_from_reference,
            "alignment": self.alignment.value,
            "trans_m": self.trans.to_dict(),
            "rot_deg": self.rot_deg.to_dict(),
        }
        if with_errors:
            out["pairs"] = self.pairs.tolist()
            out["trans_errors"] = self.trans_errors.tolist()
            out["rot_errors_deg"] = self.rot_errors_deg.tolist()
        return out


def rpe_pairs(
    positions: np.ndarray,
    delta: float,
    unit: DeltaUnit = DeltaUnit.FRAMES,
    all_pairs: bool = True,
    rel_delta_tol: float = 0.1,
) -> np.ndarray:
    """Index pairs ``(K, 2)`` a ``delta`` apart along the poses with ``positions`` (M, 3), as evo selects them.

    Frames: all pairs ``(i, i + delta)`` or, with ``all_pairs=False``, consecutive ones ``(0, d), (d, 2d), …``.
    Metres: for each i the j > i whose travelled distance from i is nearest ``delta`` and within
    ``delta · rel_delta_tol``; with ``all_pairs=False``, a new pair starts each time ``delta`` metres are passed.
    """
    p = np.asarray(positions, dtype=np.float64)
    n = len(p)
    unit = DeltaUnit(unit)
    if unit is DeltaUnit.FRAMES:
        if float(delta) != int(delta) or delta < 1:
            raise ConfigError(f"RPE delta must be a positive whole number of frames, got {delta}")
        d = int(delta)
        if all_pairs:
            i = np.arange(max(n - d, 0))
            return np.stack([i, i + d], axis=1).astype(np.int64)
        ids = np.arange(0, n, d)
        return np.stack([ids[:-1], ids[1:]], axis=1).astype(np.int64)

    if not delta > 0:
        raise ConfigError(f"RPE delta must be a positive distance in metres, got {delta}")
    steps = np.linalg.norm(p[:-1] - p[1:], axis=1)
    if all_pairs:
        # The same arithmetic as evo's filter_pairs_by_path, so near-ties resolve identically.
        dist = np.concatenate((np.array([0.0]), np.cumsum(steps)))
        tol = delta * rel_delta_tol
        out = []
        for i in range(n - 1):
            from_here = dist[i + 1 :] - dist[i]
            c = int(np.argmin(np.abs(from_here - delta)))
            if np.abs(from_here[c] - delta) <= tol:
                out.append((i, c + i + 1))
        return np.array(out, dtype=np.int64).reshape(-1, 2)
    ids = [0]
    travelled = 0.0
    for i in range(1, n):
        travelled += float(steps[i - 1])
        if travelled >= delta:
            ids.append(i)
            travelled = 0.0
    return np.stack([ids[:-1], ids[1:]], axis=1).astype(np.int64).reshape(-1, 2)


def rpe(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    delta: float = 1,
    unit: DeltaUnit = DeltaUnit.FRAMES,
    alignment: Alignment = Alignment.SIM3,
    all_pairs: bool = True,
    pairs_from_reference: bool = True,
    rel_delta_tol: float = 0.1,
) -> RpeResult:
    """RPE of associated poses ``T_est``, ``T_gt`` (M, 4, 4) (evo ``rpe``, translation part and angle in degrees).

    The estimate is aligned first (only the scale matters: a rigid alignment cancels in relative poses).
    ``pairs_from_reference`` selects the pairs on the ground-truth path (evo's ``--pairs_from_reference``),
    so a metric delta means metres of the real path whatever the estimate's scale; ``False`` is evo's default
    (pairs chosen on the aligned estimate). Raises :class:`ConfigError` when no pair is ``delta`` apart.
    """
    T_aligned, S = align_trajectory(T_est, T_gt, alignment)
    Q = np.asarray(T_gt, dtype=np.float64)
    unit = DeltaUnit(unit)
    pairs = rpe_pairs(
        (Q if pairs_from_reference else T_aligned)[:, :3, 3], delta, unit, all_pairs, rel_delta_tol
    )
    if len(pairs) == 0:
        raise ConfigError(
            f"RPE delta = {delta} {unit.value} gives no pose pair among {len(Q)} poses; use a smaller delta"
        )
    i, j = pairs[:, 0], pairs[:, 1]
    Q_rel = se3_inverse(Q[i]) @ Q[j]
    P_rel = se3_inverse(T_aligned[i]) @ T_aligned[j]
    E = se3_inverse(Q_rel) @ P_rel  # (K, 4, 4)
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(E[:, :3, :3]))
    return RpeResult(
        delta=float(delta),
        delta_unit=unit,
        all_pairs=all_pairs,
        pairs_from_reference=pairs_from_reference,
        alignment=Alignment(alignment),
        transform=S,
        pairs=pairs,
        trans_errors=trans,
        rot_errors_deg=rot,
        trans=ErrorStats.of(trans),
        rot_deg=ErrorStats.of(rot),
    )


# --------------------------------------------------------------------------------------------- comparison


@dataclass(frozen=True)
class TrajectoryComparison:
    """Everything ``vo compare`` reports and plots: the association, the aligned estimate, ATE and RPE."""

    idx_est: np.ndarray  # (K,) indices into the estimate
    idx_gt: np.ndarray  # (K,) indices into the ground truth
    timestamps: np.ndarray  # (K,) ground-truth stamps of the pairs
    T_est_aligned: np.ndarray  # (K, 4, 4) in ground-truth world
    T_gt: np.ndarray  # (K, 4, 4)
    ate: AteResult
    rpe: RpeResult
    n_est: int
    n_gt: int
    max_diff: float

    def to_dict(self, with_errors: bool = False) -> dict[str, Any]:
        """JSON-ready summary (``with_errors`` adds the per-pose and per-pair errors)."""
        return {
            "n_est": self.n_est,
            "n_gt": self.n_gt,
            "n_matched": int(len(self.idx_est)),
            "max_diff_s": self.max_diff,
            "ate": self.ate.to_dict(with_errors),
            "rpe": self.rpe.to_dict(with_errors),
        }


def compare_trajectories(
    t_est: np.ndarray,
    T_est: np.ndarray,
    t_gt: np.ndarray,
    T_gt: np.ndarray,
    alignment: Alignment = Alignment.SIM3,
    delta: float = 1,
    delta_unit: DeltaUnit = DeltaUnit.FRAMES,
    max_diff: float = DEFAULT_MAX_DIFF_S,
) -> TrajectoryComparison:
    """Associate, align and score an estimate ``(t_est (M,), T_est (M, 4, 4))`` against ground truth.

    The library call behind ``vo compare`` and the end of ``vo run``. Raises :class:`InputError` when no pose
    pair lies within ``max_diff`` seconds, or when too few do for the alignment.
    """
    t_est = np.asarray(t_est, dtype=np.float64)
    t_gt = np.asarray(t_gt, dtype=np.float64)
    for t, T, name in ((t_est, T_est, "estimate"), (t_gt, T_gt, "ground truth")):
        check_shape(T, (4, 4), f"T of the {name}")
        if T.ndim != 3 or len(t) != len(T):
            raise ValueError(
                f"the {name} needs timestamps (M,) and poses (M, 4, 4), got {t.shape} and {T.shape}"
            )
    idx_est, idx_gt = associate(t_est, t_gt, max_diff)
    if len(idx_est) == 0:
        raise InputError(
            f"no estimated pose has a ground-truth timestamp within {max_diff} s "
            f"(estimate {_span(t_est)}, ground truth {_span(t_gt)})"
        )
    if len(idx_est) < 2:
        raise InputError(f"only {len(idx_est)} pose associated within {max_diff} s; at least 2 are needed")
    dropped = len(t_est) - len(idx_est)
    if dropped:
        logger.warning(
            "%d of %d estimated poses have no ground truth within %g s", dropped, len(t_est), max_diff
        )
    T_e = np.asarray(T_est, dtype=np.float64)[idx_est]
    T_g = np.asarray(T_gt, dtype=np.float64)[idx_gt]
    ate_result = ate(T_e, T_g, alignment)
    rpe_result = rpe(T_e, T_g, delta=delta, unit=delta_unit, alignment=alignment)
    T_aligned = ate_result.transform.apply_to_poses(T_e)
    return TrajectoryComparison(
        idx_est=idx_est,
        idx_gt=idx_gt,
        timestamps=t_gt[idx_gt],
        T_est_aligned=T_aligned,
        T_gt=T_g,
        ate=ate_result,
        rpe=rpe_result,
        n_est=len(t_est),
        n_gt=len(t_gt),
        max_diff=float(max_diff),
    )


def _span(t: np.ndarray) -> str:
    return f"{len(t)} poses, t = {t.min():.3f} … {t.max():.3f}" if len(t) else "no poses"


# --------------------------------------------------------------------------------------------- camera sets


def relative_rotation_errors_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Relative-rotation errors (degrees) over all N(N−1) ordered pairs (i, j), i ≠ j, row-major.

    ``R_pred``, ``R_gt``: (N, 3, 3) camera-to-world rotations (of ``T_world_from_cam``). For each pair the
    relative rotation is ``R_rel = R_iᵀ R_j`` (= ``R_cam_i_from_cam_j``) and the error is the geodesic angle
    ``θ = angle(R_gt_rel · R_pred_relᵀ)``.

    This equals the protocol's formula written for PyTorch3D: there the row-vector rotation ``R`` of a camera is
    ``R_world_from_cam · F`` (F = diag(−1, −1, 1), the axis flip between PyTorch3D and OpenCV cameras), so its
    ``R_iᵀ R_j`` is ``F · R_cam_i_from_cam_j · F``; conjugating both relative rotations by F leaves θ unchanged.
    """
    for R, name in ((R_pred, "R_pred"), (R_gt, "R_gt")):
        check_shape(R, (3, 3), name)
        check_finite(R, name)
        if R.ndim != 3:
            raise ValueError(f"{name} must have shape (N, 3, 3), got {R.shape}")
    if R_pred.shape != R_gt.shape:
        raise ValueError(f"R_pred and R_gt differ in shape: {R_pred.shape} vs {R_gt.shape}")
    n = len(R_gt)
    i, j = np.nonzero(~np.eye(n, dtype=bool))  # (N(N−1),) each, row-major
    Rp = np.asarray(R_pred, dtype=np.float64)
    Rg = np.asarray(R_gt, dtype=np.float64)
    rel_pred = Rp[i].swapaxes(-1, -2) @ Rp[j]
    rel_gt = Rg[i].swapaxes(-1, -2) @ Rg[j]
    # angle(R_gt_rel R_pred_relᵀ) = angle(R_pred_relᵀ R_gt_rel) by conjugation.
    return np.degrees(geodesic_angle(rel_pred, rel_gt)).reshape(-1)


def rotation_accuracy(errors_deg: np.ndarray, threshold_deg: float = 15.0) -> float:
    """Fraction (0…1) of relative-rotation errors strictly below ``threshold_deg``."""
    e = np.asarray(errors_deg, dtype=np.float64)
    if e.size == 0:
        raise ValueError("errors_deg is empty")
    return float(np.mean(e < threshold_deg))


def scene_scale(c_gt_all: np.ndarray) -> float:
    """Largest distance of a camera centre from the centroid, over ALL frames (M, 3) of the GT sequence."""
    c = np.asarray(c_gt_all, dtype=np.float64)
    check_shape(c, (3,), "c_gt_all")
    check_finite(c, "c_gt_all")
    if c.ndim != 2 or len(c) == 0:
        raise ValueError(f"c_gt_all must have shape (M, 3) with M >= 1, got {c.shape}")
    return float(np.linalg.norm(c - c.mean(axis=0), axis=1).max())


def camera_centre_errors(c_pred: np.ndarray, c_gt: np.ndarray, scene_scale: float) -> np.ndarray:
    """Per-camera centre errors ``‖c_gt − ĉ‖ / scene_scale`` (N,), ĉ = Umeyama Sim(3) alignment of ``c_pred``.

    ``c_pred``, ``c_gt``: (N, 3). With N = 2 the alignment is exact (all errors 0). When the predicted centres
    all coincide, the least-squares similarity collapses them onto the GT centroid (scale 0).
    """
    for c, name in ((c_pred, "c_pred"), (c_gt, "c_gt")):
        check_shape(c, (3,), name)
        check_finite(c, name)
        if c.ndim != 2:
            raise ValueError(f"{name} must have shape (N, 3), got {c.shape}")
    if c_pred.shape != c_gt.shape or len(c_gt) == 0:
        raise ValueError(
            f"c_pred and c_gt must have the same shape (N, 3), N >= 1, got {c_pred.shape}, {c_gt.shape}"
        )
    if not scene_scale > 0:
        raise ValueError(f"scene_scale must be > 0, got {scene_scale}")
    src = np.asarray(c_pred, dtype=np.float64)
    dst = np.asarray(c_gt, dtype=np.float64)
    if np.abs(src - src.mean(axis=0)).max() < 1e-12:
        aligned = np.broadcast_to(dst.mean(axis=0), dst.shape)
    else:
        aligned = umeyama_alignment(src, dst, with_scale=True).apply_to_points(src)
    return np.linalg.norm(dst - aligned, axis=1) / scene_scale


def centre_accuracy(errors: np.ndarray, threshold: float = 0.1) -> float:
    """Fraction (0…1) of camera-centre errors (in scene-scale units) strictly below ``threshold``."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        raise ValueError("errors is empty")
    return float(np.mean(e < threshold))
