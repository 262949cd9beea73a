"""Sliding-window visual odometry: window estimates → scale propagation → GTSAM pose graph → trajectory.

The streaming API::

    odo = VisualOdometry(estimator, OdometryConfig())
    for frame in reader:
        odo.track(frame)
    traj = odo.finish()          # Trajectory: one T_world_from_cam (4, 4) per input frame, in input order

A *window estimator* (the network, the classical OpenCV front-end, or the ground-truth oracle) turns N frames
into N camera poses in a window frame of unknown scale. Each window's scale is estimated by least squares
against the current estimate on the frames it shares with earlier windows, so scale propagates through the
sequence; the relative poses of every frame pair in the window then become ``BetweenFactorPose3`` factors.
The world frame is the first frame's camera (its pose is the identity).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

import cv2
import numpy as np

from vo.errors import ConfigError, InputError
from vo.frames import Frame
from vo.geometry import relative_pose, se3_from_Rt, se3_inverse, so3_exp, so3_log
from vo.graph.posegraph import GraphConfig, PoseGraph
from vo.normalize import normalize_sequence

log = logging.getLogger(__name__)

# Noise multiplier of a window's edges to a frame its estimator could not determine (kept so the frame has a pose,
# weak enough that the edges of any window that does determine it win).
UNRELIABLE_SIGMA_FACTOR = 30.0


class WindowQuality(StrEnum):
    """How much of a window's geometry its estimator could determine."""

    OK = "ok"
    ROTATION_ONLY = "rotation_only"  # no usable parallax (pure rotation, no motion): rotations only
    HELD = "held"  # nothing could be estimated: the window's frames keep the last known pose


@dataclass
class WindowLandmarks:
    """Points a front-end triangulated in a window (for exports): ``ids`` (L,) track ids, the same in every
    window that sees the track; ``points_win`` (L, 3) in the window frame; ``colors`` (L, 3) uint8 RGB;
    ``observations`` {frame index: (ids (O,), pixels (O, 2))} of those tracks in the window's frames."""

    ids: np.ndarray
    points_win: np.ndarray
    colors: np.ndarray
    observations: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


@dataclass
class WindowEstimate:
    """Poses of a window's frames in a window frame of arbitrary scale (and optional extras for recordings).

    ``T_win_from_cam`` is ``(N, 4, 4)``; ``rays`` ``(N, P, 6)`` in the same frame when the estimator has them.
    ``quality`` and ``warnings`` say what the estimator could not determine (the back-end honours them and
    reports the warnings in the log, the recording and the summary). ``reliable`` (N,) bool marks the frames
    whose pose the estimator determined (None: all); the back-end gives the others' edges
    :data:`UNRELIABLE_SIGMA_FACTOR` times the noise and fixes the window's scale on the reliable ones.
    """

    frame_indices: list[int]
    T_win_from_cam: np.ndarray
    rays: np.ndarray | None = None
    grid_size: int | None = None
    renders: dict[str, np.ndarray] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    quality: WindowQuality = WindowQuality.OK
    warnings: list[str] = field(default_factory=list)
    refine: dict[str, float] = field(default_factory=dict)  # a refinement's before/after figures (--refine ba)
    landmarks: WindowLandmarks | None = None  # the front-end's triangulated points, when it has them
    reliable: np.ndarray | None = None


class WindowEstimator(Protocol):
    window_size: int

    def estimate(self, frames: list[Frame]) -> WindowEstimate: ...


class GroundTruthEstimator:
    """The oracle front-end: ground-truth window poses, normalised so scale must still be propagated."""

    def __init__(self, window_size: int = 8):
        self.window_size = window_size

    def estimate(self, frames: list[Frame]) -> WindowEstimate:
        if any(f.T_world_from_cam is None for f in frames):
            missing = next(f for f in frames if f.T_world_from_cam is None)
            raise InputError(f"frame {missing.index} has no ground truth (needed by the oracle front-end)", missing.path)
        T, _ = normalize_sequence(np.stack([f.T_world_from_cam for f in frames]))
        return WindowEstimate([f.index for f in frames], T)


