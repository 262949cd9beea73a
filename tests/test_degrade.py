"""``benchmarks/degrade.py``: the degraded copy reads like the original, with every image changed and nothing else."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from vo.readers import open_sequence
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout

DEGRADE = Path(__file__).resolve().parents[1] / "benchmarks" / "degrade.py"


def _run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(DEGRADE), *map(str, args)], capture_output=True, text=True)


def test_the_degraded_copy_has_the_same_frames_cameras_and_truth_with_other_pixels(tmp_path):
    seq = generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=6, width=160, height=120, seed=1))
    write_tum_layout(seq, tmp_path / "seq")
    done = _run(tmp_path / "seq", tmp_path / "deg", "--seed", "3")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"6 images degraded into {tmp_path / 'deg'}"
    a, b = open_sequence(tmp_path / "seq"), open_sequence(tmp_path / "deg")
    fa, fb = list(a), list(b)
    assert len(fa) == len(fb) == 6
    for x, y in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(x.intrinsics.K, y.intrinsics.K)
        assert x.image.shape == y.image.shape
        diff = np.abs(x.image.astype(int) - y.image)
        assert diff.mean() > 3.0  # blur, exposure and noise: every frame changed (measured 6–15 grey levels)
    assert (tmp_path / "deg" / "groundtruth.txt").is_symlink()
    assert a.ground_truth.keys() == b.ground_truth.keys() and len(a.ground_truth) == 6
    for i, T in a.ground_truth.items():
        np.testing.assert_array_equal(T, b.ground_truth[i])
    # Same seed, same bytes.
    again = _run(tmp_path / "seq", tmp_path / "deg2", "--seed", "3")
    assert again.returncode == 0
    png = sorted((tmp_path / "deg" / "rgb").iterdir())[0]
    assert png.read_bytes() == (tmp_path / "deg2" / "rgb" / png.name).read_bytes()


def test_an_existing_output_folder_is_refused_in_one_line(tmp_path):
    (tmp_path / "seq").mkdir()
    (tmp_path / "out").mkdir()
    done = _run(tmp_path / "seq", tmp_path / "out")
    assert done.returncode == 2 and done.stderr.strip().count("\n") == 0
    assert str(tmp_path / "out") in done.stderr and "exists" in done.stderr
    missing = _run(tmp_path / "nope", tmp_path / "new")
    assert missing.returncode == 2 and "not a folder" in missing.stderr and not (tmp_path / "new").exists()
