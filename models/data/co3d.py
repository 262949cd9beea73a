"""CO3Dv2 reader: sequences, the RayDiffusion and paper filters, and the report of what they drop.

Layout (one folder per category under the dataset root; paths inside the files are relative to the root)::

    <root>/<category>/frame_annotations.jgz     gzip JSON list of frames: sequence_name, frame_number,
                                                image {path, size [H, W]}, mask {path}, viewpoint {R, T,
                                                focal_length, principal_point, intrinsics_format}
    <root>/<category>/sequence_annotations.jgz  gzip JSON list: sequence_name, viewpoint_quality_score, ...
    <root>/<category>/set_lists/set_lists_<subset>.json   {"train" | "val" | "test": [[sequence, frame, path]]}

Cameras are PyTorch3D NDC cameras (row vectors ``X_cam = X_world·R + T``); they are converted to this
project's OpenCV ``T_world_from_cam`` and pixel ``K`` by :func:`vo.conventions.opencv_from_pytorch3d`
(``ndc_norm_image_bounds`` intrinsics are first rescaled to the isotropic NDC that function takes).

Filters, applied per sequence to the frames of the chosen split, each dropping the whole sequence
(:class:`FilterReason`, checked in this order, the first that applies is reported):

* fewer frames than a window needs;
* viewpoint quality score ≤ 0.5 (RelPose++ / RayDiffusion preprocessing keeps scores above 0.5);
* any |T| component > 1e5, or det R ∉ [0.99, 1.01] (RayDiffusion);
* an NDC focal length > 10 (the paper: only part of the object in view);
* the principal axis of the camera centres' PCA > 20 (the paper: biased data). The paper does not define the
  size of the axis; here it is the standard deviation of the centres along it (√ of the largest eigenvalue of
  their covariance), in the sequence's world units.

Every dropped sequence is counted in a :class:`FilterReport` (with its name), never silently.
"""

from __future__ import annotations

import gzip
import json
import logging
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from models.data.windows import Window
from vo.conventions import opencv_from_pytorch3d
from vo.errors import InputError

log = logging.getLogger(__name__)

__all__ = [
    "Co3dDataset",
    "Co3dFilters",
    "Co3dFrame",
    "Co3dSequence",
    "FilterReason",
    "FilterReport",
    "SEEN_SPLIT",
    "UNSEEN_CATEGORIES",
    "category_group",
    "list_categories",
    "load_co3d",
    "mask_bbox",
]

# RayDiffusion's held-out categories; the other 41 CO3D categories are "seen" (trained on).
UNSEEN_CATEGORIES = ("ball", "book", "couch", "frisbee", "hotdog", "kite", "remote", "sandwich", "skateboard",
                     "suitcase")
SEEN_SPLIT = "seen"
MASK_THRESHOLD = 0.4  # RelPose++ / RayDiffusion: bbox of mask pixels above 0.4


def category_group(category: str) -> str:
    """``"unseen"`` for RayDiffusion's held-out categories, else ``"seen"``."""
    return "unseen" if category in UNSEEN_CATEGORIES else "seen"


class FilterReason(StrEnum):
    TOO_FEW_FRAMES = "too_few_frames"
    VIEWPOINT_QUALITY = "viewpoint_quality"
    TRANSLATION = "translation"  # any |T| > max_abs_translation
    ROTATION = "rotation_det"  # det R outside det_range
    NDC_FOCAL = "ndc_focal"  # focal length in NDC > max_ndc_focal
    PCA_AXIS = "pca_axis"  # principal axis of the camera centres > max_pca_axis


@dataclass(frozen=True)
class Co3dFilters:
    """Thresholds of the sequence filters; ``None`` switches a filter off."""

    min_frames: int = 8
    min_viewpoint_quality: float | None = 0.5
    max_abs_translation: float | None = 1e5
    det_range: tuple[float, float] | None = (0.99, 1.01)
    max_ndc_focal: float | None = 10.0
    max_pca_axis: float | None = 20.0

    def to_dict(self) -> dict:
        return {"min_frames": self.min_frames, "min_viewpoint_quality": self.min_viewpoint_quality,
                "max_abs_translation": self.max_abs_translation,
                "det_range": None if self.det_range is None else list(self.det_range),
                "max_ndc_focal": self.max_ndc_focal, "max_pca_axis": self.max_pca_axis}


