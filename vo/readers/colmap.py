"""A COLMAP model as a sequence: ``ROOT/sparse/0/`` (or ``ROOT/sparse/``, or ``ROOT`` itself) holding
``cameras`` and ``images`` as ``.bin`` or ``.txt`` (binary first, as COLMAP does), images in ``ROOT/images/``.

Frames are the model's registered images in natural name order; their poses are the ground truth. COLMAP stores
``cam_from_world`` (quaternion wxyz, translation) with OpenCV camera axes, so ``T_world_from_cam`` is its
inverse. Pixel coordinates put the first pixel's centre at 0.5, so ``cx − 0.5``, ``cy − 0.5`` are OpenCV's
principal point. One camera per sequence (several cameras with equal parameters are one). Camera models:
SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV (OpenCV's distortion order). The files are
parsed here: the reader needs no COLMAP installation. ``points3D`` is not read.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from vo.errors import InputError
from vo.frames import CameraIntrinsics
from vo.geometry import rotmat_from_quat_wxyz, se3_from_Rt, se3_inverse
from vo.readers.base import (
    ImageFilesReader,
    OpenOptions,
    SequenceFormat,
    check_intrinsics,
    image_size,
    natural_key,
    read_rows,
    resolve_intrinsics,
)

# model name → (COLMAP model id, number of parameters)
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "SIMPLE_RADIAL": (2, 4), "RADIAL": (3, 5), "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8), "FULL_OPENCV": (6, 12), "FOV": (7, 5), "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5), "THIN_PRISM_FISHEYE": (10, 12),
}
MODEL_OF_ID = {mid: (name, n) for name, (mid, n) in CAMERA_MODELS.items()}


def _has_model(folder: Path) -> bool:
    return folder.is_dir() and any((folder / f"cameras{s}").is_file() and (folder / f"images{s}").is_file()
                                   for s in (".bin", ".txt"))


def find_model(root: Path) -> Path | None:
    """The model folder of a COLMAP project root (``sparse/0``, ``sparse`` or the root itself), or None."""
    for folder in (root / "sparse" / "0", root / "sparse", root):
        if _has_model(folder):
            return folder
    return None


# --------------------------------------------------------------------------------------------- parsing


# COLMAP parameters → (fx, fy, cx, cy, OpenCV distortion) for the models that OpenCV's pinhole model covers.
_TO_OPENCV = {
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], ()),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], ()),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], (p[3], 0.0, 0.0, 0.0)),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], (p[3], p[4], 0.0, 0.0)),
    "OPENCV": lambda p: (p[0], p[1], p[2], p[3], tuple(p[4:])),
    "FULL_OPENCV": lambda p: (p[0], p[1], p[2], p[3], tuple(p[4:])),
}


def _intrinsics(model: str, width: int, height: int, params: list[float], where: Path) -> CameraIntrinsics:
    if model not in _TO_OPENCV:
        raise InputError(f"camera model {model} is not supported (pinhole and OpenCV models only)", where)
    fx, fy, cx, cy, dist = _TO_OPENCV[model](params)
    if not any(dist):
        dist = ()
    K = CameraIntrinsics(float(fx), float(fy), float(cx) - 0.5, float(cy) - 0.5, int(width), int(height),
                         tuple(float(c) for c in dist))
    check_intrinsics(K, where)
    return K


def _pose(q_wxyz: list[float], t: list[float], where: Path, what: str) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=np.float64)
    n = np.linalg.norm(q)
    if not (np.isfinite(q).all() and np.isfinite(t).all()) or abs(n - 1.0) > 1e-3:
        raise InputError(f"{what}: pose is not a finite unit quaternion and translation", where)
    T_cam_from_world = se3_from_Rt(rotmat_from_quat_wxyz(q / n), np.asarray(t, dtype=np.float64))
    return se3_inverse(T_cam_from_world)


def _read_cameras_txt(path: Path) -> dict[int, CameraIntrinsics]:
    cameras = {}
    for lineno, f in read_rows(path):
        if len(f) < 4 or f[1] not in CAMERA_MODELS:
            raise InputError(f"line {lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]", path)
        n = CAMERA_MODELS[f[1]][1]
        if len(f) != 4 + n:
            raise InputError(f"line {lineno}: {f[1]} has {n} parameters, got {len(f) - 4}", path)
        try:
            cameras[int(f[0])] = _intrinsics(f[1], int(f[2]), int(f[3]), [float(v) for v in f[4:]], path)
        except ValueError as e:
            if isinstance(e, InputError):
                raise
            raise InputError(f"line {lineno}: not a number", path) from None
    return cameras


def _read_images_txt(path: Path) -> list[tuple[str, int, np.ndarray]]:
    # Two lines per image: the pose line, then the 2-D points (which may be empty, so read_rows cannot be used).
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read ({e.__class__.__name__})", path) from None
    images = []
    data = [(n, line) for n, line in enumerate(lines, start=1) if not line.startswith("#")]
    k = 0
    while k < len(data):
        lineno, line = data[k]
        if not line.strip():
            k += 1
            continue
        f = line.split()
        if len(f) < 10:
            raise InputError(f"line {lineno}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", path)
        try:
            values = [float(v) for v in f[1:8]]
            camera_id = int(f[8])
        except ValueError:
            raise InputError(f"line {lineno}: not a number", path) from None
        name = " ".join(f[9:])
        images.append((name, camera_id, _pose(values[:4], values[4:], path, f"line {lineno}")))
        k += 2  # skip the points line
    return images


class _Binary:
    def __init__(self, path: Path):
        try:
            self.data = path.read_bytes()
        except OSError as e:
            raise InputError(f"cannot read ({e.strerror or e.__class__.__name__})", path) from None
        self.path = path
        self.pos = 0

    def read(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise InputError(f"truncated file (ends at byte {len(self.data)})", self.path)
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def skip(self, size: int) -> None:
        if self.pos + size > len(self.data):
            raise InputError(f"truncated file (ends at byte {len(self.data)})", self.path)
        self.pos += size

    def name(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise InputError("truncated file (an image name has no end)", self.path)
        out = self.data[self.pos:end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return out


def _read_cameras_bin(path: Path) -> dict[int, CameraIntrinsics]:
    b = _Binary(path)
    (count,) = b.read("<Q")
    cameras = {}
    for _ in range(count):
        camera_id, model_id, width, height = b.read("<iiQQ")
        if model_id not in MODEL_OF_ID:
            raise InputError(f"camera {camera_id}: unknown camera model id {model_id}", path)
        name, n = MODEL_OF_ID[model_id]
        params = list(b.read(f"<{n}d"))
        cameras[camera_id] = _intrinsics(name, width, height, params, path)
    return cameras


def _read_images_bin(path: Path) -> list[tuple[str, int, np.ndarray]]:
    b = _Binary(path)
    (count,) = b.read("<Q")
    images = []
    for _ in range(count):
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = b.read("<I7dI")
        name = b.name()
        (num_points,) = b.read("<Q")
        b.skip(24 * num_points)  # (x, y, point3D_id) per 2-D point
        images.append((name, camera_id, _pose([qw, qx, qy, qz], [tx, ty, tz], path, f"image {image_id}")))
    return images


def read_model(folder: Path) -> tuple[dict[int, CameraIntrinsics], list[tuple[str, int, np.ndarray]]]:
    """``(cameras {id: intrinsics}, images [(name, camera_id, T_world_from_cam (4, 4))])`` of a model folder."""
    if (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file():
        return _read_cameras_bin(folder / "cameras.bin"), _read_images_bin(folder / "images.bin")
    return _read_cameras_txt(folder / "cameras.txt"), _read_images_txt(folder / "images.txt")


# --------------------------------------------------------------------------------------------- reader


def open_reader(root: Path, options: OpenOptions) -> ImageFilesReader:
    model = find_model(root)
    if model is None:
        raise InputError("no COLMAP model (sparse/0/, sparse/ or this folder with cameras and images .bin|.txt)",
                         root)
    cameras, images = read_model(model)
    if not images:
        raise InputError("the model has no registered images", model)
    image_dir = root / "images"
    if not image_dir.is_dir():
        raise InputError("no images/ folder beside sparse/", root)
    images.sort(key=lambda im: natural_key(im[0]))
    for name, camera_id, _ in images:
        if camera_id not in cameras:
            raise InputError(f"image {name} refers to camera {camera_id}, which the model does not have", model)
        if cameras[camera_id] != cameras[images[0][1]]:
            raise InputError(f"image {name} has another camera than {images[0][0]} (one camera only)", model)
        if not (image_dir / name).is_file():
            raise InputError(f"image {name} of the model is not in images/", image_dir)
    paths = [image_dir / name for name, _, _ in images]
    size = image_size(paths[0])
    resolved = resolve_intrinsics(options, size)  # only an explicit file overrides the model's camera
    if resolved is not None:
        intrinsics = resolved[0]
    else:
        intrinsics = cameras[images[0][1]]
        if (intrinsics.width, intrinsics.height) != size:
            raise InputError(f"the model's camera is {intrinsics.width}x{intrinsics.height} but the images are "
                             f"{size[0]}x{size[1]}", model)
    return ImageFilesReader(
        name=root.resolve().name,
        fmt=SequenceFormat.COLMAP,
        source=root,
        intrinsics=intrinsics,
        timestamps=np.arange(len(paths), dtype=np.float64),
        ground_truth={k: T for k, (_, _, T) in enumerate(images)},
        options=options,
        image_paths=paths,
    )
