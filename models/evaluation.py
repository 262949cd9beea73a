"""Camera-pose evaluation for N = 2…8 images (RelPose++ / RayDiffusion protocol, the paper's Tables 1–2).

For every scene (a CO3D test sequence, a NeRF set, a synthetic object scene), ``orderings`` (5) seeded random
orderings of its frames; for each N the first N frames of each ordering form one set. Per set and method:

* rotation: relative-rotation errors over all N(N−1) ordered pairs
  (:func:`vo.metrics.relative_rotation_errors_deg`), a hit when below 15°;
* camera centres: Umeyama Sim(3) alignment of the predicted centres to the ground truth, errors in units of the
  scene scale of the FULL ground-truth sequence (:func:`vo.metrics.camera_centre_errors`,
  :func:`vo.metrics.scene_scale`), a hit when below 0.1.

Hits are pooled per category and N (fraction of all pairs / cameras), then averaged over categories with equal
weight (and, for CO3D, also within the seen and unseen groups). Methods: ``ours`` (the pose head),
``classical`` (the classical conversion of the same model's rays) and ``ray_regression*`` (the classical
conversion of a baseline checkpoint trained without the pose head).

Results: :class:`EvalResult` with :meth:`~EvalResult.to_json` ``{method: {metric: {N: value}}}`` (metrics
``rotation@15``, ``center@0.1`` as fractions in [0, 1], and ``num_sets``; with groups also
``rotation@15:seen`` etc.) and :meth:`~EvalResult.to_markdown` (rows = methods, columns = N, in percent).
"""

from __future__ import annotations

import json
import logging
import time
import zlib
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from models.data.windows import BBOX_EVAL_JITTER, CropMode, crop_square, square_window
from models.match_geometry import FINER_PIXELS
from vo.errors import CheckpointError, OutputError
from vo.geometry import check_pose, nearest_rotation, orthonormalised_pose, se3_from_Rt, umeyama_alignment
from vo.metrics import camera_centre_errors, relative_rotation_errors_deg, scene_scale

log = logging.getLogger(__name__)

__all__ = [
    "CENTRE_METRIC",
    "METHOD_BASELINE",
    "METHOD_CLASSICAL",
    "METHOD_OURS",
    "ModelPredictor",
    "NUM_SETS",
    "EvalOptions",
    "OpenCVPredictor",
    "SlotMeanPredictor",
    "EvalResult",
    "Predictor",
    "ROTATION_METRIC",
    "evaluate",
    "evaluate_checkpoint",
    "orderings",
    "prepare_frames",
    "prepare_native_frames",
    "predictor_batch",
]

METHOD_OURS = "ours"
METHOD_CLASSICAL = "classical"
METHOD_BASELINE = "ray_regression*"
METHOD_NO_MOTION = "no_motion"
METHOD_SLOT_MEAN = "slot_mean"
METHOD_OPENCV = "opencv"
ROTATION_METRIC = "rotation@15"
CENTRE_METRIC = "center@0.1"
NUM_SETS = "num_sets"
METHOD_LABELS = {METHOD_OURS: "Ours (pose head)", METHOD_CLASSICAL: "Ours, classical conversion",
                 METHOD_BASELINE: "Ray Regression*", METHOD_NO_MOTION: "All cameras equal (no-motion prior)",
                 METHOD_SLOT_MEAN: "Training data's mean pose per slot",
                 METHOD_OPENCV: "OpenCV window estimator (SIFT, essential matrix, PnP)"}


@dataclass(frozen=True)
class EvalOptions:
    num_frames: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8)
    orderings: int = 5
    seed: int = 0
    rotation_threshold_deg: float = 15.0
    centre_threshold: float = 0.1
    crop: CropMode = CropMode.PAD

    def __post_init__(self):
        if not self.num_frames or min(self.num_frames) < 2:
            raise ValueError(f"num_frames must be values >= 2, got {self.num_frames}")
        if self.orderings < 1:
            raise ValueError(f"orderings must be >= 1, got {self.orderings}")