@dataclass
class FilterReport:
    """Sequences seen, kept, and dropped per reason (``dropped[reason]`` lists ``category/sequence`` names)."""

    total: int = 0
    kept: int = 0
    dropped: dict[FilterReason, list[str]] = field(default_factory=dict)

    def drop(self, reason: FilterReason, name: str) -> None:
        self.dropped.setdefault(FilterReason(reason), []).append(name)

    def count(self, reason: FilterReason) -> int:
        return len(self.dropped.get(FilterReason(reason), []))

    @property
    def counts(self) -> dict[str, int]:
        return {r.value: self.count(r) for r in FilterReason}

    def merge(self, other: FilterReport) -> FilterReport:
        out = FilterReport(self.total + other.total, self.kept + other.kept,
                           {r: list(v) for r, v in self.dropped.items()})
        for r, names in other.dropped.items():
            out.dropped.setdefault(r, []).extend(names)
        return out

    def summary(self) -> str:
        parts = ", ".join(f"{r.value} {n}" for r, n in ((r, self.count(r)) for r in FilterReason) if n)
        return f"kept {self.kept} of {self.total} sequences" + (f" (dropped: {parts})" if parts else "")

    def to_dict(self, with_names: bool = True) -> dict:
        out = {"total": self.total, "kept": self.kept, "dropped": self.counts}
        if with_names:
            out["dropped_sequences"] = {r.value: names for r, names in self.dropped.items()}
        return out


@dataclass(frozen=True)
class Co3dFrame:
    """One annotated frame, converted: ``T_world_from_cam`` (4, 4) OpenCV, ``K`` (3, 3) pixels of the image."""

    frame_number: int
    image_path: Path
    mask_path: Path | None
    width: int
    height: int
    T_world_from_cam: np.ndarray
    K: np.ndarray


