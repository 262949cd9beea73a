"""Feature tracks through a sequence: each frame is processed once, in order, and its observations kept.

Two trackers share one output, ``observations(frame_index) -> (track_ids (M,), points_px (M, 2))``:

* :class:`KLTTracker` — corners (Shi–Tomasi) followed by pyramidal Lucas–Kanade from frame to frame, kept only
  when the backward flow returns within ``fb_max_px`` of the start (forward-backward check); new corners are
  detected away from the surviving tracks when fewer than ``redetect_fraction`` of ``max_corners`` are left.
* :class:`DescriptorTracker` — ORB, SIFT or XFeat features matched to the previous frame (mutual nearest
  neighbours and a ratio test, the descriptor analogue of the forward-backward check); a match continues the
  previous feature's track.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np

log = logging.getLogger(__name__)


class FeatureKind(StrEnum):
    KLT = "klt"
    ORB = "orb"
    SIFT = "sift"
    XFEAT = "xfeat"


@dataclass
class TrackerConfig:
    """Tracking settings; pixel sizes are at the input resolution."""

    max_corners: int = 600
    min_distance_px: int = 10  # between corners
    quality_level: float = 0.005
    lk_window_px: int = 19
    lk_levels: int = 3
    fb_max_px: float = 0.5  # forward-backward disagreement that ends a track
    redetect_fraction: float = 0.7
    max_features: int = 2000  # descriptor trackers
    ratio: float = 0.85  # descriptor ratio test


class Tracks:
    """Observations per frame; old frames are dropped with :meth:`forget_before`."""

    def __init__(self) -> None:
        self._obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.next_id = 0

    def new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        return ids

    def add(self, index: int, ids: np.ndarray, pts: np.ndarray) -> None:
        self._obs[index] = (ids.astype(np.int64), pts.astype(np.float64).reshape(-1, 2))

    def __contains__(self, index: int) -> bool:
        return index in self._obs

    def observations(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(ids (M,), pts (M, 2))`` of frame ``index``."""
        return self._obs[index]

    def forget_before(self, index: int) -> None:
        for i in [i for i in self._obs if i < index]:
            del self._obs[i]

    def common(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tracks seen in frames a and b: ``(ids (K,), pts_a (K, 2), pts_b (K, 2))``."""
        ia, pa = self._obs[a]
        ib, pb = self._obs[b]
        ids, ka, kb = np.intersect1d(ia, ib, assume_unique=True, return_indices=True)
        return ids, pa[ka], pb[kb]


def to_gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


class KLTTracker:
    """Pyramidal KLT on corners with a forward-backward check and re-detection where tracks thin out."""

    def __init__(self, cfg: TrackerConfig | None = None):
        self.cfg = cfg or TrackerConfig()
        self.tracks = Tracks()
        self._prev_gray: np.ndarray | None = None
        self._prev_ids = np.zeros(0, np.int64)
        self._prev_pts = np.zeros((0, 1, 2), np.float32)
        self.last_survival = 1.0  # fraction of the previous frame's tracks that survived into the last frame

    def process(self, index: int, image: np.ndarray) -> None:
        """Track into frame ``index`` (frames in increasing order, each once)."""
        c = self.cfg
        gray = to_gray(image)
        ids, pts = self._prev_ids, self._prev_pts
        if self._prev_gray is not None and len(pts):
            win = (c.lk_window_px, c.lk_window_px)
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(self._prev_gray, gray, pts, None, winSize=win, maxLevel=c.lk_levels,
                                                  criteria=crit)
            back, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, self._prev_gray, nxt, None, winSize=win,
                                                     maxLevel=c.lk_levels, criteria=crit)
            h, w = gray.shape
            fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
            p = nxt.reshape(-1, 2)
            ok = ((st.reshape(-1) == 1) & (st_b.reshape(-1) == 1) & (fb < c.fb_max_px)
                  & (p[:, 0] >= 0) & (p[:, 1] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] <= h - 1))
            self.last_survival = float(ok.mean())
            ids, pts = ids[ok], nxt[ok]
        first = self._prev_gray is None
        if first:
            ids, pts = np.zeros(0, np.int64), np.zeros((0, 1, 2), np.float32)
        if first or len(ids) < c.redetect_fraction * c.max_corners:
            ids, pts = self._redetect(gray, ids, pts)
        self.tracks.add(index, ids, pts.reshape(-1, 2))
        self._prev_gray, self._prev_ids, self._prev_pts = gray, ids, pts

    def _redetect(self, gray: np.ndarray, ids: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.cfg
        mask = np.full(gray.shape, 255, np.uint8)
        for x, y in pts.reshape(-1, 2):
            cv2.circle(mask, (int(round(x)), int(round(y))), c.min_distance_px, 0, -1)
        new = cv2.goodFeaturesToTrack(gray, maxCorners=c.max_corners - len(ids), qualityLevel=c.quality_level,
                                      minDistance=c.min_distance_px, mask=mask, blockSize=7)
        if new is None or len(new) == 0:
            return ids, pts
        new = new.astype(np.float32).reshape(-1, 1, 2)
        return np.concatenate([ids, self.tracks.new_ids(len(new))]), np.concatenate([pts, new])


class DescriptorTracker:
    """Features matched frame to frame (mutual nearest neighbours + ratio test); a match continues a track."""

    def __init__(self, kind: FeatureKind, cfg: TrackerConfig | None = None):
        self.cfg = cfg or TrackerConfig()
        self.kind = FeatureKind(kind)
        self.tracks = Tracks()
        if self.kind is FeatureKind.ORB:
            self._det = cv2.ORB_create(nfeatures=self.cfg.max_features, fastThreshold=10)
            self._norm = cv2.NORM_HAMMING
        elif self.kind is FeatureKind.SIFT:
            self._det = cv2.SIFT_create(nfeatures=self.cfg.max_features)
            self._norm = cv2.NORM_L2
        elif self.kind is FeatureKind.XFEAT:
            from vo.frontend.xfeat import XFeatDetector

            self._det = XFeatDetector(top_k=self.cfg.max_features)
            self._norm = cv2.NORM_L2
        else:
            raise ValueError(f"no descriptor tracker for {kind}")
        self._matcher = cv2.BFMatcher(self._norm)
        # Tracks seen in the last ``memory`` frames: a feature missed once is picked up again.
        self._ids = np.zeros(0, np.int64)
        self._desc: np.ndarray | None = None
        self._seen = np.zeros(0, np.int64)  # frame count when each track was last observed
        self._views = np.zeros(0, np.int64)  # observations of each track so far
        self._count = 0
        self.memory = 8
        self.last_survival = 1.0

    def process(self, index: int, image: np.ndarray) -> None:
        gray = to_gray(image)
        if self.kind is FeatureKind.XFEAT:
            pts, desc = self._det.detect_and_compute(gray)
        else:
            kps, desc = self._det.detectAndCompute(gray, None)
            pts = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
        self._count += 1
        ids = np.full(len(pts), -1, np.int64)
        if self._desc is not None and desc is not None and len(pts) >= 2 and len(self._ids) >= 2:
            ia, ib = mutual_ratio_matches(self._matcher, self._desc, desc, self.cfg.ratio)
            ids[ib] = self._ids[ia]
            self.last_survival = len(ia) / max(int((self._seen == self._count - 1).sum()), 1)
        fresh = ids < 0
        ids[fresh] = self.tracks.new_ids(int(fresh.sum()))
        self.tracks.add(index, ids, pts)
        if desc is None or len(pts) == 0:
            return
        # A track is kept for ``memory`` frames once seen twice; a feature seen once only for the next frame.
        views = np.ones(len(ids), np.int64)
        if len(self._ids):
            matched = np.isin(ids, self._ids)
            prev_views = dict(zip(self._ids.tolist(), self._views.tolist(), strict=True))
            views[matched] = [prev_views[i] + 1 for i in ids[matched].tolist()]
            age = self._count - self._seen
            keep = ~np.isin(self._ids, ids) & ((age < self.memory) & (self._views >= 2))
        else:
            keep = np.zeros(0, bool)
        self._ids = np.concatenate([self._ids[keep], ids])
        self._desc = desc if self._desc is None else np.concatenate([self._desc[keep], desc])
        self._seen = np.concatenate([self._seen[keep], np.full(len(ids), self._count)])
        self._views = np.concatenate([self._views[keep], views])


def mutual_ratio_matches(matcher: cv2.BFMatcher, da: np.ndarray, db: np.ndarray, ratio: float):
    """Indices ``(ia, ib)``: b's best match is a, a's best is b, and a passes the ratio test."""
    fwd = matcher.knnMatch(da, db, k=2)
    bwd = matcher.match(db, da)
    best_a_of_b = np.array([m.trainIdx for m in bwd], int)
    ia, ib = [], []
    for p in fwd:
        if len(p) == 2 and p[0].distance < ratio * p[1].distance and best_a_of_b[p[0].trainIdx] == p[0].queryIdx:
            ia.append(p[0].queryIdx)
            ib.append(p[0].trainIdx)
    return np.array(ia, int), np.array(ib, int)


def make_tracker(kind: FeatureKind | str, cfg: TrackerConfig | None = None):
    kind = FeatureKind(kind)
    return KLTTracker(cfg) if kind is FeatureKind.KLT else DescriptorTracker(kind, cfg)
