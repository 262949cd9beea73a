"""One VO run over a sequence: odometry, incremental outputs, recording, MCAP export and the final comparison.

``run_sequence(reader, estimator, out_dir, ...)`` writes into ``out_dir``:

* ``trajectory.tum`` (the sequence's timestamps) and ``trajectory.kitti`` (one line per input frame), the final
  optimisation, each moved into place atomically when the run succeeds;
* ``summary.json``: frames, windows, window qualities, warnings, time per stage, frames/s, and ATE / RPE when
  ground truth exists (also moved into place).

With a sequence adjustment the final files hold its poses; the partial files and the MCAP stream hold the pose
graph's, as they left the sliding window.

While the run goes, poses are appended to ``trajectory.partial.{tum,kitti}`` as they leave the sliding window, so
an interrupted or failed run keeps them — and an earlier run's files in ``out_dir`` stay as they were.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from vo.atomic import atomic_write_text
from vo.errors import DegenerateGeometryError, InputError, OutputError
from vo.frames import Frame
from vo.geometry import geodesic_angle_deg, umeyama_alignment
from vo.metrics import Alignment, TrajectoryComparison, compare_trajectories
from vo.odometry import OdometryConfig, Trajectory, VisualOdometry, WindowEstimate, WindowEstimator
from vo.rays import transform_rays
from vo.readers import SequenceReader
from vo.trajio import TrajectoryWriter, write_kitti, write_tum

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    trajectory: Trajectory
    comparison: TrajectoryComparison | None
    summary: dict[str, Any]
    out_dir: Path
    edges: list[tuple[int, int]] = field(default_factory=list)
    graph: Any = None  # the final vo.graph.posegraph.PoseGraph (measurements and solution, for graph.g2o)
    # (frame indices, T_win_from_cam (N, 4, 4), WindowLandmarks) of every window whose front-end triangulated
    landmarks: list = field(default_factory=list)


class _RunHooks:
    """Everything that happens after a window: incremental trajectory lines, the recording, the MCAP export."""

    def __init__(self, reader: SequenceReader, writer: TrajectoryWriter, recorder=None, mcap=None):
        self.reader = reader
        self.writer = writer
        self.recorder = recorder
        self.mcap = mcap
        self.frames: dict[int, Frame] = {}
        self.logged_frames: set[int] = set()
        self.record_s = 0.0
        self.output_s = 0.0
        self.landmarks: list = []

    def remember(self, frame: Frame) -> None:
        if self.recorder is not None and self.recorder.enabled:
            self.frames[frame.index] = frame

    def __call__(self, odo: VisualOdometry, est: WindowEstimate) -> None:
        t0 = time.perf_counter()
        if est.landmarks is not None:
            self.landmarks.append((list(est.frame_indices), np.array(est.T_win_from_cam), est.landmarks))
        traj = odo.trajectory(odo.posed_prefix(), start=self.writer.count)  # only the frames not written yet
        for k in range(len(traj.frame_indices)):
            self.writer.append(float(traj.timestamps[k]), traj.T_world_from_cam[k])
            if self.mcap is not None:
                self.mcap.write(float(traj.timestamps[k]), traj.T_world_from_cam[k])
        self.output_s += time.perf_counter() - t0
        if self.recorder is not None and self.recorder.enabled:
            t0 = time.perf_counter()
            self._record(odo, est)
            self.record_s += time.perf_counter() - t0

    def _record(self, odo: VisualOdometry, est: WindowEstimate) -> None:
        rec = self.recorder
        traj = odo.trajectory()
        gt_aligned = _aligned_ground_truth(traj, self.reader.ground_truth)
        row_of = {int(i): k for k, i in enumerate(traj.frame_indices)}
        for i in est.frame_indices:
            if i in self.logged_frames or i not in self.frames:
                continue
            f = self.frames.pop(i)
            k = row_of[i]
            T_gt = None if gt_aligned is None or np.isnan(gt_aligned[k]).any() else gt_aligned[k]
            rec.log_frame(i, f.timestamp, f.image, f.intrinsics.K, traj.T_world_from_cam[k], T_gt)
            self.logged_frames.add(i)
        for i in [i for i in self.frames if i < est.frame_indices[0]]:
            del self.frames[i]  # frames skipped as non-keyframes: never logged with an image
        rec.log_trajectory("est", traj.T_world_from_cam[:, :3, 3], traj.frame_indices)
        if gt_aligned is not None:
            ok = ~np.isnan(gt_aligned[:, 0, 0])
            rec.log_trajectory("gt", gt_aligned[ok, :3, 3], traj.frame_indices[ok])
        rec.log_pose_graph({i: T[:3, 3] for i, T in odo.estimate.items()}, odo.graph.edges())
        if est.rays is not None and est.grid_size:
            # Window frame → world: the similarity that maps the (scaled) window poses onto the estimate.
            T_world = np.stack([odo.estimate[i] for i in est.frame_indices])
            sim = umeyama_alignment(est.T_win_from_cam[:, :3, 3], T_world[:, :3, 3]) if len(T_world) > 2 else None
            if sim is not None:
                rays_w = transform_rays(est.rays, sim.scale, sim.R, sim.t)
                rec.log_rays(T_world, rays_w, est.grid_size)
        for name, image in est.renders.items():
            rec.log_render(name, image)
        rec.log_scalars({f"timing/{k}_ms": 1000.0 * v for k, v in est.timings.items()})
        if est.refine:
            rec.log_scalars({f"refine/{k}": v for k, v in est.refine.items()})
        for w in odo.warnings[len(getattr(self, "_warned", [])):]:
            rec.log_warning(w)
        self._warned = list(odo.warnings)


def _record_final(rec, traj: Trajectory, odo: VisualOdometry, ground_truth: dict[int, np.ndarray]) -> None:
    """The optimised state last: trajectory, graph, and per-frame errors against the finally aligned ground truth.

    Errors are logged once, at the end: alignments of the short early prefixes are ill-determined.
    """
    rec.log_trajectory("est", traj.T_world_from_cam[:, :3, 3], traj.frame_indices)
    rec.log_pose_graph({i: T[:3, 3] for i, T in odo.estimate.items()}, odo.graph.edges())
    gt_aligned = _aligned_ground_truth(traj, ground_truth)
    if gt_aligned is None:
        return
    _record_edge_errors(rec, odo, ground_truth)
    ok = ~np.isnan(gt_aligned[:, 0, 0])
    rec.log_trajectory("gt", gt_aligned[ok, :3, 3], traj.frame_indices[ok])
    for k in np.flatnonzero(ok):
        rec.set_index("frame", int(traj.frame_indices[k]))
        T, G = traj.T_world_from_cam[k], gt_aligned[k]
        rec.log_scalars({
            "errors/translation_m": float(np.linalg.norm(T[:3, 3] - G[:3, 3])),
            "errors/rotation_deg": float(geodesic_angle_deg(T[:3, :3], G[:3, :3])),
        })


def _record_edge_errors(rec, odo: VisualOdometry, ground_truth: dict[int, np.ndarray]) -> None:
    from vo.graph.edge_errors import edge_errors, scale_to_estimate

    estimate = odo.estimate
    try:
        errors = edge_errors([m[:3] for m in odo.graph.measurements()], ground_truth,
                             scale_to_estimate(estimate, ground_truth))
    except InputError as e:
        log.info("no per-edge errors in the recording: %s", e)
        return
    if len(errors.edges):
        rec.log_edge_errors({i: T[:3, 3] for i, T in estimate.items()}, [tuple(e) for e in errors.edges],
                            errors.rotation_deg,
                            errors.translation_pct, errors.severity())


def _aligned_ground_truth(traj: Trajectory, ground_truth: dict[int, np.ndarray]) -> np.ndarray | None:
    """Ground truth Sim(3)-aligned onto the estimate ``(M, 4, 4)``, NaN for frames without it; None if < 3."""
    idx = [k for k, i in enumerate(traj.frame_indices) if int(i) in ground_truth]
    if len(idx) < 3:
        return None
    gt = np.stack([ground_truth[int(traj.frame_indices[k])] for k in idx])
    try:
        sim = umeyama_alignment(gt[:, :3, 3], traj.T_world_from_cam[idx, :3, 3])
    except ValueError:
        return None
    out = np.full((len(traj.frame_indices), 4, 4), np.nan)
    out[idx] = sim.apply_to_poses(gt)
    return out


PARTIAL_STEM = "trajectory.partial"


def partial_path(path: Path) -> Path:
    """Where a run writes ``path`` until it succeeds: ``name.partial.ext`` beside it."""
    return path.with_name(f"{path.stem}.partial{path.suffix}")


def publish(partial: Path, final: Path) -> None:
    """Move a finished output into place (atomic on one file system)."""
    try:
        partial.replace(final)
    except OSError as e:
        raise OutputError(f"{final}: cannot move the finished file into place ({e.strerror or e})") from None


def _keep_partial(writer: TrajectoryWriter, keep: bool = True) -> None:
    """After a failure: say where this run's poses are, or remove the partial files (empty, or not ``keep``)."""
    writer.close()
    if writer.count and keep:
        log.warning("this run's %d poses so far: %s, %s (earlier results in %s untouched)", writer.count,
                    writer.tum_path, writer.kitti_path, writer.out_dir)
    else:
        for p in (writer.tum_path, writer.kitti_path):
            p.unlink(missing_ok=True)


