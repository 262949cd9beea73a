"""``vo run`` end to end: the Rerun recording and the MCAP export it writes, read back and checked against the
trajectory files of the same run.

One synthetic sequence (32 frames, 160x120, exact ground truth) and the oracle front-end, so every pose is
known: the recorded estimate must equal ``trajectory.tum`` (within float32), and the ground truth, aligned onto
the estimate, must coincide with it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader
from rrd_rows import read_rows, with_component

from pipelines.cli import main as vo_main
from vo.export.mcap import TF_TOPIC, ns_from_seconds, read_mcap_poses
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout
from vo.trajio import read_tum

NUM_FRAMES = 32
W, H = 160, 120
F32_RTOL = 2.0**-23  # one float32 ulp, relative
TUM_ATOL = 1e-9  # trajectory.tum has 9 decimals




def vo_run(sequence: Path, out: Path, *extra: str) -> dict:
    rc = vo_main(["run", str(sequence), "--frontend", "oracle", "--out", str(out), "--no-progress", *extra])
    assert rc == 0
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=NUM_FRAMES, width=W, height=H, seed=3)
    return write_tum_layout(generate_sequence(cfg), tmp_path_factory.mktemp("seq") / "synthetic")


@pytest.fixture(scope="module")
def saved(sequence, tmp_path_factory) -> dict:
    """``vo run --save x.rrd --mcap out.mcap``: the rows of the recording and the run's outputs."""
    root = tmp_path_factory.mktemp("saved")
    rrd, mcap, out = root / "x.rrd", root / "out.mcap", root / "out"
    summary = vo_run(sequence, out, "--save", str(rrd), "--mcap", str(mcap))
    t_tum, T_tum = read_tum(out / "trajectory.tum")
    return dict(rows=read_rows(rrd), rrd=rrd, mcap=mcap, summary=summary, t_tum=t_tum, T_tum=T_tum)


# --------------------------------------------------------------------------------------------- recording


def test_entity_paths_and_components(saved):
    rows = saved["rows"]
    expected = {
        "/world": "ViewCoordinates:xyz",
        "/world/camera/est": "Transform3D:translation",
        "/world/camera/est/image": "EncodedImage:blob",
        "/world/camera/gt": "Transform3D:translation",
        "/world/trajectory/est": "LineStrips3D:strips",
        "/world/trajectory/gt": "LineStrips3D:strips",
        "/world/graph/edges": "LineStrips3D:strips",
        "/world/graph/nodes": "Points3D:positions",
        "/metrics/errors/translation_m": "Scalars:scalars",
        "/metrics/errors/rotation_deg": "Scalars:scalars",
    }
    for entity, component in expected.items():
        assert entity in rows, f"missing entity {entity}"
        assert with_component(rows[entity], component), f"{entity} has no {component}"
    pinholes = with_component(rows["/world/camera/est/image"], "Pinhole:image_from_camera")
    assert len(pinholes) == 1 and pinholes[0]["Pinhole:resolution"] == [[W, H]]
    assert [b.kind for b in RrdReader(saved["rrd"]).blueprints()] == ["blueprint"]


def test_timing_scalars(saved):
    timing = [e for e in saved["rows"] if e.startswith("/metrics/timing/")]
    assert timing, "no metrics/timing/* series"
    for entity in timing:
        values = [r["Scalars:scalars"][0] for r in with_component(saved["rows"][entity], "Scalars:scalars")]
        assert values and all(v >= 0.0 for v in values), entity


def test_one_image_per_frame_on_both_timelines(saved):
    images = with_component(saved["rows"]["/world/camera/est/image"], "EncodedImage:blob")
    frames = sorted(r["frame"] for r in images)
    assert frames == list(range(NUM_FRAMES)) and saved["summary"]["frames"] == NUM_FRAMES
    # The `time` timeline is the sensor timestamp of the same frame, to the nanosecond.
    stamp_ns = {r["frame"]: r["time"] for r in images}
    assert [stamp_ns[k] for k in range(NUM_FRAMES)] == [ns_from_seconds(t) for t in saved["t_tum"]]
    for entity in ("/world/camera/est", "/world/camera/gt", "/metrics/errors/translation_m"):
        assert len({r["frame"] for r in saved["rows"][entity] if not r["static"]}) == NUM_FRAMES, entity


