"""Crash safety: ``vo run`` and ``vo train`` killed with SIGKILL at seeded random moments, in subprocesses.

After each kill: an earlier run's files in the same ``--out`` are byte-identical, this run's partial trajectory
files and recording read back (poses on the ground truth), the last checkpoint loads, and ``--resume`` continues
to the same weights as an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.rrd_rows import read_rows, with_component
from vo.metrics import Alignment, ate
from vo.readers import open_sequence
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout
from vo.trajio import read_kitti, read_tum

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
FRAMES = 64


def vo_process(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipelines.cli", *argv], cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def lines_in(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def kill(proc: subprocess.Popen) -> bool:
    """SIGKILL; True if the process was still running (else it had finished on its own)."""
    running = proc.poll() is None
    if running:
        proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    return running


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=FRAMES, width=160, height=120, seed=5)
    return write_tum_layout(generate_sequence(cfg), tmp_path_factory.mktemp("seq") / "synthetic")


def is_atomic_temp(name: str) -> bool:
    """An atomic write's hidden ``.<name>.tmp<pid>`` that a SIGKILL left before its rename."""
    return name.startswith(".") and ".tmp" in name


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())
            if p.is_file() and ".partial" not in p.name and not is_atomic_temp(p.name)}


@pytest.mark.slow
def test_sigkilled_vo_run_keeps_earlier_results_and_readable_partials(sequence, tmp_path):
    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    argv = ["run", str(sequence), "--frontend", "oracle", "--out", str(out), "--save", str(rrd), "--no-progress"]
    t0 = time.perf_counter()
    first = vo_process(*argv)
    assert first.wait(timeout=300) == 0, first.stderr.read()
    duration = time.perf_counter() - t0
    before, rrd_before = snapshot(out), rrd.read_bytes()
    _, T_first = read_tum(out / "trajectory.tum")
    gt_reader = open_sequence(sequence)
    gt = np.stack([gt_reader.ground_truth[i] for i in range(FRAMES)])

    rng = np.random.default_rng(11)
    partial_tum, partial_rrd = out / "trajectory.partial.tum", tmp_path / "run.partial.rrd"
    # Kill moments: once the partial trajectory holds a random number of poses, and at a random time.
    moments = [("poses", int(rng.integers(8, 30))), ("poses", int(rng.integers(30, 60))),
               ("seconds", float(rng.uniform(0.3, 1.0) * duration))]
    for kind, at in moments:
        proc = vo_process(*argv)
        t0 = time.perf_counter()
        while proc.poll() is None:
            if (kind == "poses" and lines_in(partial_tum) >= at) or (kind == "seconds" and
                                                                     time.perf_counter() - t0 >= at):
                break
            time.sleep(0.005)
        killed = kill(proc)
        after = snapshot(out)
        # A kill between an atomic write and its rename leaves the hidden temp file of an output, never a torn one.
        assert all(any(name.startswith(p.split(".tmp")[0][1:]) for name in before)
                   for p in os.listdir(out) if is_atomic_temp(p))
        if not killed or after != before:
            # Finished, or killed during the final renames: each file is the earlier one or a complete new one.
            for name in after:
                assert after[name] == before[name] or name in ("trajectory.tum", "trajectory.kitti",
                                                               "summary.json", "comparison.png")
            assert len(read_tum(out / "trajectory.tum")[0]) == len(read_kitti(out / "trajectory.kitti")) == FRAMES
            assert json.loads((out / "summary.json").read_text())["frames"] == FRAMES
            continue
        assert rrd.read_bytes() == rrd_before  # the earlier recording is untouched
        if partial_tum.exists() and any(l.strip() and not l.startswith(b"#")
                                        for l in partial_tum.read_bytes().splitlines()):
            # (killed before the first window left the file with its header only: nothing to read yet)
            ts, T = read_tum(partial_tum)
            n = len(ts)
            assert lines_in(out / "trajectory.partial.kitti") in (n, n - 1)  # tum is written first
            if (out / "trajectory.partial.kitti").stat().st_size:
                assert np.allclose(read_kitti(out / "trajectory.partial.kitti"), T[: lines_in(
                    out / "trajectory.partial.kitti")], atol=1e-6)
            assert np.allclose(ts, gt_reader.timestamps[:n], atol=1e-6)
            if n >= 8:
                r = ate(T, gt[:n], Alignment.SIM3)
                assert r.rmse / r.path_length < 0.01  # the oracle's poses, whole lines only
        if partial_rrd.exists() and partial_rrd.stat().st_size:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # no footer after a kill: the chunk stream is still there
                rows = read_rows(partial_rrd)
            frames = {r["frame"] for r in with_component(rows.get("/world/camera/est", []),
                                                         "Transform3D:translation")}
            assert frames <= set(range(FRAMES))

    # A new run over the killed ones: the same results, the partial files gone.
    again = vo_process(*argv)
    assert again.wait(timeout=300) == 0, again.stderr.read()
    _, T_again = read_tum(out / "trajectory.tum")
    assert np.allclose(T_again, T_first, atol=1e-9)
    assert not partial_tum.exists() and not partial_rrd.exists()
    assert json.loads((out / "summary.json").read_text())["frames"] == FRAMES


