"""What every sequence reader shares: the reader base class, options, image decoding, intrinsics files,
timestamp checks and ground-truth association.

A reader knows its frames' timestamps, ground truth and intrinsics when it is opened, and decodes images one at a
time while it is iterated. Frame indices are the indices in the whole source sequence, so an excerpt
(``start``/``end``/``stride``) keeps each frame's identity: ``frame.index``, ``reader.indices`` and the keys of
``reader.ground_truth`` all use them.
"""

from __future__ import annotations

import json
import logging
import math
import numbers
import re
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import cv2
import numpy as np
import yaml

from vo.errors import ConfigError, InputError
from vo.frames import CameraIntrinsics, Frame
from vo.trajio import read_rows  # noqa: F401  (re-exported: the readers parse their text files with it)

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
INTRINSICS_NAMES = ("intrinsics.yaml", "intrinsics.yml", "intrinsics.json")


class SequenceFormat(StrEnum):
    TUM = "tum"
    KITTI = "kitti"
    EUROC = "euroc"
    FOLDER = "folder"
    VIDEO = "video"
    NERF = "nerf"
    TSUKUBA = "tsukuba"
    MCAP = "mcap"
    SEVEN_SCENES = "7scenes"
    COLMAP = "colmap"


class NerfSplit(StrEnum):
    """Which split of a NeRF-synthetic folder (``transforms_{train,val,test}.json``) to read."""

    TRAIN = "train"
    VAL = "val"
    TEST = "test"
    ALL = "all"  # train, then val, then test


@dataclass(frozen=True)
class OpenOptions:
    """The arguments of :func:`vo.readers.open_sequence` that every format sees.

    ``intrinsics`` is a yaml/json intrinsics file that overrides the format's own calibration. ``end`` is
    exclusive (a Python slice). ``max_time_diff`` (s) bounds the timestamp gap of ground-truth association.
    """

    intrinsics: Path | None = None
    topic: str | None = None
    start: int = 0
    end: int | None = None
    stride: int = 1
    undistort: bool = True
    max_time_diff: float = 0.02
    split: NerfSplit | None = None  # NeRF-synthetic folders only; None: train
    fov_deg: float | None = None  # horizontal field of view for inputs without intrinsics (folders, videos)

    def __post_init__(self):
        if not (isinstance(self.start, numbers.Integral) and self.start >= 0):
            raise ConfigError(f"start must be an integer >= 0, got {self.start!r}")
        if self.end is not None and not (isinstance(self.end, numbers.Integral) and self.end > self.start):
            raise ConfigError(f"end must be an integer > start ({self.start}), got {self.end!r}")
        if not (isinstance(self.stride, numbers.Integral) and self.stride >= 1):
            raise ConfigError(f"stride must be an integer >= 1, got {self.stride!r}")
        if not (math.isfinite(self.max_time_diff) and self.max_time_diff > 0):
            raise ConfigError(f"max_time_diff must be a positive number of seconds, got {self.max_time_diff!r}")
        if self.fov_deg is not None and self.intrinsics is not None:
            raise ConfigError("give --intrinsics or --fov, not both")
        if self.fov_deg is not None and not (math.isfinite(self.fov_deg) and 0 < self.fov_deg < 180):
            raise ConfigError(f"--fov must be a horizontal field of view in degrees in (0, 180), got {self.fov_deg!r}")


# --------------------------------------------------------------------------------------------- the reader


