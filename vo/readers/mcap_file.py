"""MCAP recordings: images from foxglove ``CompressedImage`` / ``RawImage`` (protobuf or JSON encoding) and ROS 2
``sensor_msgs/msg/Image`` / ``sensor_msgs/msg/CompressedImage`` (CDR), calibration from foxglove
``CameraCalibration`` or ROS 2 ``sensor_msgs/msg/CameraInfo``.

The image topic is the ``topic`` option, or the only image topic of the file. The calibration topic is the one
in the image topic's namespace (``/cam/image`` → ``/cam/…``), or the only one; an intrinsics file (the option,
``<file>.yaml`` or ``intrinsics.yaml`` beside the file) overrides it. Timestamps come from the message header /
timestamp field, or the log time where that is zero. Opening reads the image topic once (messages, not pixels)
for the count and timestamps; iterating decodes one image at a time.
"""

from __future__ import annotations

import base64
import json
import logging
import struct
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from vo.errors import InputError, VOError
from vo.frames import CameraIntrinsics
from vo.readers.base import (
    OpenOptions,
    SequenceFormat,
    SequenceReader,
    check_intrinsics,
    check_timestamps,
    decode_image,
    find_intrinsics_file,
    load_intrinsics_file,
)

try:
    from zstandard import ZstdError
except ImportError:  # zstd-compressed chunks then fail with McapError
    class ZstdError(Exception):
        pass

log = logging.getLogger(__name__)

COMPRESSED, RAW = "compressed", "raw"
IMAGE_TYPES = {
    "foxglove.CompressedImage": COMPRESSED,
    "foxglove.RawImage": RAW,
    "sensor_msgs/msg/CompressedImage": COMPRESSED,
    "sensor_msgs/msg/Image": RAW,
}
CALIBRATION_TYPES = ("foxglove.CameraCalibration", "sensor_msgs/msg/CameraInfo")
OPENCV_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "radtan", "radial-tangential")

