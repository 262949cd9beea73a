"""``vo compare`` end to end on trajectory files written by the test."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipelines.cli import main
from vo.geometry import Sim3, se3_from_Rt, so3_exp
from vo.metrics import Alignment, DeltaUnit, rpe
from vo.trajio import read_tum, write_kitti, write_tum


@pytest.fixture
def gt_traj():
    rng = np.random.default_rng(0)
    n = 60
    T = [se3_from_Rt(np.eye(3), np.zeros(3))]
    for _ in range(n - 1):
        step = se3_from_Rt(
            so3_exp(rng.normal(scale=0.04, size=3)),
            np.array([0.0, 0.0, 0.2]) + rng.normal(scale=0.05, size=3),
        )
        T.append(T[-1] @ step)
    return 1000.0 + np.arange(n) * 0.1, np.stack(T)


SIM = Sim3(0.3, so3_exp(np.array([0.2, 1.0, -0.5])), np.array([3.0, -1.0, 2.0]))  # scaled, rotated, moved


def run(capsys, *argv):
    rc = main(["compare", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_similarity_copy_scores_zero_with_sim3_only(tmp_path, capsys, gt_traj):
    t, T = gt_traj
    gt, est = tmp_path / "gt.tum", tmp_path / "est.tum"
    write_tum(gt, t, T)
    write_tum(est, t + 0.003, SIM.apply_to_poses(T))  # 3 ms clock offset, within --max-diff
    out_json, out_png = tmp_path / "sim3.json", tmp_path / "plot.png"
    rc, out, _ = run(capsys, est, gt, "--json", out_json, "--plot", out_png)
    assert rc == 0
    res = json.loads(out_json.read_text())
    assert res["n_matched"] == len(t) and res["ate"]["alignment"] == "sim3"
    assert (
        res["ate"]["rmse"] < 1e-6
        and res["rpe"]["trans_m"]["max"] < 1e-6
        and res["rpe"]["rot_deg"]["max"] < 1e-4
    )
    assert res["ate"]["transform"]["scale"] == pytest.approx(1 / SIM.scale, rel=1e-6)
    assert len(res["ate"]["errors"]) == len(t)
    assert "ATE (m)" in out and "RPE (deg)" in out

    rc, _, _ = run(capsys, est, gt, "--align", "se3", "--json", tmp_path / "se3.json")
    assert rc == 0
    se3 = json.loads((tmp_path / "se3.json").read_text())
    assert se3["ate"]["rmse"] > 0.5 and se3["rpe"]["trans_m"]["rmse"] > 0.05  # the scale is wrong by 3.3×

    img = cv2.imread(str(out_png), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 400
    assert img.std() > 10 and (img < 128).mean() > 0.005  # lines and text, not a blank canvas


def test_kitti_files_and_metric_delta(tmp_path, capsys, gt_traj):
    t, T = gt_traj
    rng = np.random.default_rng(1)
    noisy = T @ se3_from_Rt(
        so3_exp(rng.normal(scale=0.01, size=(len(T), 3))), rng.normal(scale=0.02, size=(len(T), 3))
    )
    gt, est = tmp_path / "gt.txt", tmp_path / "est.txt"
    write_kitti(gt, T)
    write_kitti(est, noisy)
    out_json = tmp_path / "r.json"
    rc, out, _ = run(
        capsys, est, gt, "--delta", "1.5", "--delta-unit", "m", "--max-diff", "0.5", "--json", out_json
    )
    assert rc == 0, out
    res = json.loads(out_json.read_text())
    want = rpe(noisy, T, delta=1.5, unit=DeltaUnit.METERS, alignment=Alignment.SIM3)
    assert res["n_matched"] == len(T) and res["rpe"]["delta_unit"] == "m"
    assert res["rpe"]["trans_m"]["rmse"] == pytest.approx(want.trans.rmse, abs=1e-7)
    assert res["rpe"]["rot_deg"]["median"] == pytest.approx(want.rot_deg.median, abs=1e-5)
    assert 0.01 < res["ate"]["rmse"] < 0.1


def test_explicit_format_and_kitti_indices(tmp_path, capsys, gt_traj):
    _, T = gt_traj
    gt, est = tmp_path / "gt.tum", tmp_path / "est.kitti"
    write_tum(gt, np.arange(len(T), dtype=float), T)  # stamps 0, 1, 2, … as KITTI frame indices
    write_kitti(est, SIM.apply_to_poses(T[:40]))
    rc, out, err = run(
        capsys, est, gt, "--format-est", "kitti", "--format-gt", "tum", "--json", tmp_path / "r.json"
    )
    assert rc == 0, err
    res = json.loads((tmp_path / "r.json").read_text())
    assert (res["n_matched"], res["n_est"], res["n_gt"]) == (40, 40, len(T))
    assert res["ate"]["rmse"] < 1e-6
    rc, _, err = run(capsys, est, gt, "--format-est", "tum")
    assert rc != 0 and "expected 8 numbers, got 12" in err


def test_bad_input_gives_one_line_errors(tmp_path, capsys, gt_traj):
    t, T = gt_traj
    gt = tmp_path / "gt.tum"
    write_tum(gt, t, T)

    rc, _, err = run(capsys, tmp_path / "missing.tum", gt)
    assert rc != 0 and err.count("\n") == 1 and "missing.tum" in err and "not found" in err

    lines = gt.read_text().splitlines()
    lines[2] = lines[2].replace(lines[2].split()[3], "abc")
    bad = tmp_path / "bad.tum"
    bad.write_text("\n".join(lines) + "\n")
    rc, _, err = run(capsys, bad, gt)
    assert rc != 0 and err.count("\n") == 1 and "bad.tum" in err and "line 3" in err

    late = tmp_path / "late.tum"
    write_tum(late, t + 500.0, T)
    rc, _, err = run(capsys, late, gt)
    assert rc != 0 and err.count("\n") == 1 and "within 0.02 s" in err and "late.tum" in err

    rc, _, err = run(capsys, gt, gt, "--delta", "1000")
    assert rc != 0 and err.count("\n") == 1 and "no pose pair" in err

    rc, _, err = run(capsys, gt, gt, "--json", tmp_path / "no" / "dir" / "r.json")
    assert rc != 0 and err.count("\n") == 1 and "r.json" in err


def test_json_round_trip_matches_written_file(tmp_path, capsys, gt_traj):
    # The estimate written and read back (9 decimals) still scores against the original poses.
    t, T = gt_traj
    path = tmp_path / "x.tum"
    write_tum(path, t, T)
    t2, T2 = read_tum(path)
    np.testing.assert_allclose(T2, T, atol=1e-8)
    rc, _, _ = run(capsys, path, path, "--align", "none", "--json", tmp_path / "r.json")
    assert rc == 0
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["ate"]["rmse"] == 0.0 and res["ate"]["percent_of_path"] == 0.0
    assert res["ate"]["path_length_m"] == pytest.approx(
        float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum()), rel=1e-7
    )
