"""KITTI odometry sequences.

A folder with ``calib.txt`` (projection matrices, one per line, labelled ``P0:`` … or not), images in
``image_0/`` (left grey), ``image_2/`` (left colour) or ``image_l/``, optional ``times.txt`` (s; else 10 Hz) and
poses in ``poses.txt`` beside them or ``poses/<sequence>.txt`` of the official tree. The images are rectified
(no distortion). Poses are those of the rectified cam0; for ``image_2`` the camera's offset from cam0 (from P2)
is applied, as KITTI's rectified cameras share their orientation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vo.errors import InputError
from vo.frames import CameraIntrinsics
from vo.readers.base import (
    ImageFilesReader,
    OpenOptions,
    SequenceFormat,
    check_timestamps,
    image_size,
    list_images,
    parse_float,
    read_rows,
    resolve_intrinsics,
    with_size,
)
from vo.trajio import read_kitti

# Image folder → index of its projection matrix in calib.txt, in order of preference.
IMAGE_FOLDERS = {"image_0": 0, "image_l": 0, "image_2": 2, "image_1": 1, "image_r": 1, "image_3": 3}
FRAME_PERIOD_S = 0.1


def read_calib(path: Path) -> dict[int, np.ndarray]:
    """Projection matrices ``{camera index: P (3, 4)}`` from ``calib.txt``, labelled (``P0: …``) or not."""
    matrices: dict[int, np.ndarray] = {}
    for k, (lineno, fields) in enumerate(read_rows(path)):
        label = None
        if fields[0].endswith(":"):
            label, fields = fields[0][:-1], fields[1:]
        if label is not None and not (label.startswith("P") and label[1:].isdigit()):
            continue  # Tr:, R0_rect: and others are not camera projections
        if len(fields) != 12:
            raise InputError(f"line {lineno}: expected 12 numbers, got {len(fields)}", path)
        P = np.array([parse_float(f, path, lineno) for f in fields]).reshape(3, 4)
        matrices[int(label[1:]) if label is not None else k] = P
    if not matrices:
        raise InputError("no projection matrix", path)
    return matrices


def find_poses(folder: Path) -> Path | None:
    for candidate in (
        folder / "poses.txt",
        folder.parent / "poses" / f"{folder.name}.txt",
        folder.parent.parent / "poses" / f"{folder.name}.txt",
    ):
        if candidate.is_file():
            return candidate
    return None


def open_reader(folder: Path, options: OpenOptions) -> ImageFilesReader:
    folder_name = folder.resolve().name
    image_dir = next((folder / n for n in IMAGE_FOLDERS if (folder / n).is_dir()), None)
    if image_dir is None:
        raise InputError(f"no image folder (expected one of {', '.join(IMAGE_FOLDERS)})", folder)
    images = list_images(image_dir)
    if not images:
        raise InputError("folder has no images", image_dir)
    size = image_size(images[0])
    n = len(images)

    calib_path = folder / "calib.txt"
    cam = IMAGE_FOLDERS[image_dir.name]
    P = None
    resolved = resolve_intrinsics(options, size, folder)
    if resolved is not None:
        intrinsics = resolved[0]
    else:
        calib = read_calib(calib_path)
        if cam not in calib:
            raise InputError(f"no P{cam} for {image_dir.name}/", calib_path)
        P = calib[cam]
        intrinsics = with_size(CameraIntrinsics.from_K(P[:, :3], *size), size, calib_path)

    times_path = folder / "times.txt"
    if times_path.is_file():
        rows = read_rows(times_path)
        timestamps = np.array([parse_float(f[0], times_path, lineno) for lineno, f in rows])
        if len(timestamps) != n:
            raise InputError(f"has {len(timestamps)} times for {n} images in {image_dir.name}/", times_path)
        check_timestamps(timestamps, times_path)
    else:
        timestamps = FRAME_PERIOD_S * np.arange(n)

    ground_truth: dict[int, np.ndarray] = {}
    poses_path = find_poses(folder)
    if poses_path is not None:
        poses = read_kitti(poses_path)
        if len(poses) != n:
            raise InputError(f"has {len(poses)} poses for {n} images in {image_dir.name}/", poses_path)
        if cam != 0:
            if P is None:
                P = read_calib(calib_path).get(cam)
            if P is not None:
                # Rectified camera i: x_i = x_0 + t_i with K t_i = P_i[:, 3].
                T_cam0_from_cam = np.eye(4)
                T_cam0_from_cam[:3, 3] = -np.linalg.solve(P[:, :3], P[:, 3])
                poses = poses @ T_cam0_from_cam
        ground_truth = dict(enumerate(poses))

    return ImageFilesReader(
        name=folder_name,
        fmt=SequenceFormat.KITTI,
        source=folder,
        intrinsics=intrinsics,
        timestamps=timestamps,
        ground_truth=ground_truth,
        options=options,
        timestamps_source=times_path if times_path.is_file() else folder,
        image_paths=images,
    )
