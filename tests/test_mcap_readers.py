"""MCAP reader on files written here with the real writers: foxglove protobuf, foxglove JSON and ROS 2 CDR."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from vo.errors import InputError
from vo.readers import SequenceFormat, open_sequence
from vo.readers.mcap_file import raw_to_rgb

W, H = 40, 30
N = 4
SEC0 = 1_700_000_000
K_CAM = [30.0, 0.0, 19.5, 0.0, 31.0, 14.5, 0.0, 0.0, 1.0]
D_CAM = [0.05, -0.01, 0.001, 0.0005, 0.0]
K_OTHER = [99.0, 0.0, 20.0, 0.0, 99.0, 15.0, 0.0, 0.0, 1.0]


def images(seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(N):
        small = rng.integers(0, 256, size=(5, 5, 3), dtype=np.uint8)
        out.append(cv2.GaussianBlur(cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC), (5, 5), 1.5))
    return out


def stamp(i: int) -> tuple[int, int]:
    return SEC0 + i, 250_000_000 + 1_000 * i


def stamp_s(i: int) -> float:
    sec, nsec = stamp(i)
    return sec + nsec * 1e-9


def log_time(i: int) -> int:
    sec, nsec = stamp(i)
    return sec * 1_000_000_000 + nsec + 7_000_000  # logged 7 ms after capture


def encode(image_rgb: np.ndarray, ext: str) -> bytes:
    ok, data = cv2.imencode(ext, cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return data.tobytes()


def raw_bytes(image_rgb: np.ndarray, encoding: str, pad: int = 0) -> tuple[bytes, int]:
    """Pixel buffer of ``image_rgb`` in a raw encoding, each row padded by ``pad`` bytes; returns (data, step)."""
    conv = {"rgb8": None, "bgr8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGB2RGBA, "bgra8": cv2.COLOR_RGB2BGRA,
            "mono8": cv2.COLOR_RGB2GRAY}[encoding]
    pixels = image_rgb if conv is None else cv2.cvtColor(image_rgb, conv)
    rows = pixels.reshape(H, -1)
    rows = np.hstack([rows, np.full((H, pad), 77, np.uint8)])
    return rows.tobytes(), rows.shape[1]


def expected_raw(image_rgb: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == "mono8":
        return np.repeat(cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)
    return image_rgb


def assert_names(err: pytest.ExceptionInfo, path: Path) -> None:
    message = str(err.value)
    assert str(path) in message and "\n" not in message, message


RAW_ENCODINGS = ("rgb8", "bgr8", "mono8", "rgba8", "bgra8")

# --------------------------------------------------------------------------------------------- foxglove protobuf


def write_foxglove_protobuf(path: Path) -> dict[str, list[np.ndarray]]:
    content = {"png": images(1), "jpeg": images(2), **{enc: images(3 + k) for k, enc in enumerate(RAW_ENCODINGS)}}
    with open(path, "wb") as f, ProtobufWriter(f) as writer:
        for topic, K, D in (("/cam/calibration", K_CAM, D_CAM), ("/other/calibration", K_OTHER, [])):
            cal = CameraCalibration(frame_id="cam", width=W, height=H, distortion_model="plumb_bob", D=D, K=K)
            cal.timestamp.seconds, cal.timestamp.nanos = stamp(0)
            writer.write_message(topic, cal, log_time=log_time(0), publish_time=log_time(0))
        for i in range(N):
            for fmt, ext in (("png", ".png"), ("jpeg", ".jpg")):
                msg = CompressedImage(frame_id="cam", format=fmt, data=encode(content[fmt][i], ext))
                msg.timestamp.seconds, msg.timestamp.nanos = stamp(i)
                writer.write_message(f"/cam/{fmt}", msg, log_time=log_time(i), publish_time=log_time(i))
            for k, enc in enumerate(RAW_ENCODINGS):
                data, step = raw_bytes(content[enc][i], enc, pad=4 * k)
                msg = RawImage(frame_id="cam", width=W, height=H, encoding=enc, step=step, data=data)
                msg.timestamp.seconds, msg.timestamp.nanos = stamp(i)
                writer.write_message(f"/cam/raw_{enc}", msg, log_time=log_time(i), publish_time=log_time(i))
            writer.write_message("/imu/accel", Vector3(x=0.0, y=0.0, z=9.81), log_time=log_time(i),
                                 publish_time=log_time(i))
    return content


def test_foxglove_protobuf_images_and_calibration(tmp_path):
    path = tmp_path / "rec.mcap"
    content = write_foxglove_protobuf(path)
    reader = open_sequence(path, topic="/cam/png", undistort=False)
    assert reader.format == SequenceFormat.MCAP and len(reader) == N
    np.testing.assert_allclose(reader.timestamps, [stamp_s(i) for i in range(N)], rtol=0, atol=1e-6)
    # The calibration in the image topic's namespace, not /other's.
    np.testing.assert_allclose(reader.intrinsics.K.reshape(-1), K_CAM)
    assert reader.intrinsics.distortion == tuple(D_CAM) and (reader.intrinsics.width, reader.intrinsics.height) == (W, H)
    frames = list(reader)
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.image, content["png"][i])  # PNG is lossless
        assert f.timestamp == reader.timestamps[i] and f.index == i
    jpeg = list(open_sequence(path, topic="/cam/jpeg", undistort=False))
    for i, f in enumerate(jpeg):
        assert np.abs(f.image.astype(int) - content["jpeg"][i]).mean() < 4.0
    for enc in RAW_ENCODINGS:
        raw = list(open_sequence(path, topic=f"/cam/raw_{enc}", undistort=False))
        assert len(raw) == N
        for i, f in enumerate(raw):
            np.testing.assert_array_equal(f.image, expected_raw(content[enc][i], enc), err_msg=enc)
    undistorted = open_sequence(path, topic="/cam/png", start=1, stride=2)
    assert undistorted.undistorted and undistorted.intrinsics.distortion == ()
    assert [f.index for f in undistorted] == [1, 3]


def test_topic_selection_errors(tmp_path):
    path = tmp_path / "rec.mcap"
    write_foxglove_protobuf(path)
    with pytest.raises(InputError, match="no topic '/cam/missing'") as err:
        open_sequence(path, topic="/cam/missing")
    assert_names(err, path)
    assert "/cam/png [foxglove.CompressedImage]" in str(err.value) and "/imu/accel [foxglove.Vector3]" in str(err.value)
    with pytest.raises(InputError, match="several image topics") as err:
        open_sequence(path)
    assert_names(err, path)
    with pytest.raises(InputError, match="not an image") as err:
        open_sequence(path, topic="/imu/accel")
    assert_names(err, path)

    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(path.read_bytes()[:3000])  # inside the one compressed chunk: nothing readable
    with pytest.raises(InputError, match="cannot read MCAP") as err:
        open_sequence(truncated, topic="/cam/png")
    assert_names(err, truncated)


def test_truncated_recording_reads_its_complete_messages(tmp_path, caplog):
    path = tmp_path / "crashed.mcap"
    want = images(7)
    # About one message per chunk, uncompressed, so that the cut can be placed inside the last image.
    with open(path, "wb") as f, ProtobufWriter(f, chunk_size=256, compression=CompressionType.NONE) as writer:
        for i in range(N):
            msg = CompressedImage(frame_id="cam", format="png", data=encode(want[i], ".png"))
            msg.timestamp.seconds, msg.timestamp.nanos = stamp(i)
            writer.write_message("/cam", msg, log_time=log_time(i), publish_time=log_time(i))
    data = path.read_bytes()
    cut = data.index(encode(want[3], ".png")[-64:])  # inside the last image: no footer, no summary
    path.write_bytes(data[:cut])
    reader = open_sequence(path, intrinsics=_intrinsics_file(tmp_path))
    assert len(reader) == 3 and "truncated recording" in caplog.text
    for f, im in zip(reader, want, strict=False):
        np.testing.assert_array_equal(f.image, im)


def test_single_topic_intrinsics_file_and_bad_messages(tmp_path):
    path = tmp_path / "solo.mcap"
    good = images(9)
    with open(path, "wb") as f, ProtobufWriter(f) as writer:
        for i in range(N):
            data = encode(good[i], ".png") if i != 2 else encode(good[i], ".png")[:-40]
            msg = CompressedImage(frame_id="cam", format="png", data=data)
            msg.timestamp.seconds, msg.timestamp.nanos = stamp(i)
            writer.write_message("/camera/image/compressed", msg, log_time=log_time(i), publish_time=log_time(i))
    with pytest.raises(InputError, match="missing intrinsics") as err:
        open_sequence(path)
    assert_names(err, path)
    (tmp_path / "solo.yaml").write_text("fx: 30\nfy: 30\ncx: 19.5\ncy: 14.5\n")
    reader = open_sequence(path)  # the only image topic; intrinsics from solo.yaml beside the file
    assert reader.intrinsics.fx == 30.0 and reader.intrinsics.width == W
    frames = iter(reader)
    next(frames), next(frames)
    with pytest.raises(InputError, match="topic /camera/image/compressed message 2: truncated") as err:
        next(frames)
    assert_names(err, path)


def test_non_monotonic_header_stamps(tmp_path):
    path = tmp_path / "jumpy.mcap"
    with open(path, "wb") as f, ProtobufWriter(f) as writer:
        for i, j in enumerate([0, 2, 1]):
            msg = CompressedImage(frame_id="cam", format="png", data=encode(images(4)[0], ".png"))
            msg.timestamp.seconds, msg.timestamp.nanos = stamp(j)
            writer.write_message("/cam", msg, log_time=log_time(i), publish_time=log_time(i))
    with pytest.raises(InputError, match="non-monotonic") as err:
        open_sequence(path, intrinsics=_intrinsics_file(tmp_path))
    assert_names(err, path)


def _intrinsics_file(folder: Path) -> Path:
    p = folder / "cam.json"
    p.write_text(json.dumps({"fx": 30.0, "fy": 30.0, "cx": 19.5, "cy": 14.5, "width": W, "height": H}))
    return p


# --------------------------------------------------------------------------------------------- foxglove JSON


JSON_SCHEMAS = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage", "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"}, "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
    "foxglove.RawImage": {
        "title": "foxglove.RawImage", "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"}, "width": {"type": "integer"}, "height": {"type": "integer"},
            "encoding": {"type": "string"}, "step": {"type": "integer"},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
    "foxglove.CameraCalibration": {
        "title": "foxglove.CameraCalibration", "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"}, "width": {"type": "integer"}, "height": {"type": "integer"},
            "distortion_model": {"type": "string"}, "D": {"type": "array", "items": {"type": "number"}},
            "K": {"type": "array", "items": {"type": "number"}}, "R": {"type": "array", "items": {"type": "number"}},
            "P": {"type": "array", "items": {"type": "number"}},
        },
    },
}


def test_foxglove_json(tmp_path):
    path = tmp_path / "json.mcap"
    png, raw = images(5), images(6)
    with open(path, "wb") as f:
        writer = McapWriter(f)
        writer.start()
        channels = {}
        for topic, schema in (("/cam/compressed", "foxglove.CompressedImage"), ("/cam/raw", "foxglove.RawImage"),
                              ("/cam/calibration", "foxglove.CameraCalibration")):
            sid = writer.register_schema(name=schema, encoding="jsonschema",
                                         data=json.dumps(JSON_SCHEMAS[schema]).encode())
            channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)

        def put(topic: str, i: int, msg: dict) -> None:
            sec, nsec = stamp(i)
            msg = {"timestamp": {"sec": sec, "nsec": nsec}, "frame_id": "cam", **msg}
            writer.add_message(channels[topic], log_time=log_time(i), data=json.dumps(msg).encode(),
                               publish_time=log_time(i))

        put("/cam/calibration", 0, {"width": W, "height": H, "distortion_model": "plumb_bob", "D": D_CAM, "K": K_CAM,
                                    "R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "P": [*K_CAM[:3], 0, *K_CAM[3:6], 0, 0, 0, 1, 0]})
        for i in range(N):
            put("/cam/compressed", i, {"format": "png", "data": base64.b64encode(encode(png[i], ".png")).decode()})
            data, step = raw_bytes(raw[i], "rgb8", pad=8)
            put("/cam/raw", i, {"width": W, "height": H, "encoding": "rgb8", "step": step,
                                "data": base64.b64encode(data).decode()})
        writer.finish()

    for topic, want in (("/cam/compressed", png), ("/cam/raw", raw)):
        reader = open_sequence(path, topic=topic, undistort=False)
        np.testing.assert_allclose(reader.intrinsics.K.reshape(-1), K_CAM)
        assert reader.intrinsics.distortion == tuple(D_CAM)
        np.testing.assert_allclose(reader.timestamps, [stamp_s(i) for i in range(N)], rtol=0, atol=1e-6)
        frames = list(reader)
        assert len(frames) == N
        for f, im in zip(frames, want, strict=True):
            np.testing.assert_array_equal(f.image, im)


# --------------------------------------------------------------------------------------------- ROS 2


TIME_HEADER = """
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
IMAGE_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data""" + TIME_HEADER
COMPRESSED_MSGDEF = """std_msgs/Header header
string format
uint8[] data""" + TIME_HEADER
CAMERA_INFO_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
sensor_msgs/RegionOfInterest roi""" + TIME_HEADER + """================================================================================
MSG: sensor_msgs/RegionOfInterest
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
"""