class SequenceReader(ABC):
    """A sequence of frames with metadata, decoded lazily.

    Attributes: ``name``; ``format``; ``source`` (the file or folder opened); ``intrinsics`` (what the frames
    carry: after undistortion the same K with ``distortion=()``); ``source_intrinsics`` (the calibration as
    read, with its distortion); ``num_source_frames``; ``indices`` (N,) source indices of the selected frames;
    ``timestamps`` (N,) seconds; ``ground_truth`` {source index: ``T_world_from_cam`` (4, 4)} for the
    selected frames that have one; ``undistorted`` (whether frames are undistorted on the fly).

    ``Frame.path`` is the image file, ``<video>#<n>`` for a video frame, ``<file.mcap>:<topic>#<n>`` for an
    MCAP message.
    """

    def __init__(
        self,
        *,
        name: str,
        fmt: SequenceFormat,
        source: Path,
        intrinsics: CameraIntrinsics,
        timestamps: np.ndarray,
        ground_truth: dict[int, np.ndarray],
        options: OpenOptions,
        timestamps_source: Path | None = None,
    ):
        timestamps = np.asarray(timestamps, dtype=np.float64)
        check_timestamps(timestamps, timestamps_source or source)
        check_intrinsics(intrinsics, source)
        self.name = name
        self.format = fmt
        self.source = source
        self.source_intrinsics = intrinsics
        self.num_source_frames = len(timestamps)
        self.indices = select_indices(len(timestamps), options, source)
        self.timestamps = timestamps[self.indices]
        selected = set(self.indices.tolist())
        self.ground_truth = {int(i): np.asarray(T, dtype=np.float64) for i, T in ground_truth.items() if i in selected}
        self.undistorted = options.undistort and intrinsics.has_distortion
        self.intrinsics = (
            CameraIntrinsics(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, intrinsics.width,
                             intrinsics.height)
            if self.undistorted
            else intrinsics
        )
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self.warnings: list[str] = []  # what the reader had to guess or drop (the run's summary lists them)

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[Frame]:
        W, H = self.intrinsics.width, self.intrinsics.height
        images = self._iter_images(self.indices)
        try:
            for index, timestamp in zip(self.indices.tolist(), self.timestamps.tolist(), strict=True):
                image, where = next(images)
                if image.shape[:2] != (H, W):
                    raise InputError(
                        f"image is {image.shape[1]}x{image.shape[0]} but the sequence's intrinsics are for {W}x{H}",
                        where or self.source,
                    )
                if self.undistorted:
                    image = self._undistort(image)
                T = self.ground_truth.get(index)
                yield Frame(index, timestamp, image, self.intrinsics, None if T is None else T.copy(), where)
        finally:
            images.close()  # releases the source (video capture, MCAP file) when iteration stops early

    @abstractmethod
    def _iter_images(self, indices: np.ndarray) -> Iterator[tuple[np.ndarray, str | None]]:
        """Yield ``(image (H, W, 3) uint8 RGB, where)`` for each source index in ``indices`` (increasing).

        ``where`` names the image's file (or message) for the frame's ``path`` and for error messages.
        """

    def _undistort(self, image: np.ndarray) -> np.ndarray:
        if self._maps is None:
            K = self.source_intrinsics.K
            D = np.asarray(self.source_intrinsics.distortion, dtype=np.float64)
            size = (self.intrinsics.width, self.intrinsics.height)
            # The new camera matrix is K itself, so the undistorted frames keep the calibrated K.
            self._maps = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_16SC2)
        return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(name={self.name!r}, format={self.format.value}, frames={len(self)}, "
                f"ground_truth={len(self.ground_truth)}, source={str(self.source)!r})")


class ImageFilesReader(SequenceReader):
    """A reader whose frames are image files (TUM, KITTI, EuRoC, folders, NeRF, Tsukuba)."""

    def __init__(self, *, image_paths: list[Path], background: tuple[int, int, int] | None = None, **kwargs):
        self.image_paths = list(image_paths)
        self.background = background  # RGB that images with alpha are composited on (None: alpha dropped)
        super().__init__(**kwargs)
        if len(self.image_paths) != self.num_source_frames:
            raise ValueError("image_paths and timestamps differ in length")

    def _iter_images(self, indices: np.ndarray) -> Iterator[tuple[np.ndarray, str | None]]:
        for i in indices.tolist():
            path = self.image_paths[i]
            yield read_image(path, self.background), str(path)


def select_indices(n: int, options: OpenOptions, source: Path) -> np.ndarray:
    """Source indices of the excerpt ``start:end:stride`` of ``n`` frames; an empty excerpt is an error."""
    indices = np.arange(n)[options.start : options.end : options.stride]
    if len(indices) == 0:
        raise InputError(f"the excerpt start={options.start} end={options.end} selects no frame of {n}", source)
    return indices


# --------------------------------------------------------------------------------------------- images


