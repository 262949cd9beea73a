"""The VO machinery end to end: window estimates → scale propagation → GTSAM graph → trajectory files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipelines.cli import main as vo_main
from vo.errors import InputError
from vo.geometry import se3_from_Rt, so3_exp
from vo.metrics import Alignment, ate
from vo.odometry import GroundTruthEstimator, KeyframePolicy, OdometryConfig, VisualOdometry, interpolate_pose
from vo.readers import open_sequence
from vo.runner import run_sequence
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout
from vo.trajio import read_kitti, read_tum


@pytest.fixture(scope="module")
def synthetic_sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("seq") / "traj"
    seq = generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=48, width=160, height=120, seed=3))
    write_tum_layout(seq, root)
    return root, seq


def gt_of(seq):
    return seq.T_world_from_cam


def test_oracle_windows_recover_trajectory_through_vo_run(synthetic_sequence, tmp_path, capsys):
    root, seq = synthetic_sequence
    out = tmp_path / "out"
    assert vo_main(["run", str(root), "--frontend", "oracle", "--out", str(out), "--no-record", "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 48 and summary["windows"] >= 11
    # Sim(3) ATE below 0.1 % of the path length: scale propagates exactly through the overlaps.
    assert summary["metrics"]["ate"]["percent_of_path"] < 0.1
    ts, T = read_tum(out / "trajectory.tum")
    assert np.allclose(ts, seq.timestamps, atol=1e-6)
    assert len(read_kitti(out / "trajectory.kitti")) == 48
    result = ate(T, gt_of(seq), Alignment.SIM3)
    assert result.rmse / result.path_length * 100 < 0.1
    assert np.allclose(T[0], np.eye(4), atol=1e-6)  # world = first camera
    assert "ATE" in capsys.readouterr().out


def test_scale_propagates_across_windows(synthetic_sequence, tmp_path):
    root, seq = synthetic_sequence
    res = run_sequence(open_sequence(root), GroundTruthEstimator(6), tmp_path, OdometryConfig(window_stride=2))
    T = res.trajectory.T_world_from_cam
    # One global scale: the estimate's step lengths are a constant multiple of the ground truth's.
    steps_est = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=-1)
    steps_gt = np.linalg.norm(np.diff(gt_of(seq)[:, :3, 3], axis=0), axis=-1)
    ratio = steps_est / steps_gt
    assert ratio.std() / ratio.mean() < 1e-6


def test_keyframes_and_interpolation_give_every_frame_a_pose(synthetic_sequence, tmp_path):
    root, seq = synthetic_sequence
    cfg = OdometryConfig(keyframes=KeyframePolicy.PARALLAX, min_parallax_px=6.0, max_frame_gap=4)
    res = run_sequence(open_sequence(root), GroundTruthEstimator(6), tmp_path, cfg)
    traj = res.trajectory
    assert len(traj.frame_indices) == 48 and len(traj.keyframe_indices) < 48
    assert traj.keyframe_indices[-1] == 47  # the last frame is always a keyframe
    r = ate(traj.T_world_from_cam, gt_of(seq), Alignment.SIM3)
    assert r.rmse / r.path_length * 100 < 1.0  # interpolated frames of a smooth path


def test_interpolate_pose_midpoint():
    Ta = np.eye(4)
    Tb = se3_from_Rt(so3_exp(np.array([0, 0, 0.4])), np.array([2.0, 0, 0]))
    Tm = interpolate_pose(Ta, Tb, 0.0, 1.0, 0.5, 0, 2, 1)
    assert np.allclose(Tm[:3, 3], [1, 0, 0]) and np.allclose(Tm[:3, :3], so3_exp(np.array([0, 0, 0.2])))


class ExplodingEstimator(GroundTruthEstimator):
    def __init__(self, after: int):
        super().__init__(8)
        self.calls, self.after = 0, after

    def estimate(self, frames):
        self.calls += 1
        if self.calls > self.after:
            raise RuntimeError("estimator crashed")
        return super().estimate(frames)


class CorruptingEstimator(GroundTruthEstimator):
    """The oracle with each window's last frame thrown 0.5 (of the window's extent) sideways and turned 20°, the
    way a front-end's unsolved frame would be; ``flag`` marks that frame unreliable."""

    def __init__(self, flag: bool):
        super().__init__(8)
        self.flag = flag

    def estimate(self, frames):
        est = super().estimate(frames)
        est.T_win_from_cam[-1] = est.T_win_from_cam[-1] @ se3_from_Rt(so3_exp(np.array([0.0, 0.35, 0.0])),
                                                                      np.array([0.5, 0.0, 0.0]))
        if self.flag:
            est.reliable = np.arange(len(frames)) < len(frames) - 1
        return est