# encoding → (channels, bytes per channel, cv2 conversion to RGB or None)
RAW_ENCODINGS: dict[str, tuple[int, int, int | None]] = {
    "rgb8": (3, 1, None),
    "bgr8": (3, 1, cv2.COLOR_BGR2RGB),
    "rgba8": (4, 1, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, 1, cv2.COLOR_BGRA2RGB),
    "mono8": (1, 1, cv2.COLOR_GRAY2RGB),
    "8uc1": (1, 1, cv2.COLOR_GRAY2RGB),
    "8uc3": (3, 1, cv2.COLOR_BGR2RGB),  # OpenCV's (and cv_bridge's) default channel order
    "8uc4": (4, 1, cv2.COLOR_BGRA2RGB),
    "rgb16": (3, 2, None),
    "bgr16": (3, 2, cv2.COLOR_BGR2RGB),
    "rgba16": (4, 2, cv2.COLOR_RGBA2RGB),
    "bgra16": (4, 2, cv2.COLOR_BGRA2RGB),
    "mono16": (1, 2, cv2.COLOR_GRAY2RGB),
    "16uc1": (1, 2, cv2.COLOR_GRAY2RGB),
    # Bayer mosaics: OpenCV names the pattern by the second row's first two pixels (as cv_bridge maps them).
    "bayer_rggb8": (1, 1, cv2.COLOR_BayerBG2RGB),
    "bayer_bggr8": (1, 1, cv2.COLOR_BayerRG2RGB),
    "bayer_gbrg8": (1, 1, cv2.COLOR_BayerGR2RGB),
    "bayer_grbg8": (1, 1, cv2.COLOR_BayerGB2RGB),
}


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes ``json``-encoded messages (foxglove's JSON schemas) to dicts."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding != "json":
            return None
        return lambda data: json.loads(bytes(data))


def _decoder_factories() -> list[McapDecoderFactory]:
    return [Ros2DecoderFactory(), ProtobufDecoderFactory(), JsonDecoderFactory()]


# What the mcap library and its decompressors raise on damaged bytes (a corrupt length can ask for any size).
READ_ERRORS = (McapError, struct.error, EOFError, ValueError, KeyError, IndexError, OSError, RuntimeError,
               MemoryError, OverflowError, TypeError, ZstdError)


@contextmanager
def _mcap_errors(path: Path):
    """Report a damaged or unreadable MCAP as one InputError naming the file."""
    try:
        yield
    except VOError:
        raise
    except READ_ERRORS as e:
        raise InputError(f"cannot read MCAP ({e.__class__.__name__}: {e})", path) from None


def _has_readable_summary(reader) -> bool:
    try:
        reader.get_summary()
        return True
    except READ_ERRORS:
        return False


def iter_messages(path: Path, topics: list[str] | None = None, decoded: bool = True) -> Iterator[tuple]:
    """``(schema, channel, message[, decoded])`` of ``topics`` (all when None), in log-time order.

    A file whose end cannot be read (a recorder that stopped without writing the footer) is read as a stream,
    in file order, up to the last complete record.
    """
    with open(path, "rb") as f, _mcap_errors(path):
        reader = make_reader(f, decoder_factories=_decoder_factories())
        if _has_readable_summary(reader):
            if decoded:
                yield from reader.iter_decoded_messages(topics=topics, log_time_order=True)
            else:
                yield from reader.iter_messages(topics=topics, log_time_order=True)
            return
        f.seek(0)
        stream = NonSeekingReader(f, decoder_factories=_decoder_factories())
        count = 0
        try:
            messages = (stream.iter_decoded_messages(topics=topics, log_time_order=False) if decoded
                        else stream.iter_messages(topics=topics, log_time_order=False))
            for item in messages:
                count += 1
                yield item
        except READ_ERRORS as e:
            if count == 0:
                where = f" on {', '.join(topics)}" if topics else ""
                raise InputError(f"cannot read MCAP: no complete message{where} before the damage "
                                 f"({e.__class__.__name__}: {e})", path) from None
            log.warning("%s: unreadable after %d messages (%s: %s); truncated recording?", path, count,
                        e.__class__.__name__, e)


# --------------------------------------------------------------------------------------------- messages


def _get(msg: Any, name: str, default: Any = None) -> Any:
    if msg is None:
        return default
    if isinstance(msg, dict):
        return msg.get(name, default)
    return getattr(msg, name, default)


def _first(msg: Any, *names: str) -> Any:
    for name in names:
        v = _get(msg, name)
        if v is not None:
            return v
    return None


def stamp_ns(msg: Any) -> int:
    """The message's own time in ns (ROS ``header.stamp``, foxglove ``timestamp``), 0 when absent."""
    stamp = _get(_get(msg, "header"), "stamp")
    if stamp is None:
        stamp = _get(msg, "timestamp")
    if stamp is None:
        return 0
    sec = _first(stamp, "sec", "seconds") or 0
    nsec = _first(stamp, "nanosec", "nsec", "nanos") or 0
    return int(sec) * 1_000_000_000 + int(nsec)


def _bytes(msg: Any, name: str = "data") -> bytes | memoryview:
    data = _get(msg, name)
    if data is None:
        return b""
    if isinstance(data, str):  # JSON encoding: base64
        return base64.b64decode(data)
    if isinstance(data, list):
        return bytes(data)
    return data


def raw_to_rgb(width: int, height: int, encoding: str, step: int, data: bytes | memoryview,
               big_endian: bool = False) -> np.ndarray:
    """A raw image buffer (ROS / foxglove encodings) → ``(H, W, 3)`` uint8 RGB; 16-bit keeps its high byte.

    Raises ``ValueError`` with the reason for an unknown encoding or a short buffer.
    """
    enc = encoding.lower()
    if enc not in RAW_ENCODINGS:
        raise ValueError(f"unsupported raw encoding {encoding!r} (supported: {', '.join(RAW_ENCODINGS)})")
    channels, depth, conversion = RAW_ENCODINGS[enc]
    row = width * channels * depth
    step = step or row
    if width <= 0 or height <= 0 or step < row:
        raise ValueError(f"bad geometry: {width}x{height}, step {step} for {row} bytes per row")
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size < step * (height - 1) + row:
        raise ValueError(f"{buf.size} data bytes, {encoding} {width}x{height} with step {step} needs "
                         f"{step * (height - 1) + row}")
    rows = np.lib.stride_tricks.as_strided(buf, shape=(height, row), strides=(step, 1))
    if depth == 2:
        pixels = rows.copy().view(">u2" if big_endian else "<u2")
        pixels = (pixels >> 8).astype(np.uint8)
    else:
        pixels = rows
    image = pixels.reshape(height, width, channels) if channels > 1 else pixels.reshape(height, width)
    if conversion is None:
        return np.ascontiguousarray(image)
    return cv2.cvtColor(np.ascontiguousarray(image), conversion)


def _calibration_intrinsics(msg: Any, schema_name: str, image_size: tuple[int, int], where: str,
                            path: Path) -> CameraIntrinsics:
    K = _first(msg, "K", "k")
    D = _first(msg, "D", "d")
    K = [float(v) for v in K] if K is not None else []
    D = tuple(float(v) for v in D) if D is not None else ()
    if len(K) != 9 or not any(K):
        raise InputError(f"{where} ({schema_name}) has no camera matrix K (uncalibrated camera)", path)
    model = str(_get(msg, "distortion_model") or "")
    if any(D) and model not in OPENCV_DISTORTION_MODELS:
        raise InputError(f"{where}: unsupported distortion model {model!r} "
                         f"(supported: {', '.join(OPENCV_DISTORTION_MODELS)})", path)
    width, height = int(_get(msg, "width") or 0), int(_get(msg, "height") or 0)
    if (width, height) == (0, 0):
        width, height = image_size
    if (width, height) != tuple(image_size):
        raise InputError(f"{where} is for {width}x{height} images but the images are "
                         f"{image_size[0]}x{image_size[1]}", path)
    intrinsics = CameraIntrinsics(K[0], K[4], K[2], K[5], width, height, D if any(D) else ())
    check_intrinsics(intrinsics, path)
    return intrinsics


# --------------------------------------------------------------------------------------------- reader


def _topics(path: Path) -> dict[str, str]:
    """``{topic: schema name}`` of the file (from the summary, else by reading it through)."""
    with open(path, "rb") as f, _mcap_errors(path):
        reader = make_reader(f)
        if _has_readable_summary(reader):
            summary = reader.get_summary()
            if summary is not None:
                return {ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "")
                        for ch in summary.channels.values()}
    return {channel.topic: (schema.name if schema else "") for schema, channel, _ in iter_messages(path, decoded=False)}


