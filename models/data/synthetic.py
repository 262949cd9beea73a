"""Synthetic training windows (:func:`vo.synth.sample_window`), both scene families mixed by a ratio.

Each window is a fresh random scene rendered on the fly at the model's input size with a random field of view,
so no crop jitter is applied. Evaluation scenes come from :func:`synthetic_scenes` (object scenes by seed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.data.scenes import FrameSet
from models.data.windows import Window
from vo.errors import ConfigError

__all__ = ["SyntheticScene", "SyntheticSource", "synthetic_scenes"]


@dataclass
class SyntheticSource:
    """Windows of ``image_size``² views: an object orbit with probability ``object_ratio``, else a walk.

    Windows carry no order a network could learn instead of looking (the slot-mean shortcut): with ``shuffle``
    the frames come in random order, so the reference (frame 0) is a random frame and time runs either way;
    walk frames are drawn from clips of up to ``max_clip_ratio`` × the window's length with strides in
    ``stride_range`` (a few pixels between frames up to wide baselines); a ``static_ratio`` share of windows are
    copies of one view (identity target). ``depth`` renders z-depth too (for ground-truth correspondences).
    """

    image_size: int
    object_ratio: float = 0.5
    shuffle: bool = True
    static_ratio: float = 0.05
    max_clip_ratio: float = 3.0
    stride_range: tuple[int, int] = (1, 8)
    depth: bool = False
    name: str = "synthetic"

    def __post_init__(self):
        if not 0.0 <= self.object_ratio <= 1.0:
            raise ConfigError(f"object_ratio must be in [0, 1], got {self.object_ratio}")
        if not 0.0 <= self.static_ratio <= 1.0:
            raise ConfigError(f"static_ratio must be in [0, 1], got {self.static_ratio}")
        if self.max_clip_ratio < 1.0 or not 1 <= self.stride_range[0] <= self.stride_range[1]:
            raise ConfigError(f"max_clip_ratio must be >= 1 and stride_range a range of positive ints, got "
                              f"{self.max_clip_ratio}, {self.stride_range}")

    def sample(self, rng: np.random.Generator, num_frames: int) -> Window:
        from vo.synth import SceneKind, sample_window

        kind = SceneKind.OBJECT if rng.random() < self.object_ratio else SceneKind.TRAJECTORY
        static = bool(rng.random() < self.static_ratio)
        clip = int(rng.integers(num_frames, int(num_frames * self.max_clip_ratio) + 1))
        seed = int(rng.integers(2**63 - 1))
        w = sample_window(seed, kind, n_frames=num_frames, size=self.image_size, stride_range=self.stride_range,
                          clip_frames=clip, shuffle=self.shuffle, static=static, depth=self.depth)
        return Window(list(w.images), w.K, w.T_world_from_cam, None, name=f"synthetic-{kind.value}-{seed}",
                      category=f"synthetic_{kind.value}", augment=False,
                      depth=None if w.depth is None else list(w.depth))

    def describe(self) -> dict:
        return {"name": self.name, "object_ratio": self.object_ratio, "image_size": self.image_size,
                "shuffle": self.shuffle, "static_ratio": self.static_ratio, "max_clip_ratio": self.max_clip_ratio,
                "stride_range": list(self.stride_range), "depth": self.depth}


# Walk scenes for evaluation: frames at 10 Hz, so 16 frames span 1.6 s of a hand-held walk.
WALK_EVAL_FPS = 10.0


class SyntheticScene:
    """A synthetic scene rendered on first use (``num_frames`` square views) and dropped by :meth:`release`, so
    an evaluation over many seeds holds one scene's images at a time: an object orbit (``kind="object"``) or
    a hand-held walk through a room (``kind="trajectory"``, frames at :data:`WALK_EVAL_FPS`)."""

    def __init__(self, seed: int, image_size: int, num_frames: int = 16, kind: str = "object"):
        from vo.synth import SceneKind

        self.seed = int(seed)
        self.image_size = int(image_size)
        self.kind = SceneKind(kind)
        self.name = f"synthetic-{self.kind.value}-{self.seed}"
        self.category = f"synthetic_{self.kind.value}"
        self._num_frames = int(num_frames)
        self._frames: FrameSet | None = None

    def _rendered(self) -> FrameSet:
        if self._frames is None:
            from vo.synth import SceneKind, SynthConfig, generate_sequence

            fps = WALK_EVAL_FPS if self.kind is SceneKind.TRAJECTORY else 30.0
            seq = generate_sequence(SynthConfig(scene=self.kind, frames=self._num_frames, fps=fps,
                                                width=self.image_size, height=self.image_size, seed=self.seed))
            self._frames = FrameSet(self.name, self.category, list(seq.images), seq.K, seq.T_world_from_cam,
                                    augment=False)
        return self._frames

    @property
    def num_frames(self) -> int:
        return self._num_frames

    @property
    def T_world_from_cam(self) -> np.ndarray:
        return self._rendered().T_world_from_cam

    def window(self, indices) -> Window:
        return self._rendered().window(indices)

    def release(self) -> None:
        self._frames = None


def synthetic_scenes(seeds: range, image_size: int, num_frames: int = 16, kind: str = "object"
                     ) -> list[SyntheticScene]:
    """Scenes of one kind (:class:`vo.synth.SceneKind` value), one per seed, ``num_frames`` square views each."""
    return [SyntheticScene(seed, image_size, num_frames, kind) for seed in seeds]
