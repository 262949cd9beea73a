"""The training stream: endless, deterministic batches of windows from a mix of sources.

Determinism: batch ``b`` of rank ``r`` is a pure function of ``(seed, r, b)``: its number of frames N is drawn
from ``default_rng([seed, r, b])`` and its i-th sample from ``default_rng([seed, r, b, i])`` (source choice,
window, crop jitter, and any redraw after a degenerate window). DataLoader workers split the batch indices
round-robin (worker w of W yields b = start + w, start + w + W, …), the order in which the DataLoader collects
them, so the stream is the same for any number of workers, different on every rank, and resuming a run at step
``k`` means starting the stream at batch ``k`` — no generator state to save.

One N ∈ {2…8} per batch (RayDiffusion): every window has ``frames_per_window`` (8) frames, is normalised with
all of them, and is truncated to the batch's N by :func:`models.data.windows.collate`.
"""

from __future__ import annotations

import logging
import signal
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from models.data.scenes import WindowSource
from models.data.windows import SampleSpec, collate, prepare_window
from vo.errors import ConfigError, DegenerateGeometryError

log = logging.getLogger(__name__)

__all__ = ["WindowBatches", "make_loader"]


class WindowBatches(IterableDataset):
    """Batches ``images`` (B, N, 3, S, S), ``K`` (B, N, 3, 3), ``T_world_from_cam`` (B, N, 4, 4), ``rays``
    (B, N, P, 6): see :func:`models.data.windows.collate`.

    ``weights`` mixes the sources (default equal). ``num_frames`` is the inclusive range of N. A window whose
    cameras cannot be normalised (:class:`DegenerateGeometryError`) is redrawn, at most ``max_redraws`` times
    per sample; redraws are counted in :attr:`redraws` and logged.
    """

    def __init__(self, sources: Sequence[WindowSource], spec: SampleSpec, batch_size: int, *, seed: int = 0,
                 rank: int = 0, start_batch: int = 0, frames_per_window: int = 8,
                 num_frames: tuple[int, int] = (2, 8), weights: Sequence[float] | None = None,
                 max_redraws: int = 20):
        super().__init__()
        if not sources:
            raise ConfigError("no training data source")
        lo, hi = num_frames
        if not 1 <= lo <= hi <= frames_per_window:
            raise ConfigError(f"num_frames {num_frames} must lie within [1, {frames_per_window}] "
                              "(frames_per_window)")
        if batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
        w = np.ones(len(sources)) if weights is None else np.asarray(weights, dtype=np.float64)
        if w.shape != (len(sources),) or (w < 0).any() or w.sum() <= 0:
            raise ConfigError(f"weights must be {len(sources)} non-negative numbers, not all 0, got {weights}")
        self.sources = list(sources)
        self.weights = w / w.sum()
        self.spec = spec
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.rank = int(rank)
        self.start_batch = int(start_batch)
        self.frames_per_window = int(frames_per_window)
        self.num_frames = (int(lo), int(hi))
        self.max_redraws = int(max_redraws)
        self.redraws = 0

    def num_frames_of(self, index: int) -> int:
        """The N of batch ``index``."""
        lo, hi = self.num_frames
        return int(np.random.default_rng([self.seed, self.rank, index]).integers(lo, hi + 1))

    def sample(self, index: int, i: int) -> dict[str, np.ndarray]:
        """Sample ``i`` of batch ``index``, all its frames (numpy, see :func:`prepare_window`)."""
        rng = np.random.default_rng([self.seed, self.rank, index, i])
        last: Exception | None = None
        for _ in range(self.max_redraws + 1):
            source = self.sources[int(rng.choice(len(self.sources), p=self.weights))]
            window = source.sample(rng, self.frames_per_window)
            try:
                return prepare_window(window, self.spec, rng)
            except DegenerateGeometryError as e:
                self.redraws += 1
                last = e
                log.debug("redrawing window %s of %s: %s", window.name, source.name, e)
        raise DegenerateGeometryError(f"{self.max_redraws + 1} windows in a row could not be normalised "
                                      f"({self.spec.normalization} normalisation): {last}")

    def batch(self, index: int) -> dict[str, torch.Tensor]:
        """Batch ``index`` of this rank's stream."""
        n = self.num_frames_of(index)
        return collate([self.sample(index, i) for i in range(self.batch_size)], n)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        index = self.start_batch + worker
        while True:
            yield self.batch(index)
            index += workers

    def describe(self) -> dict:
        return {"sources": [s.describe() for s in self.sources], "weights": self.weights.tolist(),
                "sample": self.spec.to_dict(), "batch_size": self.batch_size, "seed": self.seed,
                "frames_per_window": self.frames_per_window, "num_frames": list(self.num_frames)}


def _worker_init(worker_id: int) -> None:
    # Ctrl-C reaches the whole process group: the main process stops the run, the workers carry on until then.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    # Workers draw from their own generators; the global ones are seeded per worker for any library code.
    np.random.seed(torch.initial_seed() % 2**32)


def make_loader(stream: WindowBatches, workers: int = 0, pin_memory: bool = False) -> DataLoader:
    """A DataLoader over ``stream`` (already batched). Its own generator keeps the global torch RNG untouched."""
    return DataLoader(stream, batch_size=None, num_workers=workers, pin_memory=pin_memory,
                      worker_init_fn=_worker_init if workers else None,
                      generator=torch.Generator().manual_seed(stream.seed),
                      prefetch_factor=2 if workers else None, persistent_workers=False)
