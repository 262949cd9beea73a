"""The plain frame-to-frame VO every classical configuration is measured against.

Per consecutive frame pair: features (ORB or SIFT) matched with a ratio test, essential matrix (OpenCV RANSAC),
``recoverPose``, and a step of unit length along the recovered direction. No windows, no scale, no graph.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from vo.frames import Frame
from vo.frontend.tracks import FeatureKind, to_gray
from vo.geometry import se3_from_Rt, se3_inverse


def frame_to_frame_vo(frames: Iterable[Frame], features: FeatureKind | str = FeatureKind.ORB,
                      max_features: int = 2000, ratio: float = 0.8,
                      threshold_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(timestamps (M,), T_world_from_cam (M, 4, 4))``; the world is the first camera. A pair without geometry
    repeats the previous step."""
    kind = FeatureKind(features)
    if kind is FeatureKind.ORB:
        det, norm = cv2.ORB_create(nfeatures=max_features), cv2.NORM_HAMMING
    elif kind is FeatureKind.SIFT:
        det, norm = cv2.SIFT_create(nfeatures=max_features), cv2.NORM_L2
    else:
        raise ValueError(f"the frame-to-frame baseline uses orb or sift, not {kind}")
    matcher = cv2.BFMatcher(norm)
    stamps, poses = [], []
    prev = None
    T_world = np.eye(4)
    T_step = np.eye(4)
    for frame in frames:
        kps, desc = det.detectAndCompute(to_gray(frame.image), None)
        pts = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
        if prev is not None and desc is not None and prev[1] is not None and len(pts) > 8 and len(prev[0]) > 8:
            pairs = matcher.knnMatch(prev[1], desc, k=2)
            good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
            if len(good) >= 8:
                a = prev[0][[m.queryIdx for m in good]]
                b = pts[[m.trainIdx for m in good]]
                K = frame.intrinsics.K
                try:  # the 5-point solver can throw on degenerate samples: that pair has no geometry
                    E, mask = cv2.findEssentialMat(a, b, K, cv2.RANSAC, 0.999, threshold_px)
                except cv2.error:
                    E = None
                if E is not None and E.shape == (3, 3):
                    _, R, t, _ = cv2.recoverPose(E, a, b, K, mask=mask)
                    T_step = se3_inverse(se3_from_Rt(R, t.reshape(3)))  # T_prev_from_cur, unit length
        if prev is not None:
            T_world = T_world @ T_step
        stamps.append(frame.timestamp)
        poses.append(T_world.copy())
        prev = (pts, desc)
    return np.array(stamps), np.stack(poses)