def test_frames_the_estimator_could_not_determine_barely_pull_the_graph(synthetic_sequence, tmp_path):
    """Each frame is some window's corrupted last frame once and an exact frame of the next one: flagged, the
    exact edges win (the error drops by far, and the overlap's scale ignores it); unflagged, the corruption is
    averaged in."""
    root, seq = synthetic_sequence
    err = {}
    for flag in (False, True):
        res = run_sequence(open_sequence(root), CorruptingEstimator(flag), tmp_path / str(flag))
        # The sequence's last frame is only ever a corrupted one: it is left out.
        r = ate(res.trajectory.T_world_from_cam[:-1], gt_of(seq)[:-1], Alignment.SIM3)
        err[flag] = r.rmse / r.path_length * 100
    assert err[True] < 0.5 and err[True] < 0.2 * err[False], err


class FirstWindowUnsureEstimator(GroundTruthEstimator):
    """The oracle, its first window flagged as determining no frame but the reference."""

    def __init__(self):
        super().__init__(8)
        self.calls = 0

    def estimate(self, frames):
        est = super().estimate(frames)
        self.calls += 1
        if self.calls == 1:
            est.reliable = np.arange(len(frames)) == 0
        return est


def test_a_first_window_with_only_its_reference_determined_keeps_its_scale(synthetic_sequence, tmp_path):
    root, seq = synthetic_sequence
    res = run_sequence(open_sequence(root), FirstWindowUnsureEstimator(), tmp_path)
    r = ate(res.trajectory.T_world_from_cam, gt_of(seq), Alignment.SIM3)
    assert r.rmse / r.path_length * 100 < 0.1
    # The first window's extent (not a zero one) sets the scale: its farthest camera at distance 1.
    assert np.linalg.norm(res.trajectory.T_world_from_cam[:8, :3, 3], axis=-1).max() == pytest.approx(1.0, rel=1e-3)


class JumpEstimator(GroundTruthEstimator):
    """The oracle blind across a capture jump after frame ``jump``: a window whose reference is before it leaves
    the frames after it undetermined, their centres shrunk 100× towards the reference (as the rays' centres of
    ngp_fox's jump frames were)."""

    def __init__(self, jump: int):
        super().__init__(8)
        self.jump = jump

    def estimate(self, frames):
        est = super().estimate(frames)
        ids = np.array([f.index for f in frames])
        if ids[0] <= self.jump:
            blind = ids > self.jump
            T = est.T_win_from_cam
            T[blind, :3, 3] = T[0, :3, 3] + 0.01 * (T[blind, :3, 3] - T[0, :3, 3])
            est.reliable = ~blind
        return est