def _describe(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} [{s}]" for t, s in sorted(topics.items())) or "none"


class McapImageReader(SequenceReader):
    """Images of one topic of an MCAP file."""

    def __init__(self, *, topic: str, **kwargs):
        self.topic = topic
        super().__init__(**kwargs)

    def _iter_images(self, indices: np.ndarray) -> Iterator[tuple[np.ndarray, str | None]]:
        wanted = iter(indices.tolist())
        target = next(wanted, None)
        for k, (schema, _, _, decoded) in enumerate(iter_messages(self.source, [self.topic])):
            if target is None:
                return
            if k == target:
                yield image_from_message(decoded, schema.name, self.topic, k, self.source), \
                    f"{self.source}:{self.topic}#{k}"
                target = next(wanted, None)
        if target is not None:
            raise InputError(f"topic {self.topic} ended before message {target}", self.source)


def image_from_message(msg: Any, schema_name: str, topic: str, k: int, path: Path) -> np.ndarray:
    """Decode one image message to ``(H, W, 3)`` uint8 RGB."""
    with _message_errors(topic, k, path):
        if IMAGE_TYPES[schema_name] == COMPRESSED:
            try:
                return decode_image(_bytes(msg), path)
            except InputError as e:
                raise InputError(f"topic {topic} message {k}: {e.reason}", path) from None
        return raw_to_rgb(int(_get(msg, "width") or 0), int(_get(msg, "height") or 0),
                          str(_get(msg, "encoding") or ""), int(_get(msg, "step") or 0), _bytes(msg),
                          bool(_get(msg, "is_bigendian") or False))


