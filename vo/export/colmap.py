"""A COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) of a trajectory.

COLMAP stores ``cam_from_world`` (quaternion wxyz, translation) with OpenCV camera axes and puts the first
pixel's centre at 0.5, so ``cx + 0.5``, ``cy + 0.5`` are written. The camera is PINHOLE, OPENCV (k1 k2 p1 p2)
or FULL_OPENCV (k1 k2 p1 p2 k3 k4 k5 k6) by the distortion of the images on disk. Image names are relative to
the images' common folder, which ``ROOT/images`` links to when it does not exist yet, so ``ROOT`` is a COLMAP
project (``ROOT/sparse/0`` + ``ROOT/images``). Landmarks, when given, become ``points3D.txt`` with their tracks
(each observation a 2-D point of its image); without them ``points3D.txt`` has only its header.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo.atomic import atomic_write_text
from vo.errors import ConfigError, OutputError
from vo.frames import CameraIntrinsics
from vo.geometry import quat_wxyz_from_rotmat, se3_inverse


@dataclass(frozen=True)
class Landmarks:
    """World points ``positions`` (L, 3), ``colors`` (L, 3) uint8 RGB, and ``observations`` (O, 4) rows
    ``(landmark, frame index, x, y)`` in OpenCV pixels."""

    positions: np.ndarray
    colors: np.ndarray
    observations: np.ndarray


def camera_line(K: CameraIntrinsics, camera_id: int = 1) -> str:
    d = list(K.distortion)
    pp = (K.cx + 0.5, K.cy + 0.5)
    if not any(d):
        model, params = "PINHOLE", [K.fx, K.fy, *pp]
    elif len(d) == 4:
        model, params = "OPENCV", [K.fx, K.fy, *pp, *d]
    elif len(d) in (5, 8):
        model, params = "FULL_OPENCV", [K.fx, K.fy, *pp, *(d + [0.0] * (8 - len(d)))]
    else:
        raise ConfigError(f"{len(d)} distortion coefficients have no COLMAP camera model (4, 5 or 8 do)")
    return f"{camera_id} {model} {K.width} {K.height} " + " ".join(repr(float(v)) for v in params)


def write_colmap_model(root: str | Path, intrinsics: CameraIntrinsics, images: list[Path], frame_indices,
                       T_world_from_cam: np.ndarray, landmarks: Landmarks | None = None) -> Path:
    """Write ``ROOT/sparse/0/{cameras,images,points3D}.txt``; returns the model folder.

    ``images`` (M,) image files, ``frame_indices`` (M,), ``T_world_from_cam`` (M, 4, 4).
    """
    root = Path(root)
    model = root / "sparse" / "0"
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    image_root = Path(os.path.commonpath([str(Path(p).resolve().parent) for p in images]))
    names = [Path(p).resolve().relative_to(image_root).as_posix() for p in images]
    image_id_of = {int(i): k + 1 for k, i in enumerate(frame_indices)}

    # Each observation is a 2-D point of its image; POINT2D_IDX counts within the image.
    points2d: dict[int, list[str]] = {k + 1: [] for k in range(len(images))}
    tracks: dict[int, list[str]] = {}
    if landmarks is not None:
        for m, i, x, y in np.asarray(landmarks.observations, dtype=np.float64):
            image_id = image_id_of.get(int(i))
            if image_id is None:
                continue
            tracks.setdefault(int(m) + 1, []).append(f"{image_id} {len(points2d[image_id])}")
            points2d[image_id].append(f"{float(x) + 0.5!r} {float(y) + 0.5!r} {int(m) + 1}")

    image_lines = ["# Image list with two lines of data per image:",
                   "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                   "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                   f"# Number of images: {len(images)}"]
    T_cam_from_world = se3_inverse(T)
    q = np.asarray(quat_wxyz_from_rotmat(T_cam_from_world[:, :3, :3]), dtype=np.float64)
    for k, name in enumerate(names):
        values = (*q[k], *T_cam_from_world[k, :3, 3])
        image_lines.append(f"{k + 1} " + " ".join(repr(float(v)) for v in values) + f" 1 {name}")
        image_lines.append(" ".join(points2d[k + 1]))
    point_lines = ["# 3D point list with one line of data per point:",
                   "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                   f"# Number of points: {len(tracks)}"]
    if landmarks is not None:
        for m in sorted(tracks):
            X = landmarks.positions[m - 1]
            c = landmarks.colors[m - 1]
            point_lines.append(f"{m} " + " ".join(repr(float(v)) for v in X)
                               + f" {int(c[0])} {int(c[1])} {int(c[2])} 0 " + " ".join(tracks[m]))
    camera_lines = ["# Camera list with one line of data per camera:",
                    "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", "# Number of cameras: 1",
                    camera_line(intrinsics)]
    for name, lines in (("cameras.txt", camera_lines), ("images.txt", image_lines), ("points3D.txt", point_lines)):
        atomic_write_text(model / name, "\n".join(lines) + "\n", what="the COLMAP model")
    try:
        link = root / "images"
        if not link.exists() and not link.is_symlink() and image_root != link.resolve():
            link.symlink_to(image_root, target_is_directory=True)
    except OSError as e:
        raise OutputError(f"{model}: cannot write the COLMAP model ({e.strerror or e})") from None
    return model
