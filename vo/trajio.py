"""Trajectory files: TUM (``timestamp tx ty tz qx qy qz qw``) and KITTI (12 numbers, row-major 3×4).

Both hold camera-to-world poses (``T_world_from_cam``). Writers flush after every pose, so an interrupted run keeps
every pose written so far; whole-file writes go through a temporary file and an atomic rename.
"""

from __future__ import annotations

from pathlib import Path
from typing import IO

import numpy as np

from vo.atomic import atomic_write_text
from vo.errors import InputError, OutputError, missing_reason
from vo.geometry import check_pose, quat_xyzw_from_rotmat, rotmat_from_quat_xyzw, se3_from_Rt


def read_rows(path: Path, sep: str | None = None) -> list[tuple[int, list[str]]]:
    """Non-empty, non-comment (``#``) lines of a text file as ``(line number, fields)``; ``sep`` as ``str.split``."""
    if not path.is_file():
        raise InputError(missing_reason(path, "file not found"), path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read ({e.__class__.__name__})", path) from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append((lineno, [f.strip() for f in line.split(sep)]))
    return rows


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    # Pose files are whitespace- or comma-separated.
    rows = [(n, " ".join(f).replace(",", " ").split()) for n, f in read_rows(path)]
    if not rows:
        raise InputError("no poses in file", path)
    return rows


def _floats(fields: list[str], n: int, path: Path, lineno: int) -> np.ndarray:
    if len(fields) != n:
        raise InputError(f"line {lineno}: expected {n} numbers, got {len(fields)}", path)
    try:
        values = np.array([float(f) for f in fields])
    except ValueError:
        raise InputError(f"line {lineno}: not a number", path) from None
    if not np.isfinite(values).all():
        raise InputError(f"line {lineno}: NaN or inf", path)
    return values


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``(timestamps (M,), T_world_from_cam (M, 4, 4))``.

    Quaternions are normalised; a zero-length quaternion is an error.
    """
    path = Path(path)
    rows = _rows(path)
    data = np.stack([_floats(f, 8, path, n) for n, f in rows])
    norms = np.linalg.norm(data[:, 4:8], axis=1)
    if (norms < 1e-9).any():
        raise InputError(f"line {rows[int(np.argmax(norms < 1e-9))][0]}: zero-length quaternion", path)
    R = rotmat_from_quat_xyzw(data[:, 4:8])  # normalises (also quaternions whose squared norm overflows)
    return data[:, 0].copy(), se3_from_Rt(R, data[:, 1:4])


def read_kitti(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file: ``T_world_from_cam (M, 4, 4)``; rotations are re-orthonormalised (file precision)."""
    path = Path(path)
    data = np.stack([_floats(f, 12, path, n) for n, f in _rows(path)]).reshape(-1, 3, 4)
    U, _, Vt = np.linalg.svd(data[:, :, :3])
    R = U @ Vt
    if (np.abs(R - data[:, :, :3]).max(axis=(1, 2)) > 1e-3).any():
        bad = int(np.argmax(np.abs(R - data[:, :, :3]).max(axis=(1, 2)) > 1e-3))
        raise InputError(f"pose {bad + 1}: rotation is not orthonormal", path)
    return se3_from_Rt(R, data[:, :, 3])


def read_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read TUM or KITTI by the number of columns (8 or 12); KITTI timestamps are the frame indices."""
    path = Path(path)
    n = len(_rows(path)[0][1])
    if n == 8:
        return read_tum(path)
    if n == 12:
        T = read_kitti(path)
        return np.arange(len(T), dtype=np.float64), T
    raise InputError(f"unknown trajectory format: {n} columns (TUM has 8, KITTI 12)", path)


def format_tum_line(timestamp: float, T_world_from_cam: np.ndarray) -> str:
    q = quat_xyzw_from_rotmat(np.asarray(T_world_from_cam[:3, :3], dtype=np.float64))
    t = T_world_from_cam[:3, 3]
    return f"{timestamp:.9f} " + " ".join(f"{v:.9f}" for v in (*t, *q))


def format_kitti_line(T_world_from_cam: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(T_world_from_cam[:3, :4]).reshape(-1))


def write_tum(path: str | Path, timestamps: np.ndarray, T_world_from_cam: np.ndarray) -> Path:
    """Write a TUM trajectory atomically."""
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    check_pose(T, "T_world_from_cam")
    if len(timestamps) != len(T):
        raise ValueError(f"timestamps ({len(timestamps)}) and poses ({len(T)}) differ in length")
    path = Path(path)
    atomic_write_text(path, "".join(format_tum_line(float(ts), Ti) + "\n" for ts, Ti in zip(timestamps, T, strict=True)))
    return path


def write_kitti(path: str | Path, T_world_from_cam: np.ndarray) -> Path:
    """Write a KITTI pose file atomically."""
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    check_pose(T, "T_world_from_cam")
    path = Path(path)
    atomic_write_text(path, "".join(format_kitti_line(Ti) + "\n" for Ti in T))
    return path


class TrajectoryWriter:
    """Append poses to ``trajectory.tum`` and ``trajectory.kitti`` as they become final, flushing each line.

    Lines are written in frame order; ``append`` must be called with consecutive frames. After a crash the files
    hold every pose appended so far.
    """

    def __init__(self, out_dir: str | Path, stem: str = "trajectory"):
        self.out_dir = Path(out_dir)
        self.tum_path = self.out_dir / f"{stem}.tum"
        self.kitti_path = self.out_dir / f"{stem}.kitti"
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self._tum: IO[str] = open(self.tum_path, "w")
            self._kitti: IO[str] = open(self.kitti_path, "w")
        except OSError as e:
            raise OutputError(f"{self.out_dir}: cannot write trajectory files ({e.strerror or e})") from None
        self.count = 0

    def append(self, timestamp: float, T_world_from_cam: np.ndarray) -> None:
        self._tum.write(format_tum_line(timestamp, T_world_from_cam) + "\n")
        self._kitti.write(format_kitti_line(T_world_from_cam) + "\n")
        self._tum.flush()
        self._kitti.flush()
        self.count += 1

    def rewrite(self, timestamps: np.ndarray, T_world_from_cam: np.ndarray) -> None:
        """Replace both files with a final (e.g. globally optimised) trajectory, atomically."""
        self.close()
        write_tum(self.tum_path, timestamps, T_world_from_cam)
        write_kitti(self.kitti_path, T_world_from_cam)
        self.count = len(T_world_from_cam)

    def close(self) -> None:
        for f in (self._tum, self._kitti):
            if not f.closed:
                f.close()

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
