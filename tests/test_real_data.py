"""Readers on the real sequences of the shared data folder (``VO_DATA``): counts, intrinsics, and the pose
conventions checked against the images (two-view geometry from SIFT matches vs. ground-truth relative rotation)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vo.geometry import geodesic_angle_deg, relative_pose
from vo.readers import SequenceFormat, open_sequence
from vo.trajio import read_tum


def two_view(image_a: np.ndarray, image_b: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R_b_from_a, unit t_b_from_a)`` from SIFT matches, essential matrix (RANSAC) and recoverPose."""
    sift = cv2.SIFT_create(nfeatures=2000)
    grey = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (image_a, image_b)]
    (kp_a, des_a), (kp_b, des_b) = (sift.detectAndCompute(g, None) for g in grey)
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(des_a, des_b, k=2)
    good = [m for m, n in matches if m.distance < 0.75 * n.distance]
    pa = np.float64([kp_a[m.queryIdx].pt for m in good])
    pb = np.float64([kp_b[m.trainIdx].pt for m in good])
    E, mask = cv2.findEssentialMat(pa, pb, K, cv2.RANSAC, 0.999, 1.0)
    _, R, t, _ = cv2.recoverPose(E, pa, pb, K, mask=mask)
    return R, t[:, 0] / np.linalg.norm(t)


def pair_errors(frames: dict, pairs: list[tuple[int, int]], K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation errors and translation-direction errors (degrees) of two-view estimates vs. ground truth."""
    rot, trans = [], []
    for a, b in pairs:
        R, t = two_view(frames[a].image, frames[b].image, K)
        T_b_from_a = relative_pose(frames[b].T_world_from_cam, frames[a].T_world_from_cam)
        rot.append(float(geodesic_angle_deg(R, T_b_from_a[:3, :3])))
        t_gt = T_b_from_a[:3, 3] / np.linalg.norm(T_b_from_a[:3, 3])
        trans.append(float(np.degrees(np.arccos(np.clip(t @ t_gt, -1, 1)))))
    return np.array(rot), np.array(trans)


def downscale(image: np.ndarray, K: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Shrink by an integer factor; pixel centres at integers: u -> (u + 0.5) / factor - 0.5."""
    small = cv2.resize(image, (image.shape[1] // factor, image.shape[0] // factor), interpolation=cv2.INTER_AREA)
    A = np.array([[1 / factor, 0, 0.5 / factor - 0.5], [0, 1 / factor, 0.5 / factor - 0.5], [0, 0, 1]])
    return small, A @ K


def test_new_tsukuba(vo_data):
    folder = vo_data / "new_tsukuba"
    if not folder.is_dir():
        pytest.skip(f"{folder} not present")
    reader = open_sequence(folder)
    assert reader.format == SequenceFormat.TSUKUBA and len(reader) == 150 and len(reader.ground_truth) == 150
    K = reader.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height, K.distortion) == (615.0, 615.0, 320.0, 240.0, 640, 480, ())
    np.testing.assert_array_equal(reader.timestamps, np.arange(150))
    np.testing.assert_allclose(reader.ground_truth[0], np.eye(4), atol=1e-9)
    # The poses derived here from cam_traj_truth.txt agree with the scout's TUM file.
    index, T_tum = read_tum(folder / "groundtruth_tum_opencv.txt")
    np.testing.assert_array_equal(index, np.arange(150))
    ours = np.stack([reader.ground_truth[i] for i in range(150)])
    assert np.abs(ours - T_tum).max() < 1e-6

    frames = {f.index: f for f in reader}
    assert frames[149].path.endswith("image0150.jpg") and frames[0].image.shape == (480, 640, 3)
    pairs = [(i, i + 3) for i in range(10, 145, 15)]
    rot, _ = pair_errors(frames, pairs, K.K)
    gt_rotation = [float(geodesic_angle_deg(frames[a].T_world_from_cam[:3, :3], frames[b].T_world_from_cam[:3, :3]))
                   for a, b in pairs]
    assert np.median(gt_rotation) > 2.0  # the check has rotation to see
    assert np.median(rot) < 1.0, rot


def test_kitti_seq1(vo_data):
    folder = vo_data / "kitti_seq1"
    if not folder.is_dir():
        pytest.skip(f"{folder} not present")
    reader = open_sequence(folder)
    assert reader.format == SequenceFormat.KITTI and len(reader) == 51 and len(reader.ground_truth) == 51
    K = reader.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height, K.distortion) == (
        707.0912, 707.0912, 601.8873, 183.1104, 1226, 370, ())
    np.testing.assert_allclose(reader.timestamps, 0.1 * np.arange(51), atol=1e-12)
    np.testing.assert_allclose(reader.ground_truth[0], np.eye(4), atol=1e-9)

    frames = {f.index: f for f in reader}
    first = frames[0].image
    assert first.shape == (370, 1226, 3) and np.array_equal(first[..., 0], first[..., 2])  # grey, expanded
    pairs = [(0, 1), (8, 10), (16, 19), (24, 28), (32, 37), (40, 41), (44, 46), (45, 50)]
    rot, trans = pair_errors(frames, pairs, K.K)
    assert np.median(rot) < 1.0, rot
    assert np.median(trans) < 3.0, trans  # the car drives forward: camera +z


def test_ngp_fox(vo_data):
    path = vo_data / "ngp_fox"
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    full = open_sequence(path)
    assert full.format == SequenceFormat.NERF and len(full) == 67 and len(full.ground_truth) == 67
    src = full.source_intrinsics
    assert (src.fx, src.fy, src.width, src.height) == (1375.52, 1374.49, 1080, 1920)
    assert src.cx == pytest.approx(554.558 - 0.5) and src.cy == pytest.approx(965.268 - 0.5)
    assert src.distortion == (0.0578421, -0.0805099, -0.000980296, 0.00015575)
    assert full.undistorted and full.intrinsics.distortion == ()

    reader = open_sequence(path, end=17)
    frames = {}
    for f in reader:
        small, K_small = downscale(f.image, f.intrinsics.K, 2)
        f.image = small
        frames[f.index] = f
    pairs = [(k, k + 1) for k in range(0, 16, 2)]
    rot, _ = pair_errors(frames, pairs, K_small)
    assert np.median(rot) < 1.0, rot
