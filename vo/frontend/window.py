"""The classical window estimator on feature tracks.

Every input frame is tracked once (:meth:`TrackWindowEstimator.observe`, called by the odometry for each frame;
keyframes by parallax and track survival come from the same tracks). Per window of keyframes:

1. the first frame and the latest frame that still shares enough tracks with it give the two-view geometry
   (relative pose by LO-RANSAC, unit baseline);
2. degenerate motion is caught first: median flow under ``no_motion_px`` → the window is HELD (identity poses);
   rotation-compensated parallax under ``rotation_only_px`` → ROTATION_ONLY (each frame's rotation from a
   homography, no translation);
3. otherwise the inlier tracks are triangulated and every other frame is placed against them by PnP, so all poses
   of the window share one scale.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from vo.frames import Frame
from vo.frontend.geometry import (
    GeometrySolver,
    absolute_pose,
    refine_relative,
    relative_pose,
    rotation_compensated_parallax,
    rotation_from_homography,
    triangulate,
)
from vo.frontend.tracks import FeatureKind, TrackerConfig, make_tracker
from vo.geometry import geodesic_angle_deg, se3_from_Rt, se3_inverse
from vo.odometry import WindowEstimate, WindowLandmarks, WindowQuality

log = logging.getLogger(__name__)


@dataclass
class WindowConfig:
    """Geometry and degeneracy settings of the track-based window estimator (pixels at input resolution)."""

    solver: GeometrySolver = GeometrySolver.POSELIB
    ransac_px: float = 1.0
    pnp_px: float = 2.0
    planar_ratio: float = 0.95  # share of tracks a homography explains from which the scene counts as planar
    planar_parallax_px: float = 3.0  # rotation-compensated parallax from which a planar fit is tested
    min_tracks: int = 30  # shared by a frame pair for two-view geometry
    no_motion_px: float = 0.5  # median flow below which nothing moved
    rotation_only_px: float = 1.0  # median parallax left after removing the rotation: below it, no translation
    keyframe_parallax: float = 0.02  # median flow since the last keyframe, as a fraction of the image width
    keyframe_survival: float = 0.6  # fraction of the last keyframe's tracks still alive
    max_frame_gap: int = 10  # a keyframe at least every this many frames
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


class TrackWindowEstimator:
    """Window poses from feature tracks (KLT, ORB, SIFT or XFeat) with PoseLib or OpenCV geometry."""

    def __init__(self, window_size: int = 8, features: FeatureKind | str = FeatureKind.KLT,
                 config: WindowConfig | None = None, max_features: int | None = None):
        self.window_size = window_size
        self.cfg = config or WindowConfig()
        if max_features is not None:
            self.cfg.tracker.max_features = max_features
        self.kind = FeatureKind(features)
        self.tracker = make_tracker(self.kind, self.cfg.tracker)
        self.tracks = self.tracker.tracks
        # KLT tracks passed a forward-backward check: 20 RANSAC iterations find the pose PoseLib's default 1000
        # find (10× faster on 500 tracks); descriptor matches keep the full search, which their outliers need.
        self._min_iterations = 20 if self.kind is FeatureKind.KLT else 1000
        self.warnings: list[str] = []  # the estimator's own notes; each window's go with its WindowEstimate
        self._last_index: int | None = None
        self._last_kf: int | None = None
        self._since_kf = 0

    # ------------------------------------------------------------------------------------------- per frame

    def observe(self, frame: Frame) -> None:
        """Track into ``frame`` (every input frame, in order; a frame already seen is skipped)."""
        if self._last_index is not None and frame.index <= self._last_index:
            return
        self.tracker.process(frame.index, frame.image)
        self._last_index = frame.index

    def is_keyframe(self, frame: Frame) -> bool:
        """Keyframe when the median flow since the last keyframe or the loss of its tracks is large enough."""
        self.observe(frame)
        if self._last_kf is None or self._last_kf not in self.tracks:
            return self._take_keyframe(frame)
        self._since_kf += 1
        if self._since_kf >= self.cfg.max_frame_gap:
            return self._take_keyframe(frame)
        ids_kf, _ = self.tracks.observations(self._last_kf)
        ids, pa, pb = self.tracks.common(self._last_kf, frame.index)
        survival = len(ids) / max(len(ids_kf), 1)
        flow = float(np.median(np.linalg.norm(pb - pa, axis=1))) if len(ids) else np.inf
        if survival < self.cfg.keyframe_survival or flow >= self.cfg.keyframe_parallax * frame.intrinsics.width:
            return self._take_keyframe(frame)
        return False

    def _take_keyframe(self, frame: Frame) -> bool:
        self._last_kf, self._since_kf = frame.index, 0
        return True

    # ------------------------------------------------------------------------------------------- per window

    def estimate(self, frames: list[Frame]) -> WindowEstimate:
        for f in frames:
            self.observe(f)
        self.tracks.forget_before(min(frames[0].index, self._last_kf if self._last_kf is not None else 0))
        n = len(frames)
        ids = [f.index for f in frames]
        intr = frames[0].intrinsics
        K, size = intr.K, (intr.width, intr.height)
        c = self.cfg
        ref = None
        for j in range(n - 1, 0, -1):
            common = self.tracks.common(ids[0], ids[j])
            if len(common[0]) >= c.min_tracks:
                ref = j
                break
        if ref is None:
            return self._held(frames, "too few tracks shared with the window's first frame")
        track_ids, pa, pb = common
        if float(np.median(np.linalg.norm(pb - pa, axis=1))) < c.no_motion_px:
            return self._held(frames, "no motion")
        fit = relative_pose(pa, pb, K, size, c.solver, c.ransac_px, self._min_iterations)
        if fit is None:
            return self._rotation_only(frames, K, "no two-view geometry")
        inl = fit.inliers
        parallax = rotation_compensated_parallax(pa[inl], pb[inl], K, fit.T_b_from_a[:3, :3])
        if float(np.median(parallax)) < c.rotation_only_px:
            return self._rotation_only(frames, K, "no parallax beyond rotation")
        # A planar scene's twisted solution is a second candidate (with little parallax a homography fits any
        # scene, and there is nothing to tell apart).
        candidates = [fit.T_b_from_a]
        if float(np.median(parallax)) >= c.planar_parallax_px:
            candidates += [refine_relative(pa[inl], pb[inl], K, size, T)
                           for T in self._planar_alternatives(pa[inl], pb[inl], K, fit.T_b_from_a)]
        best = None
        for T_ref in candidates:  # the candidate the window's other frames place against best
            placed = self._place_frames(ids, ref, T_ref, track_ids[inl], pa[inl], pb[inl], K, size)
            if best is None or placed[1] < best[1]:
                best = placed
        T_cam_from_win, _, points, point_ids = best
        warnings = []
        missing = [k for k in range(n) if T_cam_from_win[k] is None]
        if missing:
            warnings.append(f"window at frame {ids[0]}: {len(missing)} frame(s) not posed by PnP; interpolated")
            log.info(warnings[-1])
            _fill_missing(T_cam_from_win)
        T_win_from_cam = np.stack([se3_inverse(T) for T in T_cam_from_win])
        return WindowEstimate(ids, T_win_from_cam, warnings=warnings,
                              landmarks=self._landmarks(frames, point_ids, points))

    def _landmarks(self, frames: list[Frame], point_ids: np.ndarray, points: np.ndarray) -> WindowLandmarks:
        """The window's triangulated tracks (window frame = frame 0's camera), their colours in frame 0 and
        their observations in every frame of the window."""
        tid, pts = self.tracks.observations(frames[0].index)
        _, kp, kt = np.intersect1d(point_ids, tid, assume_unique=True, return_indices=True)
        image = frames[0].image
        uv = np.clip(np.rint(pts[kt]).astype(int), 0, [image.shape[1] - 1, image.shape[0] - 1])
        colors = image[uv[:, 1], uv[:, 0]].reshape(-1, 3).astype(np.uint8) if image.ndim == 3 else \
            np.repeat(image[uv[:, 1], uv[:, 0]][:, None], 3, axis=1).astype(np.uint8)
        observations = {}
        for f in frames:
            ids_f, pts_f = self.tracks.observations(f.index)
            _, a, b = np.intersect1d(ids_f, point_ids[kp], assume_unique=True, return_indices=True)
            observations[f.index] = (ids_f[a], pts_f[a])
        return WindowLandmarks(point_ids[kp], points[kp], colors, observations)

    def _planar_alternatives(self, pa, pb, K, T_two_view) -> list[np.ndarray]:
        """The homography's other solution(s) when a plane explains the tracks, else nothing.

        Two views of a plane leave two poses that explain every track equally well; the third and later views
        of the window tell them apart (the twisted one places them with larger reprojection errors).
        """
        H, mask = cv2.findHomography(pa, pb, cv2.RANSAC, 2.0 * self.cfg.ransac_px)
        if H is None or mask.mean() < self.cfg.planar_ratio:
            return []
        return [T for T, _ in _plane_solutions(H, K, pa, pb)
                if geodesic_angle_deg(T[:3, :3], T_two_view[:3, :3]) > 0.5]

    def _place_frames(self, ids, ref, T_ref, track_ids, pa, pb, K, size):
        """Poses ``T_cam_from_win`` of the window (None where PnP fails) from the reference pair's pose; the
        median over the other frames of their median reprojection error (px; inf when none is placed); the
        triangulated points ``(L, 3)`` in the window frame and their track ids ``(L,)``."""
        X, ok = triangulate(K, T_ref, pa, pb)
        points, point_ids = X[ok], track_ids[ok]
        poses: list[np.ndarray | None] = [None] * len(ids)
        poses[0], poses[ref] = np.eye(4), T_ref
        errors = []
        for k in range(1, len(ids)):
            if k == ref:
                continue
            placed = self._pnp(ids[k], points, point_ids, K, size)
            if placed is not None:
                poses[k], e = placed
                errors.append(e)
        return poses, float(np.median(errors)) if errors else np.inf, points, point_ids

    def _pnp(self, index: int, points: np.ndarray, point_ids: np.ndarray, K: np.ndarray,
             size) -> tuple[np.ndarray, float] | None:
        """``T_cam_from_win`` of frame ``index`` by PnP on the window's points, and its median reprojection error."""
        tid, pts = self.tracks.observations(index)
        _, kp, kt = np.intersect1d(point_ids, tid, assume_unique=True, return_indices=True)
        if len(kp) < 12:
            return None
        fit = absolute_pose(pts[kt], points[kp], K, size, self.cfg.solver, self.cfg.pnp_px, self._min_iterations)
        if fit is None or fit.inliers.sum() < 12:
            return None
        T = fit.T_b_from_a
        x = (points[kp] @ T[:3, :3].T + T[:3, 3]) @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            err = float(np.median(np.linalg.norm(x[:, :2] / x[:, 2:] - pts[kt], axis=1)))
        return T, err

    def _held(self, frames: list[Frame], reason: str) -> WindowEstimate:
        msg = f"window at frame {frames[0].index}: {reason}; poses held"
        log.warning(msg)
        return WindowEstimate([f.index for f in frames], np.tile(np.eye(4), (len(frames), 1, 1)),
                              quality=WindowQuality.HELD, warnings=[msg])

    def _rotation_only(self, frames: list[Frame], K: np.ndarray, reason: str) -> WindowEstimate:
        """Rotations from a homography per frame (pure rotation); frames without one keep their neighbour's."""
        T = [np.eye(4)] + [None] * (len(frames) - 1)
        for k in range(1, len(frames)):
            _, pa, pb = self.tracks.common(frames[0].index, frames[k].index)
            rot = rotation_from_homography(pa, pb, K, 2.0 * self.cfg.ransac_px)
            T[k] = None if rot is None else se3_from_Rt(rot[0], np.zeros(3))
        if all(t is None for t in T[1:]):
            return self._held(frames, reason + ", no rotation either")
        for k in range(1, len(T)):
            T[k] = T[k] if T[k] is not None else T[k - 1]
        msg = f"window at frame {frames[0].index}: {reason}; rotation only"
        log.warning(msg)
        return WindowEstimate([f.index for f in frames], np.stack([se3_inverse(t) for t in T]),
                              quality=WindowQuality.ROTATION_ONLY, warnings=[msg])


