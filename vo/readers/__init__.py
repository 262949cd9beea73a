"""Sequence readers: every supported input becomes one stream of :class:`vo.frames.Frame`.

``open_sequence(path)`` detects the format from the file or folder (or takes it from ``format``) and returns a
:class:`SequenceReader`: metadata (``name``, ``format``, ``intrinsics``, ``timestamps``, ``ground_truth``) known
at once, images decoded one at a time while iterating. Formats, one module each:

========  ==========================================================================================
tum       TUM RGB-D folder: ``rgb.txt``, optional ``groundtruth.txt`` (nearest-timestamp association)
kitti     KITTI odometry folder: ``calib.txt``, ``image_0/`` | ``image_2/`` | ``image_l/``, poses, ``times.txt``
euroc     EuRoC / ASL folder: ``mav0/cam0/data.csv`` + ``sensor.yaml``, body ground truth · T_BS
folder    a folder of images (natural order) + an intrinsics yaml/json
video     a video file (OpenCV) + an intrinsics yaml/json beside it
nerf      NeRF / instant-ngp ``transforms.json`` (OpenGL camera poses, converted to OpenCV)
tsukuba   the New Tsukuba layout: ``images/`` + ``cam_traj_truth.txt``
mcap      MCAP: foxglove (protobuf / JSON) and ROS 2 images, with CameraCalibration / CameraInfo
7scenes   Microsoft 7-Scenes sequence: ``frame-XXXXXX.color.png|jpg`` + ``frame-XXXXXX.pose.txt``
colmap    a COLMAP model (``sparse/0`` or ``sparse/``, text or binary) + ``images/``; its poses are ground truth
========  ==========================================================================================

A NeRF-synthetic folder (``transforms_{train,val,test}.json``) is the ``nerf`` format with a ``split``.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from vo.errors import ConfigError, InputError, missing_reason
from vo.readers.base import (
    IMAGE_SUFFIXES,
    NerfSplit,
    OpenOptions,
    SequenceFormat,
    SequenceReader,
    decode_image,
    list_images,
    load_intrinsics_file,
    read_image,
)

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".mjpeg")

_MODULES = {
    SequenceFormat.TUM: "vo.readers.tum",
    SequenceFormat.KITTI: "vo.readers.kitti",
    SequenceFormat.EUROC: "vo.readers.euroc",
    SequenceFormat.FOLDER: "vo.readers.folder",
    SequenceFormat.VIDEO: "vo.readers.video",
    SequenceFormat.NERF: "vo.readers.nerf",
    SequenceFormat.TSUKUBA: "vo.readers.tsukuba",
    SequenceFormat.MCAP: "vo.readers.mcap_file",
    SequenceFormat.SEVEN_SCENES: "vo.readers.sevenscenes",
    SequenceFormat.COLMAP: "vo.readers.colmap",
}

__all__ = [
    "IMAGE_SUFFIXES",
    "NerfSplit",
    "VIDEO_SUFFIXES",
    "OpenOptions",
    "SequenceFormat",
    "SequenceReader",
    "decode_image",
    "detect_format",
    "load_intrinsics_file",
    "open_sequence",
    "read_image",
]


def detect_format(path: str | Path) -> SequenceFormat:
    """The format of a sequence file or folder, from its name and layout."""
    path = Path(path)
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".mcap":
            return SequenceFormat.MCAP
        if suffix in VIDEO_SUFFIXES:
            return SequenceFormat.VIDEO
        if suffix == ".json":
            return SequenceFormat.NERF
        raise InputError("unknown sequence format (expected .mcap, a video file or transforms.json)", path)
    if not path.is_dir():
        raise InputError(missing_reason(path), path)
    if (path / "transforms.json").is_file():
        return SequenceFormat.NERF
    from vo.readers.colmap import find_model
    from vo.readers.nerf import split_files
    from vo.readers.sevenscenes import is_sevenscenes

    if split_files(path):
        return SequenceFormat.NERF
    if find_model(path) is not None:
        return SequenceFormat.COLMAP
    if is_sevenscenes(path):
        return SequenceFormat.SEVEN_SCENES
    if (path / "mav0").is_dir() or (path.name == "mav0" and (path / "cam0").is_dir()):
        return SequenceFormat.EUROC
    if (path / "rgb.txt").is_file():
        return SequenceFormat.TUM
    if (path / "calib.txt").is_file():
        return SequenceFormat.KITTI
    if (path / "cam_traj_truth.txt").is_file():
        return SequenceFormat.TSUKUBA
    if list_images(path):
        return SequenceFormat.FOLDER
    seqs = sorted(p.name for p in path.iterdir() if p.is_dir() and is_sevenscenes(p))
    if seqs:
        raise InputError(f"a 7-Scenes scene: pass one of its sequences ({', '.join(seqs[:4])}"
                         f"{', …' if len(seqs) > 4 else ''})", path)
    raise InputError(
        "unknown sequence format: no images and no known layout (rgb.txt, calib.txt, mav0/, transforms.json, "
        "transforms_train.json, cam_traj_truth.txt, sparse/, frame-000000.color.png)",
        path,
    )


def open_sequence(
    path: str | Path,
    format: SequenceFormat | str | None = None,
    *,
    intrinsics: str | Path | None = None,
    topic: str | None = None,
    start: int = 0,
    end: int | None = None,
    stride: int = 1,
    undistort: bool = True,
    max_time_diff: float = 0.02,
    split: NerfSplit | str | None = None,
    fov_deg: float | None = None,
) -> SequenceReader:
    """Open a sequence for reading.

    ``format`` overrides detection. ``intrinsics`` is a yaml/json file (keys fx fy cx cy, optional width height
    distortion) that overrides the format's calibration. ``topic`` picks the MCAP image topic (EuRoC: the camera
    folder, default ``cam0``). ``start:end:stride`` selects an excerpt (source indices are kept). With
    ``undistort`` the frames are undistorted with the calibration's distortion and carry the same K without it.
    ``max_time_diff`` (s) bounds the timestamp gap when associating ground truth. ``split`` picks the split of
    a NeRF-synthetic folder (train by default). ``fov_deg`` (horizontal field of view) gives intrinsics to an
    image folder or video that has no intrinsics file.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(missing_reason(path), path)
    if format is None:
        fmt = detect_format(path)
    else:
        try:
            fmt = SequenceFormat(format)
        except ValueError:
            choices = ", ".join(f.value for f in SequenceFormat)
            raise InputError(f"unknown format {format!r} (choose from {choices})", path) from None
    if split is not None:
        try:
            split = NerfSplit(split)
        except ValueError:
            choices = ", ".join(s.value for s in NerfSplit)
            raise ConfigError(f"unknown split {split!r} (choose from {choices})") from None
    options = OpenOptions(
        intrinsics=None if intrinsics is None else Path(intrinsics),
        topic=topic,
        start=start,
        end=end,
        stride=stride,
        undistort=undistort,
        max_time_diff=float(max_time_diff),
        split=split,
        fov_deg=None if fov_deg is None else float(fov_deg),
    )
    return importlib.import_module(_MODULES[fmt]).open_reader(path, options)
