"""Scenes with ground-truth cameras, and the sources that draw training windows from them.

A *scene* is anything with ``name``, ``category``, ``num_frames``, ``T_world_from_cam`` ``(M, 4, 4)`` (all its
ground-truth poses) and ``window(indices) -> Window``: a CO3D sequence (:mod:`models.data.co3d`, images read on
demand) or a :class:`FrameSet` (frames held in memory: a NeRF ``transforms.json`` set, any sequence that
:func:`vo.readers.open_sequence` reads, a rendered synthetic sequence).

A :class:`SceneSource` draws windows from a list of scenes: a scene uniformly, then its frames either as a
random subset (:attr:`FrameSampling.RANDOM`, RayDiffusion's CO3D sampling, object-centric sets) or as
consecutive frames at a random stride (:attr:`FrameSampling.CONTIGUOUS`, VO-like sequences).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from models.data.windows import Window
from vo.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["FrameSampling", "FrameSet", "Scene", "SceneSource", "WindowSource", "load_frame_set",
           "resize_max_side"]


class Scene(Protocol):
    name: str
    category: str

    @property
    def num_frames(self) -> int: ...

    @property
    def T_world_from_cam(self) -> np.ndarray: ...

    def window(self, indices: Sequence[int]) -> Window: ...


class WindowSource(Protocol):
    """Anything that draws a random window of ``num_frames`` frames from a generator, deterministically."""

    name: str

    def sample(self, rng: np.random.Generator, num_frames: int) -> Window: ...

    def describe(self) -> dict: ...


class FrameSampling(StrEnum):
    RANDOM = "random"  # any num_frames distinct frames, in random order (object-centric sets)
    CONTIGUOUS = "contiguous"  # consecutive frames at a random stride, in order (VO sequences)


def resize_max_side(image: np.ndarray, K: np.ndarray, max_side: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Downscale ``image`` so its longer side is at most ``max_side`` (area averaging); ``K`` updated exactly."""
    H, W = image.shape[:2]
    if max_side is None or max(H, W) <= max_side:
        return image, np.asarray(K, dtype=np.float64)
    s = max_side / max(H, W)
    w, h = max(1, round(W * s)), max(1, round(H * s))
    out = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    sx, sy = w / W, h / H  # per axis: cv2.resize maps edges to edges
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = sx * (K2[0, 2] + 0.5) - 0.5
    K2[1, 2] = sy * (K2[1, 2] + 0.5) - 0.5
    return out, K2


@dataclass
class FrameSet:
    """A scene held in memory: ``images`` M × ``(H, W, 3)`` uint8, ``K`` ``(M, 3, 3)``, poses ``(M, 4, 4)``.

    ``augment`` is passed on to the windows (crop jitter on or off).
    """

    name: str
    category: str
    images: list[np.ndarray]
    K: np.ndarray
    T_world_from_cam: np.ndarray
    source: Path | None = None
    augment: bool = True
    frame_ids: list[int] = field(default_factory=list)  # the source's frame indices, for reports

    def __post_init__(self):
        M = len(self.images)
        self.K = np.broadcast_to(np.asarray(self.K, dtype=np.float64), (M, 3, 3)).copy()
        self.T_world_from_cam = np.asarray(self.T_world_from_cam, dtype=np.float64)
        if self.T_world_from_cam.shape != (M, 4, 4):
            raise ValueError(f"T_world_from_cam must be ({M}, 4, 4), got {self.T_world_from_cam.shape}")
        if not self.frame_ids:
            self.frame_ids = list(range(M))

    @property
    def num_frames(self) -> int:
        return len(self.images)

    def window(self, indices: Sequence[int]) -> Window:
        idx = [int(i) for i in indices]
        return Window([self.images[i] for i in idx], self.K[idx], self.T_world_from_cam[idx], None,
                      name=self.name, category=self.category, augment=self.augment)


def load_frame_set(path: str | Path, format: str | None = None, *, category: str | None = None,
                   max_side: int | None = None, min_frames: int = 2) -> FrameSet:
    """Read a whole sequence with ground truth through :func:`vo.readers.open_sequence` (undistorted frames).

    Images are downscaled to ``max_side`` on load (K updated exactly). Frames without a ground-truth pose are
    left out (logged); fewer than ``min_frames`` posed frames is an :class:`InputError` naming the source.
    """
    from vo.readers import open_sequence

    reader = open_sequence(path, format, undistort=True)
    images, Ks, poses, ids = [], [], [], []
    skipped = 0
    for frame in reader:
        if frame.T_world_from_cam is None:
            skipped += 1
            continue
        image, K = resize_max_side(frame.image, frame.intrinsics.K, max_side)
        images.append(image)
        Ks.append(K)
        poses.append(frame.T_world_from_cam)
        ids.append(int(frame.index))
    if skipped:
        log.warning("%s: %d of %d frames have no ground-truth pose and are left out", reader.source, skipped,
                    skipped + len(images))
    if len(images) < min_frames:
        raise InputError(f"only {len(images)} frames with a ground-truth pose; at least {min_frames} are needed",
                         reader.source)
    return FrameSet(reader.name, category or reader.name, images, np.stack(Ks), np.stack(poses),
                    source=Path(reader.source), frame_ids=ids)


@dataclass
class SceneSource:
    """Windows drawn from ``scenes``: a scene uniformly at random, then frames by ``sampling``.

    ``max_stride`` bounds the stride of contiguous windows (it is also limited by the scene's length).
    Scenes with fewer frames than a window needs are never drawn; none long enough is an :class:`InputError`.
    """

    scenes: list
    sampling: FrameSampling = FrameSampling.RANDOM
    name: str = "scenes"
    max_stride: int = 4

    def __post_init__(self):
        self.sampling = FrameSampling(self.sampling)
        if not self.scenes:
            raise InputError(f"{self.name}: no scene to sample from")
        if self.max_stride < 1:
            raise ValueError(f"max_stride must be >= 1, got {self.max_stride}")

    def _eligible(self, num_frames: int) -> list:
        ok = [s for s in self.scenes if s.num_frames >= num_frames]
        if not ok:
            longest = max(s.num_frames for s in self.scenes)
            raise InputError(f"{self.name}: no scene has {num_frames} frames (the longest has {longest})")
        return ok

    def sample(self, rng: np.random.Generator, num_frames: int) -> Window:
        scenes = self._eligible(num_frames)
        scene = scenes[int(rng.integers(len(scenes)))]
        M = scene.num_frames
        if self.sampling is FrameSampling.RANDOM:
            idx = rng.choice(M, size=num_frames, replace=False)
        else:
            top = max(1, min(self.max_stride, (M - 1) // max(num_frames - 1, 1)))
            stride = int(rng.integers(1, top + 1))
            start = int(rng.integers(0, M - (num_frames - 1) * stride))
            idx = start + stride * np.arange(num_frames)
        return scene.window(idx)

    def describe(self) -> dict:
        return {"name": self.name, "sampling": self.sampling.value, "scenes": len(self.scenes),
                "frames": int(sum(s.num_frames for s in self.scenes)), "max_stride": self.max_stride}