def test_last_estimate_is_the_returned_trajectory(saved):
    strips = with_component(saved["rows"]["/world/trajectory/est"], "LineStrips3D:strips")
    last = np.array(strips[-1]["LineStrips3D:strips"][0], dtype=np.float64)  # (M, 3) float32 in the file
    assert last.shape == (NUM_FRAMES, 3)
    np.testing.assert_allclose(last, saved["T_tum"][:, :3, 3], rtol=F32_RTOL, atol=TUM_ATOL)
    assert strips[-1]["frame"] == NUM_FRAMES - 1
    # One estimate per window, then the final optimisation.
    assert len(strips) == saved["summary"]["windows"] + 1
    edges = with_component(saved["rows"]["/world/graph/edges"], "LineStrips3D:strips")[-1]
    assert len(edges["LineStrips3D:strips"]) == saved["summary"]["graph_edges"]


def test_oracle_estimate_coincides_with_aligned_ground_truth(saved):
    rows = saved["rows"]
    est = {r["frame"]: r for r in with_component(rows["/world/camera/est"], "Transform3D:translation")}
    gt = {r["frame"]: r for r in with_component(rows["/world/camera/gt"], "Transform3D:translation")}
    assert sorted(est) == sorted(gt) == list(range(NUM_FRAMES))
    path_scale = float(np.abs(saved["T_tum"][:, :3, 3]).max())
    for k in range(NUM_FRAMES):
        np.testing.assert_allclose(est[k]["Transform3D:translation"][0], gt[k]["Transform3D:translation"][0],
                                   atol=1e-6 * path_scale)
        R_est = np.array(est[k]["Transform3D:mat3x3"][0]).reshape(3, 3).T  # stored column-major
        R_gt = np.array(gt[k]["Transform3D:mat3x3"][0]).reshape(3, 3).T
        np.testing.assert_allclose(R_est, R_gt, atol=1e-6)
    for name, tol in (("translation_m", 1e-6 * path_scale), ("rotation_deg", 1e-4)):
        values = [r["Scalars:scalars"][0] for r in with_component(rows[f"/metrics/errors/{name}"],
                                                                   "Scalars:scalars")]
        assert len(values) == NUM_FRAMES and max(values) < tol, name


# --------------------------------------------------------------------------------------------- MCAP


def test_mcap_poses_match_the_trajectory(saved):
    """The MCAP gets each pose when it leaves the sliding window, before the final optimisation (the poses of
    the last window after it): one pose per frame with trajectory.tum's timestamps, in order, and poses close
    to the final ones (the oracle's windows are exact, so the final optimisation moves them by float noise
    only; with a real front-end they differ by what the final optimisation changes)."""
    t, T = read_mcap_poses(saved["mcap"])
    assert len(t) == NUM_FRAMES
    np.testing.assert_array_equal(t, saved["t_tum"])
    scale = float(np.abs(saved["T_tum"][:, :3, 3]).max())
    np.testing.assert_allclose(T[:, :3, 3], saved["T_tum"][:, :3, 3], atol=1e-6 * scale)
    np.testing.assert_allclose(T[:, :3, :3], saved["T_tum"][:, :3, :3], atol=1e-6)
    t_tf, T_tf = read_mcap_poses(saved["mcap"], TF_TOPIC)
    np.testing.assert_array_equal(t_tf, t)
    np.testing.assert_array_equal(T_tf, T)


# --------------------------------------------------------------------------------------------- file names


def test_default_recording_name(sequence, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    vo_run(sequence, tmp_path / "out")
    files = sorted((tmp_path / "recordings").iterdir())
    assert len(files) == 1
    assert re.fullmatch(rf"{sequence.name}-oracle-\d{{8}}-\d{{6}}\.rrd", files[0].name), files[0].name
    images = with_component(read_rows(files[0])["/world/camera/est/image"], "EncodedImage:blob")
    assert sorted(r["frame"] for r in images) == list(range(NUM_FRAMES))


def test_no_record_writes_no_recording(sequence, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summary = vo_run(sequence, tmp_path / "out", "--no-record")
    assert not list(tmp_path.rglob("*.rrd"))
    assert summary["time_s"]["record"] == 0.0
    assert summary["frames"] == NUM_FRAMES
