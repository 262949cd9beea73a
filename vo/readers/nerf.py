"""NeRF / instant-ngp camera files (``transforms.json``).

Shared intrinsics ``fl_x fl_y cx cy w h`` (or ``camera_angle_x``/``_y``), OpenCV radial-tangential distortion
``k1 k2 p1 p2 [k3]``; per frame ``file_path`` (relative to the json) and ``transform_matrix``: camera-to-world
with OpenGL camera axes, converted here to OpenCV axes. transforms.json measures pixels from the image's corner
(COLMAP's convention: the first pixel's centre is at 0.5), so ``cx − 0.5``, ``cy − 0.5`` are OpenCV's principal
point. Frames come in file order; there are no timestamps, a frame's timestamp is its index.

A NeRF-synthetic folder (Blender scenes: ``transforms_train.json``, ``transforms_val.json``,
``transforms_test.json`` side by side, ``file_path`` without extension, RGBA images) is read one split at a
time (``split``: train by default, or val, test, or all = train then val then test). Images with an alpha
channel are composited on white (:data:`BACKGROUND_RGB`), the background NeRF-synthetic is trained and scored
on.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from vo.conventions import opencv_from_opengl_pose
from vo.errors import ConfigError, InputError
from vo.frames import CameraIntrinsics
from vo.readers.base import (
    IMAGE_SUFFIXES,
    ImageFilesReader,
    NerfSplit,
    OpenOptions,
    SequenceFormat,
    check_intrinsics,
    image_size,
    is_file,
    resolve_intrinsics,
)

BACKGROUND_RGB = (255, 255, 255)
SPLITS = (NerfSplit.TRAIN, NerfSplit.VAL, NerfSplit.TEST)
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "k1", "k2", "k3",
                  "p1", "p2")


def _resolve_image(folder: Path, file_path: str) -> Path | None:
    image = folder / file_path
    if is_file(image):
        return image
    if not image.suffix and image.name:  # Blender synthetic scenes omit the extension
        for suffix in IMAGE_SUFFIXES:
            if is_file(image.with_suffix(suffix)):
                return image.with_suffix(suffix)
    return None


def _intrinsics(d: dict, size: tuple[int, int], path: Path) -> CameraIntrinsics:
    def num(key: str, default: float | None = None) -> float | None:
        v = d.get(key)
        if v is None:  # absent or null
            return None if default is None else float(default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise InputError(f"'{key}' must be a number, got {v!r}", path)
        return float(v)

    if d.get("is_fisheye"):
        raise InputError("fisheye cameras are not supported", path)
    width, height = int(num("w", size[0])), int(num("h", size[1]))
    if (width, height) != tuple(size):
        raise InputError(f"w/h {width}x{height} do not match the images ({size[0]}x{size[1]})", path)
    fx = num("fl_x")
    if fx is None:
        angle_x = num("camera_angle_x")
        if angle_x is None:
            raise InputError("needs fl_x or camera_angle_x", path)
        if not 0 < angle_x < math.pi:
            raise InputError(f"camera_angle_x must be in (0, π) radians, got {angle_x:g}", path)
        fx = 0.5 * width / math.tan(0.5 * angle_x)
    fy = num("fl_y")
    if fy is None:
        angle_y = num("camera_angle_y")
        if angle_y is not None and not 0 < angle_y < math.pi:
            raise InputError(f"camera_angle_y must be in (0, π) radians, got {angle_y:g}", path)
        fy = 0.5 * height / math.tan(0.5 * angle_y) if angle_y is not None else fx
    cx = num("cx", width / 2.0) - 0.5
    cy = num("cy", height / 2.0) - 0.5
    k1, k2, p1, p2, k3 = (num(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3"))
    distortion = (k1, k2, p1, p2, k3) if k3 else (k1, k2, p1, p2)
    if not any(distortion):
        distortion = ()
    K = CameraIntrinsics(fx, fy, cx, cy, width, height, distortion)
    check_intrinsics(K, path)
    return K


def split_files(folder: Path) -> dict[NerfSplit, Path]:
    """The ``transforms_<split>.json`` files of a NeRF-synthetic folder (empty when it has none)."""
    return {sp: folder / f"transforms_{sp.value}.json" for sp in SPLITS
            if (folder / f"transforms_{sp.value}.json").is_file()}


def _json_files(path: Path, options: OpenOptions) -> list[Path]:
    if path.is_file() or (path / "transforms.json").is_file():
        if options.split is not None:
            raise ConfigError(f"--split needs a folder with transforms_{{train,val,test}}.json, not {path}")
        return [path if path.is_file() else path / "transforms.json"]
    splits = split_files(path)
    if not splits:
        raise InputError("no transforms.json and no transforms_{train,val,test}.json", path)
    split = NerfSplit(options.split or NerfSplit.TRAIN)
    if split is NerfSplit.ALL:
        return list(splits.values())
    if split not in splits:
        raise InputError(f"no transforms_{split.value}.json (has {', '.join(s.value for s in splits)})", path)
    return [splits[split]]


def _load(json_path: Path) -> tuple[dict, list]:
    if not json_path.is_file():
        raise InputError("file not found", json_path)
    try:
        d = json.loads(json_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"not valid JSON ({e.__class__.__name__})", json_path) from None
    frames = d.get("frames") if isinstance(d, dict) else None
    if not isinstance(frames, list) or not frames:
        raise InputError("no 'frames' list", json_path)
    return d, frames


def _frames(json_path: Path, frames: list) -> tuple[list[Path], list[np.ndarray]]:
    images, poses = [], []
    for k, frame in enumerate(frames):
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise InputError(f"frame {k} needs file_path and transform_matrix", json_path)
        image = _resolve_image(json_path.parent, str(frame["file_path"]))
        if image is None:
            raise InputError(f"frame {k}: image {frame['file_path']} not found", json_path)
        images.append(image)
        try:
            T = np.array(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"frame {k}: transform_matrix is not a 4x4 matrix of numbers", json_path) from None
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise InputError(f"frame {k}: transform_matrix is not a finite 4x4 matrix", json_path)
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise InputError(f"frame {k}: transform_matrix rotation is not orthonormal", json_path)
        U, _, Vt = np.linalg.svd(R)
        T[:3, :3] = U @ Vt
        poses.append(opencv_from_opengl_pose(T))
        # Per-frame intrinsics (some exporters) must agree with the first frame's: one camera per sequence.
        if any(key in frame for key in INTRINSIC_KEYS):
            own = {key: frame[key] for key in INTRINSIC_KEYS if key in frame}
            first = {key: frames[0].get(key) for key in own}
            if own != first:
                raise InputError(f"frame {k}: per-frame intrinsics differ from frame 0 (one camera only)", json_path)
    return images, poses


def open_reader(path: Path, options: OpenOptions) -> ImageFilesReader:
    images: list[Path] = []
    poses: list[np.ndarray] = []
    shared: dict | None = None
    json_paths = _json_files(path, options)
    for json_path in json_paths:
        d, frames = _load(json_path)
        split_images, split_poses = _frames(json_path, frames)  # checks every frame's fields first
        own = {key: v for key, v in d.items() if key in INTRINSIC_KEYS}
        own.update({key: v for key, v in frames[0].items() if key in INTRINSIC_KEYS})
        if shared is None:
            shared = own
        elif own != shared:
            raise InputError(f"intrinsics differ from {json_paths[0].name}'s (one camera only)", json_path)
        images += split_images
        poses += split_poses

    json_path = json_paths[0]
    size = image_size(images[0])
    resolved = resolve_intrinsics(options, size)  # only an explicit file overrides transforms.json
    intrinsics = resolved[0] if resolved is not None else _intrinsics(shared, size, json_path)
    source = json_path if len(json_paths) == 1 else json_path.parent
    name = json_path.parent.resolve().name
    if len(json_paths) > 1:
        name += "-all"
    elif json_path.name != "transforms.json":
        name += "-" + json_path.stem.removeprefix("transforms_")

    return ImageFilesReader(
        name=name,
        fmt=SequenceFormat.NERF,
        source=source,
        intrinsics=intrinsics,
        timestamps=np.arange(len(images), dtype=np.float64),
        ground_truth=dict(enumerate(poses)),
        options=options,
        image_paths=images,
        background=BACKGROUND_RGB,
    )
