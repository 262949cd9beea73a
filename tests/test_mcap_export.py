"""MCAP pose export: write foxglove poses, read them back with the mcap reader and with Rerun's reader."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from rerun.chunk import McapReader

from vo.errors import InputError, OutputError
from vo.export.mcap import McapPoseWriter, ns_from_seconds, read_mcap_poses, seconds_from_ns
from vo.geometry import se3_from_Rt, so3_exp

M = 50


@pytest.fixture
def poses():
    rng = np.random.default_rng(3)
    T = se3_from_Rt(so3_exp(rng.standard_normal((M, 3))), 5.0 * rng.standard_normal((M, 3)))
    # TUM-style stamps (epoch seconds, 6 decimals), parsed from text as a reader would.
    timestamps = np.array([float(f"{1305031102.175304 + 0.0333 * k:.6f}") for k in range(M)])
    return timestamps, T


def test_round_trip_exact_stamps_and_poses(tmp_path, poses):
    timestamps, T = poses
    path = tmp_path / "poses.mcap"
    with McapPoseWriter(path) as writer:
        for t, pose in zip(timestamps, T, strict=True):  # incremental, one pose at a time
            writer.write(t, pose)
    assert writer.count == M
    for topic in ("/vo/pose", "/tf"):
        t_back, T_back = read_mcap_poses(path, topic=topic)
        assert t_back.tolist() == timestamps.tolist()  # exact
        assert np.abs(T_back - T).max() < 1e-9


def test_raw_messages_topics_frames_and_times(tmp_path, poses):
    timestamps, T = poses
    path = tmp_path / "poses.mcap"
    with McapPoseWriter(path) as writer:
        writer.write_many(timestamps, T)
    seen = {"/vo/pose": [], "/tf": []}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        schemas = {c.topic: reader.get_summary().schemas[c.schema_id].name
                   for c in reader.get_summary().channels.values()}
        for _schema, channel, message, msg in reader.iter_decoded_messages():
            stamp_ns = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
            assert message.log_time == message.publish_time == stamp_ns
            seen[channel.topic].append((stamp_ns, msg))
    assert schemas == {"/vo/pose": "foxglove.PoseInFrame", "/tf": "foxglove.FrameTransform"}
    expected_ns = [ns_from_seconds(t) for t in timestamps]
    for topic, msgs in seen.items():
        assert [ns for ns, _ in msgs] == expected_ns, topic
    assert all(m.frame_id == "world" for _, m in seen["/vo/pose"])
    assert all((m.parent_frame_id, m.child_frame_id) == ("world", "camera") for _, m in seen["/tf"])
    # The pose is the camera centre in the world (T_world_from_cam translation).
    p = seen["/vo/pose"][7][1].pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], T[7, :3, 3], atol=1e-12)


def test_rerun_reads_the_mcap_as_transforms(tmp_path, poses):
    timestamps, T = poses
    path = tmp_path / "poses.mcap"
    with McapPoseWriter(path) as writer:
        writer.write_many(timestamps, T)
    chunks = [c for c in McapReader(path).stream().to_chunks() if c.entity_path == "/tf" and c.timeline_names]
    rows = [r for c in chunks for r in c.to_record_batch().to_pylist()]
    assert len(rows) == M
    frames = {(r["Transform3D:parent_frame"][0], r["Transform3D:child_frame"][0]) for r in rows}
    assert frames == {("world", "camera")}
    np.testing.assert_allclose([r["Transform3D:translation"][0] for r in rows], T[:, :3, 3], atol=1e-5)
    stamps = [pa.scalar(r["timestamp"], pa.timestamp("ns")).value for r in rows]
    assert stamps == [ns_from_seconds(t) for t in timestamps]


def test_truncated_file_yields_the_complete_chunks(tmp_path, caplog):
    """A crashed run leaves no footer: the poses of every finished chunk are still read back."""
    rng = np.random.default_rng(4)
    n = 400
    T = se3_from_Rt(so3_exp(rng.standard_normal((n, 3))), rng.standard_normal((n, 3)))
    path, cut = tmp_path / "live.mcap", tmp_path / "cut.mcap"
    writer = McapPoseWriter(path, chunk_size=4096)
    for k in range(n):
        writer.write(0.1 * k, T[k])
    writer._file.flush()
    cut.write_bytes(path.read_bytes())  # the file as a crash would leave it
    writer.close()
    t_back, T_back = read_mcap_poses(cut)
    assert "truncated" in caplog.text
    assert n - 60 <= len(t_back) < n  # all but the open chunk (~30 poses of 4 KiB)
    assert [ns_from_seconds(t) for t in t_back] == [ns_from_seconds(0.1 * k) for k in range(len(t_back))]
    assert np.abs(T_back - T[: len(t_back)]).max() < 1e-9
    rerun_rows = sum(c.num_rows for c in McapReader(cut, recover=True).stream().to_chunks()
                     if c.entity_path == "/vo/pose" and c.timeline_names)
    assert rerun_rows == len(t_back)


def test_seconds_ns_conversion():
    assert ns_from_seconds(1.5) == 1_500_000_000
    assert ns_from_seconds(-0.25) == -250_000_000
    t = 1403636579.763555527  # EuRoC-sized stamp
    assert seconds_from_ns(ns_from_seconds(t)) == t
    with pytest.raises(ValueError):
        ns_from_seconds(float("nan"))


def test_errors(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="file"):
        McapPoseWriter(blocker / "poses.mcap")
    with pytest.raises(InputError, match="no such"):
        read_mcap_poses(tmp_path / "missing.mcap")
    with McapPoseWriter(tmp_path / "p.mcap") as writer, pytest.raises(ValueError, match="T_world_from_cam"):
        writer.write(0.0, np.full((4, 4), np.inf))
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(InputError, match="junk"):
        read_mcap_poses(tmp_path / "junk.mcap")