def is_file(path: Path) -> bool:
    """``path.is_file()`` that is False, not an error, for names the OS rejects (too long, NUL bytes)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers by value: frame2 < frame10."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder``, in natural order."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda p: natural_key(p.name))


def _truncated(data: bytes) -> bool:
    if data[:2] == b"\xff\xd8":
        # JPEG: the end-of-image marker must follow the last scan header; neither can occur inside
        # entropy-coded data (0xFF is byte-stuffed there), so a cut-off file lacks it.
        last_scan = data.rfind(b"\xff\xda")
        return last_scan < 0 or data.find(b"\xff\xd9", last_scan) < 0
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return data.rfind(b"IEND") < 0
    return False


def decode_image(data: bytes | bytearray | memoryview | np.ndarray, where: str | Path,
                 background: tuple[int, int, int] | None = None) -> np.ndarray:
    """Decode an encoded image (PNG, JPEG, ...) to ``(H, W, 3)`` uint8 RGB; grey is expanded, EXIF ignored.

    With ``background`` (RGB), an image with an alpha channel is composited on it (``rgb·a + bg·(1 − a)``);
    without, the alpha channel is dropped.
    """
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1)
    if buf.size == 0:
        raise InputError("empty image data", where)
    if _truncated(data if isinstance(data, bytes) else buf.tobytes()):
        raise InputError("truncated image (the file ends before its end marker)", where)
    if background is not None:
        image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        if image is None:
            raise InputError("cannot decode image", where)
        if image.ndim == 3 and image.shape[2] == 4:
            return composite_on(image, background)
    image = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise InputError("cannot decode image", where)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def composite_on(bgra: np.ndarray, background: tuple[int, int, int]) -> np.ndarray:
    """``(H, W, 4)`` BGRA (uint8 or uint16, as OpenCV decodes) over an RGB background → ``(H, W, 3)`` uint8 RGB."""
    scale = 65535.0 if bgra.dtype == np.uint16 else 255.0
    x = bgra.astype(np.float64) / scale
    alpha = x[..., 3:4]
    rgb = x[..., 2::-1] * alpha + np.asarray(background, dtype=np.float64) / 255.0 * (1.0 - alpha)
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def read_image(path: Path, background: tuple[int, int, int] | None = None) -> np.ndarray:
    """Read and decode one image file (see :func:`decode_image`)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read image ({e.strerror or e.__class__.__name__})", path) from None
    return decode_image(data, path, background)


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file (decodes it)."""
    image = read_image(path)
    return image.shape[1], image.shape[0]


# --------------------------------------------------------------------------------------------- intrinsics


def check_intrinsics(K: CameraIntrinsics, where: str | Path) -> None:
    """InputError unless focal lengths are positive and the principal point lies inside the image."""
    values = (K.fx, K.fy, K.cx, K.cy, *K.distortion)
    if not all(math.isfinite(v) for v in values):
        raise InputError("intrinsics contain NaN or inf", where)
    if K.width <= 0 or K.height <= 0:
        raise InputError(f"image size {K.width}x{K.height} is not positive", where)
    if K.fx <= 0 or K.fy <= 0:
        raise InputError(f"focal lengths must be positive (fx={K.fx}, fy={K.fy})", where)
    if not (-0.5 <= K.cx <= K.width - 0.5 and -0.5 <= K.cy <= K.height - 0.5):
        raise InputError(
            f"principal point ({K.cx}, {K.cy}) lies outside the {K.width}x{K.height} image", where
        )
    if K.distortion and len(K.distortion) not in (4, 5, 8, 12, 14):
        raise InputError(f"distortion needs 4, 5, 8, 12 or 14 OpenCV coefficients, got {len(K.distortion)}", where)


def find_intrinsics_file(*folders: Path) -> Path | None:
    """The first ``intrinsics.yaml``/``.yml``/``.json`` in ``folders``, or None."""
    for folder in folders:
        for name in INTRINSICS_NAMES:
            if (folder / name).is_file():
                return folder / name
    return None


def _number(d: dict, key: str, path: Path) -> float:
    if key not in d:
        raise InputError(f"missing key '{key}'", path)
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InputError(f"'{key}' must be a number, got {v!r}", path)
    return float(v)


def load_intrinsics_file(path: Path, image_size: tuple[int, int] | None = None) -> CameraIntrinsics:
    """Read an intrinsics yaml/json: keys ``fx fy cx cy``, optional ``width height`` and ``distortion`` (list).

    ``image_size`` (width, height) of the images: the file's width/height must match it and default to it.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read intrinsics ({e.__class__.__name__})", path) from None
    try:
        d = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise InputError(f"not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'} ({e.__class__.__name__})",
                         path) from None
    if not isinstance(d, dict):
        raise InputError("intrinsics must be a mapping with keys fx, fy, cx, cy", path)
    fx, fy, cx, cy = (_number(d, k, path) for k in ("fx", "fy", "cx", "cy"))
    dist = d.get("distortion") or []
    if not isinstance(dist, list) or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in dist):
        raise InputError(f"'distortion' must be a list of numbers, got {dist!r}", path)
    if ("width" in d) != ("height" in d):
        raise InputError("give both width and height, or neither", path)
    if "width" in d:
        width, height = int(_number(d, "width", path)), int(_number(d, "height", path))
        if image_size is not None and (width, height) != tuple(image_size):
            raise InputError(
                f"width/height {width}x{height} do not match the images ({image_size[0]}x{image_size[1]})", path
            )
    elif image_size is not None:
        width, height = image_size
    else:
        raise InputError("width and height are needed (no image to take them from)", path)
    K = CameraIntrinsics(fx, fy, cx, cy, int(width), int(height), tuple(float(c) for c in dist))
    check_intrinsics(K, path)
    return K


