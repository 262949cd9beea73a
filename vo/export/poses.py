"""One entry for every trajectory export: from a finished run in memory (``vo run --export-*``) or from a run
folder (``vo export-poses RUN_DIR``)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import numpy as np

from vo.errors import InputError
from vo.export.colmap import Landmarks, write_colmap_model
from vo.export.nerfstudio import write_transforms_json
from vo.export.runinfo import RunFrames, read_run_frames, require_image_files

LANDMARKS_FILE = "landmarks.npz"


class ExportTarget(StrEnum):
    COLMAP = "colmap"  # a COLMAP project folder: sparse/0/*.txt (+ images/ link)
    NERFSTUDIO = "nerfstudio"  # a transforms.json (nerfstudio, instant-ngp)


def default_destination(run_dir: Path, target: ExportTarget) -> Path:
    return run_dir / "colmap" if target is ExportTarget.COLMAP else run_dir / "transforms.json"


def export_poses(frames: RunFrames, T_world_from_cam: np.ndarray, target: ExportTarget | str, dest: str | Path,
                 landmarks: Landmarks | None = None) -> Path:
    """Write the poses ``T_world_from_cam`` (M, 4, 4) of ``frames`` as ``target`` at ``dest``; returns what was
    written (the COLMAP model folder, or the json)."""
    target = ExportTarget(target)
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    if len(T) != len(frames.frame_indices):
        raise InputError(f"{len(T)} poses for {len(frames.frame_indices)} frames")
    images = require_image_files(frames, f"a {target.value} export")
    if target is ExportTarget.COLMAP:
        return write_colmap_model(dest, frames.intrinsics, images, frames.frame_indices, T, landmarks)
    return write_transforms_json(dest, frames.intrinsics, images, T)


def export_run_dir(run_dir: str | Path, target: ExportTarget | str, dest: str | Path | None = None) -> Path:
    """Export the trajectory of a ``vo run`` output folder (``trajectory.tum`` + ``frames.json``, and the
    front-end's landmarks from ``landmarks.npz`` when the run has them)."""
    from vo.trajio import read_tum

    run_dir = Path(run_dir)
    target = ExportTarget(target)
    frames = read_run_frames(run_dir)
    _, T = read_tum(run_dir / "trajectory.tum")
    if len(T) != len(frames.frame_indices):
        raise InputError(f"has {len(T)} poses but frames.json lists {len(frames.frame_indices)} frames "
                         "(an interrupted run?)", run_dir / "trajectory.tum")
    landmarks = None
    if target is ExportTarget.COLMAP and (run_dir / LANDMARKS_FILE).is_file():
        from vo.export.landmarks import read_landmarks

        landmarks = read_landmarks(run_dir / LANDMARKS_FILE)
    return export_poses(frames, T, target, dest or default_destination(run_dir, target), landmarks)


def write_run_exports(result, reader, colmap: str | Path | None = None,
                      nerfstudio: str | Path | None = None, write_frames: bool = False) -> dict[str, Path]:
    """After a run: ``frames.json``, ``graph.g2o`` and (when the front-end triangulated) ``landmarks.npz`` in its
    folder, and the exports asked for. A video's or MCAP file's frames — any input's with ``write_frames`` —
    are written to ``images/`` in the run folder first, as the run saw them (undistorted: pinhole cameras, as
    Gaussian-splatting trainers need), and the exports point at them.

    ``result`` is the :class:`vo.runner.RunResult` of ``reader``; returns {what: path written}.
    """
    from vo.export.g2o import write_g2o
    from vo.export.runinfo import extract_frames, run_frames, write_run_frames

    traj = result.trajectory
    frames = run_frames(reader, traj.frame_indices, traj.timestamps)
    # Frames without image files (video, MCAP) are written out for the exports, and frames.json points at them.
    extracted = (colmap is not None or nerfstudio is not None) and (write_frames or
                                                                     any(p is None for p in frames.images))
    if extracted:
        frames = extract_frames(reader, frames, Path(result.out_dir) / "images")
    written = {"frames": write_run_frames(result.out_dir, frames)}
    if result.graph is not None:
        written["graph"] = write_g2o(Path(result.out_dir) / "graph.g2o", result.graph.measurements(),
                                     result.graph.estimate())
    from vo.export.landmarks import distort_observations, merge_window_landmarks, write_landmarks

    poses = dict(zip(traj.frame_indices.tolist(), traj.T_world_from_cam, strict=True))
    landmarks = merge_window_landmarks(getattr(result, "landmarks", []), poses, reader.intrinsics.K)
    if landmarks is not None and reader.undistorted and not extracted:  # tracked undistorted; exported: the files
        landmarks = distort_observations(landmarks, reader.intrinsics.K, reader.source_intrinsics.distortion)
    if landmarks is not None:
        written["landmarks"] = write_landmarks(Path(result.out_dir) / LANDMARKS_FILE, landmarks)
    if colmap is not None:
        written["colmap"] = export_poses(frames, traj.T_world_from_cam, ExportTarget.COLMAP, colmap, landmarks)
    if nerfstudio is not None:
        written["nerfstudio"] = export_poses(frames, traj.T_world_from_cam, ExportTarget.NERFSTUDIO, nerfstudio)
    return written
