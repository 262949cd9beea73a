"""EuRoC MAV / ASL sequences.

``mav0/cam0/data.csv`` (``#timestamp [ns],filename``, images in ``mav0/cam0/data/``), ``mav0/cam0/sensor.yaml``
(pinhole intrinsics ``[fu, fv, cu, cv]``, radial-tangential distortion, ``T_BS``: the camera in the body
frame, 4×4 row-major), ground truth ``mav0/state_groundtruth_estimate0/data.csv`` (ns, p_RS_R xyz, q_RS wxyz,
…) of the body: ``T_world_from_cam = T_world_from_body · T_BS``, associated by nearest timestamp.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from vo.errors import InputError
from vo.frames import CameraIntrinsics
from vo.geometry import rotmat_from_quat_wxyz, se3_from_Rt
from vo.readers.base import (
    ImageFilesReader,
    OpenOptions,
    SequenceFormat,
    associate_nearest,
    check_timestamps,
    image_size,
    is_file,
    read_rows,
    require_coverage,
    resolve_intrinsics,
    with_size,
)

GROUND_TRUTH = "state_groundtruth_estimate0/data.csv"


def _ns(text: str, path: Path, lineno: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"line {lineno}: {text!r} is not an integer nanosecond timestamp", path) from None
    if not 0 <= value < 2**63:
        raise InputError(f"line {lineno}: timestamp {text} ns is out of range", path)
    return value


def read_camera_csv(path: Path) -> tuple[np.ndarray, list[Path]]:
    """``(timestamps_ns (N,) int64, image paths)``; every listed image must exist."""
    stamps, images = [], []
    for lineno, fields in read_rows(path, sep=","):
        if len(fields) != 2:
            raise InputError(f"line {lineno}: expected 'timestamp,filename', got {len(fields)} fields", path)
        stamps.append(_ns(fields[0], path, lineno))
        image = path.parent / "data" / fields[1]
        if not is_file(image):
            raise InputError(f"line {lineno}: image data/{fields[1]} not found", path)
        images.append(image)
    if not images:
        raise InputError("lists no images", path)
    stamps = np.array(stamps, dtype=np.int64)
    check_timestamps(stamps, path)
    return stamps, images


def _matrix(entry, path: Path, key: str) -> np.ndarray:
    try:
        M = np.array(entry["data"], dtype=np.float64).reshape(int(entry["rows"]), int(entry["cols"]))
    except (KeyError, TypeError, ValueError):
        raise InputError(f"'{key}' must have rows, cols and data", path) from None
    return M


def read_sensor_yaml(path: Path) -> tuple[CameraIntrinsics, np.ndarray]:
    """``(intrinsics with distortion, T_body_from_cam (4, 4))`` from a camera's ``sensor.yaml``."""
    if not path.is_file():
        raise InputError("file not found", path)
    text = path.read_text()
    # Kalibr/OpenCV files may start with a %YAML:1.0 directive, which PyYAML rejects.
    text = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise InputError(f"not valid YAML ({e.__class__.__name__})", path) from None
    if not isinstance(d, dict):
        raise InputError("expected a mapping", path)
    model = d.get("camera_model", "pinhole")
    if model != "pinhole":
        raise InputError(f"unsupported camera_model {model!r} (only pinhole)", path)
    try:
        fu, fv, cu, cv = (float(v) for v in d["intrinsics"])
        width, height = (int(v) for v in d["resolution"])
    except (KeyError, TypeError, ValueError):
        raise InputError("needs 'intrinsics: [fu, fv, cu, cv]' and 'resolution: [width, height]'", path) from None
    dist_model = d.get("distortion_model", "radial-tangential")
    try:
        coeffs = tuple(float(c) for c in d.get("distortion_coefficients") or ())
    except (TypeError, ValueError):
        raise InputError("'distortion_coefficients' must be a list of numbers", path) from None
    if coeffs and dist_model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise InputError(f"unsupported distortion_model {dist_model!r} (only radial-tangential)", path)
    if "T_BS" not in d:
        raise InputError("missing T_BS", path)
    T_BS = _matrix(d["T_BS"], path, "T_BS")
    if T_BS.shape != (4, 4):
        raise InputError(f"T_BS must be 4x4, got {T_BS.shape}", path)
    return CameraIntrinsics(fu, fv, cu, cv, width, height, coeffs), T_BS


def read_body_ground_truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(timestamps_ns (M,), T_world_from_body (M, 4, 4))`` from ``state_groundtruth_estimate0/data.csv``."""
    stamps, values = [], []
    for lineno, fields in read_rows(path, sep=","):
        if len(fields) < 8:
            raise InputError(f"line {lineno}: expected at least 8 columns, got {len(fields)}", path)
        stamps.append(_ns(fields[0], path, lineno))
        try:
            values.append([float(f) for f in fields[1:8]])
        except ValueError:
            raise InputError(f"line {lineno}: not a number", path) from None
    if not stamps:
        raise InputError("no poses in file", path)
    stamps = np.array(stamps, dtype=np.int64)
    check_timestamps(stamps, path)
    values = np.array(values)
    if not np.isfinite(values).all() or (np.linalg.norm(values[:, 3:7], axis=1) < 1e-9).any():
        raise InputError("NaN, inf or zero-length quaternion", path)
    return stamps, se3_from_Rt(rotmat_from_quat_wxyz(values[:, 3:7]), values[:, 0:3])


def open_reader(path: Path, options: OpenOptions) -> ImageFilesReader:
    mav0 = path if path.name == "mav0" and not (path / "mav0").is_dir() else path / "mav0"
    camera = options.topic or "cam0"
    cam_dir = mav0 / camera
    csv = cam_dir / "data.csv"
    stamps_ns, images = read_camera_csv(csv)
    size = image_size(images[0])

    sensor_yaml = cam_dir / "sensor.yaml"
    calibration, T_body_from_cam = read_sensor_yaml(sensor_yaml)
    resolved = resolve_intrinsics(options, size, path)
    intrinsics = resolved[0] if resolved is not None else with_size(calibration, size, sensor_yaml)

    ground_truth: dict[int, np.ndarray] = {}
    gt_path = mav0 / GROUND_TRUTH
    if gt_path.is_file():
        gt_ns, T_world_from_body = read_body_ground_truth(gt_path)
        pairs = associate_nearest(stamps_ns, gt_ns, round(options.max_time_diff * 1e9))
        ground_truth = {i: T_world_from_body[j] @ T_body_from_cam for i, j in pairs}
        require_coverage(ground_truth, gt_path, f"max difference {options.max_time_diff} s to the camera times")

    name = (mav0.parent if mav0.name == "mav0" else mav0).resolve().name
    return ImageFilesReader(
        name=name,
        fmt=SequenceFormat.EUROC,
        source=path,
        intrinsics=intrinsics,
        timestamps=stamps_ns * 1e-9,
        ground_truth=ground_truth,
        options=options,
        timestamps_source=csv,
        image_paths=images,
    )
