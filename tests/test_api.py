"""The Python API of the main job (``vo.api``): what it returns, what it writes, and that ``vo run`` is its caller."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipelines.cli import main as vo_main
from vo.api import Frontend, FrontendOptions, open_sequence, run_vo
from vo.errors import ConfigError
from vo.geometry import umeyama_alignment
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout
from vo.trajio import read_tum


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=20, width=160, height=120, seed=11)
    return write_tum_layout(generate_sequence(cfg), tmp_path_factory.mktemp("api") / "walk")


def test_run_vo_returns_trajectory_summary_and_recording(sequence, tmp_path):
    seq = open_sequence(sequence)
    rrd = tmp_path / "rec" / "walk.rrd"
    run = run_vo(seq, FrontendOptions(Frontend.ORACLE), out_dir=tmp_path / "out", recording=rrd)
    assert run.model_name == "oracle" and run.recording == rrd and rrd.is_file()
    assert not (tmp_path / "rec" / "walk.partial.rrd").exists()
    T = run.trajectory.T_world_from_cam
    assert T.shape == (20, 4, 4) and run.trajectory.frame_indices.tolist() == list(range(20))
    # The oracle's trajectory is the ground truth up to one similarity.
    gt = np.stack([seq.ground_truth[i] for i in range(20)])
    sim = umeyama_alignment(gt[:, :3, 3], T[:, :3, 3])
    np.testing.assert_allclose(sim.apply_to_points(gt[:, :3, 3]), T[:, :3, 3], atol=1e-6)
    assert run.summary["frames"] == 20 and run.summary["metrics"]["ate"]["rmse"] < 1e-6
    assert run.summary == json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(run.outputs) == {"frames", "graph", "comparison"} and all(p.is_file() for p in run.outputs.values())
    _, T_file = read_tum(tmp_path / "out" / "trajectory.tum")
    np.testing.assert_allclose(T_file, T, atol=1e-8)


def test_run_vo_takes_a_path_and_a_name(sequence, tmp_path):
    run = run_vo(sequence, "oracle", out_dir=tmp_path / "o", record=False,
                 export_nerfstudio=tmp_path / "t.json")
    assert run.recording is None and run.outputs["nerfstudio"] == tmp_path / "t.json"
    with pytest.raises(ConfigError, match="unknown front-end 'magic'"):
        run_vo(sequence, "magic", out_dir=tmp_path / "x", record=False)


def test_network_front_end_through_the_api(sequence, tmp_path):
    """The network's windows go through the local bundle adjustment by default; ``refine="none"`` turns it off."""
    run = run_vo(sequence, FrontendOptions("network", window=4), out_dir=tmp_path / "n", record=False)
    assert run.model_name == "small-head-ba" and run.summary["window_size"] == 4
    assert run.summary["refine"]["windows"] == run.summary["windows"]
    assert run.summary["refine"]["median_reproj_after_px"] < run.summary["refine"]["median_reproj_before_px"]
    assert np.isfinite(run.trajectory.T_world_from_cam).all() and run.comparison is not None
    assert run.summary["sequence_ba"]["adjusted"] == 1 and run.summary["sequence_ba"]["frames"] == 20
    plain = run_vo(sequence, FrontendOptions("network", window=4, refine="none", sequence_ba=False),
                   out_dir=tmp_path / "p", record=False)
    assert plain.model_name == "small-head" and "refine" not in plain.summary and "sequence_ba" not in plain.summary


def test_only_the_network_front_end_refines_by_default():
    assert FrontendOptions("network").refinement == "ba"
    assert FrontendOptions("opencv").refinement == FrontendOptions("oracle").refinement == "none"
    assert FrontendOptions("opencv", refine="ba").refinement == "ba"
    assert FrontendOptions("network", refine="none").refinement == "none"
    assert FrontendOptions("network").sequence_adjustment and FrontendOptions("network", refine="none").sequence_adjustment
    assert not FrontendOptions("opencv").sequence_adjustment and not FrontendOptions("oracle").sequence_adjustment
    assert FrontendOptions("opencv", sequence_ba=True).sequence_adjustment
    assert not FrontendOptions("network", sequence_ba=False).sequence_adjustment
    assert FrontendOptions("network").octaves == 0 and FrontendOptions("network", refine="none").octaves == 2
    assert FrontendOptions("network", finer_octaves=1).octaves == 1
    with pytest.raises(ConfigError, match="finer_octaves must be ≥ 0, got -1"):
        FrontendOptions("network", finer_octaves=-1)
    assert not FrontendOptions("network").turned and FrontendOptions("network", refine="none").turned
    assert FrontendOptions("network", turns=True).turned and not FrontendOptions("network", refine="none", turns=False).turned


def test_the_front_ends_keyframe_defaults_under_the_settings_given():
    """Every frame is a network keyframe by default (skipping still frames missed fast forward motion); the
    classical front-end keeps its own tracks' choice; settings given win."""
    from vo.odometry import KeyframePolicy

    network = FrontendOptions("network").odometry()
    assert network.keyframes is KeyframePolicy.ALL and network.max_frame_gap == 10
    opencv = FrontendOptions("opencv").odometry(window_stride=3)
    assert opencv.keyframes is KeyframePolicy.TRACKS and opencv.window_stride == 3
    skipping = FrontendOptions("network").odometry(keyframes=KeyframePolicy.PARALLAX, max_frame_gap=2)
    assert skipping.keyframes is KeyframePolicy.PARALLAX and skipping.max_frame_gap == 2


def test_cli_is_a_caller_of_the_api(sequence, tmp_path):
    """``vo run`` and ``run_vo`` with the same options write the same trajectory, byte for byte."""
    assert vo_main(["run", str(sequence), "--frontend", "oracle", "--out", str(tmp_path / "cli"), "--no-record",
                    "--no-progress", "--window", "6"]) == 0
    run_vo(sequence, FrontendOptions("oracle", window=6), out_dir=tmp_path / "api", record=False)
    for name in ("trajectory.tum", "trajectory.kitti", "graph.g2o"):
        assert (tmp_path / "cli" / name).read_bytes() == (tmp_path / "api" / name).read_bytes()