def header(i: int | None) -> dict:
    sec, nsec = stamp(i) if i is not None else (0, 0)
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "camera_optical_frame"}


def test_ros2_image_compressed_and_camera_info(tmp_path):
    path = tmp_path / "ros2.mcap"
    content = {enc: images(10 + k) for k, enc in enumerate(RAW_ENCODINGS)}
    jpeg, unstamped = images(20), images(21)
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        image_schema = writer.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        compressed_schema = writer.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_MSGDEF)
        info_schema = writer.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO_MSGDEF)
        info = {"header": header(0), "height": H, "width": W, "distortion_model": "plumb_bob", "d": D_CAM, "k": K_CAM,
                "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": [*K_CAM[:3], 0.0, *K_CAM[3:6], 0.0, 0.0, 0.0, 1.0, 0.0],
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
        writer.write_message("/camera/camera_info", info_schema, info, log_time=log_time(0))
        for i in range(N):
            for k, enc in enumerate(RAW_ENCODINGS):
                data, step = raw_bytes(content[enc][i], enc, pad=2 * k)
                msg = {"header": header(i), "height": H, "width": W, "encoding": enc, "is_bigendian": 0,
                       "step": step, "data": data}
                writer.write_message(f"/camera/{enc}", image_schema, msg, log_time=log_time(i))
            msg = {"header": header(i), "format": "jpeg", "data": encode(jpeg[i], ".jpg")}
            writer.write_message("/camera/image/compressed", compressed_schema, msg, log_time=log_time(i))
            msg = {"header": header(None), "format": "png", "data": encode(unstamped[i], ".png")}
            writer.write_message("/camera/unstamped", compressed_schema, msg, log_time=log_time(i))
        writer.finish()

    for enc in RAW_ENCODINGS:
        reader = open_sequence(path, topic=f"/camera/{enc}", undistort=False)
        np.testing.assert_allclose(reader.intrinsics.K.reshape(-1), K_CAM)
        assert reader.intrinsics.distortion == tuple(D_CAM)
        np.testing.assert_allclose(reader.timestamps, [stamp_s(i) for i in range(N)], rtol=0, atol=1e-6)
        for f, im in zip(reader, content[enc], strict=True):
            np.testing.assert_array_equal(f.image, expected_raw(im, enc), err_msg=enc)
    reader = open_sequence(path, topic="/camera/image/compressed", undistort=False)
    for f, im in zip(reader, jpeg, strict=True):
        assert np.abs(f.image.astype(int) - im).mean() < 4.0
    # A zero header stamp falls back to the log time.
    reader = open_sequence(path, topic="/camera/unstamped", undistort=False)
    np.testing.assert_allclose(reader.timestamps, [log_time(i) * 1e-9 for i in range(N)], rtol=0, atol=1e-6)
    assert all(np.array_equal(f.image, im) for f, im in zip(reader, unstamped, strict=True))


def test_ros2_camera_info_size_mismatch(tmp_path):
    path = tmp_path / "mismatch.mcap"
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        image_schema = writer.register_msgdef("sensor_msgs/msg/Image", IMAGE_MSGDEF)
        info_schema = writer.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO_MSGDEF)
        info = {"header": header(0), "height": 480, "width": 640, "distortion_model": "plumb_bob", "d": [], "k": K_CAM,
                "r": [0.0] * 9, "p": [0.0] * 12, "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
        writer.write_message("/cam/camera_info", info_schema, info, log_time=log_time(0))
        data, step = raw_bytes(images(1)[0], "rgb8")
        writer.write_message("/cam/image_raw", image_schema, {"header": header(0), "height": H, "width": W,
                                                               "encoding": "rgb8", "is_bigendian": 0, "step": step,
                                                               "data": data}, log_time=log_time(0))
        writer.finish()
    with pytest.raises(InputError, match="640x480") as err:
        open_sequence(path)
    assert_names(err, path)


# --------------------------------------------------------------------------------------------- raw encodings


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_encodings_give_the_scene_colour(pattern):
    colour = np.array([200, 120, 40], np.uint8)  # R, G, B of a flat scene
    index = {"r": 0, "g": 1, "b": 2}
    mosaic = np.zeros((8, 8), np.uint8)
    for dy in range(2):
        for dx in range(2):
            mosaic[dy::2, dx::2] = colour[index[pattern[2 * dy + dx]]]
    rgb = raw_to_rgb(8, 8, f"bayer_{pattern}8", 8, mosaic.tobytes())
    np.testing.assert_array_equal(rgb[2:6, 2:6], np.broadcast_to(colour, (4, 4, 3)))


def test_raw_16bit_and_short_buffer():
    values = np.array([[0x1234, 0xFF00], [0x0100, 0x8001]], dtype=">u2")
    rgb = raw_to_rgb(2, 2, "mono16", 4, values.tobytes(), big_endian=True)
    np.testing.assert_array_equal(rgb[..., 0], [[0x12, 0xFF], [0x01, 0x80]])
    with pytest.raises(ValueError, match="data bytes"):
        raw_to_rgb(4, 4, "rgb8", 12, b"\x00" * 40)
    with pytest.raises(ValueError, match="unsupported raw encoding 'yuv9'"):
        raw_to_rgb(4, 4, "yuv9", 12, b"\x00" * 48)