@contextmanager
def _message_errors(topic: str, k: int, path: Path):
    """A message whose fields have the wrong types or values (JSON messages can hold anything) → InputError."""
    try:
        yield
    except VOError:
        raise
    except (TypeError, ValueError, OverflowError, AttributeError, MemoryError) as e:
        raise InputError(f"topic {topic} message {k}: malformed message ({e.__class__.__name__}: {e})",
                         path) from None


def _choose_calibration(topics: dict[str, str], image_topic: str, path: Path) -> str | None:
    calibrations = sorted(t for t, s in topics.items() if s in CALIBRATION_TYPES)
    if len(calibrations) <= 1:
        return calibrations[0] if calibrations else None
    namespace = image_topic.rsplit("/", 1)[0]
    near = [t for t in calibrations if t.rsplit("/", 1)[0] == namespace]
    if len(near) == 1:
        return near[0]
    raise InputError(
        f"several calibration topics ({', '.join(calibrations)}) and none alone in {namespace or '/'}: "
        "pass an intrinsics file", path,
    )


def open_reader(path: Path, options: OpenOptions) -> McapImageReader:
    if not path.is_file():
        raise InputError("not a file", path)
    topics = _topics(path)
    images = {t: s for t, s in topics.items() if s in IMAGE_TYPES}
    if options.topic is not None:
        if options.topic not in topics:
            raise InputError(f"no topic {options.topic!r} (topics: {_describe(topics)})", path)
        if options.topic not in images:
            raise InputError(f"topic {options.topic} is a {topics[options.topic] or 'schemaless topic'}, "
                             f"not an image (image types: {', '.join(IMAGE_TYPES)})", path)
        topic = options.topic
    elif len(images) == 1:
        topic = next(iter(images))
    elif not images:
        raise InputError(f"no image topic (topics: {_describe(topics)})", path)
    else:
        raise InputError(f"several image topics ({', '.join(sorted(images))}): choose one with topic", path)

    stamps: list[int] = []
    size = None
    for schema, _, message, decoded in iter_messages(path, [topic]):
        with _message_errors(topic, len(stamps), path):
            ns = stamp_ns(decoded) or message.log_time
            if not 0 <= ns < 2**63:
                raise ValueError(f"timestamp {ns} ns is out of range")
            stamps.append(ns)
        if size is None:
            first = image_from_message(decoded, schema.name, topic, 0, path)
            size = (first.shape[1], first.shape[0])
    if size is None:
        raise InputError(f"topic {topic} has no messages", path)
    check_timestamps(np.array(stamps, dtype=np.int64), f"{path} (topic {topic})")

    intrinsics_path = options.intrinsics
    if intrinsics_path is None:
        beside = [path.with_suffix(s) for s in (".yaml", ".yml", ".json")]
        intrinsics_path = next((p for p in beside if p.is_file()), None)
    calibration_topic = _choose_calibration(topics, topic, path) if intrinsics_path is None else None
    if calibration_topic is not None:
        schema, _, _, decoded = next(iter_messages(path, [calibration_topic]), (None,) * 4)
        if decoded is None:
            raise InputError(f"calibration topic {calibration_topic} has no messages", path)
        with _message_errors(calibration_topic, 0, path):
            intrinsics = _calibration_intrinsics(decoded, schema.name, size, f"calibration topic {calibration_topic}",
                                                 path)
    else:
        intrinsics_path = intrinsics_path or find_intrinsics_file(path.parent)
        if intrinsics_path is None:
            raise InputError("missing intrinsics: no CameraCalibration/CameraInfo topic and no intrinsics file "
                             f"(topics: {_describe(topics)})", path)
        if not Path(intrinsics_path).is_file():
            raise InputError("intrinsics file not found", intrinsics_path)
        intrinsics = load_intrinsics_file(Path(intrinsics_path), size)

    return McapImageReader(
        name=f"{path.stem}_{topic.strip('/').replace('/', '_')}",
        fmt=SequenceFormat.MCAP,
        source=path,
        intrinsics=intrinsics,
        timestamps=np.array(stamps, dtype=np.int64) * 1e-9,
        ground_truth={},
        options=options,
        timestamps_source=f"{path} (topic {topic})",
        topic=topic,
    )
