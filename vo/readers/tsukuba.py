"""The New Tsukuba layout (MathWorks' 150-frame subset): ``images/image0001.jpg …`` and ``cam_traj_truth.txt``.

Each line of ``cam_traj_truth.txt`` belongs to the image of the same rank (natural order) and holds
``tx ty tz`` followed by a 3×3 matrix R stored column by column. With F = diag(1, −1, −1) the camera-to-world
pose in OpenCV axes is ``[F·Rᵀ·F | t]`` (t is the camera centre; the world is the first camera's frame).
Intrinsics 615, 615, 320, 240 for 640×480 (synthetic, no distortion) unless an intrinsics file is given.
No timestamps (the frames are unevenly subsampled in time): a frame's timestamp is its index.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vo.errors import InputError
from vo.frames import CameraIntrinsics
from vo.geometry import se3_from_Rt
from vo.readers.base import (
    ImageFilesReader,
    OpenOptions,
    SequenceFormat,
    image_size,
    list_images,
    parse_float,
    read_rows,
    resolve_intrinsics,
    with_size,
)

TSUKUBA_INTRINSICS = CameraIntrinsics(615.0, 615.0, 320.0, 240.0, 640, 480)
F = np.diag([1.0, -1.0, -1.0])


def read_cam_traj_truth(path: Path) -> np.ndarray:
    """``T_world_from_cam (M, 4, 4)`` (OpenCV camera axes) from ``cam_traj_truth.txt``."""
    rows = read_rows(path)
    if not rows:
        raise InputError("no poses in file", path)
    values = []
    for lineno, fields in rows:
        if len(fields) != 12:
            raise InputError(f"line {lineno}: expected 12 numbers, got {len(fields)}", path)
        values.append([parse_float(f, path, lineno) for f in fields])
    values = np.array(values)
    t = values[:, 0:3]
    R = values[:, 3:12].reshape(-1, 3, 3).swapaxes(-1, -2)  # stored column by column
    if np.abs(R.swapaxes(-1, -2) @ R - np.eye(3)).max() > 1e-3:
        bad = int(np.argmax(np.abs(R.swapaxes(-1, -2) @ R - np.eye(3)).max(axis=(1, 2)) > 1e-3))
        raise InputError(f"line {rows[bad][0]}: rotation is not orthonormal", path)
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    return se3_from_Rt(F @ R.swapaxes(-1, -2) @ F, t)


def open_reader(folder: Path, options: OpenOptions) -> ImageFilesReader:
    image_dir = folder / "images"
    if not image_dir.is_dir():
        raise InputError("no images/ folder", folder)
    images = list_images(image_dir)
    if not images:
        raise InputError("folder has no images", image_dir)
    size = image_size(images[0])
    resolved = resolve_intrinsics(options, size, folder)
    intrinsics = resolved[0] if resolved is not None else with_size(TSUKUBA_INTRINSICS, size, images[0])

    gt_path = folder / "cam_traj_truth.txt"
    ground_truth: dict[int, np.ndarray] = {}
    if gt_path.is_file():
        poses = read_cam_traj_truth(gt_path)
        if len(poses) != len(images):
            raise InputError(f"has {len(poses)} poses for {len(images)} images in images/", gt_path)
        ground_truth = dict(enumerate(poses))

    return ImageFilesReader(
        name=folder.resolve().name,
        fmt=SequenceFormat.TSUKUBA,
        source=folder,
        intrinsics=intrinsics,
        timestamps=np.arange(len(images), dtype=np.float64),
        ground_truth=ground_truth,
        options=options,
        image_paths=images,
    )