class KeyframePolicy(StrEnum):
    ALL = "all"
    PARALLAX = "parallax"
    TRACKS = "tracks"  # the estimator's own decision from its feature tracks (parallax and track survival)


class SigmaMode(StrEnum):
    CONFIG = "config"
    AGREEMENT = "agreement"


@dataclass
class OdometryConfig:
    """Window, keyframe and measurement-noise settings."""

    window_stride: int | None = None  # default: half the window (overlap ≥ 2 frames is needed for scale)
    keyframes: KeyframePolicy = KeyframePolicy.ALL
    min_parallax_px: float = 12.0  # median feature flow (at 320 px width) that makes a new keyframe
    max_frame_gap: int = 10  # a keyframe at least every this many frames
    sigma_mode: SigmaMode = SigmaMode.CONFIG
    rotation_sigma_deg: float = 1.0
    translation_sigma_rel: float = 0.05  # of the edge length
    translation_sigma_floor: float = 0.01  # of the window's mean step
    graph: GraphConfig = field(default_factory=GraphConfig)


@dataclass
class Trajectory:
    """One pose per input frame: ``T_world_from_cam`` ``(M, 4, 4)``, with frame indices and timestamps ``(M,)``."""

    frame_indices: np.ndarray
    timestamps: np.ndarray
    T_world_from_cam: np.ndarray
    keyframe_indices: np.ndarray


