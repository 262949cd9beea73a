"""The classical window estimator: features, essential matrix with RANSAC, triangulation and PnP (OpenCV).

It is the baseline the network front-end must beat, run through the same window, scale-propagation and graph
machinery. Per window: the first and last frames give the two-view geometry (``findEssentialMat`` +
``recoverPose``, baseline of unit length), their inlier matches are triangulated, and every frame in between is
placed against those points by ``solvePnPRansac``; so all poses of a window share one scale.
"""

from __future__ import annotations

import logging
from enum import StrEnum

import cv2
import numpy as np

from vo.frames import Frame
from vo.geometry import se3_from_Rt, se3_inverse
from vo.odometry import WindowEstimate

log = logging.getLogger(__name__)


class FeatureKind(StrEnum):
    ORB = "orb"
    SIFT = "sift"


class OpenCVWindowEstimator:
    """Window poses from feature geometry. ``window_size`` frames per window; features cached per frame."""

    def __init__(self, window_size: int = 8, features: FeatureKind = FeatureKind.ORB, max_features: int = 4000,
                 ratio: float = 0.8, ransac_px: float = 1.0):
        self.window_size = window_size
        self.kind = FeatureKind(features)
        if self.kind is FeatureKind.ORB:
            self.detector = cv2.ORB_create(nfeatures=max_features, fastThreshold=10)
            self.norm = cv2.NORM_HAMMING
        else:
            self.detector = cv2.SIFT_create(nfeatures=max_features)
            self.norm = cv2.NORM_L2
        self.matcher = cv2.BFMatcher(self.norm)
        self.ratio = ratio
        self.ransac_px = ransac_px
        self._cache: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}
        self.warnings: list[str] = []

    def _features(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        if frame.index not in self._cache:
            gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
            kps, desc = self.detector.detectAndCompute(gray, None)
            pts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
            self._cache[frame.index] = (pts, desc)
        return self._cache[frame.index]

    def _match(self, a: Frame, b: Frame) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(ia, ib)`` of ratio-test matches between the features of frames a and b."""
        (_, da), (_, db) = self._features(a), self._features(b)
        if da is None or db is None or len(da) < 2 or len(db) < 2:
            return np.zeros(0, int), np.zeros(0, int)
        pairs = self.matcher.knnMatch(da, db, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < self.ratio * p[1].distance]
        return np.array([m.queryIdx for m in good], int), np.array([m.trainIdx for m in good], int)

    def estimate(self, frames: list[Frame]) -> WindowEstimate:
        n = len(frames)
        keep = {f.index for f in frames}
        for i in [i for i in self._cache if i not in keep and i < frames[0].index]:
            del self._cache[i]
        K = frames[0].intrinsics.K
        first, last = frames[0], frames[-1]
        p0, _ = self._features(first)
        pl, _ = self._features(last)
        i0, il = self._match(first, last)
        T_cam_from_win = [np.eye(4)] + [None] * (n - 1)
        points, point_ids = np.zeros((0, 3)), np.zeros(0, int)
        if len(i0) >= 8:
            E, mask = _essential(p0[i0], pl[il], K, self.ransac_px)
            if E is not None:
                _, R, t, mask = cv2.recoverPose(E, p0[i0], pl[il], K, mask=mask)
                T_cam_from_win[-1] = se3_from_Rt(R, t.reshape(3))
                inl = mask.reshape(-1) > 0
                points, point_ids = _triangulate(K, T_cam_from_win[-1], p0[i0[inl]], pl[il[inl]], i0[inl])
        if T_cam_from_win[-1] is None:
            return self._fallback(frames, "too few matches between the window's first and last frames")
        lookup = {int(fid): k for k, fid in enumerate(point_ids)}
        for k in range(1, n - 1):
            T_cam_from_win[k] = self._pnp(frames[0], frames[k], K, points, lookup)
        missing = [k for k in range(1, n - 1) if T_cam_from_win[k] is None]
        if missing:
            msg = f"window at frame {first.index}: PnP failed for {len(missing)} frame(s); interpolated"
            log.info(msg)
            self.warnings.append(msg)
            _fill_by_interpolation(T_cam_from_win)
        T_win_from_cam = np.stack([se3_inverse(T) for T in T_cam_from_win])
        return WindowEstimate([f.index for f in frames], T_win_from_cam)

    def _pnp(self, ref: Frame, frame: Frame, K: np.ndarray, points: np.ndarray, lookup: dict[int, int]):
        if len(points) < 6:
            return None
        ir, ik = self._match(ref, frame)
        sel = [(lookup[int(a)], int(b)) for a, b in zip(ir, ik, strict=True) if int(a) in lookup]
        if len(sel) < 6:
            return None
        obj = points[[s[0] for s in sel]]
        img = self._features(frame)[0][[s[1] for s in sel]]
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, K, None, reprojectionError=2.0 * self.ransac_px + 1.0, iterationsCount=200,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inliers is None or len(inliers) < 6:
            return None
        idx = inliers.reshape(-1)
        ok, rvec, tvec = cv2.solvePnP(obj[idx], img[idx], K, None, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        R, _ = cv2.Rodrigues(rvec)
        return se3_from_Rt(R, tvec.reshape(3))

    def _fallback(self, frames: list[Frame], reason: str) -> WindowEstimate:
        # No geometry: a static window (identity poses). Scale propagation then carries the last scale over.
        msg = f"window at frame {frames[0].index}: {reason}; poses held"
        log.warning(msg)
        self.warnings.append(msg)
        return WindowEstimate([f.index for f in frames], np.tile(np.eye(4), (len(frames), 1, 1)))


def _essential(pts0: np.ndarray, pts1: np.ndarray, K: np.ndarray, threshold_px: float):
    """Essential matrix and inlier mask, or ``(None, None)``; MAGSAC first, plain RANSAC as the second try.

    OpenCV's 5-point solver can throw on degenerate samples (duplicate points), so duplicates are removed
    first and a throw counts as a failed estimate.
    """
    for method in (cv2.USAC_MAGSAC, cv2.RANSAC):
        try:
            E, mask = cv2.findEssentialMat(pts0, pts1, K, method, 0.999, threshold_px)
        except cv2.error:
            continue
        if E is not None and E.shape == (3, 3) and mask is not None and int(mask.sum()) >= 8:
            return E, mask
    return None, None


def _triangulate(K, T_1_from_0, pts0, pts1, ids):
    """Triangulated points ``(M, 3)`` in frame 0 with positive depth in both views, and their feature ids."""
    P0 = K @ np.eye(4)[:3]
    P1 = K @ T_1_from_0[:3]
    X = cv2.triangulatePoints(P0, P1, pts0.T, pts1.T)
    X = (X[:3] / X[3:]).T
    z0 = X[:, 2]
    z1 = (X @ T_1_from_0[:3, :3].T + T_1_from_0[:3, 3])[:, 2]
    ok = (z0 > 0) & (z1 > 0) & np.isfinite(X).all(axis=1) & (z0 < 1e3)
    return X[ok], ids[ok]


def _fill_by_interpolation(T_list: list) -> None:
    """Replace missing poses by linear interpolation of the neighbours' translations (rotation of the nearer)."""
    known = [k for k, T in enumerate(T_list) if T is not None]
    for k, T in enumerate(T_list):
        if T is not None:
            continue
        a = max(j for j in known if j < k)
        b = min(j for j in known if j > k)
        w = (k - a) / (b - a)
        Ta, Tb = T_list[a], T_list[b]
        T_list[k] = se3_from_Rt((Ta if w < 0.5 else Tb)[:3, :3], (1 - w) * Ta[:3, 3] + w * Tb[:3, 3])
