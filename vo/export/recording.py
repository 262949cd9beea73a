"""Rerun recordings of VO runs, evaluations and training: one :class:`Recorder` per recording.

The entity tree mirrors the frame tree::

    world                       ViewCoordinates RDF (the VO world is the first camera's OpenCV frame)
    world/camera/est            Transform3D world_from_camera (parent-from-child), estimated pose
    world/camera/est/image      Pinhole (OpenCV axes, RDF) + the input image
    world/camera/gt             Transform3D world_from_camera of the aligned ground truth
    world/camera/gt/image       Pinhole (another colour, no image)
    world/trajectory/{est,gt}   LineStrips3D of the camera centres (the estimate re-logged per optimisation)
    world/graph/{edges,nodes}   pose graph: LineStrips3D segments + Points3D
    world/rays                  Arrows3D of predicted rays from the camera centres
    fields/{direction,moment}   ray fields as colour images (the paper's Figure 4a)
    render/{input,current,novel} render-head reconstructions beside the network input
    metrics/...                 Scalars time series (errors, ``metrics/timing/<stage>`` in ms)
    log                         TextLog

Time: timeline ``frame`` (sequence = frame index) and ``time`` (duration = the sensor timestamp in seconds).
Rerun stores positions and transforms as float32.
"""

from __future__ import annotations

import enum
import logging
import socket
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import wraps
from pathlib import Path
from typing import Any, TypeVar
from urllib.parse import urlsplit

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from vo.errors import InputError, OutputError
from vo.export.mcap import ns_from_seconds
from vo.frames import CameraIntrinsics
from vo.geometry import check_finite, check_shape

logger = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., Any])

COLOR_EST = (255, 140, 0)
COLOR_GT = (40, 160, 255)
COLOR_GRAPH_ODOMETRY = (180, 180, 180)
COLOR_GRAPH_LOOP = (230, 50, 200)
# tab10: one colour per image of a camera set, prediction and ground truth alike.
PALETTE = np.array(
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
     [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]],
    dtype=np.uint8,
)
GT_ALPHA = 90
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"


class ImageEncoding(enum.Enum):
    """How images go into the recording."""

    JPEG = "jpeg"  # rr.EncodedImage; ~10-20x smaller than raw
    RAW = "raw"  # rr.Image, lossless


@dataclass
class RecorderOptions:
    """What a recording holds and how much it costs.

    ``image_scale`` < 1 downsamples the logged input image (and scales the logged intrinsics to match).
    ``flush_interval_s``: the file sink is flushed (blocking) when this much time has passed since the last
    flush at the end of :meth:`Recorder.log_frame`, so a killed run leaves everything up to then on disk;
    0 flushes after every frame.
    """

    image_encoding: ImageEncoding = ImageEncoding.JPEG
    jpeg_quality: int = 75
    image_scale: float = 1.0
    flush_interval_s: float = 1.0
    ray_subsample: int = 2
    camera_set_image_max_side: int = 128


def _timed(fn: F) -> F:
    """Skip the call when the recorder is disabled; otherwise add its duration to ``overhead_s``."""

    @wraps(fn)
    def wrapper(self: Recorder, *args, **kwargs):
        if self._rec is None:
            return None
        t0 = time.perf_counter()
        try:
            return fn(self, *args, **kwargs)
        finally:
            self.overhead_s += time.perf_counter() - t0

    return wrapper  # type: ignore[return-value]