def resolve_intrinsics(
    options: OpenOptions, image_size: tuple[int, int], *folders: Path
) -> tuple[CameraIntrinsics, Path] | None:
    """Intrinsics from the ``intrinsics`` option, else from an intrinsics file in ``folders``; None if neither."""
    path = options.intrinsics or find_intrinsics_file(*folders)
    if path is None:
        return None
    if not Path(path).is_file():
        raise InputError("intrinsics file not found", path)
    return load_intrinsics_file(Path(path), image_size), Path(path)


def with_size(K: CameraIntrinsics, image_size: tuple[int, int], where: Path) -> CameraIntrinsics:
    """``K`` checked against (or completed with) the images' size."""
    if (K.width, K.height) != tuple(image_size):
        raise InputError(
            f"the calibration is for {K.width}x{K.height} images but the images are {image_size[0]}x{image_size[1]}",
            where,
        )
    check_intrinsics(K, where)
    return K


# --------------------------------------------------------------------------------------------- time


def check_timestamps(timestamps: np.ndarray, where: str | Path) -> None:
    """InputError unless timestamps are finite and strictly increasing (no duplicates)."""
    if not np.isfinite(timestamps).all():
        raise InputError(f"timestamp {int(np.argmin(np.isfinite(timestamps)))} is NaN or inf", where)
    steps = np.diff(timestamps)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0)) + 1
        kind = "duplicate" if steps[k - 1] == 0 else "non-monotonic"
        raise InputError(
            f"{kind} timestamps: entry {k} ({timestamps[k]!r}) follows {timestamps[k - 1]!r}", where
        )


def associate_nearest(
    frame_times: np.ndarray, reference_times: np.ndarray, max_diff: float
) -> list[tuple[int, int]]:
    """Pairs ``(frame i, reference j)``: each frame with its nearest reference time, when within ``max_diff``.

    Both arrays are increasing and in the same unit as ``max_diff`` (integers work exactly, e.g. nanoseconds).
    """
    if len(reference_times) == 0:
        return []
    j = np.searchsorted(reference_times, frame_times)
    lo = np.clip(j - 1, 0, len(reference_times) - 1)
    hi = np.clip(j, 0, len(reference_times) - 1)
    d_lo = np.abs(frame_times - reference_times[lo])
    d_hi = np.abs(reference_times[hi] - frame_times)
    nearest = np.where(d_hi < d_lo, hi, lo)
    diff = np.minimum(d_lo, d_hi)
    return [(int(i), int(nearest[i])) for i in np.flatnonzero(diff <= max_diff)]


def require_coverage(ground_truth: dict[int, np.ndarray], gt_path: Path, detail: str) -> None:
    """InputError when a ground-truth file associates with no frame at all."""
    if not ground_truth:
        raise InputError(f"ground truth covers no frame ({detail})", gt_path)


def parse_float(text: str, path: Path, lineno: int) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"line {lineno}: {text!r} is not a number", path) from None
    if not math.isfinite(v):
        raise InputError(f"line {lineno}: NaN or inf", path)
    return v