def test_a_window_after_a_jump_continues_the_scale_of_the_steps_before(synthetic_sequence, tmp_path):
    """The first window past the jump shares only undetermined frames with the estimate: its scale follows the
    steps before (fitted to the undetermined frames, every step after the jump came out about 100× short)."""
    root, seq = synthetic_sequence
    res = run_sequence(open_sequence(root), JumpEstimator(17), tmp_path)
    steps = np.linalg.norm(np.diff(res.trajectory.T_world_from_cam[:, :3, 3], axis=0), axis=-1)
    steps_gt = np.linalg.norm(np.diff(gt_of(seq)[:, :3, 3], axis=0), axis=-1)
    ratio = steps / steps_gt  # (47,): step k is frame k → k + 1
    before, after = np.median(ratio[:16]), np.median(ratio[24:])
    assert 0.5 < after / before < 2.0, (before, after)
    assert any("scale continued" in w for w in res.summary["warnings"])


def test_crash_keeps_every_pose_written_so_far(synthetic_sequence, tmp_path):
    root, seq = synthetic_sequence
    with pytest.raises(RuntimeError, match="crashed"):
        run_sequence(open_sequence(root), ExplodingEstimator(after=5), tmp_path)
    ts, T = read_tum(tmp_path / "trajectory.partial.tum")
    # Five windows of 8 with stride 4: frames 0..19 have left the window and were written.
    assert len(ts) >= 16 and len(read_kitti(tmp_path / "trajectory.partial.kitti")) == len(ts)
    assert not (tmp_path / "trajectory.tum").exists()  # final names only for a finished run
    r = ate(T, gt_of(seq)[: len(T)], Alignment.SIM3)
    assert r.rmse / r.path_length * 100 < 0.1


def test_streaming_api_rejects_short_sequences_and_reordered_frames(synthetic_sequence):
    root, _ = synthetic_sequence
    frames = list(open_sequence(root, end=5))
    odo = VisualOdometry(GroundTruthEstimator(8))
    for f in frames:
        odo.track(f)
    with pytest.raises(InputError, match="fewer than the window"):
        odo.finish()
    odo = VisualOdometry(GroundTruthEstimator(8))
    odo.track(frames[3])
    with pytest.raises(InputError, match="not after"):
        odo.track(frames[1])


def test_cli_bad_input_is_one_line(synthetic_sequence, tmp_path, capsys):
    root, _ = synthetic_sequence
    code = vo_main(["run", str(root), "--end", "5", "--frontend", "oracle", "--out", str(tmp_path / "o"),
                    "--no-record", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and "fewer than the window" in err and len(err.splitlines()) == 1 and "Traceback" not in err
    code = vo_main(["run", str(tmp_path / "missing"), "--frontend", "oracle", "--no-record"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and "missing" in err and len(err.splitlines()) == 1


def test_unwritable_output_fails_before_the_run(synthetic_sequence, tmp_path, capsys):
    root, _ = synthetic_sequence
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code = vo_main(["run", str(root), "--frontend", "oracle", "--out", str(blocker / "sub"), "--no-record",
                    "--no-progress"])
    err = capsys.readouterr().err
    assert code != 0 and "cannot create the output folder" in err


def test_opencv_frontend_on_synthetic_sequence(tmp_path):
    from vo.frontend.opencv import FeatureKind, OpenCVWindowEstimator

    seq = generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=48, width=320, height=240, seed=3))
    write_tum_layout(seq, tmp_path / "seq")
    for kind, limit in ((FeatureKind.KLT, 2.0), (FeatureKind.SIFT, 6.0)):
        res = run_sequence(open_sequence(tmp_path / "seq"), OpenCVWindowEstimator(8, kind), tmp_path / "o",
                           OdometryConfig(keyframes=KeyframePolicy.TRACKS))
        assert res.comparison.ate.percent_of_path < limit, kind


def test_sim3_graph_keeps_exact_windows_exact(synthetic_sequence, tmp_path):
    root, seq = synthetic_sequence
    out = tmp_path / "sim3"
    assert vo_main(["run", str(root), "--frontend", "oracle", "--sim3", "--out", str(out), "--no-record",
                    "--no-progress"]) == 0
    _, T = read_tum(out / "trajectory.tum")
    r = ate(T, gt_of(seq), Alignment.SIM3)
    assert r.rmse / r.path_length * 100 < 0.1
