"""TUM and KITTI trajectory files: exact round trips, malformed rows, incremental writing."""

from __future__ import annotations

import numpy as np
import pytest

from vo.errors import InputError
from vo.geometry import se3_from_Rt, so3_exp
from vo.trajio import TrajectoryWriter, read_kitti, read_trajectory, read_tum, write_kitti, write_tum


def poses(rng, n=20):
    return se3_from_Rt(so3_exp(rng.normal(size=(n, 3))), rng.normal(size=(n, 3)) * 10)


def test_tum_round_trip(tmp_path, rng):
    T = poses(rng)
    ts = 1.3e9 + np.arange(20) / 30
    write_tum(tmp_path / "t.tum", ts, T)
    ts2, T2 = read_tum(tmp_path / "t.tum")
    assert np.abs(ts2 - ts).max() < 1e-6 and np.abs(T2 - T).max() < 1e-8
    assert tmp_path.joinpath("t.tum").read_text().splitlines()[0].count(" ") == 7


def test_kitti_round_trip_and_detection(tmp_path, rng):
    T = poses(rng)
    write_kitti(tmp_path / "t.txt", T)
    assert np.abs(read_kitti(tmp_path / "t.txt") - T).max() < 1e-8
    ts, T2 = read_trajectory(tmp_path / "t.txt")
    assert np.array_equal(ts, np.arange(20.0)) and np.abs(T2 - T).max() < 1e-8


@pytest.mark.parametrize(
    "text, message",
    [
        ("0 1 2 3 0 0 0 1\n1 1 2 3 0 0 1\n", "line 2: expected 8 numbers, got 7"),
        ("0 1 2 3 0 0 0 x\n", "line 1: not a number"),
        ("# header\n0 1 2 3 0 0 0 1\n1 1 2 3 0 0 0 0\n", "line 3: zero-length quaternion"),
        ("# only a comment\n", "no poses"),
        ("0 nan 2 3 0 0 0 1\n", "NaN"),
    ],
)
def test_malformed_tum_rows(tmp_path, text, message):
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as e:
        read_tum(path)
    assert str(path) in str(e.value)


def test_missing_file_names_it(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_trajectory(tmp_path / "nope.txt")


def test_incremental_writer_keeps_every_pose(tmp_path, rng):
    T = poses(rng, 5)
    w = TrajectoryWriter(tmp_path / "out")
    for i in range(3):
        w.append(float(i), T[i])
    # Not closed yet: what is on disk already has three full lines.
    assert np.abs(read_tum(w.tum_path)[1] - T[:3]).max() < 1e-8
    assert len(read_kitti(w.kitti_path)) == 3
    w.rewrite(np.arange(5.0), T)
    assert np.abs(read_kitti(w.kitti_path) - T).max() < 1e-8
    assert not list((tmp_path / "out").glob(".*tmp*"))