class Predictor(Protocol):
    """Poses of B sets of N frames: ``{method: T_world_from_cam (B, N, 4, 4)}`` in any world frame.

    ``batch`` holds ``images`` (B, N, 3, S, S) float32 in [0, 1] at :attr:`image_size`, ``K`` (B, N, 3, 3) of
    those images, and ``T_world_from_cam`` (B, N, 4, 4) float64, the ground truth: only oracles (tests) may
    read it. A predictor whose :attr:`native_pixels` is set (> 0) also gets ``native_images`` (B, N, 3, h, w)
    and ``native_K``: the full frames at their own aspect, about that many pixels (:func:`prepare_native_frames`),
    when the frames share one size and the evaluation uses full images; and ``finer``, a callable ``level`` →
    ``(images, K)`` of the same frames ``level`` octaves finer (``FINER_PIXELS ** level`` times the pixels),
    prepared only when a window the solve cannot finish asks for them.
    """

    methods: tuple[str, ...]
    image_size: int
    native_pixels: int = 0

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]: ...


class NoMotionPredictor:
    """The reference a learned model must beat: every camera of a set predicted at the same rotation, with
    centres a hair apart on a line (so the similarity alignment is defined). Reads nothing of the input."""

    methods = (METHOD_NO_MOTION,)

    def __init__(self, image_size: int):
        self.image_size = image_size

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        B, N = batch["images"].shape[:2]
        T = np.tile(np.eye(4), (B, N, 1, 1))
        T[..., 2, 3] = 1e-3 * np.arange(N)
        return {METHOD_NO_MOTION: T}


class SlotMeanPredictor:
    """The best image-blind answer a network could learn: the mean normalised pose of each window slot over
    ``windows`` training windows (chordal mean of the rotations, mean of the centres). Reads nothing of the input.

    ``source`` is a training source (:class:`models.data.synthetic.SyntheticSource` by default) sampled with a
    fixed seed; ``normalization`` that of the model.
    """

    methods = (METHOD_SLOT_MEAN,)

    def __init__(self, image_size: int, normalization, source=None, windows: int = 128, frames: int = 8,
                 seed: int = 0):
        from models.data.synthetic import SyntheticSource
        from vo.normalize import normalize_cameras

        self.image_size = image_size
        source = source or SyntheticSource(image_size)
        rng = np.random.default_rng(seed)
        Ts = []
        while len(Ts) < windows:
            w = source.sample(rng, frames)
            try:
                Ts.append(normalize_cameras(w.T_world_from_cam, normalization)[0])
            except Exception as e:  # noqa: BLE001 - a window that cannot be normalised is skipped, as in training
                log.debug("slot mean: skipping %s (%s)", w.name, e)
        T = np.stack(Ts)  # (W, F, 4, 4)
        self.T_slot = se3_from_Rt(nearest_rotation(T[..., :3, :3].sum(axis=0)), T[..., :3, 3].mean(axis=0))  # (F, 4, 4)
        self.T_slot[..., :3, 3] += 1e-3 * np.arange(frames)[:, None] * np.array([0.0, 0.0, 1.0])  # alignable

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        B, N = batch["images"].shape[:2]
        return {METHOD_SLOT_MEAN: np.broadcast_to(self.T_slot[:N], (B, N, 4, 4)).copy()}


class OpenCVPredictor:
    """The project's classical window estimator (:class:`vo.frontend.opencv.OpenCVWindowEstimator`, SIFT) on
    the same sets, at ``image_size`` (larger than the network's input: features need the pixels; evaluation
    scenes are held at twice the network's input size)."""

    methods = (METHOD_OPENCV,)

    def __init__(self, image_size: int = 256):
        self.image_size = image_size

    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        from vo.frames import CameraIntrinsics, Frame
        from vo.frontend.opencv import FeatureKind, OpenCVWindowEstimator

        images = (batch["images"].numpy().transpose(0, 1, 3, 4, 2) * 255 + 0.5).astype(np.uint8)  # (B, N, S, S, 3)
        K = batch["K"].double().numpy()
        B, N = images.shape[:2]
        out = np.empty((B, N, 4, 4))
        for b in range(B):
            est = OpenCVWindowEstimator(window_size=N, features=FeatureKind.SIFT)
            frames = [Frame(i, float(i), images[b, i], CameraIntrinsics(K[b, i, 0, 0], K[b, i, 1, 1], K[b, i, 0, 2],
                                                                         K[b, i, 1, 2], self.image_size,
                                                                         self.image_size))
                      for i in range(N)]
            T = np.asarray(est.estimate(frames).T_win_from_cam, dtype=np.float64)
            out[b] = T if np.isfinite(T).all() else np.tile(np.eye(4), (N, 1, 1))
        return {METHOD_OPENCV: out}


