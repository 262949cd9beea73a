"""A nerfstudio / instant-ngp ``transforms.json`` of a trajectory.

``transform_matrix`` is camera-to-world with OpenGL camera axes (:func:`vo.conventions.opengl_from_opencv_pose`);
the intrinsics ``fl_x fl_y cx cy w h`` put the first pixel's centre at 0.5 (``cx + 0.5``), with
``camera_model`` OPENCV and ``k1 k2 p1 p2 [k3]`` for the distortion of the images on disk. ``file_path`` is
relative to the json's folder. :mod:`vo.readers.nerf` reads the file back to the same cameras.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from vo.atomic import atomic_write_text
from vo.conventions import opengl_from_opencv_pose
from vo.errors import ConfigError
from vo.frames import CameraIntrinsics


def write_transforms_json(path: str | Path, intrinsics: CameraIntrinsics, images: list[Path],
                          T_world_from_cam: np.ndarray) -> Path:
    """Write ``path`` (a ``transforms.json``) for ``images`` (M,) with poses ``T_world_from_cam`` (M, 4, 4)."""
    path = Path(path)
    K = intrinsics
    d: dict = {"camera_model": "OPENCV", "fl_x": K.fx, "fl_y": K.fy, "cx": K.cx + 0.5, "cy": K.cy + 0.5,
               "w": K.width, "h": K.height}
    dist = list(K.distortion)
    if any(dist):
        if len(dist) not in (4, 5):
            raise ConfigError(f"{len(dist)} distortion coefficients do not fit transforms.json (k1 k2 p1 p2 [k3])")
        d.update(zip(("k1", "k2", "p1", "p2", "k3"), dist, strict=False))
    T_gl = opengl_from_opencv_pose(np.asarray(T_world_from_cam, dtype=np.float64))
    folder = path.resolve().parent
    d["frames"] = [{"file_path": Path(os.path.relpath(Path(p).resolve(), folder)).as_posix(),
                    "transform_matrix": T.tolist()} for p, T in zip(images, T_gl, strict=True)]
    return atomic_write_text(path, json.dumps(d, indent=1) + "\n")
