"""Estimated camera poses as an MCAP file of foxglove protobuf messages (read by Foxglove, Rerun, ROS tools).

Two topics per pose: ``/vo/pose`` (``foxglove.PoseInFrame``, frame id ``world``) and ``/tf``
(``foxglove.FrameTransform`` ``world`` → ``camera``). Both carry the pose ``T_world_from_cam`` (the camera's
position and orientation in the world, OpenCV camera axes); the message timestamp, the MCAP ``log_time`` and
``publish_time`` are all the sensor timestamp in nanoseconds.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.writer import Writer

from vo.errors import InputError, OutputError
from vo.geometry import check_finite, check_shape, quat_xyzw_from_rotmat, rotmat_from_quat_xyzw, se3_from_Rt

logger = logging.getLogger(__name__)

POSE_TOPIC = "/vo/pose"
TF_TOPIC = "/tf"
NS_PER_S = 1_000_000_000


def ns_from_seconds(t: float) -> int:
    """Seconds → integer nanoseconds without the ~256 ns rounding of ``t * 1e9`` for epoch-sized ``t``."""
    if not math.isfinite(t):
        raise ValueError(f"timestamp must be finite, got {t}")
    whole = math.floor(t)
    return int(whole) * NS_PER_S + round((t - whole) * NS_PER_S)  # t - floor(t) is exact in float64


def seconds_from_ns(ns: int) -> float:
    """Integer nanoseconds → seconds (the float nearest to ``ns`` / 1e9)."""
    whole, frac = divmod(int(ns), NS_PER_S)
    return whole + frac / NS_PER_S


class McapPoseWriter:
    """Write poses incrementally as they are estimated; close (or use as a context manager) to finish.

    An unfinished file (a crashed run) still holds every completed chunk of ``chunk_size`` bytes (about 500
    poses at the default): :func:`read_mcap_poses` and Rerun's ``McapReader(path, recover=True)`` read those.
    """

    def __init__(self, path: Path | str, *, parent_frame: str = "world", child_frame: str = "camera",
                 pose_topic: str = POSE_TOPIC, tf_topic: str = TF_TOPIC, chunk_size: int = 64 * 1024):
        self.path = Path(path)
        self.parent_frame, self.child_frame = parent_frame, child_frame
        self.pose_topic, self.tf_topic = pose_topic, tf_topic
        if self.path.is_dir():
            raise OutputError(f"{self.path}: is a directory, cannot write an MCAP file there")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot write the MCAP file ({exc.strerror or exc})") from exc
        self._writer: Writer | None = Writer(self._file, chunk_size=chunk_size)
        self._sequence = 0
        self.count = 0

    def write(self, timestamp: float, T_world_from_cam: np.ndarray) -> None:
        """One pose at ``timestamp`` (seconds): a PoseInFrame on the pose topic, a FrameTransform on /tf."""
        if self._writer is None:
            raise ValueError("McapPoseWriter is closed")
        T = np.asarray(T_world_from_cam, dtype=np.float64)
        check_shape(T, (4, 4), "T_world_from_cam")
        check_finite(T, "T_world_from_cam")
        ns = ns_from_seconds(float(timestamp))
        stamp = Timestamp(seconds=ns // NS_PER_S, nanos=ns % NS_PER_S)
        x, y, z, w = (float(v) for v in quat_xyzw_from_rotmat(T[:3, :3]))
        tx, ty, tz = (float(v) for v in T[:3, 3])
        position, rotation = Vector3(x=tx, y=ty, z=tz), Quaternion(x=x, y=y, z=z, w=w)
        pose = PoseInFrame(timestamp=stamp, frame_id=self.parent_frame,
                           pose=Pose(position=position, orientation=rotation))
        tf = FrameTransform(timestamp=stamp, parent_frame_id=self.parent_frame,
                            child_frame_id=self.child_frame, translation=position, rotation=rotation)
        seq = self._sequence
        self._writer.write_message(self.pose_topic, pose, log_time=ns, publish_time=ns, sequence=seq)
        self._writer.write_message(self.tf_topic, tf, log_time=ns, publish_time=ns, sequence=seq)
        self._sequence += 1
        self.count += 1

    def write_many(self, timestamps: np.ndarray, T_world_from_cam: np.ndarray) -> None:
        """``timestamps`` (M,) seconds, ``T_world_from_cam`` (M, 4, 4)."""
        timestamps = np.asarray(timestamps, dtype=np.float64)
        if len(timestamps) != len(T_world_from_cam):
            raise ValueError(f"{len(timestamps)} timestamps for {len(T_world_from_cam)} poses")
        for t, T in zip(timestamps, T_world_from_cam, strict=True):
            self.write(float(t), T)

    def close(self) -> None:
        """Write the index and footer and close the file. Idempotent."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        try:
            writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> McapPoseWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def read_mcap_poses(path: Path | str, topic: str = POSE_TOPIC) -> tuple[np.ndarray, np.ndarray]:
    """Poses of one topic (PoseInFrame or FrameTransform messages) in log-time order.

    Returns ``timestamps`` (M,) seconds (from the message timestamps) and ``T_world_from_cam`` (M, 4, 4).
    The file is read sequentially, so one cut short by a crash yields every pose of its complete chunks.
    """
    from mcap.exceptions import EndOfFile, McapError
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap_protobuf.decoder import DecoderFactory

    path = Path(path)
    if not path.is_file():
        raise InputError("no such MCAP file", path)
    factory = DecoderFactory()
    schemas: dict[int, Schema] = {}
    decoders: dict[int, object] = {}  # channel id → decode function, for the requested topic only
    found: list[tuple[int, float, tuple, tuple]] = []  # (log_time, stamp_s, position, quat_xyzw)
    complete = False
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel) and record.topic == topic:
                    schema = schemas.get(record.schema_id)
                    decoders[record.id] = factory.decoder_for(record.message_encoding, schema)
                elif isinstance(record, Message) and record.channel_id in decoders:
                    decode = decoders[record.channel_id]
                    if decode is None:
                        raise InputError(f"topic {topic} is not protobuf-encoded", path)
                    found.append((record.log_time, *_pose_of(decode(record.data), topic, path)))
                elif isinstance(record, Footer):
                    complete = True
    except EndOfFile:
        pass
    except McapError as exc:
        raise InputError(f"not a readable MCAP file ({exc})", path) from exc
    if not complete:
        logger.warning("%s: MCAP file is truncated; read the %d poses of its complete chunks",
                       path, len(found))
    if not found:
        return np.zeros(0), np.zeros((0, 4, 4))
    found.sort(key=lambda item: item[0])
    stamps = np.array([item[1] for item in found])
    R = rotmat_from_quat_xyzw(np.array([item[3] for item in found]))
    return stamps, se3_from_Rt(R, np.array([item[2] for item in found]))


def _pose_of(msg, topic: str, path: Path) -> tuple[float, tuple, tuple]:
    """(stamp in seconds, position, quat_xyzw) of a foxglove PoseInFrame or FrameTransform."""
    name = msg.DESCRIPTOR.full_name
    if name == "foxglove.PoseInFrame":
        p, q = msg.pose.position, msg.pose.orientation
    elif name == "foxglove.FrameTransform":
        p, q = msg.translation, msg.rotation
    else:
        raise InputError(f"topic {topic} holds {name}, not a pose", path)
    stamp = seconds_from_ns(msg.timestamp.seconds * NS_PER_S + msg.timestamp.nanos)
    return stamp, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)


__all__ = ["POSE_TOPIC", "TF_TOPIC", "McapPoseWriter", "ns_from_seconds", "read_mcap_poses",
           "seconds_from_ns"]
