"""Per-edge errors of a pose graph against ground truth: how wrong each relative-pose measurement is.

An edge (i, j) measures ``T_i_from_j`` (camera j in camera i's frame, estimate units); the ground truth gives
``T_gt_i_from_j = T_gt_world_from_i⁻¹ · T_gt_world_from_j`` (ground-truth units). Both live in camera i's frame,
so no rotation alignment is needed; a monocular graph's unknown scale is one factor ``s`` (estimate units per
ground-truth unit), fitted once for the whole graph by a Umeyama similarity from the ground-truth camera centres
to the graph's solved centres.

* rotation error (deg): the geodesic angle between the measured and the true relative rotation;
* translation error (% of the edge length): ``100 · ‖t_meas − s·t_gt‖ / ‖s·t_gt‖`` (NaN for an edge of zero true
  length).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from vo.errors import InputError
from vo.geometry import geodesic_angle_deg, relative_pose, umeyama_alignment

# The edge colour of a recording saturates at these errors (red), green at 0.
ROTATION_RED_DEG = 5.0
TRANSLATION_RED_PCT = 20.0


@dataclass(frozen=True)
class EdgeErrors:
    """Errors of the E edges that have ground truth at both ends.

    ``edges`` (E, 2) frame indices; ``rotation_deg`` (E,); ``translation_pct`` (E,), % of the true edge length;
    ``length`` (E,) the true edge length in estimate units; ``scale`` the fitted ``s``; ``skipped`` edges
    without ground truth at an end.
    """

    edges: np.ndarray
    rotation_deg: np.ndarray
    translation_pct: np.ndarray
    length: np.ndarray
    scale: float
    skipped: int = 0

    def worst(self, k: int, by: str = "rotation") -> np.ndarray:
        """Indices of the ``k`` worst edges by ``rotation`` or ``translation`` (NaN last)."""
        values = {"rotation": self.rotation_deg, "translation": self.translation_pct}[by]
        order = np.argsort(np.where(np.isnan(values), -np.inf, values), kind="stable")[::-1]
        return order[:k]

    def severity(self) -> np.ndarray:
        """(E,) in [0, 1]: 1 at ≥ :data:`ROTATION_RED_DEG` or ≥ :data:`TRANSLATION_RED_PCT` (the colour scale)."""
        t = np.nan_to_num(self.translation_pct / TRANSLATION_RED_PCT, nan=0.0)
        return np.clip(np.maximum(self.rotation_deg / ROTATION_RED_DEG, t), 0.0, 1.0)

    def stats(self) -> dict[str, dict[str, float]]:
        out = {}
        for name, v in (("rotation_deg", self.rotation_deg), ("translation_pct", self.translation_pct)):
            v = v[np.isfinite(v)]
            out[name] = ({"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max())}
                         if len(v) else {"mean": None, "median": None, "max": None})
        return out

    def to_dict(self) -> dict:
        return {
            "scale": self.scale,
            "edges": len(self.edges),
            "skipped": self.skipped,
            **self.stats(),
            "per_edge": [
                {"i": int(i), "j": int(j), "rotation_deg": float(r),
                 "translation_pct": None if np.isnan(t) else float(t), "length": float(n)}
                for (i, j), r, t, n in zip(self.edges, self.rotation_deg, self.translation_pct, self.length,
                                           strict=True)
            ],
        }


def scale_to_estimate(estimate: Mapping[int, np.ndarray], ground_truth: Mapping[int, np.ndarray]) -> float:
    """``s`` (estimate units per ground-truth unit): the Umeyama similarity of the true centres onto the solved
    ones, over the frames that have both. Needs 3 frames whose centres are not all on one point."""
    common = sorted(set(estimate) & set(ground_truth))
    if len(common) < 3:
        raise InputError(f"ground truth covers {len(common)} of the graph's poses; 3 are needed for the scale")
    gt = np.stack([ground_truth[i][:3, 3] for i in common])
    est = np.stack([estimate[i][:3, 3] for i in common])
    try:
        return float(umeyama_alignment(gt, est, with_scale=True).scale)
    except ValueError as e:
        raise InputError(f"cannot fit the graph's scale to the ground truth ({e})") from None


def edge_errors(measurements: Sequence[tuple[int, int, np.ndarray]], ground_truth: Mapping[int, np.ndarray],
                scale: float) -> EdgeErrors:
    """Errors of ``measurements`` ``[(i, j, T_i_from_j (4, 4)), ...]`` against ``ground_truth`` {frame: T (4, 4)}
    with the graph's scale ``s`` (see :func:`scale_to_estimate`)."""
    kept = [(i, j, np.asarray(T, dtype=np.float64)) for i, j, T in measurements
            if i in ground_truth and j in ground_truth]
    skipped = len(measurements) - len(kept)
    if not kept:
        empty = np.zeros(0)
        return EdgeErrors(np.zeros((0, 2), int), empty, empty, empty, float(scale), skipped)
    edges = np.array([(i, j) for i, j, _ in kept], dtype=np.int64)
    T_meas = np.stack([T for _, _, T in kept])  # (E, 4, 4)
    T_gt = relative_pose(np.stack([ground_truth[i] for i, _, _ in kept]),
                         np.stack([ground_truth[j] for _, j, _ in kept]))  # (E, 4, 4) T_gt_i_from_j
    rot = np.asarray(geodesic_angle_deg(T_meas[:, :3, :3], T_gt[:, :3, :3]), dtype=np.float64)
    t_true = scale * T_gt[:, :3, 3]
    length = np.linalg.norm(t_true, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        trans = np.where(length > 0, 100.0 * np.linalg.norm(T_meas[:, :3, 3] - t_true, axis=1) / length, np.nan)
    return EdgeErrors(edges, rot, trans, length, float(scale), skipped)
