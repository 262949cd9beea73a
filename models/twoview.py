"""``vo eval --data pairs:FILE``: every method row of the evaluation on a two-view pairs file, scored by the AUC
of the pose error at 5° / 10° / 20° (:mod:`vo.twoview`).

Each pair is one window of N = 2: both images (turned by their quarter turns), padded to the model's square
input as in the main protocol (:func:`models.evaluation.prepare_frames`). A method's relative pose is
``T_cam1_from_cam0 = T_world_from_cam1⁻¹ · T_world_from_cam0`` of its two predicted cameras.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.data.windows import CropMode
from models.evaluation import METHOD_LABELS, Predictor, build_predictors, predictor_batch
from vo.errors import InputError
from vo.geometry import se3_inverse
from vo.twoview import THRESHOLDS_DEG, pose_auc, pose_errors_deg, read_pairs, rotated_pair

PAIRS_PREFIX = "pairs:"


@dataclass
class _PairWindow:
    """The two frames of a pair as :func:`models.evaluation.prepare_frames` reads a window."""

    images: list[np.ndarray]
    K: np.ndarray  # (2, 3, 3)
    name: str
    bboxes: None = None

    def __len__(self) -> int:
        return len(self.images)


@dataclass
class TwoViewResult:
    """Per method: the pose error of every pair (deg, ``inf`` for a failed prediction) and its AUCs."""

    methods: tuple[str, ...]
    thresholds: tuple[float, ...]
    errors: dict[str, np.ndarray]  # method → (P,) max(rotation, translation-direction) error
    rotation_errors: dict[str, np.ndarray]
    translation_errors: dict[str, np.ndarray]
    pairs: int
    seconds: float
    description: dict[str, Any] = field(default_factory=dict)

    @property
    def windows(self) -> int:
        return self.pairs

    def auc(self, method: str) -> list[float]:
        return pose_auc(self.errors[method], self.thresholds)

    def to_json(self) -> dict[str, dict[str, float]]:
        out: dict[str, Any] = {}
        for m in self.methods:
            out[m] = {f"auc@{t:g}": a for t, a in zip(self.thresholds, self.auc(m), strict=True)}
            out[m]["median_rotation_deg"] = float(np.median(self.rotation_errors[m]))
            out[m]["median_translation_deg"] = float(np.median(self.translation_errors[m]))
            out[m]["pairs"] = self.pairs
        return out

    def to_markdown(self) -> str:
        head = "| pose AUC, % (" + f"{self.pairs} pairs) | " + " | ".join(f"@{t:g}°" for t in self.thresholds)
        lines = [head + " |", "|---|" + "---:|" * len(self.thresholds)]
        for m in self.methods:
            lines.append(f"| {METHOD_LABELS.get(m, m)} | " + " | ".join(f"{100 * a:.1f}" for a in self.auc(m)) + " |")
        return "\n".join(lines) + "\n"


def evaluate_pairs(pairs_file: str | Path, predictors: list[Predictor], images_dir: str | Path | None = None,
                   thresholds: tuple[float, ...] = THRESHOLDS_DEG, progress: bool = False,
                   description: dict | None = None) -> TwoViewResult:
    """Score every method of ``predictors`` on the pairs of ``pairs_file``; image names are relative to
    ``images_dir`` (default: the pairs file's folder)."""
    from vo.readers import read_image

    pairs_file = Path(pairs_file)
    pairs = read_pairs(pairs_file)
    root = Path(images_dir) if images_dir is not None else pairs_file.parent
    if not root.is_dir():
        raise InputError("image folder not found", root)
    methods = tuple(m for p in predictors for m in p.methods)
    T_pred = {m: np.empty((len(pairs), 4, 4)) for m in methods}
    T_gt = np.empty((len(pairs), 4, 4))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(pairs), desc="pairs", unit="pair", dynamic_ncols=True)
    t0 = time.perf_counter()
    for k, pair in enumerate(pairs):
        images = []
        for name in (pair.name0, pair.name1):
            path = root / name
            if not path.is_file():
                raise InputError(f"line {pair.lineno}: image {name} not found in {root}", pairs_file)
            images.append(read_image(path))
        sizes = [(im.shape[1], im.shape[0]) for im in images]
        K0, K1, T_gt[k] = rotated_pair(pair, *sizes)
        images = [np.ascontiguousarray(np.rot90(im, r)) for im, r in zip(images, (pair.rot0, pair.rot1),
                                                                          strict=True)]
        window = _PairWindow(images, np.stack([K0, K1]), f"{pair.name0}|{pair.name1}")
        # Ground truth in camera 0's frame, for oracles only: T_world_from_cam = [I, T_cam1_from_cam0⁻¹].
        gt_world = np.stack([np.eye(4), se3_inverse(T_gt[k])])[None]
        prepared: dict = {}
        for p in predictors:
            batch = predictor_batch(p, window, np.arange(2)[None], gt_world, CropMode.PAD, prepared)
            for m, T in p(batch).items():
                T = np.asarray(T, dtype=np.float64)[0]  # (2, 4, 4)
                T_pred[m][k] = se3_inverse(T[1]) @ T[0]
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    rot, trans, err = {}, {}, {}
    for m in methods:
        finite = np.isfinite(T_pred[m]).all(axis=(1, 2))
        r, t = pose_errors_deg(np.where(finite[:, None, None], T_pred[m], np.eye(4)), T_gt)
        rot[m] = np.where(finite, r, np.inf)
        trans[m] = np.where(finite, t, np.inf)
        err[m] = np.maximum(rot[m], trans[m])
    return TwoViewResult(methods, tuple(thresholds), err, rot, trans, len(pairs), time.perf_counter() - t0,
                         dict(description or {}))


def evaluate_pairs_checkpoint(source: str, checkpoint: str | Path | None = None, *,
                              baseline_checkpoint: str | Path | None = None, no_motion: bool = False,
                              images_dir: str | Path | None = None, device: str | None = None,
                              progress: bool = False, **rows) -> TwoViewResult:
    """``source`` is ``pairs:FILE``; the method rows are those of :func:`models.evaluation.evaluate_checkpoint`
    (``rows``: the further reference rows :func:`models.evaluation.build_predictors` offers)."""
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    predictors, description, _ = build_predictors(checkpoint, baseline_checkpoint, no_motion, device, **rows)
    path = Path(source.removeprefix(PAIRS_PREFIX))
    description["data"] = {"pairs": str(path), "images": str(images_dir or path.parent)}
    return evaluate_pairs(path, predictors, images_dir, progress=progress, description=description)