@dataclass
class Co3dSequence:
    """A kept sequence; images (and masks, for bbox crops) are read when a window asks for them."""

    name: str
    category: str
    frames: list[Co3dFrame]
    viewpoint_quality: float | None = None
    with_masks: bool = False

    @property
    def num_frames(self) -> int:
        return len(self.frames)

    @property
    def T_world_from_cam(self) -> np.ndarray:
        return np.stack([f.T_world_from_cam for f in self.frames])

    def window(self, indices: Sequence[int]) -> Window:
        from vo.readers import read_image

        frames = [self.frames[int(i)] for i in indices]
        images = []
        for f in frames:
            image = read_image(f.image_path)
            if image.shape[:2] != (f.height, f.width):
                raise InputError(f"image is {image.shape[1]}x{image.shape[0]}, the annotation says "
                                 f"{f.width}x{f.height}", f.image_path)
            images.append(image)
        bboxes = np.stack([self._bbox(f) for f in frames]) if self.with_masks else None
        return Window(images, np.stack([f.K for f in frames]), np.stack([f.T_world_from_cam for f in frames]),
                      bboxes, name=f"{self.category}/{self.name}", category=self.category)

    def _bbox(self, f: Co3dFrame) -> np.ndarray:
        import cv2

        if f.mask_path is None:
            raise InputError(f"frame {f.frame_number} of {self.category}/{self.name} has no mask for a bbox crop",
                             f.image_path)
        mask = cv2.imread(str(f.mask_path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise InputError("cannot read mask", f.mask_path)
        return mask_bbox(mask, f.width, f.height)


def mask_bbox(mask: np.ndarray, width: int | None = None, height: int | None = None) -> np.ndarray:
    """Bounding box ``(x0, y0, x1, y1)`` (edge coordinates) of mask pixels above 0.4 (uint8 masks: /255).

    An empty mask gives the whole image. A mask of another size than the image is mapped onto it.
    """
    m = np.asarray(mask)
    frac = m.astype(np.float64) / 255.0 if m.dtype == np.uint8 else m.astype(np.float64)
    H, W = m.shape[:2]
    width, height = width or W, height or H
    rows = np.flatnonzero((frac > MASK_THRESHOLD).any(axis=1))
    cols = np.flatnonzero((frac > MASK_THRESHOLD).any(axis=0))
    if rows.size == 0:
        return np.array([0.0, 0.0, float(width), float(height)])
    sx, sy = width / W, height / H
    return np.array([cols[0] * sx, rows[0] * sy, (cols[-1] + 1) * sx, (rows[-1] + 1) * sy], dtype=np.float64)


@dataclass
class Co3dDataset:
    """Kept sequences (sorted by category, then name) and the report of the dropped ones."""

    root: Path
    split: str
    subset: str
    sequences: list[Co3dSequence]
    report: FilterReport
    categories: list[str]

    def describe(self) -> dict:
        return {"root": str(self.root), "split": self.split, "subset": self.subset, "categories": self.categories,
                "sequences": len(self.sequences), "filter": self.report.to_dict(with_names=False)}


# --------------------------------------------------------------------------------------------- reading


def _read_jgz(path: Path):
    if not path.is_file():
        raise InputError("missing CO3D annotation file", path)
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except (OSError, EOFError, zlib.error, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"corrupt CO3D annotation file ({e.__class__.__name__}: {e})", path) from None


def _read_json(path: Path):
    if not path.is_file():
        raise InputError("missing CO3D set list", path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"corrupt CO3D set list ({e.__class__.__name__}: {e})", path) from None


def list_categories(root: str | Path) -> list[str]:
    """Category folders under ``root`` (those holding ``frame_annotations.jgz``), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("CO3D root is not a folder", root)
    cats = sorted(p.name for p in root.iterdir() if (p / "frame_annotations.jgz").is_file())
    if not cats:
        raise InputError("no CO3D category folder (<category>/frame_annotations.jgz) under this root", root)
    return cats


@dataclass
class _RawFrame:
    frame_number: int
    image_path: str
    mask_path: str | None
    height: int
    width: int
    R: np.ndarray  # (3, 3) PyTorch3D row-vector rotation
    T: np.ndarray  # (3,)
    focal: np.ndarray  # (2,) NDC, isotropic
    principal: np.ndarray  # (2,) NDC, isotropic


def _raw_frame(entry: dict, where: Path, k: int) -> _RawFrame:
    try:
        image = entry["image"]
        vp = entry["viewpoint"]
        height, width = (int(v) for v in image["size"])
        R = np.asarray(vp["R"], dtype=np.float64)
        T = np.asarray(vp["T"], dtype=np.float64)
        f = np.asarray(vp["focal_length"], dtype=np.float64)
        p = np.asarray(vp["principal_point"], dtype=np.float64)
        fmt = vp.get("intrinsics_format", "ndc_norm_image_bounds")
        mask = entry.get("mask") or {}
        frame = _RawFrame(int(entry["frame_number"]), str(image["path"]), mask.get("path"), height, width,
                          R, T, f, p)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"entry {k} is malformed ({e.__class__.__name__}: {e})", where) from None
    if R.shape != (3, 3) or T.shape != (3,) or f.shape != (2,) or p.shape != (2,):
        raise InputError(f"entry {k}: viewpoint R/T/focal_length/principal_point have wrong shapes", where)
    if not (np.isfinite(R).all() and np.isfinite(T).all() and np.isfinite(f).all() and np.isfinite(p).all()):
        raise InputError(f"entry {k}: viewpoint holds NaN or inf", where)
    if width < 1 or height < 1:
        raise InputError(f"entry {k}: image size {height}x{width} is not positive", where)
    if fmt == "ndc_norm_image_bounds":
        # Each axis spans [−1, 1]: rescale to the isotropic NDC (shorter side spans [−1, 1]).
        s = np.array([width, height], dtype=np.float64) / min(width, height)
        frame.focal, frame.principal = f * s, p * s
    elif fmt != "ndc_isotropic":
        raise InputError(f"entry {k}: unknown intrinsics_format {fmt!r}", where)
    return frame


def _pca_axis(R: np.ndarray, T: np.ndarray) -> float:
    """√ of the largest eigenvalue of the covariance of the camera centres ``c = −T·Rᵀ`` (row vectors)."""
    c = -np.einsum("mj,mij->mi", T, R)  # (M, 3)
    if len(c) < 2:
        return 0.0
    return float(np.sqrt(max(np.linalg.eigvalsh(np.cov(c.T, bias=True))[-1], 0.0)))


def _reason(frames: list[_RawFrame], quality: float | None, filters: Co3dFilters) -> FilterReason | None:
    if len(frames) < filters.min_frames:
        return FilterReason.TOO_FEW_FRAMES
    q_min = filters.min_viewpoint_quality
    if q_min is not None and (quality is None or not quality > q_min):
        return FilterReason.VIEWPOINT_QUALITY
    R = np.stack([f.R for f in frames])
    T = np.stack([f.T for f in frames])
    if filters.max_abs_translation is not None and (np.abs(T) > filters.max_abs_translation).any():
        return FilterReason.TRANSLATION
    if filters.det_range is not None:
        det = np.linalg.det(R)
        lo, hi = filters.det_range
        if (det < lo).any() or (det > hi).any():
            return FilterReason.ROTATION
    if filters.max_ndc_focal is not None and max(float(f.focal.max()) for f in frames) > filters.max_ndc_focal:
        return FilterReason.NDC_FOCAL
    if filters.max_pca_axis is not None and _pca_axis(R, T) > filters.max_pca_axis:
        return FilterReason.PCA_AXIS
    return None


def _convert(raw: _RawFrame, root: Path) -> Co3dFrame:
    U, _, Vt = np.linalg.svd(raw.R)  # det within 1 ± 0.01: project onto SO(3) for the rigid-pose code
    R = U @ Vt
    T_wc, K = opencv_from_pytorch3d(R, raw.T, raw.focal, raw.principal, raw.width, raw.height)
    mask = None if raw.mask_path is None else root / raw.mask_path
    return Co3dFrame(raw.frame_number, root / raw.image_path, mask, raw.width, raw.height, T_wc, K)


def _load_category(root: Path, category: str, split: str, subset: str, filters: Co3dFilters,
                   with_masks: bool) -> tuple[list[Co3dSequence], FilterReport]:
    folder = root / category
    frames_path = folder / "frame_annotations.jgz"
    seq_path = folder / "sequence_annotations.jgz"
    set_path = folder / "set_lists" / f"set_lists_{subset}.json"
    frame_data = _read_jgz(frames_path)
    seq_data = _read_jgz(seq_path)
    set_lists = _read_json(set_path)
    if not isinstance(frame_data, list):
        raise InputError("expected a JSON list of frame annotations", frames_path)
    if not isinstance(seq_data, list):
        raise InputError("expected a JSON list of sequence annotations", seq_path)
    if not isinstance(set_lists, dict) or split not in set_lists or not isinstance(set_lists[split], list):
        have = ", ".join(sorted(set_lists)) if isinstance(set_lists, dict) else "none"
        raise InputError(f"no {split!r} list in the set lists (have: {have})", set_path)

    by_key: dict[tuple[str, int], tuple[int, dict]] = {}
    for k, entry in enumerate(frame_data):
        if not isinstance(entry, dict) or "sequence_name" not in entry or "frame_number" not in entry:
            raise InputError(f"entry {k} lacks sequence_name / frame_number", frames_path)
        by_key[(str(entry["sequence_name"]), int(entry["frame_number"]))] = (k, entry)
    quality: dict[str, float | None] = {}
    for k, entry in enumerate(seq_data):
        if not isinstance(entry, dict) or "sequence_name" not in entry:
            raise InputError(f"entry {k} lacks sequence_name", seq_path)
        q = entry.get("viewpoint_quality_score")
        quality[str(entry["sequence_name"])] = None if q is None else float(q)

    per_seq: dict[str, list[_RawFrame]] = {}
    for k, item in enumerate(set_lists[split]):
        try:
            seq_name, frame_number = str(item[0]), int(item[1])
        except (TypeError, ValueError, IndexError):
            raise InputError(f"{split} entry {k} is not [sequence_name, frame_number, path]", set_path) from None
        hit = by_key.get((seq_name, frame_number))
        if hit is None:
            raise InputError(f"{split} entry {k} names frame {frame_number} of sequence {seq_name}, which "
                             f"{frames_path.name} lacks", set_path)
        per_seq.setdefault(seq_name, []).append(_raw_frame(hit[1], frames_path, hit[0]))

    report = FilterReport()
    kept = []
    for seq_name in sorted(per_seq):
        raw = sorted(per_seq[seq_name], key=lambda f: f.frame_number)
        report.total += 1
        reason = _reason(raw, quality.get(seq_name), filters)
        if reason is not None:
            report.drop(reason, f"{category}/{seq_name}")
            continue
        report.kept += 1
        kept.append(Co3dSequence(seq_name, category, [_convert(f, root) for f in raw], quality.get(seq_name),
                                 with_masks))
    return kept, report


def load_co3d(root: str | Path, categories: Sequence[str] | str | None = None, *, split: str = "train",
              subset: str = "fewview_dev", filters: Co3dFilters | None = None,
              with_masks: bool = False) -> Co3dDataset:
    """Read and filter the ``split`` of the set lists ``subset`` for ``categories``.

    ``categories``: a list of names, ``"seen"`` / ``"unseen"`` (RayDiffusion's split of the folders found),
    or ``None`` / ``"all"`` for every category folder under ``root``. ``with_masks`` makes windows carry the
    mask bounding boxes (for bbox crops). Missing or corrupt annotation files raise :class:`InputError`
    naming the file; the filters' effect is in :attr:`Co3dDataset.report` (also logged).
    """
    root = Path(root)
    found = list_categories(root)
    if categories is None or categories == "all":
        cats = found
    elif categories in ("seen", "unseen"):
        cats = [c for c in found if category_group(c) == categories]
    else:
        cats = [categories] if isinstance(categories, str) else list(categories)
        missing = [c for c in cats if c not in found]
        if missing:
            raise InputError(f"no category folder with frame_annotations.jgz for {', '.join(missing)}", root)
    if not cats:
        raise InputError(f"no {categories} category among {', '.join(found)}", root)
    filters = filters or Co3dFilters()
    sequences: list[Co3dSequence] = []
    report = FilterReport()
    for c in cats:
        seqs, rep = _load_category(root, c, split, subset, filters, with_masks)
        sequences.extend(seqs)
        report = report.merge(rep)
    log.info("CO3D %s (%s, %d categories): %s", split, subset, len(cats), report.summary())
    for reason in FilterReason:
        if report.count(reason):
            log.info("  %s: %s", reason.value, ", ".join(report.dropped[reason][:10]))
    return Co3dDataset(root, split, subset, sequences, report, cats)
