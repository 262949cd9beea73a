"""Microsoft 7-Scenes sequences (``chess/seq-01/`` …): ``frame-000000.color.png`` (or ``.jpg``),
``frame-000000.pose.txt``, ``frame-000000.depth.png``.

``pose.txt`` holds a 4×4 camera-to-world matrix (OpenCV camera axes, metres) whose rotation, fused by
KinectFusion and printed with few digits, is only nearly orthonormal: it is re-orthonormalised (nearest rotation
by SVD). A pose with non-finite entries (some RGB-D datasets in this layout mark lost tracking with ``-inf``)
leaves its frame without ground truth. Depth images are ignored.

Intrinsics: the ``intrinsics`` option, else an intrinsics file in the folder or its parent, else the colour
camera's fx = fy = 525, cx = 320, cy = 240 (640×480) that the literature uses; the dataset itself documents
only the depth camera (585). No timestamps: a frame's timestamp is its index.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from vo.errors import InputError
from vo.frames import CameraIntrinsics
from vo.readers.base import (
    ImageFilesReader,
    OpenOptions,
    SequenceFormat,
    image_size,
    natural_key,
    parse_float,
    read_rows,
    resolve_intrinsics,
    with_size,
)

log = logging.getLogger(__name__)

SEVEN_SCENES_INTRINSICS = CameraIntrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)
COLOR_NAME = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)
ORTHONORMAL_TOL = 0.02  # printed poses are off by up to ~1e-3; a larger deviation is a damaged file


def _colour_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and COLOR_NAME.match(p.name)),
                  key=lambda p: natural_key(p.name))


def is_sevenscenes(folder: Path) -> bool:
    return folder.is_dir() and any(COLOR_NAME.match(p.name) for p in folder.iterdir())


def read_pose(path: Path) -> np.ndarray | None:
    """``T_world_from_cam (4, 4)`` from one ``frame-XXXXXX.pose.txt``, re-orthonormalised; None if not finite."""
    rows = read_rows(path)
    if len(rows) != 4 or any(len(fields) != 4 for _, fields in rows):
        raise InputError("expected a 4x4 matrix (4 lines of 4 numbers)", path)
    try:
        T = np.array([[float(f) for f in fields] for _, fields in rows])
    except ValueError:
        for lineno, fields in rows:
            for f in fields:
                parse_float(f, path, lineno)  # names the line and the field
        raise
    if not np.isfinite(T).all():
        return None
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        raise InputError(f"last row is {T[3].tolist()}, not [0, 0, 0, 1]", path)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > ORTHONORMAL_TOL or np.linalg.det(R) <= 0:
        raise InputError("rotation is not orthonormal", path)
    U, _, Vt = np.linalg.svd(R)
    T[:3, :3] = U @ Vt
    return T


def open_reader(folder: Path, options: OpenOptions) -> ImageFilesReader:
    if not folder.is_dir():
        raise InputError("not a folder", folder)
    images = _colour_images(folder)
    if not images:
        raise InputError("no frame-XXXXXX.color.png|jpg images", folder)
    size = image_size(images[0])
    resolved = resolve_intrinsics(options, size, folder, folder.parent)
    intrinsics = resolved[0] if resolved is not None else with_size(SEVEN_SCENES_INTRINSICS, size, images[0])

    ground_truth: dict[int, np.ndarray] = {}
    lost = 0
    for k, image in enumerate(images):
        stem = COLOR_NAME.match(image.name).group(1)
        pose_path = folder / f"frame-{stem}.pose.txt"
        if not pose_path.is_file():
            continue
        T = read_pose(pose_path)
        if T is None:
            lost += 1
        else:
            ground_truth[k] = T
    reader = ImageFilesReader(
        name=f"{folder.resolve().parent.name}-{folder.resolve().name}",
        fmt=SequenceFormat.SEVEN_SCENES,
        source=folder,
        intrinsics=intrinsics,
        timestamps=np.arange(len(images), dtype=np.float64),
        ground_truth=ground_truth,
        options=options,
        image_paths=images,
    )
    if lost:
        note = f"{folder}: {lost} pose files are not finite (lost tracking): those frames have no ground truth"
        log.warning(note)
        reader.warnings.append(note)
    return reader
