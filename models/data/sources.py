"""Data specifications of the command line (``synthetic``, ``co3d:ROOT``, ``nerf:PATH``, ``seq:PATH``).

:func:`build_source` turns one into a training :class:`~models.data.scenes.WindowSource`,
:func:`load_eval_scenes` into the scenes of an evaluation (``synthetic:SEED0-SEED1`` names object scenes by an
inclusive seed range).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from models.data.co3d import Co3dFilters, category_group, load_co3d
from models.data.scenes import FrameSampling, SceneSource, WindowSource, load_frame_set
from models.data.synthetic import SyntheticSource, synthetic_scenes
from models.data.windows import CropMode
from vo.errors import ConfigError

log = logging.getLogger(__name__)

__all__ = ["DataKind", "DataOptions", "DataSpec", "EvalScenes", "build_source", "build_sources",
           "load_eval_scenes"]


class DataKind(StrEnum):
    SYNTHETIC = "synthetic"
    SYNTHETIC_WALK = "synthetic-walk"  # evaluation only: hand-held walks through rooms
    CO3D = "co3d"
    NERF = "nerf"
    SEQ = "seq"


@dataclass(frozen=True)
class DataSpec:
    """One ``--data`` value: a kind and its path (``synthetic`` takes none, or a seed range for evaluation)."""

    kind: DataKind
    arg: str | None = None

    @staticmethod
    def parse(text: str) -> DataSpec:
        kind, _, arg = str(text).partition(":")
        try:
            k = DataKind(kind.strip().lower())
        except ValueError:
            raise ConfigError(f"unknown data source {text!r}: use synthetic, synthetic-walk:SEEDS, co3d:ROOT, "
                              "nerf:PATH or seq:PATH") from None
        if k not in (DataKind.SYNTHETIC, DataKind.SYNTHETIC_WALK) and not arg:
            raise ConfigError(f"data source {text!r} needs a path: {k.value}:PATH")
        return DataSpec(k, arg or None)

    @property
    def path(self) -> Path:
        if self.arg is None:
            raise ConfigError(f"data source {self} has no path")
        return Path(self.arg).expanduser()

    def __str__(self) -> str:
        return self.kind.value if self.arg is None else f"{self.kind.value}:{self.arg}"


@dataclass(frozen=True)
class DataOptions:
    """Options of the data sources.

    ``co3d_categories``: ``"seen"`` (RayDiffusion's 41 training categories), ``"unseen"``, ``"all"``, a tuple of
    names, or ``None``: seen categories for training, all for evaluation. ``cache_max_side``: in-memory frame
    sets (nerf, seq) are downscaled to this longer side on load (``None``: twice the model's input size, enough
    for the crop jitter).
    """

    object_ratio: float = 0.5
    crop: CropMode = CropMode.PAD
    co3d_categories: str | tuple[str, ...] | None = None
    co3d_subset: str = "fewview_dev"
    co3d_filters: Co3dFilters = field(default_factory=Co3dFilters)
    max_stride: int = 4
    cache_max_side: int | None = None
    synthetic_depth: bool = False  # render depth for ground-truth correspondences (the flow loss)

    def to_dict(self) -> dict:
        cats = self.co3d_categories
        return {"object_ratio": self.object_ratio, "crop": CropMode(self.crop).value,
                "co3d_categories": cats if cats is None or isinstance(cats, str) else list(cats),
                "co3d_subset": self.co3d_subset,
                "co3d_filters": self.co3d_filters.to_dict(), "max_stride": self.max_stride,
                "cache_max_side": self.cache_max_side, "synthetic_depth": self.synthetic_depth}


def build_source(spec: DataSpec | str, image_size: int, options: DataOptions | None = None,
                 frames_per_window: int = 8) -> WindowSource:
    """The training source of ``spec`` for a model with ``image_size``² inputs."""
    spec = spec if isinstance(spec, DataSpec) else DataSpec.parse(spec)
    options = options or DataOptions()
    cache = options.cache_max_side or 2 * image_size
    if spec.kind is DataKind.SYNTHETIC_WALK:
        raise ConfigError(f"training data {spec}: synthetic-walk is an evaluation set; train on synthetic "
                          "(--object-ratio sets the share of orbits and walks)")
    if spec.kind is DataKind.SYNTHETIC:
        if spec.arg is not None:
            raise ConfigError(f"training data {spec}: synthetic windows are drawn on the fly, "
                              "without a seed range")
        return SyntheticSource(image_size, options.object_ratio, depth=options.synthetic_depth)
    if spec.kind is DataKind.CO3D:
        filters = dataclasses.replace(options.co3d_filters, min_frames=frames_per_window)
        cats = options.co3d_categories or "seen"
        ds = load_co3d(spec.path, cats, split="train", subset=options.co3d_subset,
                       filters=filters, with_masks=CropMode(options.crop) is CropMode.BBOX)
        log.warning("CO3D training set %s: %s", spec.path, ds.report.summary())
        return SceneSource(ds.sequences, FrameSampling.RANDOM, name=str(spec))
    sampling = FrameSampling.RANDOM if spec.kind is DataKind.NERF else FrameSampling.CONTIGUOUS
    fmt = "nerf" if spec.kind is DataKind.NERF else None
    frames = load_frame_set(spec.path, fmt, max_side=cache, min_frames=frames_per_window)
    return SceneSource([frames], sampling, name=str(spec), max_stride=options.max_stride)


def build_sources(specs: list[DataSpec | str], image_size: int, options: DataOptions | None = None,
                  frames_per_window: int = 8) -> list[WindowSource]:
    return [build_source(s, image_size, options, frames_per_window) for s in specs]


@dataclass
class EvalScenes:
    """Scenes of an evaluation; ``groups`` maps a category to its table block (CO3D: seen / unseen)."""

    scenes: list
    groups: dict[str, str]
    description: dict


def _seed_range(arg: str | None) -> range:
    if arg is None:
        return range(0, 10)
    lo, sep, hi = arg.partition("-")
    try:
        a, b = int(lo), int(hi) if sep else int(lo)
    except ValueError:
        raise ConfigError(f"synthetic seed range {arg!r} must be SEED0-SEED1 (inclusive), "
                          "e.g. synthetic:0-9") from None
    if b < a:
        raise ConfigError(f"synthetic seed range {arg!r} is empty (SEED1 < SEED0)")
    return range(a, b + 1)


def load_eval_scenes(spec: DataSpec | str, image_size: int, *, options: DataOptions | None = None,
                     min_frames: int = 8, synthetic_frames: int = 16) -> EvalScenes:
    """Scenes to evaluate on: the CO3D test split (all categories), a NeRF set or sequence (one scene, one
    category), or rendered synthetic object scenes (``synthetic:SEED0-SEED1``, inclusive, default 0-9)."""
    spec = spec if isinstance(spec, DataSpec) else DataSpec.parse(spec)
    options = options or DataOptions()
    cache = options.cache_max_side or 2 * image_size
    if spec.kind in (DataKind.SYNTHETIC, DataKind.SYNTHETIC_WALK):
        seeds = _seed_range(spec.arg)
        kind = "trajectory" if spec.kind is DataKind.SYNTHETIC_WALK else "object"
        scenes = synthetic_scenes(seeds, cache, synthetic_frames, kind)  # rendered finer, resized per method
        return EvalScenes(scenes, {}, {"source": str(spec), "scenes": len(scenes),
                                       "frames_per_scene": synthetic_frames})
    if spec.kind is DataKind.CO3D:
        cats = options.co3d_categories or "all"
        filters = dataclasses.replace(options.co3d_filters, min_frames=min_frames)
        ds = load_co3d(spec.path, cats, split="test", subset=options.co3d_subset, filters=filters,
                       with_masks=CropMode(options.crop) is CropMode.BBOX)
        log.warning("CO3D test set %s: %s", spec.path, ds.report.summary())
        groups = {c: category_group(c) for c in ds.categories}
        return EvalScenes(ds.sequences, groups, {"source": str(spec), **ds.describe()})
    fmt = "nerf" if spec.kind is DataKind.NERF else None
    frames = load_frame_set(spec.path, fmt, max_side=cache, min_frames=min_frames)
    return EvalScenes([frames], {}, {"source": str(spec), "scene": frames.name, "frames": frames.num_frames})
