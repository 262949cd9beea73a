"""Failure behaviour: one-line errors naming the option or file, degenerate input detected and reported,
rejected windows skipped by the graph, and a failed run that leaves an earlier run's files as they were."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines.cli import main as vo_main
from tests.rrd_rows import read_rows, with_component
from vo.errors import ConfigError, InputError
from vo.odometry import GroundTruthEstimator, OdometryConfig, VisualOdometry, WindowQuality
from vo.readers import open_sequence
from vo.runner import run_sequence
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout
from vo.trajio import read_tum

W, H = 160, 120


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=32, width=W, height=H, seed=3)
    return write_tum_layout(generate_sequence(cfg), tmp_path_factory.mktemp("seq") / "synthetic")


def copy_with_images(src: Path, dst: Path, image_for) -> Path:
    """A copy of a TUM-layout sequence whose k-th image (in rgb.txt order) is ``image_for(k, image)``."""
    shutil.copytree(src, dst)
    rows = [ln.split() for ln in (dst / "rgb.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    for k, (_, rel) in enumerate(rows):
        img = cv2.imread(str(dst / rel))
        cv2.imwrite(str(dst / rel), image_for(k, img))
    return dst


def run_cli(capsys, *argv: str) -> tuple[int, str]:
    rc = vo_main(list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    return rc, (err[-1] if err else "")


# ------------------------------------------------------------------------------------------ option checks

RUN_CASES = [
    (["--window", "1"], "--window must be an integer ≥ 2, got 1"),
    (["--frontend", "network", "--window", "100"], "--window must be in 2…8"),
    (["--window-stride", "-2"], "--window-stride must be an integer ≥ 1, got -2"),
    (["--window-stride", "0"], "--window-stride must be an integer ≥ 1, got 0"),
    (["--window", "8", "--window-stride", "7"], "--window-stride 7 leaves fewer than 2 frames"),
    (["--device", "gpu0"], "--device: unknown device 'gpu0'"),
    (["--stride", "0"], "--stride must be an integer ≥ 1, got 0"),
    (["--start", "-1"], "--start must be an integer ≥ 0, got -1"),
    (["--start", "5", "--end", "5"], "--end must be greater than --start (5), got 5"),
    (["--huber", "-1"], "--huber must be a finite number ≥ 0, got -1"),
    (["--min-parallax", "0"], "--min-parallax must be a finite number > 0, got 0"),
    (["--rotation-sigma-deg", "nan"], "--rotation-sigma-deg must be a finite number > 0, got nan"),
    (["--max-features", "0"], "--max-features must be an integer ≥ 8, got 0"),
]


@pytest.mark.parametrize("extra,message", RUN_CASES, ids=[" ".join(c[0]) for c in RUN_CASES])
def test_run_options_fail_before_work_with_one_line(sequence, tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    rc, line = run_cli(capsys, "run", str(sequence), "--frontend", "oracle", "--out", str(out), "--no-record",
                       "--no-progress", *extra)
    assert rc == 2
    assert line.startswith("vo run: error: ") and message in line
    assert not out.exists()  # nothing was written


def test_unavailable_cuda_device_is_named(sequence, tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    rc, line = run_cli(capsys, "run", str(sequence), "--out", str(tmp_path / "o"), "--device", "cuda:0")
    assert rc == 2 and line == "vo run: error: --device cuda:0: CUDA is not available on this machine"


OTHER_CASES = [
    (["eval", "--data", "synthetic:0-1", "--orderings", "0"], "vo eval: error: --orderings must be an integer ≥ 1, got 0"),
    (["eval", "--data", "synthetic:0-1", "--device", "tpu"], "vo eval: error: --device: unknown device 'tpu' (use cpu, cuda, cuda:N or mps)"),
    (["train", "--out", "{tmp}/t", "--batch-size", "0"], "vo train: error: --batch-size must be an integer ≥ 1, got 0"),
    (["train", "--out", "{tmp}/t", "--lr=-1e-3"], "vo train: error: --lr must be a finite number > 0, got -0.001"),
    (["train", "--out", "{tmp}/t", "--object-ratio", "2"],
     "vo train: error: --object-ratio must be a finite number ≥ 0 and ≤ 1, got 2"),
    (["train", "--out", "{tmp}/t", "--device", "cuda:x"], "vo train: error: --device: unknown device 'cuda:x' (use cpu, cuda, cuda:N or mps)"),
    (["compare", "a.txt", "b.txt", "--delta", "0"], "vo compare: error: --delta must be a finite number > 0, got 0"),
    (["synth", "{tmp}/s", "--frames", "0"], "vo synth: error: --frames must be an integer ≥ 1, got 0"),
    (["synth", "{tmp}/s", "--fps", "-30"], "vo synth: error: --fps must be a finite number > 0, got -30"),
    (["demo", "--out", "{tmp}/d", "--frames", "3"], "vo demo: error: --frames must be an integer ≥ 16, got 3"),
]


@pytest.mark.parametrize("argv,line", OTHER_CASES, ids=[" ".join(c[0][:1] + c[0][-2:]) for c in OTHER_CASES])
def test_other_commands_check_their_options(tmp_path, capsys, argv, line):
    rc, got = run_cli(capsys, *[a.format(tmp=tmp_path) for a in argv])
    assert (rc, got) == (2, line)
    assert list(tmp_path.iterdir()) == []


def test_error_lines_carry_no_numpy_reprs():
    e = InputError(f"values {(np.float64(0.5), np.int64(3))} and {np.float32(2)!r}", "x.txt")
    assert str(e) == "x.txt: values (0.5, 3) and 2.0"


def test_symlink_loop_is_not_reported_as_missing(tmp_path, capsys):
    loop = tmp_path / "loop"
    os.symlink(loop, loop)
    rc, line = run_cli(capsys, "run", str(loop), "--out", str(tmp_path / "o"))
    assert (rc, line) == (2, f"vo run: error: {loop}: symbolic link loop")
    rc, line = run_cli(capsys, "compare", str(loop), str(loop))
    assert (rc, line) == (2, f"vo compare: error: {loop}: symbolic link loop")
    broken = tmp_path / "broken"
    os.symlink(tmp_path / "nowhere", broken)
    rc, line = run_cli(capsys, "run", str(broken), "--out", str(tmp_path / "o"))
    assert line == f"vo run: error: {broken}: broken symbolic link (to {tmp_path / 'nowhere'})"


def test_window_stride_checked_by_the_library():
    with pytest.raises(ConfigError, match="window stride must be ≥ 1, got -3"):
        VisualOdometry(GroundTruthEstimator(8), OdometryConfig(window_stride=-3))


# ------------------------------------------------------------------------------------------ degenerate input


def test_identical_frames_are_an_error_not_a_trajectory(sequence, tmp_path, capsys):
    first = cv2.imread(str(sequence / "rgb" / sorted(os.listdir(sequence / "rgb"))[0]))
    seq = copy_with_images(sequence, tmp_path / "same", lambda k, img: first)
    out = tmp_path / "out"
    rc, line = run_cli(capsys, "run", str(seq), "--frontend", "opencv", "--keyframes", "all", "--out", str(out),
                       "--no-record", "--no-progress")
    assert rc == 2
    assert line.startswith(f"vo run: error: {seq}: nothing could be estimated: all 7 windows were rejected")
    assert "are identical images (no motion)" in line
    assert list(out.iterdir()) == []  # no trajectory, and no partial one of held poses


@pytest.mark.parametrize("kind", ["black", "tiny"])
def test_black_and_tiny_frames_are_errors(sequence, tmp_path, capsys, kind):
    make = (lambda k, img: np.zeros_like(img)) if kind == "black" else (lambda k, img: img[:1, :1])
    seq = copy_with_images(sequence, tmp_path / kind, make)
    if kind == "tiny":  # intrinsics of the 1×1 images
        (seq / "intrinsics.yaml").write_text("fx: 1.5\nfy: 1.5\ncx: 0.5\ncy: 0.5\nwidth: 1\nheight: 1\n")
    rc, line = run_cli(capsys, "run", str(seq), "--frontend", "opencv", "--out", str(tmp_path / "o"),
                       "--no-record", "--no-progress")
    assert rc == 2
    if kind == "black":
        assert "nothing could be estimated" in line and "are blank (no texture)" in line
    else:
        assert line.endswith("frame 0: the image is 1×1 px, too small to estimate motion (at least 16×16)")


def test_frozen_tail_is_held_with_a_warning_everywhere(sequence, tmp_path, caplog):
    """Frames 20…31 repeat frame 19 (a stalled camera): their poses stay at frame 19's, and the warning is in
    the log, the recording and summary.json."""
    names = sorted(os.listdir(sequence / "rgb"))
    frozen = cv2.imread(str(sequence / "rgb" / names[19]))
    seq = copy_with_images(sequence, tmp_path / "stall", lambda k, img: frozen if k >= 19 else img)
    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    assert vo_main(["run", str(seq), "--frontend", "oracle", "--out", str(out), "--save", str(rrd),
                    "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["window_quality"]["held"] >= 1 and summary["windows_rejected"] >= 1
    assert summary["degenerate_frames"] == {"blank": 0, "repeated": 12}
    held = [w for w in summary["warnings"] if "are identical images (no motion); poses held" in w]
    assert held
    assert any("identical images" in r.getMessage() and r.levelname == "WARNING" for r in caplog.records)
    _, T = read_tum(out / "trajectory.tum")
    # A held window's new frames sit where the last posed frame was (the oracle knows better: it is not asked).
    moved = np.linalg.norm(T[24:, :3, 3] - T[23, :3, 3], axis=-1)
    assert moved.max() < 1e-6
    logs = with_component(read_rows(rrd)["/log"], "TextLog:text")
    assert [r["TextLog:text"][0] for r in logs if r["TextLog:level"] == ["WARN"]] == held


class NaNOnce(GroundTruthEstimator):
    """The oracle, except that window ``bad`` comes back as NaN."""

    def __init__(self, bad: int):
        super().__init__(8)
        self.calls, self.bad = 0, bad

    def estimate(self, frames):
        est = super().estimate(frames)
        self.calls += 1
        if self.calls == self.bad:
            est.T_win_from_cam = np.full_like(est.T_win_from_cam, np.nan)
        return est


def test_nan_window_is_rejected_and_the_run_goes_on(sequence, tmp_path):
    res = run_sequence(open_sequence(sequence), NaNOnce(bad=3), tmp_path)
    s = res.summary
    assert s["windows_rejected"] == 1 and s["window_quality"]["ok"] == s["windows"] - 1
    assert any("window at frame 8: non-finite pose estimate" in w for w in s["warnings"])
    T = res.trajectory.T_world_from_cam
    assert np.isfinite(T).all() and len(T) == 32
    # The rejected window's new frames (12…15) got no motion of their own: one window stride is missing.
    from vo.metrics import Alignment, ate

    gt = np.stack([open_sequence(sequence).ground_truth[i] for i in range(32)])
    r = ate(T, gt, Alignment.SIM3)
    assert r.rmse / r.path_length < 0.1


class RotationOnly(GroundTruthEstimator):
    def estimate(self, frames):
        est = super().estimate(frames)
        est.quality = WindowQuality.ROTATION_ONLY
        return est


def test_rotation_only_windows_keep_rotations_and_hold_translations(sequence, tmp_path):
    res = run_sequence(open_sequence(sequence), RotationOnly(8), tmp_path)
    T = res.trajectory.T_world_from_cam
    gt = np.stack([open_sequence(sequence).ground_truth[i] for i in range(32)])
    assert res.summary["window_quality"]["rotation_only"] == res.summary["windows"]
    assert np.abs(T[:, :3, 3]).max() < 1e-6  # every camera stays at the first one's centre
    R_rel = T[-1, :3, :3].T @ T[0, :3, :3]
    R_gt = gt[-1, :3, :3].T @ gt[0, :3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R_rel.T @ R_gt) - 1) / 2, -1, 1))) < 0.5


# ------------------------------------------------------------------------------------------ outputs kept


def snapshot(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


@pytest.fixture
def earlier_run(sequence, tmp_path):
    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    assert vo_main(["run", str(sequence), "--frontend", "oracle", "--out", str(out), "--save", str(rrd),
                    "--no-progress"]) == 0
    return out, rrd, snapshot(out), rrd.read_bytes()


@pytest.mark.parametrize("case", ["short sequence", "bad frame", "bad window"])
def test_failure_before_the_first_window_leaves_earlier_files(sequence, tmp_path, capsys, earlier_run, case):
    out, rrd, before, rrd_before = earlier_run
    seq, extra = sequence, []
    if case == "short sequence":
        extra = ["--end", "5"]
    elif case == "bad frame":
        seq = shutil.copytree(sequence, tmp_path / "bad")
        (seq / "rgb" / sorted(os.listdir(seq / "rgb"))[2]).write_bytes(b"not a png")
    else:
        extra = ["--window", "40"]
    rc = vo_main(["run", str(seq), "--frontend", "oracle", "--out", str(out), "--save", str(rrd),
                  "--no-progress", *extra])
    assert rc == 2
    assert snapshot(out) == before and rrd.read_bytes() == rrd_before
    assert not (out / "trajectory.partial.tum").exists()


class Exploding(GroundTruthEstimator):
    def __init__(self, after: int):
        super().__init__(8)
        self.calls, self.after = 0, after

    def estimate(self, frames):
        self.calls += 1
        if self.calls > self.after:
            raise InputError("frame cannot be decoded", frames[0].path)
        return super().estimate(frames)


def test_failure_mid_run_keeps_earlier_files_and_says_where_its_poses_are(sequence, earlier_run, caplog):
    out, _, before, _ = earlier_run
    with pytest.raises(InputError, match="cannot be decoded"):
        run_sequence(open_sequence(sequence), Exploding(after=4), out)
    assert snapshot(out) == {**before, **{k: v for k, v in snapshot(out).items() if "partial" in k}}
    ts, _ = read_tum(out / "trajectory.partial.tum")
    assert len(ts) == 12  # windows 1…4 (stride 4) finalised frames 0…11
    assert any(str(out / "trajectory.partial.tum") in r.getMessage() for r in caplog.records)