class VisualOdometry:
    """Streaming front-end + back-end. ``on_window`` / ``on_final`` hooks feed writers and recordings."""

    def __init__(
        self,
        estimator: WindowEstimator,
        config: OdometryConfig | None = None,
        on_window: Callable[[VisualOdometry, WindowEstimate], None] | None = None,
    ):
        self.estimator = estimator
        self.cfg = config or OdometryConfig()
        self.N = int(estimator.window_size)
        self.stride = max(1, self.N // 2) if self.cfg.window_stride is None else int(self.cfg.window_stride)
        if self.N < 2:
            raise ConfigError(f"window size must be ≥ 2, got {self.N}")
        if self.stride < 1:
            raise ConfigError(f"window stride must be ≥ 1, got {self.stride}")
        if self.stride > self.N - 2 and self.N > 2:
            raise ConfigError(f"window stride {self.stride} leaves fewer than 2 overlapping frames (window {self.N})")
        self.graph = PoseGraph(self.cfg.graph)
        self.on_window = on_window
        self.frames_seen: list[tuple[int, float]] = []  # (index, timestamp) of every input frame, in order
        self.keyframes: list[Frame] = []  # pending keyframes of the next window (images kept only here)
        self.keyframe_ids: list[int] = []
        self._recent: deque[Frame] = deque(maxlen=self.N)  # the last N keyframes, for the tail window
        self.estimate: dict[int, np.ndarray] = {}
        self.windows = 0
        self.timings: dict[str, float] = {"frontend": 0.0, "graph": 0.0, "keyframes": 0.0}
        self.warnings: list[str] = []
        self.window_quality: dict[str, int] = {q.value: 0 for q in WindowQuality}
        self.degenerate_frames: dict[str, int] = {"blank": 0, "repeated": 0}
        self._thumbs: dict[int, np.ndarray] = {}  # keyframe → small grey image, for input-level degeneracy
        self._last_thumb: np.ndarray | None = None
        self._typical_step = 0.0  # mean step between determined keyframes of the last such window (world units)
        self._last_scale = 1.0
        self._determined: set[int] = set()  # frames some window's estimator determined (WindowEstimate.reliable)
        self._last_kf_gray: np.ndarray | None = None
        self._last_frame: Frame | None = None
        self._frames_since_kf = 0

    # ------------------------------------------------------------------------------------------- streaming

    def track(self, frame: Frame) -> None:
        """Take one frame; runs a window through the estimator and the graph whenever one is complete."""
        if self.frames_seen and frame.index <= self.frames_seen[-1][0]:
            raise InputError(f"frame index {frame.index} is not after {self.frames_seen[-1][0]}", frame.path)
        thumb = self._check_input(frame)
        self.frames_seen.append((frame.index, frame.timestamp))
        self._last_frame = frame
        t0 = time.perf_counter()
        observe = getattr(self.estimator, "observe", None)
        if observe is not None:  # estimators that track features see every frame once, keyframe or not
            observe(frame)
        is_kf = self._is_keyframe(frame)
        if is_kf:
            self._thumbs[frame.index] = thumb
        self.timings["keyframes"] += time.perf_counter() - t0
        if is_kf:
            self._add_keyframe(frame)

    def finish(self) -> Trajectory:
        """Flush the last window, run the final batch optimisation, and return one pose per input frame."""
        if not self.frames_seen:
            raise InputError("the sequence has no frames")
        last = self._last_frame
        if last is not None and (not self.keyframe_ids or self.keyframe_ids[-1] != last.index):
            self._add_keyframe(last)  # the last frame is always a keyframe, so nothing is extrapolated
        if self.windows == 0:
            if len(self.keyframes) < self.N:
                raise InputError(
                    f"the sequence gives {len(self.keyframes)} keyframes, fewer than the window of {self.N} frames"
                )
        unposed = [f for f in self.keyframes if f.index not in self.estimate]
        if unposed and len(self.keyframes) >= 2:
            # The tail: a last window ending at the last keyframe (it overlaps the previous one more than usual).
            self._process_window(list(self._recent))
            self.keyframes.clear()
        if self.windows and self.window_quality[WindowQuality.HELD] == self.windows:
            raise InputError(f"nothing could be estimated: all {self.windows} windows were rejected "
                             f"({self.warnings[-1] if self.warnings else 'degenerate input'})")
        t0 = time.perf_counter()
        self.graph.optimize_batch()
        self.estimate = self.graph.estimate()
        self.timings["graph"] += time.perf_counter() - t0
        return self.trajectory()

    # ------------------------------------------------------------------------------------------- keyframes

    def _is_keyframe(self, frame: Frame) -> bool:
        if self.cfg.keyframes is KeyframePolicy.ALL:
            return True
        if self.cfg.keyframes is KeyframePolicy.TRACKS:
            if not hasattr(self.estimator, "is_keyframe"):
                raise InputError("keyframes by tracks need a front-end that tracks features (--frontend opencv)")
            return bool(self.estimator.is_keyframe(frame))
        gray = _small_gray(frame.image)
        if self._last_kf_gray is None or self._frames_since_kf + 1 >= self.cfg.max_frame_gap:
            self._last_kf_gray, self._frames_since_kf = gray, 0
            return True
        self._frames_since_kf += 1
        if _median_parallax(self._last_kf_gray, gray) >= self.cfg.min_parallax_px:
            self._last_kf_gray, self._frames_since_kf = gray, 0
            return True
        return False

    def _check_input(self, frame: Frame) -> np.ndarray:
        """Tiny images are an error; blank frames and repeats of the previous frame are counted.

        Returns the frame's thumbnail, which :meth:`_input_degeneracy` compares within a window.
        """
        h, w = frame.image.shape[:2]
        if min(h, w) < MIN_IMAGE_SIDE:
            raise InputError(f"frame {frame.index}: the image is {w}×{h} px, too small to estimate motion "
                             f"(at least {MIN_IMAGE_SIDE}×{MIN_IMAGE_SIDE})", frame.path)
        thumb = _thumbnail(frame.image)
        if float(thumb.std()) < BLANK_STD:
            self.degenerate_frames["blank"] += 1
        elif self._last_thumb is not None and _same_image(thumb, self._last_thumb):
            self.degenerate_frames["repeated"] += 1
        self._last_thumb = thumb
        return thumb

    def _input_degeneracy(self, ids: list[int]) -> str | None:
        """Why a window's images cannot give motion (all blank, or all the same picture); None if they can."""
        thumbs = [self._thumbs.get(i) for i in ids]
        if any(t is None for t in thumbs):
            return None
        span = f"frames {ids[0]}…{ids[-1]}"
        if all(float(t.std()) < BLANK_STD for t in thumbs):
            return f"window at frame {ids[0]}: {span} are blank (no texture); poses held"
        if all(_same_image(a, b) for a, b in zip(thumbs[:-1], thumbs[1:], strict=True)):
            return f"window at frame {ids[0]}: {span} are identical images (no motion); poses held"
        return None

    def _warn(self, message: str) -> None:
        log.warning(message)
        self.warnings.append(message)

    def _add_keyframe(self, frame: Frame) -> None:
        self.keyframes.append(frame)
        self._recent.append(frame)
        self.keyframe_ids.append(frame.index)
        if len(self.keyframes) == self.N:
            self._process_window(list(self.keyframes))
            del self.keyframes[: self.stride]

    # ------------------------------------------------------------------------------------------- windows

    def _process_window(self, frames: list[Frame]) -> None:
        ids = [f.index for f in frames]
        t0 = time.perf_counter()
        reason = self._input_degeneracy(ids)
        if reason is not None:  # the estimator is not asked: whatever it returned would be noise
            est = WindowEstimate(ids, np.tile(np.eye(4), (len(ids), 1, 1)), quality=WindowQuality.HELD,
                                 warnings=[reason])
        else:
            est = self._estimate(frames)
        frontend_s = time.perf_counter() - t0
        self.timings["frontend"] += frontend_s
        t0 = time.perf_counter()
        quality = self._judge(est, ids)
        self.window_quality[quality] += 1
        for w in est.warnings:
            self._warn(w)
        T_win = np.array(est.T_win_from_cam, dtype=np.float64) if quality is not WindowQuality.HELD \
            else np.tile(np.eye(4), (len(ids), 1, 1))
        overlap = [k for k, i in enumerate(ids) if i in self.estimate]
        if self.estimate and not overlap:
            raise InputError(f"window starting at frame {ids[0]} shares no frame with the estimate")
        reliable = np.ones(len(ids), bool) if est.reliable is None else np.asarray(est.reliable, bool)
        if quality is not WindowQuality.OK:
            self._hold_window(ids, T_win, overlap)
        elif not self.estimate:
            # The first window's extent is that of its reliable frames, unless they do not move.
            spread = np.linalg.norm(T_win[:, :3, 3] - T_win[0, :3, 3], axis=-1)
            extent = spread[reliable].max() if spread[reliable].max() > 1e-9 else spread.max()
            T_win[:, :3, 3] *= 1.0 / max(extent, 1e-12)
            T_anchor = se3_inverse(T_win[0])  # frame 0 becomes the world frame
        else:
            # The scale rests on the overlap frames this window and an earlier one determined, when at least two
            # are (else on the typical step before, or failing that on all of the overlap).
            trusted = [k for k in overlap if reliable[k] and ids[k] in self._determined]
            scale = self._window_scale(T_win, ids, trusted) if len(trusted) >= 2 else \
                self._continued_scale(T_win, ids, reliable) or self._window_scale(T_win, ids, overlap)
            T_win[:, :3, 3] *= scale
            a = overlap[0]
            T_anchor = self.estimate[ids[a]] @ se3_inverse(T_win[a])
        if quality is WindowQuality.OK:
            self._add_window_factors(ids, T_win, overlap, T_anchor, reliable)
            self._determined.update(i for i, ok in zip(ids, reliable, strict=True) if ok)
        self.graph.update()
        # Only this window's poses are refreshed (O(N), not O(graph)); finish() reads the whole graph.
        for i in ids:
            self.estimate[i] = self.graph.pose(i)
        graph_s = time.perf_counter() - t0
        self.timings["graph"] += graph_s
        est.timings = {**est.timings, "frontend": frontend_s, "graph": graph_s}
        self.windows += 1
        est.frame_indices = ids
        est.T_win_from_cam = T_win
        est.quality = quality
        if self.on_window is not None:
            self.on_window(self, est)

    def _estimate(self, frames: list[Frame]) -> WindowEstimate:
        """The estimator's window; OpenCV failures on the input images become a one-line error naming them."""
        try:
            return self.estimator.estimate(frames)
        except cv2.error as e:
            reason = (e.err or str(e)).strip().splitlines()[-1] if str(e) else "OpenCV error"
            raise InputError(f"frames {frames[0].index}…{frames[-1].index}: the front-end cannot use these "
                             f"images ({reason})", frames[0].path) from None

    def _judge(self, est: WindowEstimate, ids: list[int]) -> WindowQuality:
        """The estimator's quality, downgraded when the poses are non-finite, not rigid, or do not translate."""
        T = np.asarray(est.T_win_from_cam)
        where = f"window at frame {ids[0]}"
        if T.shape != (len(ids), 4, 4):
            est.warnings.append(f"{where}: the estimate has shape {T.shape}, not ({len(ids)}, 4, 4); rejected")
            return WindowQuality.HELD
        if not np.isfinite(T).all():
            est.warnings.append(f"{where}: non-finite pose estimate (NaN or inf); rejected, poses held")
            return WindowQuality.HELD
        R = T[:, :3, :3]
        if np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() > 1e-3 or (np.linalg.det(R) < 0).any():
            est.warnings.append(f"{where}: the estimate has rotations that are not rotations; rejected, poses held")
            return WindowQuality.HELD
        quality = WindowQuality(est.quality)
        if quality is WindowQuality.OK and np.linalg.norm(T[:, :3, 3] - T[:1, :3, 3], axis=-1).max() < 1e-9:
            est.warnings.append(f"{where}: the estimate has no translation; rotations only")
            return WindowQuality.ROTATION_ONLY
        return quality

    def _hold_window(self, ids: list[int], T_win: np.ndarray, overlap: list[int]) -> None:
        """A window without usable translation: its new frames keep the position of the newest posed frame.

        ROTATION_ONLY windows keep their relative rotations; HELD ones (identity ``T_win``) keep the rotation
        too. Only edges from that frame to the new ones are added: the window says nothing about the rest.
        """
        if not self.estimate:
            a = 0
            self.graph.add_initial(ids[0], np.eye(4))
            self.graph.add_prior(ids[0], np.eye(4))
            self.estimate[ids[0]] = np.eye(4)
        else:
            a = overlap[-1]
        T_a = self.estimate[ids[a]]
        step = self._typical_step if self._typical_step > 0 else 1.0 / self.N
        sigmas = np.array([np.deg2rad(self.cfg.rotation_sigma_deg)] * 3 + [self.cfg.translation_sigma_rel * step] * 3)
        for k, i in enumerate(ids):
            if i in self.estimate:
                continue
            T_ak = se3_from_Rt(T_win[a, :3, :3].T @ T_win[k, :3, :3], np.zeros(3))
            self.graph.add_initial(i, T_a @ T_ak)
            self.graph.add_between(ids[a], i, T_ak, sigmas)

    def _add_window_factors(self, ids: list[int], T_win: np.ndarray, overlap: list[int],
                            T_anchor: np.ndarray, reliable: np.ndarray) -> None:
        sig_rot, sig_rel = self._sigmas(T_win, ids, overlap)
        first_window = not self.estimate
        for k, i in enumerate(ids):
            if i not in self.estimate:
                self.graph.add_initial(i, T_anchor @ T_win[k])
        if first_window:
            self.graph.add_prior(ids[0], np.eye(4))
        steps = np.linalg.norm(np.diff(T_win[:, :3, 3], axis=0), axis=-1)
        floor = self.cfg.translation_sigma_floor * max(float(steps.mean()), 1e-9)
        sure = _determined_steps(T_win, reliable)
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                T_ab = relative_pose(T_win[a], T_win[b])
                length = float(np.linalg.norm(T_ab[:3, 3]))
                sig_t = max(sig_rel * length, floor)
                weight = 1.0 if reliable[a] and reliable[b] else UNRELIABLE_SIGMA_FACTOR
                self.graph.add_between(ids[a], ids[b], T_ab, weight * np.array([sig_rot] * 3 + [sig_t] * 3))
        if len(sure) and sure.mean() > 0:
            self._typical_step = float(sure.mean())

    def _continued_scale(self, T_win: np.ndarray, ids: list[int], reliable: np.ndarray) -> float | None:
        """The scale that gives the window's steps between determined frames the typical step of the windows
        before, for a window whose overlap no estimator determined (a capture that jumps: its overlap's poses
        are the rays' and their translations say nothing; fitted to them, ngp_fox's scale fell 300× after its
        jump and stayed there). None when the window has no such step."""
        steps = _determined_steps(T_win, reliable)
        if not len(steps) or steps.mean() <= 1e-12 or self._typical_step <= 0:
            return None
        msg = f"window at frame {ids[0]}: no determined frames on the overlap; scale continued from the steps before"
        log.warning(msg)
        self.warnings.append(msg)
        return self._typical_step / float(steps.mean())

    def _window_scale(self, T_win: np.ndarray, ids: list[int], overlap: list[int]) -> float:
        """Least-squares scale s of the window: s·t_win ≈ t_est for relative translations on the overlap."""
        a = overlap[0]
        t_win, t_est = [], []
        for b in overlap[1:]:
            t_win.append(relative_pose(T_win[a], T_win[b])[:3, 3])
            t_est.append(relative_pose(self.estimate[ids[a]], self.estimate[ids[b]])[:3, 3])
        if t_win:
            tw, te = np.stack(t_win), np.stack(t_est)
            denom = float((tw * tw).sum())
            if denom > 1e-18 and float((te * te).sum()) > 1e-18:
                s = float((tw * te).sum()) / denom
                if s > 0:
                    self._last_scale = s
                    return s
        msg = f"window at frame {ids[0]}: no usable motion on the overlap; scale carried over from the last window"
        log.warning(msg)
        self.warnings.append(msg)
        return self._last_scale

    def _sigmas(self, T_win: np.ndarray, ids: list[int], overlap: list[int]) -> tuple[float, float]:
        sig_rot = np.deg2rad(self.cfg.rotation_sigma_deg)
        sig_rel = self.cfg.translation_sigma_rel
        if self.cfg.sigma_mode is SigmaMode.AGREEMENT and len(overlap) >= 2:
            # Disagreement of this window with the estimate on the shared frames sets its edges' noise.
            a = overlap[0]
            rot_err, trans_err = [], []
            for b in overlap[1:]:
                E = se3_inverse(relative_pose(self.estimate[ids[a]], self.estimate[ids[b]])) @ relative_pose(
                    T_win[a], T_win[b]
                )
                length = max(float(np.linalg.norm(relative_pose(T_win[a], T_win[b])[:3, 3])), 1e-9)
                rot_err.append(float(np.linalg.norm(so3_log(E[:3, :3]))))
                trans_err.append(float(np.linalg.norm(E[:3, 3])) / length)
            sig_rot = float(np.clip(np.sqrt(np.mean(np.square(rot_err))), 0.25 * sig_rot, 10 * sig_rot))
            sig_rel = float(np.clip(np.sqrt(np.mean(np.square(trans_err))), 0.25 * sig_rel, 10 * sig_rel))
        return float(sig_rot), float(sig_rel)

    # ------------------------------------------------------------------------------------------- output

    def posed_prefix(self) -> int:
        """Number of input frames whose poses no later window will add factors to (safe to write out)."""
        if not self.keyframes:
            return len(self.frames_seen)
        first_pending = self.keyframes[0].index
        return sum(1 for i, _ in self.frames_seen if i < first_pending)

    def trajectory(self, upto: int | None = None, start: int = 0) -> Trajectory:
        """Poses of input frames ``start … upto − 1`` (all by default); non-keyframes interpolated on time."""
        seen = self.frames_seen[start : len(self.frames_seen) if upto is None else upto]
        kf = np.array(sorted(self.estimate), dtype=np.int64)
        if len(kf) == 0:
            raise InputError("no frame has been posed yet")
        ts_of = dict(self.frames_seen)
        kf_t = np.array([ts_of[i] for i in kf])
        kf_T = np.stack([self.estimate[i] for i in kf])
        out = []
        for i, t in seen:
            j = int(np.searchsorted(kf, i))
            if j < len(kf) and kf[j] == i:
                out.append(kf_T[j])
            elif j == 0:
                out.append(kf_T[0])
            elif j >= len(kf):
                out.append(kf_T[-1])
            else:
                out.append(interpolate_pose(kf_T[j - 1], kf_T[j], kf_t[j - 1], kf_t[j], t, kf[j - 1], kf[j], i))
        return Trajectory(
            frame_indices=np.array([i for i, _ in seen], dtype=np.int64),
            timestamps=np.array([t for _, t in seen], dtype=np.float64),
            T_world_from_cam=np.stack(out) if out else np.zeros((0, 4, 4)),
            keyframe_indices=kf,
        )



def _determined_steps(T_win: np.ndarray, reliable: np.ndarray) -> np.ndarray:
    """Lengths of a window's steps ``(N, 4, 4)`` → ``(M,)`` between consecutive frames both determined."""
    steps = np.linalg.norm(np.diff(T_win[:, :3, 3], axis=0), axis=-1)
    return steps[reliable[:-1] & reliable[1:]]

def interpolate_pose(
    T_a: np.ndarray, T_b: np.ndarray, t_a: float, t_b: float, t: float, i_a: int, i_b: int, i: int
) -> np.ndarray:
    """Pose between two keyframes: SLERP of the rotation, linear centre; on time, or on index if times tie."""
    w = (t - t_a) / (t_b - t_a) if t_b > t_a else (i - i_a) / max(i_b - i_a, 1)
    w = float(np.clip(w, 0.0, 1.0))
    R_ab = T_a[:3, :3].T @ T_b[:3, :3]
    R = T_a[:3, :3] @ so3_exp(w * so3_log(R_ab))
    return se3_from_Rt(R, (1 - w) * T_a[:3, 3] + w * T_b[:3, 3])


MIN_IMAGE_SIDE = 16  # px: below this no front-end finds features to match
BLANK_STD = 2.0  # grey levels (0…255) of the thumbnail: less is a blank image (lens cap, black frame)
SAME_IMAGE_DIFF = 0.5  # mean absolute grey difference of two thumbnails below which they are the same picture


def _thumbnail(image: np.ndarray) -> np.ndarray:
    """A 64-px-wide float grey thumbnail ``(h, 64)``: enough to tell blank and repeated frames apart cheaply."""
    h, w = image.shape[:2]
    small = cv2.resize(image, (64, max(1, round(64 * h / w))), interpolation=cv2.INTER_AREA)
    gray = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY) if small.ndim == 3 else small
    return gray.astype(np.float32)


def _same_image(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and float(np.abs(a - b).mean()) < SAME_IMAGE_DIFF


def _small_gray(image: np.ndarray, width: int = 320) -> np.ndarray:
    h, w = image.shape[:2]
    scale = width / w
    small = cv2.resize(image, (width, max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)


def _median_parallax(gray_a: np.ndarray, gray_b: np.ndarray) -> float:
    """Median optical-flow magnitude (pixels at 320 px width) of corners tracked from a to b; inf if lost."""
    pts = cv2.goodFeaturesToTrack(gray_a, maxCorners=200, qualityLevel=0.01, minDistance=8)
    if pts is None or len(pts) < 8:
        return float("inf")
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(gray_a, gray_b, pts, None)
    ok = status.reshape(-1) == 1
    if ok.sum() < 8:
        return float("inf")
    return float(np.median(np.linalg.norm((nxt - pts).reshape(-1, 2)[ok], axis=-1)))
