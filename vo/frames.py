"""The frame stream every sequence reader yields, and its camera model."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels (OpenCV: pixel centres at integer coordinates) and optional distortion.

    ``distortion`` holds OpenCV coefficients (k1, k2, p1, p2[, k3, ...]) or is empty.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(abs(c) > 0 for c in self.distortion)

    @staticmethod
    def from_K(K: np.ndarray, width: int, height: int, distortion: tuple[float, ...] = ()) -> CameraIntrinsics:
        return CameraIntrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height),
                                tuple(float(c) for c in distortion))


@dataclass
class Frame:
    """One image of a sequence.

    ``image`` is ``(H, W, 3)`` uint8 RGB (grey sources are expanded to 3 channels). ``timestamp`` is in seconds
    (the frame index where the source has none). ``T_world_from_cam`` is the ground-truth pose when known.
    """

    index: int
    timestamp: float
    image: np.ndarray
    intrinsics: CameraIntrinsics
    T_world_from_cam: np.ndarray | None = None
    path: str | None = None


@dataclass
class Sequence:
    """A readable sequence: metadata plus a lazily decoded frame iterator.

    ``ground_truth`` maps frame index → ``T_world_from_cam`` (4, 4) for the frames that have one.
    """

    name: str
    intrinsics: CameraIntrinsics
    num_frames: int
    frames: Iterator[Frame] | None = None
    ground_truth: dict[int, np.ndarray] = field(default_factory=dict)
    timestamps: list[float] = field(default_factory=list)
