"""TUM RGB-D sequences: ``rgb.txt`` (timestamp, file), optional ``groundtruth.txt`` (TUM trajectory).

Ground truth is associated by nearest timestamp within ``max_time_diff``; frames without a pose that close get
none. Intrinsics: the ``intrinsics`` option, else ``intrinsics.yaml``/``.json`` in the folder, else the
published calibration of the Freiburg camera named by the folder (``rgbd_dataset_freiburg1_…``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from vo.errors import InputError
from vo.frames import CameraIntrinsics
from vo.readers.base import (
    ImageFilesReader,
    OpenOptions,
    SequenceFormat,
    associate_nearest,
    check_timestamps,
    image_size,
    is_file,
    parse_float,
    read_rows,
    require_coverage,
    resolve_intrinsics,
    with_size,
)
from vo.trajio import read_tum

# The TUM website's calibration of the colour cameras (640x480); distortion in OpenCV order k1 k2 p1 p2 k3.
# fr3 images were undistorted by the dataset authors.
FREIBURG_INTRINSICS = {
    1: CameraIntrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    2: CameraIntrinsics(520.9, 521.0, 325.1, 249.7, 640, 480, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    3: CameraIntrinsics(535.4, 539.2, 320.1, 247.6, 640, 480, ()),
}


def freiburg_camera(folder_name: str) -> int | None:
    """1, 2 or 3 from a TUM folder name such as ``rgbd_dataset_freiburg2_desk`` (or ``fr2_desk``)."""
    m = re.search(r"(?:freiburg|fr)([123])(?![0-9])", folder_name.lower())
    return int(m.group(1)) if m else None


def read_rgb_list(path: Path) -> tuple[np.ndarray, list[Path]]:
    """``(timestamps (N,), image paths)`` from ``rgb.txt``; every listed image must exist."""
    timestamps, images = [], []
    for lineno, fields in read_rows(path):
        if len(fields) != 2:
            raise InputError(f"line {lineno}: expected 'timestamp filename', got {len(fields)} fields", path)
        timestamps.append(parse_float(fields[0], path, lineno))
        image = path.parent / fields[1]
        if not is_file(image):
            raise InputError(f"line {lineno}: image {fields[1]} not found", path)
        images.append(image)
    if not images:
        raise InputError("lists no images", path)
    timestamps = np.array(timestamps)
    check_timestamps(timestamps, path)
    return timestamps, images


def open_reader(folder: Path, options: OpenOptions) -> ImageFilesReader:
    rgb_txt = folder / "rgb.txt"
    timestamps, images = read_rgb_list(rgb_txt)
    size = image_size(images[0])

    resolved = resolve_intrinsics(options, size, folder)
    if resolved is not None:
        intrinsics = resolved[0]
    else:
        cam = freiburg_camera(folder.resolve().name)
        if cam is None:
            raise InputError(
                "missing intrinsics: no intrinsics.yaml/.json in the folder, no --intrinsics file, and the folder "
                "name does not say freiburg1/2/3",
                folder,
            )
        intrinsics = with_size(FREIBURG_INTRINSICS[cam], size, images[0])

    ground_truth: dict[int, np.ndarray] = {}
    gt_path = folder / "groundtruth.txt"
    if gt_path.is_file():
        gt_times, gt_poses = read_tum(gt_path)
        check_timestamps(gt_times, gt_path)
        pairs = associate_nearest(timestamps, gt_times, options.max_time_diff)
        ground_truth = {i: gt_poses[j] for i, j in pairs}
        require_coverage(
            ground_truth, gt_path,
            f"frames {timestamps[0]:.3f}–{timestamps[-1]:.3f} s, poses {gt_times[0]:.3f}–{gt_times[-1]:.3f} s, "
            f"max difference {options.max_time_diff} s",
        )

    return ImageFilesReader(
        name=folder.resolve().name,
        fmt=SequenceFormat.TUM,
        source=folder,
        intrinsics=intrinsics,
        timestamps=timestamps,
        ground_truth=ground_truth,
        options=options,
        timestamps_source=rgb_txt,
        image_paths=images,
    )
