"""``frames.json`` of a run folder: the camera and the image of every trajectory line, so that exports can be
made later from the run folder alone (``vo export-poses RUN_DIR``).

The camera is the calibration of the images as they are on disk (with their distortion: the run may have
undistorted them on the fly); frame k belongs to line k of ``trajectory.tum`` / ``trajectory.kitti``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo.atomic import atomic_write_text
from vo.errors import InputError, OutputError
from vo.frames import CameraIntrinsics

FRAMES_FILE = "frames.json"


@dataclass(frozen=True)
class RunFrames:
    """What an export needs besides the poses. ``images`` (M,) absolute image paths, None for a frame with no
    image file (video, MCAP); ``frame_indices`` and ``timestamps`` (M,) as in the trajectory."""

    sequence: str
    format: str
    intrinsics: CameraIntrinsics
    frame_indices: np.ndarray
    timestamps: np.ndarray
    images: list[Path | None]


def run_frames(reader, frame_indices: np.ndarray, timestamps: np.ndarray) -> RunFrames:
    """The :class:`RunFrames` of a run of ``reader`` whose trajectory has ``frame_indices``."""
    paths = getattr(reader, "image_paths", None)
    images = [Path(paths[int(i)]).resolve() if paths is not None else None for i in frame_indices]
    fmt = reader.format.value if hasattr(reader.format, "value") else str(reader.format)
    return RunFrames(reader.name, fmt, reader.source_intrinsics, np.asarray(frame_indices, dtype=np.int64),
                     np.asarray(timestamps, dtype=np.float64), images)


def write_run_frames(out_dir: str | Path, frames: RunFrames) -> Path:
    K = frames.intrinsics
    d = {
        "sequence": frames.sequence,
        "format": frames.format,
        "camera": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height,
                   "distortion": list(K.distortion)},
        "frames": [{"index": int(i), "timestamp": float(t), "image": None if p is None else str(p)}
                   for i, t, p in zip(frames.frame_indices, frames.timestamps, frames.images, strict=True)],
    }
    return atomic_write_text(Path(out_dir) / FRAMES_FILE, json.dumps(d, indent=1) + "\n")


def read_run_frames(run_dir: str | Path) -> RunFrames:
    path = Path(run_dir) / FRAMES_FILE
    if not path.is_file():
        raise InputError(f"no {FRAMES_FILE} (not the output folder of `vo run`)", Path(run_dir))
    try:
        d = json.loads(path.read_text())
        c = d["camera"]
        K = CameraIntrinsics(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]), int(c["width"]),
                             int(c["height"]), tuple(float(v) for v in c.get("distortion") or ()))
        rows = d["frames"]
        return RunFrames(str(d["sequence"]), str(d["format"]), K,
                         np.array([int(r["index"]) for r in rows], dtype=np.int64),
                         np.array([float(r["timestamp"]) for r in rows], dtype=np.float64),
                         [None if r.get("image") is None else Path(r["image"]) for r in rows])
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise InputError(f"malformed ({e.__class__.__name__}: {e})", path) from None


def extract_frames(reader, frames: RunFrames, folder: str | Path) -> RunFrames:
    """Write the frames of ``frames`` (as the run saw them: undistorted when the reader undistorts) from
    ``reader`` to ``folder/frame_XXXXXX.png``; the same frames with those images and the frames' camera."""
    import cv2

    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{folder}: cannot create the image folder ({e.strerror or e})") from None
    wanted = {int(i): k for k, i in enumerate(frames.frame_indices)}
    images: list[Path | None] = [None] * len(wanted)
    for frame in reader:
        k = wanted.get(int(frame.index))
        if k is None:
            continue
        path = folder / f"frame_{int(frame.index):06d}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)):
            raise OutputError(f"{path}: cannot write the frame")
        images[k] = path.resolve()
    if any(p is None for p in images):
        raise InputError(f"the sequence gave {sum(p is not None for p in images)} of the run's {len(images)} "
                         "frames on a second read", reader.source)
    return RunFrames(frames.sequence, frames.format, reader.intrinsics, frames.frame_indices, frames.timestamps,
                     images)


def require_image_files(frames: RunFrames, what: str) -> list[Path]:
    """The image paths, or an InputError when the frames have no image files (video, MCAP input)."""
    if any(p is None for p in frames.images):
        raise InputError(f"{what} needs image files, but the frames of this {frames.format} input have none "
                         "(vo run --export-colmap / --export-nerfstudio writes them)")
    return list(frames.images)
