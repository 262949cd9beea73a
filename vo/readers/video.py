"""Video files, read with OpenCV (``cv2.VideoCapture``).

Intrinsics: the ``intrinsics`` option, else ``<video>.yaml``/``.yml``/``.json`` (same stem) or
``intrinsics.yaml``/``.json`` beside the video, else the ``fov_deg`` option (which also overrides those files). Opening scans the stream once (``grab``, no colour conversion)
for the exact frame count and each frame's ``CAP_PROP_POS_MSEC``; where the container gives no usable times,
timestamps are index / fps (or the index when the fps is unknown).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from vo.errors import InputError
from vo.readers.base import (
    OpenOptions,
    SequenceFormat,
    SequenceReader,
    find_intrinsics_file,
    load_intrinsics_file,
)
from vo.readers.exif import missing_intrinsics

log = logging.getLogger(__name__)


def _capture(path: Path) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise InputError("cannot open video (unsupported codec or damaged file)", path)
    return capture


def scan_video(path: Path) -> tuple[np.ndarray, float, tuple[int, int]]:
    """``(timestamps (N,) s, fps, (width, height))`` by reading through the stream once."""
    capture = _capture(path)
    try:
        fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        ok, first = capture.read()
        if not ok or first is None:
            raise InputError("video has no decodable frame", path)
        size = (first.shape[1], first.shape[0])
        msec = [capture.get(cv2.CAP_PROP_POS_MSEC)]
        while capture.grab():
            msec.append(capture.get(cv2.CAP_PROP_POS_MSEC))
    finally:
        capture.release()
    times = np.array(msec, dtype=np.float64) * 1e-3
    if len(times) > 1 and np.isfinite(times).all() and (np.diff(times) > 0).all():
        return times, fps, size
    log.debug("%s: no usable frame times from the container, using index / fps", path)
    n = len(times)
    return (np.arange(n) / fps if fps > 0 else np.arange(n, dtype=np.float64)), fps, size


class VideoReader(SequenceReader):
    """Frames of a video file, decoded in order; skipped frames are grabbed but not converted."""

    def __init__(self, *, fps: float, **kwargs):
        self.fps = fps
        super().__init__(**kwargs)

    def _iter_images(self, indices: np.ndarray) -> Iterator[tuple[np.ndarray, str | None]]:
        capture = _capture(self.source)
        try:
            wanted = iter(indices.tolist())
            target = next(wanted, None)
            position = 0
            while target is not None:
                if not capture.grab():
                    raise InputError(
                        f"video ended at frame {position}, before frame {target} of {self.num_source_frames}",
                        self.source,
                    )
                if position == target:
                    ok, bgr = capture.retrieve()
                    if not ok or bgr is None:
                        raise InputError(f"cannot decode frame {position}", self.source)
                    yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), f"{self.source}#{position}"
                    target = next(wanted, None)
                position += 1
        finally:
            capture.release()


def open_reader(path: Path, options: OpenOptions) -> VideoReader:
    if not path.is_file():
        raise InputError("not a file", path)
    timestamps, fps, size = scan_video(path)
    intrinsics_path = options.intrinsics
    if intrinsics_path is None and options.fov_deg is None:
        beside = [path.with_suffix(s) for s in (".yaml", ".yml", ".json")]
        intrinsics_path = next((p for p in beside if p.is_file()), None) or find_intrinsics_file(path.parent)
    if intrinsics_path is None:
        intrinsics, _ = missing_intrinsics(options, size, None, path,
                                           f"put {path.stem}.yaml or intrinsics.yaml (fx fy cx cy) beside the video")
    else:
        if not Path(intrinsics_path).is_file():
            raise InputError("intrinsics file not found", intrinsics_path)
        intrinsics = load_intrinsics_file(Path(intrinsics_path), size)
    return VideoReader(
        name=path.stem,
        fmt=SequenceFormat.VIDEO,
        source=path,
        intrinsics=intrinsics,
        timestamps=timestamps,
        ground_truth={},
        options=options,
        fps=fps,
    )