class ModelPredictor:
    """A network as a predictor: ``ours`` from its pose head (when it has one), ``classical`` from its rays.

    ``names`` renames the methods (the baseline: ``{"classical": "ray_regression*"}``, without ``ours``).
    The last batch's rays ``(B, N, P, 6)`` are kept in :attr:`last_rays` for recordings.
    """

    def __init__(self, model, device: str | torch.device = "cpu", names: dict[str, str] | None = None):
        self.model = model.eval().to(device)
        self.device = torch.device(device)
        self.image_size = int(model.cfg.image_size)
        # A head that starts from the match geometry solves it on the frames at their own aspect, as `vo run`
        # does (padding a wide frame to the square leaves the matching a band of it).
        self.native_pixels = self.image_size ** 2 if model.uses_match_geometry else 0
        self.grid_size = int(model.cfg.grid_size)
        default = {METHOD_OURS: METHOD_OURS, METHOD_CLASSICAL: METHOD_CLASSICAL}
        self.names = default if names is None else names
        if model.pose_head is None:
            self.names = {k: v for k, v in self.names.items() if k != METHOD_OURS}
        self.methods = tuple(self.names.values())
        self.last_rays: np.ndarray | None = None
        self.forward_s = 0.0

    @torch.no_grad()
    def __call__(self, batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        images = batch["images"].to(self.device)
        K = batch["K"].to(self.device)
        t0 = time.perf_counter()
        geometry = None
        if "native_images" in batch:
            geometry = self.model.solve_geometry(
                batch["native_images"].to(self.device), batch["native_K"].to(self.device),
                finer=lambda level: tuple(x.to(self.device) for x in batch["finer"](level)))
        out = self.model(images, K, render_rays=0, geometry=geometry)
        preds: dict[str, np.ndarray] = {}
        if METHOD_OURS in self.names:
            preds[self.names[METHOD_OURS]] = orthonormalised_pose(out.T_world_from_cam.double().cpu().numpy())
        if METHOD_CLASSICAL in self.names:
            preds[self.names[METHOD_CLASSICAL]] = self.model.classical_poses(out, K).cpu().numpy()
        self.forward_s += time.perf_counter() - t0
        self.last_rays = out.rays.double().cpu().numpy()
        return preds


def orderings(scene_name: str, num_frames: int, count: int, seed: int = 0) -> list[np.ndarray]:
    """``count`` seeded random orderings (permutations of ``num_frames`` frame indices) of one scene."""
    key = zlib.crc32(scene_name.encode())
    return [np.random.default_rng([seed, key, k]).permutation(num_frames) for k in range(count)]


def prepare_frames(window, size: int, crop: CropMode) -> tuple[np.ndarray, np.ndarray]:
    """Model inputs of a window's frames without augmentation: ``(images (F, 3, S, S) float32, K (F, 3, 3))``.

    Full images are padded to a square with :func:`vo.preprocess.prepare_image` (the same pixels and K as the
    training crop without jitter); bbox crops enlarge the object's box by 1.15 (RayDiffusion's evaluation).
    """
    from vo.preprocess import PreprocessMode, prepare_image

    F = len(window)
    images = np.empty((F, 3, size, size), dtype=np.float32)
    Ks = np.empty((F, 3, 3), dtype=np.float64)
    for i, image in enumerate(window.images):
        if CropMode(crop) is CropMode.PAD:
            img, K = prepare_image(image, window.K[i], size, PreprocessMode.PAD)
        else:
            if window.bboxes is None:
                raise ValueError(f"bbox crops need object boxes, which {window.name} lacks")
            H, W = image.shape[:2]
            cx, cy, side = square_window(W, H, window.bboxes[i])
            img, K = crop_square(image, window.K[i], (cx, cy, side * BBOX_EVAL_JITTER.scale[0]), size)
        images[i] = img.transpose(2, 0, 1).astype(np.float32) / 255.0
        Ks[i] = K
    return images, Ks


def prepare_native_frames(window, pixels: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The window's full frames at their own aspect, about ``pixels`` pixels each
    (:func:`vo.preprocess.prepare_native`): ``(images (F, 3, h, w) float32, K (F, 3, 3))``, or None when the
    frames do not share one size."""
    from vo.preprocess import prepare_native

    if len({im.shape for im in window.images}) != 1:
        return None
    frames = [prepare_native(image, window.K[i], pixels) for i, image in enumerate(window.images)]
    images = np.stack([im.transpose(2, 0, 1) for im, _ in frames]).astype(np.float32) / 255.0
    return images, np.stack([K for _, K in frames])


def predictor_batch(p: Predictor, window, rows: np.ndarray, T_gt: np.ndarray, crop: CropMode,
                    prepared: dict) -> dict:
    """Predictor ``p``'s batch of the sets ``rows`` (B, N) of ``window``'s frames (see :class:`Predictor`);
    ``prepared`` caches each input size's frames across predictors and N."""
    if p.image_size not in prepared:
        prepared[p.image_size] = prepare_frames(window, p.image_size, crop)
    images, Ks = prepared[p.image_size]
    batch = {"images": torch.from_numpy(images[rows]), "K": torch.from_numpy(Ks[rows].astype(np.float32)),
             "T_world_from_cam": torch.from_numpy(T_gt)}
    pixels = getattr(p, "native_pixels", 0)
    if pixels and CropMode(crop) is CropMode.PAD:
        key = ("native", pixels)
        if key not in prepared:
            prepared[key] = prepare_native_frames(window, pixels)
        if prepared[key] is not None:
            native, K_native = prepared[key]
            batch["native_images"] = torch.from_numpy(native[rows])
            batch["native_K"] = torch.from_numpy(K_native[rows].astype(np.float32))

            def finer(level: int) -> tuple[torch.Tensor, torch.Tensor]:
                """The sets' frames ``level`` octaves finer, prepared once per window when a solve asks."""
                key = ("native", FINER_PIXELS ** level * pixels)
                if key not in prepared:
                    prepared[key] = prepare_native_frames(window, FINER_PIXELS ** level * pixels)
                fine, K_fine = prepared[key]
                return torch.from_numpy(fine[rows]), torch.from_numpy(K_fine[rows].astype(np.float32))

            batch["finer"] = finer
    return batch


# --------------------------------------------------------------------------------------------- accumulation


@dataclass
class _Counts:
    rot_hits: int = 0
    rot_total: int = 0
    centre_hits: int = 0
    centre_total: int = 0


@dataclass
class EvalResult:
    """Accuracies per method, metric and N; see the module docstring."""

    methods: tuple[str, ...]
    num_frames: tuple[int, ...]
    per_category: dict[str, dict[str, dict[str, dict[int, float]]]]  # category → method → metric → N → value
    num_sets: dict[str, dict[int, int]]  # category → N → sets
    groups: dict[str, str] = field(default_factory=dict)  # category → group (CO3D: seen / unseen)
    windows: int = 0
    seconds: float = 0.0
    description: dict[str, Any] = field(default_factory=dict)

    def _average(self, categories: Sequence[str]) -> dict[str, dict[str, dict[int, float]]]:
        out: dict[str, dict[str, dict[int, float]]] = {}
        for m in self.methods:
            out[m] = {}
            for metric in (ROTATION_METRIC, CENTRE_METRIC):
                out[m][metric] = {}
                for n in self.num_frames:
                    per = [self.per_category[c][m][metric] for c in categories]
                    vals = [v[n] for v in per if n in v]
                    out[m][metric][n] = float(np.mean(vals)) if vals else float("nan")
            out[m][NUM_SETS] = {n: sum(self.num_sets[c].get(n, 0) for c in categories) for n in self.num_frames}
        return out

    @property
    def table(self) -> dict[str, dict[str, dict[int, float]]]:
        """``{method: {metric: {N: value}}}`` averaged over all categories (unweighted)."""
        return self._average(sorted(self.per_category))

    def group_names(self) -> list[str]:
        present = {self.groups.get(c) for c in self.per_category} - {None}
        return [g for g in ("seen", "unseen") if g in present] + sorted(present - {"seen", "unseen"})

    def group_table(self, group: str) -> dict[str, dict[str, dict[int, float]]]:
        return self._average(sorted(c for c in self.per_category if self.groups.get(c) == group))

    def to_json(self) -> dict[str, dict[str, dict[str, float | int | None]]]:
        """``{method: {metric: {"N": value}}}``; group metrics as ``"rotation@15:seen"`` etc.; NaN → null."""

        def conv(d):
            return {str(n): (None if isinstance(v, float) and np.isnan(v) else v) for n, v in d.items()}

        out = {m: {k: conv(v) for k, v in metrics.items()} for m, metrics in self.table.items()}
        for g in self.group_names():
            for m, metrics in self.group_table(g).items():
                for k, v in metrics.items():
                    out[m][f"{k}:{g}"] = conv(v)
        return out

    def to_markdown(self) -> str:
        """The paper's Tables 1–2 layout: one table per metric, rows = methods, columns = N, in percent."""
        groups = self.group_names()
        blocks = [(g, self.group_table(g)) for g in groups] if groups else [(None, self.table)]
        header = "| Number of images | " + " | ".join(str(n) for n in self.num_frames) + " |"
        rule = "|---|" + "---:|" * len(self.num_frames)
        lines: list[str] = []
        for metric, title in ((ROTATION_METRIC, "Camera rotation accuracy (@ 15°), %"),
                              (CENTRE_METRIC, "Camera centre accuracy (@ 0.1), %")):
            lines += [f"**{title}**", "", header, rule]
            for group, table in blocks:
                if group is not None:
                    lines.append(f"| *{group.capitalize()} categories* |" + " |" * len(self.num_frames))
                for m in self.methods:
                    vals = table[m][metric]
                    cells = " | ".join("–" if np.isnan(vals[n]) else f"{100 * vals[n]:.1f}"
                                       for n in self.num_frames)
                    lines.append(f"| {METHOD_LABELS.get(m, m)} | {cells} |")
            lines.append("")
        sets = self.table[self.methods[0]][NUM_SETS] if self.methods else {}
        cats = len(self.per_category)
        lines.append(f"Sets per N: {', '.join(f'{n}: {sets.get(n, 0)}' for n in self.num_frames)} "
                     f"({cats} categor{'y' if cats == 1 else 'ies'}, averaged with equal weight).")
        return "\n".join(lines) + "\n"


def _rays_in_world(rays: np.ndarray, S) -> np.ndarray:
    """Plücker rays ``(..., 6)`` mapped by a similarity: d' = R d, p' = s R p + t for p = d × m, m' = p' × d'."""
    d = rays[..., :3] / np.linalg.norm(rays[..., :3], axis=-1, keepdims=True)
    p = np.cross(d, rays[..., 3:])
    d2 = d @ S.R.T
    p2 = S.apply_to_points(p)
    return np.concatenate([d2, np.cross(p2, d2)], axis=-1)


def evaluate(scenes: Sequence, predictors: Sequence[Predictor], options: EvalOptions | None = None, *,
             groups: dict[str, str] | None = None, recorder=None, progress: bool = False,
             description: dict | None = None) -> EvalResult:
    """Run the protocol over ``scenes`` (see :mod:`models.data.scenes`) for every method of ``predictors``."""
    options = options or EvalOptions()
    methods = tuple(m for p in predictors for m in p.methods)
    if len(set(methods)) != len(methods):
        raise ValueError(f"predictors give duplicate method names: {methods}")
    counts: dict[tuple[str, str, int], _Counts] = defaultdict(_Counts)
    num_sets: dict[str, dict[int, int]] = defaultdict(lambda: defaultdict(int))
    n_max = max(options.num_frames)
    windows = 0
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(scenes), desc="eval", unit="scene", dynamic_ncols=True)
    for k, scene in enumerate(scenes):
        M = scene.num_frames
        T_all = np.asarray(scene.T_world_from_cam, dtype=np.float64)
        check_pose(T_all, f"ground truth of {scene.name}")
        scale = scene_scale(T_all[:, :3, 3])
        orders = orderings(scene.name, M, options.orderings, options.seed)
        needed = np.unique(np.concatenate([o[: min(n_max, M)] for o in orders]))
        window = scene.window(needed)
        pos = {int(i): j for j, i in enumerate(needed)}
        prepared: dict = {}
        for n in options.num_frames:
            if n > M:
                log.debug("%s has %d frames: skipping N = %d", scene.name, M, n)
                continue
            rows = np.array([[pos[int(i)] for i in o[:n]] for o in orders])  # (B, N) into `needed`
            T_gt = window.T_world_from_cam[rows]  # (B, N, 4, 4)
            preds: dict[str, np.ndarray] = {}
            for p in predictors:
                preds.update(p(predictor_batch(p, window, rows, T_gt, options.crop, prepared)))
            windows += len(rows)
            num_sets[scene.category][n] += len(rows)
            for m in methods:
                T_pred = np.asarray(preds[m], dtype=np.float64)
                c = counts[(m, scene.category, n)]
                for b in range(len(rows)):
                    rot = relative_rotation_errors_deg(T_pred[b, :, :3, :3], T_gt[b, :, :3, :3])
                    cen = camera_centre_errors(T_pred[b, :, :3, 3], T_gt[b, :, :3, 3], scale)
                    c.rot_hits += int((rot < options.rotation_threshold_deg).sum())
                    c.rot_total += rot.size
                    c.centre_hits += int((cen < options.centre_threshold).sum())
                    c.centre_total += cen.size
            if recorder is not None and n == min(n_max, M):
                _record_set(recorder, k, scene, window, rows[0], T_gt[0], preds, predictors, prepared)
        release = getattr(scene, "release", None)
        if release is not None:  # scenes rendered or read on demand drop their images
            release()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    per_category: dict[str, dict[str, dict[str, dict[int, float]]]] = {}
    for cat in sorted(num_sets):
        per_category[cat] = {}
        for m in methods:
            per_category[cat][m] = {ROTATION_METRIC: {}, CENTRE_METRIC: {}}
            for n in options.num_frames:
                c = counts.get((m, cat, n))
                if c is None or c.rot_total == 0:
                    continue
                per_category[cat][m][ROTATION_METRIC][n] = c.rot_hits / c.rot_total
                per_category[cat][m][CENTRE_METRIC][n] = c.centre_hits / c.centre_total
    return EvalResult(methods, tuple(options.num_frames), per_category, {c: dict(v) for c, v in num_sets.items()},
                      dict(groups or {}), windows, time.perf_counter() - t0, dict(description or {}))


def _record_set(recorder, k: int, scene, window, row: np.ndarray, T_gt: np.ndarray, preds: dict[str, np.ndarray],
                predictors, prepared) -> None:
    """Input images, predicted cameras aligned to the GT (Sim(3) of the centres) and the ray field of one set."""
    recorder.set_index("set", k)
    recorder.log_text(f"set {k}: {scene.category}/{scene.name}, {len(row)} frames")
    p0 = predictors[0]
    images, Ks = prepared[p0.image_size]
    imgs = [(images[i].transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8) for i in row]
    for m, T in preds.items():
        S = umeyama_alignment(T[0, :, :3, 3], T_gt[:, :3, 3], with_scale=True)
        T_aligned = S.apply_to_poses(T[0])
        recorder.log_cameras_set(f"world/{m.replace('*', '_star')}", T_aligned, T_gt, Ks[row], imgs)
        rays = getattr(p0, "last_rays", None)
        if m == p0.methods[0] and rays is not None:
            recorder.log_rays(T_aligned, _rays_in_world(rays[0], S), p0.grid_size)


# --------------------------------------------------------------------------------------------- checkpoints


def _load(path: Path, device: str, what: str):
    from models.checkpoint import load_model

    if not Path(path).is_file():
        raise CheckpointError(f"{path}: {what} checkpoint not found (train one with `vo train`, or pass "
                              f"--checkpoint PATH)")
    return load_model(path, device=device)


def build_predictors(checkpoint: str | Path | None, baseline_checkpoint: str | Path | None, no_motion: bool,
                     device: str, *, slot_mean: bool = False, opencv: bool = False
                     ) -> tuple[list[Predictor], dict[str, Any], Any]:
    """The method rows of an evaluation: ``(predictors, description, the main model)``; the reference rows a
    learned model must beat are ``no_motion`` (all cameras equal), ``slot_mean`` (the training data's mean pose
    per slot) and ``opencv`` (the classical window estimator on the same sets)."""
    from models.estimator import DEFAULT_CHECKPOINT

    ckpt = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    model, meta = _load(ckpt, device, "model")
    predictors: list[Predictor] = [ModelPredictor(model, device)]
    description: dict[str, Any] = {"checkpoint": str(ckpt), "step": meta.get("step"),
                                   "preset": meta.get("preset")}
    if baseline_checkpoint is not None:
        base, base_meta = _load(Path(baseline_checkpoint), device, "baseline")
        predictors.append(ModelPredictor(base, device, names={METHOD_CLASSICAL: METHOD_BASELINE}))
        description["baseline_checkpoint"] = str(baseline_checkpoint)
        description["baseline_step"] = base_meta.get("step")
    if no_motion:
        predictors.append(NoMotionPredictor(model.cfg.image_size))
    if slot_mean:
        predictors.append(SlotMeanPredictor(model.cfg.image_size, model.cfg.normalization))
    if opencv:
        predictors.append(OpenCVPredictor(2 * model.cfg.image_size))
    return predictors, description, model


def evaluate_checkpoint(source: str, checkpoint: str | Path | None = None, *,
                        baseline_checkpoint: str | Path | None = None, options: EvalOptions | None = None,
                        data_options=None, device: str | None = None, record: str | Path | None = None,
                        progress: bool = False, synthetic_frames: int = 16,
                        no_motion: bool = False, slot_mean: bool = False, opencv: bool = False) -> EvalResult:
    """Evaluate ``checkpoint`` (default: the shipped ``models/weights/small.pt``) on ``source``
    (``synthetic:SEED0-SEED1`` | ``synthetic-walk:SEED0-SEED1`` | ``co3d:ROOT`` | ``nerf:PATH`` | ``seq:PATH``),
    with ``ray_regression*`` from ``baseline_checkpoint`` when given and the reference rows of
    :func:`build_predictors`."""
    from models.data import DataOptions, load_eval_scenes

    options = options or EvalOptions()
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    predictors, description, model = build_predictors(checkpoint, baseline_checkpoint, no_motion, device,
                                                      slot_mean=slot_mean, opencv=opencv)
    data_options = data_options or DataOptions(crop=options.crop)
    scenes = load_eval_scenes(source, model.cfg.image_size, options=data_options,
                              min_frames=max(options.num_frames), synthetic_frames=synthetic_frames)
    description["data"] = scenes.description
    recorder = None
    if record is not None:
        from vo.export.recording import Recorder

        recorder = Recorder(record, application_id="vo-eval", recording_name=str(source))
    try:
        result = evaluate(scenes.scenes, predictors, options, groups=scenes.groups, recorder=recorder,
                          progress=progress, description=description)
    finally:
        if recorder is not None:
            recorder.close()
    forward = sum(getattr(p, "forward_s", 0.0) for p in predictors)
    result.description["network_s"] = forward
    return result


def write_outputs(result: EvalResult, json_path: Path | None = None, markdown_path: Path | None = None) -> None:
    """Save the JSON and/or Markdown tables (parent folders created)."""
    for path, text in ((json_path, lambda: json.dumps(result.to_json(), indent=2) + "\n"),
                       (markdown_path, result.to_markdown)):
        if path is None:
            continue
        try:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(text())
        except OSError as e:
            raise OutputError(f"{path}: cannot write ({e.strerror or e})") from e