TINY = {"image_size": 32, "grid_size": 4, "encoder": {"cnn_widths": [8, 16, 32]},
        "dit": {"depth": 1, "hidden": 32, "heads": 2}, "pose": {"hidden": 32},
        "render": {"hidden": 32, "heads": 2, "layers": 1}}
STEPS = 12


@pytest.mark.slow
def test_sigkilled_vo_train_resumes_to_the_uninterrupted_weights(tmp_path):
    from models.checkpoint import load_checkpoint

    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))

    def args(out: Path, *extra: str) -> list[str]:
        return ["train", "--out", str(out), "--steps", str(STEPS), "--model-config", str(cfg), "--batch-size", "2",
                "--ckpt-every", "1", "--seed", "3", "--no-progress", *extra]

    reference = tmp_path / "ref"
    # In a subprocess like the killed run: the same thread count, so the same float reductions (in-process, the
    # weights matched only when an earlier test had set torch's threads to the subprocesses' 1).
    uninterrupted = subprocess.run([sys.executable, "-m", "pipelines.cli", *args(reference)], cwd=REPO, env=ENV,
                                   capture_output=True, text=True, timeout=300)
    assert uninterrupted.returncode == 0, uninterrupted.stderr
    ref = load_checkpoint(reference / "checkpoint.pt")

    rng = np.random.default_rng(5)
    out = tmp_path / "killed"
    proc = vo_process(*args(out))
    ckpt = out / "checkpoint.pt"
    while proc.poll() is None and not ckpt.exists():
        time.sleep(0.005)
    time.sleep(float(rng.uniform(0.0, 0.5)))  # somewhere in the following steps (or inside a checkpoint write)
    killed = kill(proc)
    got = load_checkpoint(ckpt)  # never half-written: written to a temporary file and renamed
    assert 1 <= got["step"] <= STEPS
    stray = [p.name for p in out.iterdir() if p.name not in ("checkpoint.pt", "metrics.csv")]
    assert all(".tmp" in s for s in stray), stray

    resumed = subprocess.run([sys.executable, "-m", "pipelines.cli", *args(out, "--resume")], cwd=REPO, env=ENV,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    final = load_checkpoint(ckpt)
    assert final["step"] == STEPS
    for k, v in ref["model"].items():
        assert torch.equal(v, final["model"][k]), k
    steps = [json.loads(json.dumps(r)) for r in (out / "metrics.csv").read_text().splitlines()[1:]]
    assert len(steps) == STEPS  # rows past the last checkpoint were rewritten, not duplicated
    assert killed or got["step"] == STEPS