def run_sequence(
    reader: SequenceReader,
    estimator: WindowEstimator,
    out_dir: str | Path,
    config: OdometryConfig | None = None,
    recorder=None,
    mcap=None,
    alignment: Alignment = Alignment.SIM3,
    progress=None,
    sequence_ba=None,
) -> RunResult:
    """Run VO over ``reader`` with ``estimator``; outputs in ``out_dir`` (see the module docstring).
    ``sequence_ba``: a :class:`vo.frontend.bundle.SequenceAdjuster` that sees every frame and adjusts the pose
    graph's trajectory once at the end."""
    out_dir = Path(out_dir)
    hooks = _RunHooks(reader, None, recorder, mcap)
    odo = VisualOdometry(estimator, config, on_window=hooks)
    if len(reader) < odo.N:
        raise InputError(f"the sequence has {len(reader)} frames, fewer than the window of {odo.N}", reader.source)
    writer = hooks.writer = TrajectoryWriter(out_dir, stem=PARTIAL_STEM)
    if recorder is not None and recorder.enabled:
        recorder.log_static_setup(reader.intrinsics)
        for w in getattr(reader, "warnings", []):
            recorder.log_warning(w)
    t_start = time.perf_counter()
    decode_s = 0.0
    frames = iter(reader)
    try:
        while True:
            t0 = time.perf_counter()
            try:
                frame = next(frames)
            except StopIteration:
                break
            decode_s += time.perf_counter() - t0
            hooks.remember(frame)
            odo.track(frame)
            if sequence_ba is not None:
                sequence_ba.observe(frame)
            if progress is not None:
                progress.update(1)
        traj = odo.finish()
        t0 = time.perf_counter()
        if mcap is not None:  # MCAP is append-only: the tail of the window gets its final poses
            for k in range(mcap.count, len(traj.frame_indices)):
                mcap.write(float(traj.timestamps[k]), traj.T_world_from_cam[k])
        hooks.output_s += time.perf_counter() - t0
        if sequence_ba is not None:
            traj = replace(traj, T_world_from_cam=sequence_ba.adjust(traj.frame_indices, traj.T_world_from_cam,
                                                                     traj.keyframe_indices))
    except InputError as e:
        # Poses of a run where every window was held are no estimate at all: not kept.
        _keep_partial(writer, keep=odo.window_quality["held"] < odo.windows or not odo.windows)
        if e.path is None:  # the odometry's complaints are about the sequence: name it
            raise InputError(e.reason, reader.source) from None
        raise
    except BaseException:
        _keep_partial(writer)
        raise
    writer.close()
    if recorder is not None and recorder.enabled:
        t0 = time.perf_counter()
        _record_final(recorder, traj, odo, reader.ground_truth)
        if sequence_ba is not None:  # at the last frame: what the sequence adjustment changed
            recorder.log_scalars({f"sequence_ba/{k}": v for k, v in sequence_ba.stats.items()})
        hooks.record_s += time.perf_counter() - t0
    total_s = time.perf_counter() - t_start

    comparison = None
    if reader.ground_truth:
        gt_ids = sorted(reader.ground_truth)
        ts_of = dict(zip(reader.indices.tolist(), reader.timestamps.tolist(), strict=True))
        t_gt = np.array([ts_of[i] for i in gt_ids])
        T_gt = np.stack([reader.ground_truth[i] for i in gt_ids])
        try:
            comparison = compare_trajectories(traj.timestamps, traj.T_world_from_cam, t_gt, T_gt, alignment,
                                              max_diff=1e-6)
        except (InputError, DegenerateGeometryError) as e:
            log.warning("no comparison with ground truth: %s", e)
    n = len(traj.frame_indices)
    summary: dict[str, Any] = {
        "sequence": reader.name,
        "format": str(reader.format.value if hasattr(reader.format, "value") else reader.format),
        "frames": n,
        "keyframes": int(len(traj.keyframe_indices)),
        "windows": odo.windows,
        "window_size": odo.N,
        "window_stride": odo.stride,
        "graph_edges": len(odo.graph.edges()),
        "time_s": {
            "total": total_s,
            "decode": decode_s,
            "network": odo.timings["frontend"],
            "keyframes": odo.timings["keyframes"],
            "graph": odo.timings["graph"],
            "output": hooks.output_s,
            "record": hooks.record_s,
        },
        "frames_per_s": n / total_s if total_s > 0 else None,
        "window_quality": dict(odo.window_quality),
        "windows_rejected": odo.window_quality["held"],
        "degenerate_frames": dict(odo.degenerate_frames),
        "warnings": list(getattr(reader, "warnings", [])) + odo.warnings + list(getattr(estimator, "warnings", [])),
    }
    if hasattr(estimator, "summary") and callable(estimator.summary):  # a refinement's before/after figures
        summary["refine"] = estimator.summary()
    if sequence_ba is not None:
        summary["sequence_ba"] = dict(sequence_ba.stats)
        summary["time_s"]["sequence_ba"] = sequence_ba.stats.get("time_s", 0.0)
    if comparison is not None:
        summary["metrics"] = comparison.to_dict()
    # Final files last, each by an atomic rename: until here an earlier run's files are untouched.
    write_tum(out_dir / "trajectory.tum", traj.timestamps, traj.T_world_from_cam)
    write_kitti(out_dir / "trajectory.kitti", traj.T_world_from_cam)
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=2))
    for p in (writer.tum_path, writer.kitti_path):
        p.unlink(missing_ok=True)
    return RunResult(traj, comparison, summary, out_dir, odo.graph.edges(), odo.graph, hooks.landmarks)