def _check_writable(path: Path) -> Path:
    """Create the parent folder and the (empty) file now, so a bad path fails before any work starts."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a directory, cannot write a recording there")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb"):
            pass
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the recording ({exc.strerror or exc})") from exc
    return path


def _check_viewer_listening(url: str, timeout_s: float = 1.0) -> None:
    """Fail now on a viewer that is not there (Rerun would block 5 s, then buffer and drop the data)."""
    parts = urlsplit(url)
    if not parts.scheme.startswith("rerun") or parts.hostname is None:
        raise OutputError(f"{url}: not a Rerun viewer URL (rerun+http://host:port/proxy)")
    port = parts.port or 9876
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise OutputError(f"{url}: no Rerun viewer is listening ({exc.strerror or exc})") from exc


def _as_image_u8(image: np.ndarray, name: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB; float images are taken as [0, 1]."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must have shape (H, W, 3), got {image.shape}")
    if image.dtype == np.uint8:
        return image
    if np.issubdtype(image.dtype, np.floating):
        return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    raise ValueError(f"{name} must be uint8 or float in [0, 1], got {image.dtype}")


def _scaled_K(K: np.ndarray, s: float) -> np.ndarray:
    """Intrinsics of the image resized by ``s`` (pixel centres at integer coordinates: u' = s(u + ½) − ½)."""
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = s * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = s * (K[1, 2] + 0.5) - 0.5
    return K


def _transform(T_world_from_cam: np.ndarray) -> rr.Transform3D:
    # Rerun's Transform3D maps child to parent by default; stated explicitly: world_from_camera.
    return rr.Transform3D(translation=T_world_from_cam[:3, 3], mat3x3=T_world_from_cam[:3, :3],
                          relation=rr.TransformRelation.ParentFromChild)


def direction_field_rgb(directions: np.ndarray) -> np.ndarray:
    """(..., 3) unit directions → uint8 RGB 0.5 + 0.5·d."""
    return (np.clip(0.5 + 0.5 * directions, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def moment_field_rgb(moments: np.ndarray) -> np.ndarray:
    """(..., 3) moments → uint8 RGB 0.5 + 0.5·m / max|m| (one normalisation for the whole array)."""
    scale = float(np.abs(moments).max()) if moments.size else 0.0
    m = moments / scale if scale > 0 else np.zeros_like(moments)
    return direction_field_rgb(m)


def vo_blueprint() -> rrb.Blueprint:
    """Viewer layout of a VO run: 3D world, input / render / ray-field images, metrics, timings, text log."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="world"),
                rrb.TextLogView(origin="log", name="log"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.Grid(
                    rrb.Spatial2DView(origin="world/camera/est/image", name="input"),
                    rrb.Spatial2DView(origin="render/input", name="network input"),
                    rrb.Spatial2DView(origin="render/current", name="render (current)"),
                    rrb.Spatial2DView(origin="render/novel", name="render (novel view)"),
                    rrb.Spatial2DView(origin="fields/direction", name="ray directions"),
                    rrb.Spatial2DView(origin="fields/moment", name="ray moments"),
                    grid_columns=2,
                ),
                rrb.TimeSeriesView(origin="metrics", contents=["+ $origin/**", "- $origin/timing/**",
                                                               "- $origin/graph/**"], name="errors"),
                rrb.TimeSeriesView(origin="metrics/timing", name="timings [ms]"),
                # Logged once at the end, one point per graph edge: shown on the `edge` timeline.
                rrb.TimeSeriesView(origin="metrics/graph", name="edge errors (timeline: edge)"),
                row_shares=[3, 1, 1, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=False,
    )


def cameras_blueprint(prefixes: Sequence[str]) -> rrb.Blueprint:
    """Viewer layout of camera-set recordings (evaluation, training): one 3D view per prefix, metrics, log."""
    views = [rrb.Spatial3DView(origin=p, name=p) for p in prefixes]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Grid(*views) if len(views) > 1 else views[0],
            rrb.Horizontal(rrb.TimeSeriesView(origin="metrics", name="metrics"),
                           rrb.TextLogView(origin="log")),
            row_shares=[3, 1],
        )
    )


class Recorder:
    """One Rerun recording, saved to ``path`` (.rrd) and/or streamed to a viewer.

    ``connect``: a viewer URL (``rerun+http://host:port/proxy``; ``""`` for the default local viewer).
    ``spawn``: start a local viewer and stream to it. With no sink at all, or ``enabled=False``, every method
    is a no-op. Each recorder owns its own ``rr.RecordingStream`` (never the global one), so several coexist.
    Close it (or use it as a context manager) so the .rrd gets its footer; a file cut short by a crash is
    still readable with ``rerun.chunk.RrdReader(path).stream()`` and can be rewritten by :func:`repair_rrd`.

    All inputs are numpy; poses are ``T_world_from_cam`` (4, 4) in OpenCV camera axes.
    """

    def __init__(self, path: Path | str | None, *, application_id: str = "vo",
                 recording_name: str | None = None, connect: str | None = None, spawn: bool = False,
                 enabled: bool = True,
                 options: RecorderOptions | None = None, spawn_port: int = 9876):
        self.options = options or RecorderOptions()
        self.path = None if path is None else Path(path)
        self.overhead_s = 0.0
        self._rec: rr.RecordingStream | None = None
        self._last_flush = time.perf_counter()
        self._pinholes: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
        self._series_styled: set[str] = set()
        self._frame: int | None = None
        self._flush_warned = False
        self._K_setup: np.ndarray | None = None
        self._image_size: tuple[int, int] | None = None
        if not enabled or (path is None and connect is None and not spawn):
            return

        sinks: list[Any] = []
        if connect is not None and not spawn:
            _check_viewer_listening(connect or DEFAULT_VIEWER_URL)
            sinks.append(rr.GrpcSink(connect or DEFAULT_VIEWER_URL))
        if self.path is not None:
            _check_writable(self.path)
            sinks.append(rr.FileSink(str(self.path)))
        rec = rr.RecordingStream(application_id, make_default=False, make_thread_default=False)
        if spawn:
            rec.spawn(port=spawn_port, connect=False)
            sinks.append(rr.GrpcSink(DEFAULT_VIEWER_URL.replace("9876", str(spawn_port))))
        rec.set_sinks(*sinks)
        if recording_name:
            rec.send_recording_name(recording_name)
        self._rec = rec

    # ------------------------------------------------------------------------------------------ lifecycle

    @property
    def enabled(self) -> bool:
        return self._rec is not None

    def close(self) -> None:
        """Flush everything and disconnect every sink (writes the .rrd footer). Idempotent."""
        if self._rec is None:
            return
        rec, self._rec = self._rec, None
        try:
            rec.flush()
        except RuntimeError as exc:  # a viewer that went away; the file sink is flushed regardless
            logger.warning("recording: flush failed: %s", exc)
        finally:
            rec.disconnect()
        logger.debug("recording closed (%.3f s spent logging)", self.overhead_s)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    @_timed
    def flush(self) -> None:
        """Block until everything logged so far is written to the sinks."""
        self._flush_quietly()

    @_timed
    def send_blueprint(self, blueprint: rrb.Blueprint) -> None:
        self._rec.send_blueprint(blueprint, make_active=True, make_default=True)

    @_timed
    def set_index(self, timeline: str, value: int) -> None:
        """Set a sequence timeline (e.g. ``step`` of a training run, ``sample`` of an evaluation)."""
        self._rec.set_time(timeline, sequence=int(value))

    # ------------------------------------------------------------------------------------------ VO run

    @_timed
    def log_static_setup(self, intrinsics: CameraIntrinsics,
                         image_size: tuple[int, int] | None = None) -> None:
        """View coordinates, the VO blueprint, and the default camera of :meth:`log_frame`. Call once first.

        ``image_size`` is (width, height) of the images ``intrinsics`` describe, default the intrinsics' own.
        """
        # The VO world is the first camera's frame, so it has OpenCV axes: x right, y down, z forward (RDF).
        self._rec.log("world", rr.ViewCoordinates.RDF, static=True)
        w, h = image_size if image_size is not None else (intrinsics.width, intrinsics.height)
        self._image_size = (int(w), int(h))
        self._K_setup = intrinsics.K
        self._rec.send_blueprint(vo_blueprint(), make_active=True, make_default=True)

    def _set_frame_time(self, index: int, timestamp: float | None) -> None:
        self._rec.set_time("frame", sequence=int(index))
        if timestamp is not None:
            # Integer ns: Rerun's own float conversion (t·1e9) rounds epoch-sized stamps to 256 ns.
            self._rec.set_time("time", duration=np.timedelta64(ns_from_seconds(float(timestamp)), "ns"))
        self._frame = int(index)

    def _encode(self, image: np.ndarray) -> rr.EncodedImage | rr.Image:
        if self.options.image_encoding is ImageEncoding.RAW:
            return rr.Image(image, color_model="RGB")
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(self.options.jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")

    @_timed
    def log_frame(self, index: int, timestamp: float, image: np.ndarray, K: np.ndarray | None,
                  T_world_from_cam_est: np.ndarray | None = None,
                  T_world_from_cam_gt: np.ndarray | None = None) -> None:
        """One input frame: sets the ``frame``/``time`` timelines, logs the image and the camera poses.

        ``image`` (H, W, 3) uint8 RGB; ``K`` (3, 3) of that image (None: the setup intrinsics). A missing
        estimate (tracking lost) leaves the camera where it was; the ground truth is expected already aligned
        to the estimate's world.
        """
        image = _as_image_u8(image, "image")
        if K is None:
            if self._K_setup is None:
                raise ValueError("K is None and log_static_setup was not called")
            if (image.shape[1], image.shape[0]) != self._image_size:
                raise ValueError(f"image is {image.shape[1]}x{image.shape[0]} but the setup intrinsics are "
                                 f"for {self._image_size[0]}x{self._image_size[1]}; pass K")
            K = self._K_setup
        K = np.asarray(K, dtype=np.float64)
        check_shape(K, (3, 3), "K")
        self._set_frame_time(index, timestamp)
        rec = self._rec

        s = self.options.image_scale
        if s != 1.0:
            h, w = image.shape[:2]
            size = (max(1, round(w * s)), max(1, round(h * s)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            K = _scaled_K(K, size[0] / w)
        h, w = image.shape[:2]
        self._log_pinhole("world/camera/est/image", K, (w, h), color=COLOR_EST)

        if T_world_from_cam_est is not None:
            T = np.asarray(T_world_from_cam_est, dtype=np.float64)
            check_shape(T, (4, 4), "T_world_from_cam_est")
            check_finite(T, "T_world_from_cam_est")
            rec.log("world/camera/est", _transform(T))
        if T_world_from_cam_gt is not None:
            T = np.asarray(T_world_from_cam_gt, dtype=np.float64)
            check_shape(T, (4, 4), "T_world_from_cam_gt")
            check_finite(T, "T_world_from_cam_gt")
            rec.log("world/camera/gt", _transform(T))
            # Only once there is a ground-truth pose: a frustum without one would sit at the world origin.
            self._log_pinhole("world/camera/gt/image", K, (w, h), color=COLOR_GT, line_width=-1.0)  # < 0: screen points
        rec.log("world/camera/est/image", self._encode(image))

        if time.perf_counter() - self._last_flush >= self.options.flush_interval_s:
            self._flush_quietly()

    def _flush_quietly(self) -> None:
        try:
            self._rec.flush()
        except RuntimeError as exc:
            if not self._flush_warned:
                logger.warning("recording: flush failed (further failures not reported): %s", exc)
                self._flush_warned = True
        self._last_flush = time.perf_counter()

    def _log_pinhole(self, entity: str, K: np.ndarray, size: tuple[int, int], **style) -> None:
        """Log the camera model when it changes. Temporal, not static: a static Pinhole would hide every later
        change of the intrinsics."""
        if entity in self._pinholes and np.array_equal(self._pinholes[entity][0], K) \
                and self._pinholes[entity][1] == size:
            return
        self._rec.log(entity, rr.Pinhole(image_from_camera=K, resolution=list(size),
                                         camera_xyz=rr.ViewCoordinates.RDF, **style))
        self._pinholes[entity] = (K.copy(), size)

    def _ensure_time(self, frame_indices: np.ndarray) -> None:
        """Before the first frame, log at the newest of ``frame_indices`` instead of at no time at all."""
        if self._frame is None and len(frame_indices):
            self._set_frame_time(int(np.max(frame_indices)), None)

    @_timed
    def log_trajectory(self, name: str, positions: np.ndarray, frame_indices: np.ndarray) -> None:
        """The camera-centre path ``world/trajectory/<name>`` (``name``: ``"est"`` or ``"gt"``) at the current
        frame. Re-log the estimate after each optimisation: the latest call is what the viewer shows.

        ``positions`` (M, 3) in the order of ``frame_indices`` (M,). Each call sends all M points, so call it
        per optimisation, not per frame, on long runs.
        """
        if name not in ("est", "gt"):
            raise ValueError(f"name must be 'est' or 'gt', got {name!r}")
        positions = np.asarray(positions, dtype=np.float64)
        check_shape(positions, (3,), "positions")
        check_finite(positions, "positions")
        frame_indices = np.asarray(frame_indices)
        if positions.ndim != 2 or frame_indices.shape != (len(positions),):
            raise ValueError(f"positions (M, 3) and frame_indices (M,) disagree: {positions.shape}, "
                             f"{frame_indices.shape}")
        self._ensure_time(frame_indices)
        color = COLOR_EST if name == "est" else COLOR_GT
        self._rec.log(f"world/trajectory/{name}", rr.LineStrips3D([positions], colors=[color]))

    @_timed
    def log_pose_graph(self, positions: Mapping[int, np.ndarray], edges: Sequence[tuple[int, int]],
                       loop_edges: Sequence[tuple[int, int]] = ()) -> None:
        """Pose-graph nodes (``world/graph/nodes``) and edges (``world/graph/edges``, one segment each).

        Edges are grey; those also in ``loop_edges`` (loop closures) magenta.
        """
        keys = sorted(positions)
        rank = {k: r for r, k in enumerate(keys)}
        P = np.array([np.asarray(positions[k], dtype=np.float64) for k in keys]).reshape(-1, 3)
        check_finite(P, "positions")
        missing = [e for e in edges if e[0] not in rank or e[1] not in rank]
        if missing:
            raise ValueError(f"edges refer to nodes without a position: {missing[:3]}")
        segments = np.array([[P[rank[i]], P[rank[j]]] for i, j in edges]).reshape(-1, 2, 3)
        loops = {(int(i), int(j)) for i, j in loop_edges} | {(int(j), int(i)) for i, j in loop_edges}
        colors = [COLOR_GRAPH_LOOP if (int(i), int(j)) in loops else COLOR_GRAPH_ODOMETRY for i, j in edges]
        self._ensure_time(np.array(keys))
        self._rec.log("world/graph/edges", rr.LineStrips3D(segments, colors=colors))
        self._rec.log("world/graph/nodes", rr.Points3D(P, radii=[-2.0], labels=[str(k) for k in keys],
                                                       show_labels=False))

    @_timed
    def log_edge_errors(self, positions: Mapping[int, np.ndarray], edges: Sequence[tuple[int, int]],
                        rotation_deg: np.ndarray, translation_pct: np.ndarray, severity: np.ndarray) -> None:
        """Per-edge errors against ground truth: ``world/graph/edges`` coloured green (0) → yellow → red
        (``severity`` (E,) in [0, 1], see :meth:`vo.graph.edge_errors.EdgeErrors.severity`), and the time series
        ``metrics/graph/rotation_deg`` and ``metrics/graph/translation_pct`` on the ``edge`` timeline (edge k
        at k, in graph order). ``edges`` (E,) with ``rotation_deg``, ``translation_pct`` (E,)."""
        P = {int(k): np.asarray(v, dtype=np.float64) for k, v in positions.items()}
        sev = np.clip(np.nan_to_num(np.asarray(severity, dtype=np.float64)), 0.0, 1.0)
        # Green → yellow over the first half, yellow → red over the second.
        colors = np.stack([np.minimum(1.0, 2.0 * sev), np.minimum(1.0, 2.0 * (1.0 - sev)), np.zeros_like(sev)],
                          axis=-1)
        segments = np.array([[P[int(i)], P[int(j)]] for i, j in edges]).reshape(-1, 2, 3)
        labels = [f"{int(i)}→{int(j)}: {r:.2f}°, {t:.1f} %" for (i, j), r, t in
                  zip(edges, rotation_deg, translation_pct, strict=True)]
        self._rec.log("world/graph/edges", rr.LineStrips3D(segments, colors=(255 * colors).astype(np.uint8),
                                                           labels=labels, show_labels=False))
        for k, (r, t) in enumerate(zip(rotation_deg, translation_pct, strict=True)):
            self._rec.set_time("edge", sequence=k)
            values = {"graph/rotation_deg": float(r)}
            if np.isfinite(t):
                values["graph/translation_pct"] = float(t)
            self.log_scalars(values)
        self._rec.reset_time()

    @_timed
    def log_rays(self, T_world_from_cam: np.ndarray, rays: np.ndarray, grid_size: int,
                 subsample: int | None = None, length: float | None = None) -> None:
        """Predicted rays (N cameras, P = G·G patches each, (d, m) Plücker, row-major grid).

        3D: ``world/rays`` arrows from each camera centre along d, every ``subsample``-th grid row and column,
        ``length`` long (default a fifth of the cameras' extent), coloured by direction.
        2D: ``fields/direction`` (0.5 + 0.5·d) and ``fields/moment`` (normalised m), a (G, G) tile per camera.
        """
        T = np.asarray(T_world_from_cam, dtype=np.float64)
        rays = np.asarray(rays, dtype=np.float64)
        check_shape(T, (4, 4), "T_world_from_cam")
        check_shape(rays, (6,), "rays")
        G = int(grid_size)
        if T.ndim != 3 or rays.ndim != 3 or rays.shape[0] != T.shape[0] or rays.shape[1] != G * G:
            raise ValueError(f"expected T_world_from_cam (N, 4, 4) and rays (N, {G * G}, 6), got "
                             f"{T.shape} and {rays.shape}")
        s = max(1, int(subsample if subsample is not None else self.options.ray_subsample))
        N = T.shape[0]
        grid = rays.reshape(N, G, G, 6)  # (N, G, G, 6), row-major patches
        sub = grid[:, ::s, ::s].reshape(N, -1, 6)  # (N, P', 6)
        centres = T[:, :3, 3]  # (N, 3)
        if length is None:
            extent = float(np.linalg.norm(centres - centres.mean(0), axis=1).max()) if N > 1 else 0.0
            length = 0.2 * extent if extent > 1e-9 else 0.1
        d = sub[..., :3]
        origins = np.broadcast_to(centres[:, None, :], d.shape).reshape(-1, 3)
        self._rec.log("world/rays", rr.Arrows3D(vectors=(d * length).reshape(-1, 3), origins=origins,
                                                colors=direction_field_rgb(d.reshape(-1, 3))))
        # Tiles side by side: (G, N·G, 3).
        dir_img = direction_field_rgb(grid[..., :3]).transpose(1, 0, 2, 3).reshape(G, N * G, 3)
        mom_img = moment_field_rgb(grid[..., 3:]).transpose(1, 0, 2, 3).reshape(G, N * G, 3)
        nearest = rr.components.MagnificationFilter.Nearest
        self._rec.log("fields/direction", rr.Image(np.ascontiguousarray(dir_img), color_model="RGB",
                                                   magnification_filter=nearest))
        self._rec.log("fields/moment", rr.Image(np.ascontiguousarray(mom_img), color_model="RGB",
                                                magnification_filter=nearest))

    @_timed
    def log_render(self, name: str, image: np.ndarray) -> None:
        """A render-head image at ``render/<name>``: ``current`` (the current frame re-rendered), ``novel`` (a
        view nobody captured), or ``input`` (the network's input of the current frame, to compare with).

        ``image`` (H, W, 3) uint8 or float in [0, 1].
        """
        if name not in ("input", "current", "novel"):
            raise ValueError(f"name must be 'input', 'current' or 'novel', got {name!r}")
        self._rec.log(f"render/{name}", self._encode(_as_image_u8(image, "image")))

    @_timed
    def log_scalars(self, values: Mapping[str, float]) -> None:
        """Time series ``metrics/<name>`` at the current time, e.g. ``{"error/translation_m": 0.02,
        "timing/track": 12.5}`` (timings in ms). Each series gets its style once, static."""
        for name, value in values.items():
            path = f"metrics/{name.strip('/')}"
            if path not in self._series_styled:
                color = PALETTE[len(self._series_styled) % len(PALETTE)]
                style = rr.SeriesLines(names=[name.rsplit("/", 1)[-1]], colors=[color], widths=[1.5])
                self._rec.log(path, style, static=True)
                self._series_styled.add(path)
            self._rec.log(path, rr.Scalars(float(value)))

    @_timed
    def log_text(self, text: str, level: str = rr.TextLogLevel.INFO) -> None:
        self._rec.log("log", rr.TextLog(text, level=level))

    def log_warning(self, text: str) -> None:
        self.log_text(text, level=rr.TextLogLevel.WARN)

    # ------------------------------------------------------------------------------------------ camera sets

    @_timed
    def log_cameras_set(self, prefix: str, T_pred: np.ndarray, T_gt: np.ndarray | None, K: np.ndarray,
                        images: np.ndarray | Sequence[np.ndarray] | None = None,
                        image_size: tuple[int, int] | None = None) -> None:
        """A set of N cameras, prediction against ground truth (the paper's Figure 4b).

        ``<prefix>/pred/<i>``: solid frusta with the (downscaled) image; ``<prefix>/gt/<i>``: faded thin
        frusta; the same colour per image. ``K`` (3, 3) or (N, 3, 3) of the images; ``image_size`` (width,
        height) is needed only without images (default 2·principal point + 1). Both sets should be aligned
        beforehand.
        """
        T_pred = np.asarray(T_pred, dtype=np.float64)
        check_shape(T_pred, (4, 4), "T_pred")
        N = T_pred.shape[0]
        if T_gt is not None:
            T_gt = np.asarray(T_gt, dtype=np.float64)
            check_shape(T_gt, (4, 4), "T_gt")
            if T_gt.shape != T_pred.shape:
                raise ValueError(f"T_gt {T_gt.shape} and T_pred {T_pred.shape} disagree")
        K = np.broadcast_to(np.asarray(K, dtype=np.float64), (N, 3, 3))
        if images is not None and len(images) != N:
            raise ValueError(f"images has {len(images)} entries for {N} cameras")
        prefix = prefix.strip("/")
        max_side = self.options.camera_set_image_max_side
        for i in range(N):
            color = PALETTE[i % len(PALETTE)]
            Ki = K[i]
            img = None
            if images is not None:
                img = _as_image_u8(images[i], f"images[{i}]")
                h, w = img.shape[:2]
                s = min(1.0, max_side / max(h, w))
                if s < 1.0:
                    size = (max(1, round(w * s)), max(1, round(h * s)))
                    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
                    Ki = _scaled_K(Ki, size[0] / w)
                w, h = img.shape[1], img.shape[0]
            elif image_size is not None:
                w, h = image_size
            else:
                w, h = round(2 * Ki[0, 2] + 1), round(2 * Ki[1, 2] + 1)
            self._rec.log(f"{prefix}/pred/{i}", _transform(T_pred[i]))
            self._rec.log(f"{prefix}/pred/{i}/image", rr.Pinhole(image_from_camera=Ki, resolution=[w, h],
                                                                 camera_xyz=rr.ViewCoordinates.RDF,
                                                                 color=color, line_width=-2.0))
            if img is not None:
                self._rec.log(f"{prefix}/pred/{i}/image", self._encode(img))
            if T_gt is not None:
                self._rec.log(f"{prefix}/gt/{i}", _transform(T_gt[i]))
                self._rec.log(f"{prefix}/gt/{i}/image", rr.Pinhole(
                    image_from_camera=Ki, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF,
                    color=(*color.tolist(), GT_ALPHA), line_width=-1.0))


def repair_rrd(src: Path | str, dst: Path | str) -> int:
    """Rewrite an .rrd cut short (no footer, e.g. a killed run) as a complete one; returns the chunk count.

    Only the recording store is kept (not the blueprint).
    """
    from rerun.chunk import LazyChunkStream, RrdReader

    if not Path(src).is_file():
        raise InputError("no such recording", src)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")  # expected: that is the point
        reader = RrdReader(src)
        entries = reader.recordings()
        if not entries:
            raise InputError("no recording in the file", src)
        chunks = reader.stream(store=entries[0]).to_chunks()
    _check_writable(Path(dst))
    LazyChunkStream.from_iter(chunks).write_rrd(dst, application_id=entries[0].application_id,
                                                recording_id=entries[0].recording_id)
    return len(chunks)


__all__ = [
    "ImageEncoding",
    "Recorder",
    "RecorderOptions",
    "cameras_blueprint",
    "direction_field_rgb",
    "moment_field_rgb",
    "repair_rrd",
    "vo_blueprint",
]