def _plane_solutions(H: np.ndarray, K: np.ndarray, pa: np.ndarray, pb: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Decompositions of H: ``(T_b_from_a (4, 4) with unit translation, plane normal (3,) in a)`` with most of the
    tracks in front of both cameras."""
    _, Rs, ts, ns = cv2.decomposeHomographyMat(H, K)
    out = []
    for R, t, n in zip(Rs, ts, ns, strict=True):
        t = t.reshape(3)
        if np.linalg.norm(t) < 1e-9:
            continue
        T = se3_from_Rt(R, t / np.linalg.norm(t))
        if triangulate(K, T, pa, pb, min_angle_deg=0.0)[1].mean() > 0.5:
            out.append((T, n.reshape(3) / np.linalg.norm(n)))
    return out


def _fill_missing(T_list: list) -> None:
    """Missing poses: linear interpolation of the neighbours' translations (rotation of the nearer), or the
    nearest known pose at the ends."""
    known = [k for k, T in enumerate(T_list) if T is not None]
    for k, T in enumerate(T_list):
        if T is not None:
            continue
        before = [j for j in known if j < k]
        after = [j for j in known if j > k]
        if not after:
            T_list[k] = T_list[before[-1]]
            continue
        a, b = before[-1], after[0]
        w = (k - a) / (b - a)
        Ta, Tb = T_list[a], T_list[b]
        T_list[k] = se3_from_Rt((Ta if w < 0.5 else Tb)[:3, :3], (1 - w) * Ta[:3, 3] + w * Tb[:3, 3])
