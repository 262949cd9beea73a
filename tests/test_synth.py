"""The synthetic renderer: determinism, images that agree with their poses, depth, files, motion, command line."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from pipelines.cli import main as vo_main
from pipelines.synth import parse_size
from vo.errors import ConfigError, OutputError
from vo.geometry import geodesic_angle_deg, relative_pose, se3_from_Rt
from vo.synth import (
    TUM_DEPTH_FACTOR,
    SceneKind,
    SynthConfig,
    generate_sequence,
    render_views,
    render_views_and_depth,
    sample_window,
    write_tum_layout,
)
from vo.trajio import read_tum

W, H = 256, 192


@pytest.fixture(scope="module")
def object_seq():
    return generate_sequence(SynthConfig(scene=SceneKind.OBJECT, frames=24, width=W, height=H, seed=0, depth=True))


@pytest.fixture(scope="module")
def trajectory_seq():
    return generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=61, width=W, height=H, seed=0,
                                         depth=True))


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _matches(img1, img2, detector: str) -> tuple[np.ndarray, np.ndarray]:
    """Ratio-test matches ``(N, 2)`` pixel pairs between two RGB images."""
    if detector == "sift":
        feat, norm = cv2.SIFT_create(), cv2.NORM_L2
    else:
        feat, norm = cv2.ORB_create(2000), cv2.NORM_HAMMING
    k1, d1 = feat.detectAndCompute(_gray(img1), None)
    k2, d2 = feat.detectAndCompute(_gray(img2), None)
    good = [m for m, n in cv2.BFMatcher(norm).knnMatch(d1, d2, k=2) if m.distance < 0.8 * n.distance]
    return (np.float64([k1[m.queryIdx].pt for m in good]), np.float64([k2[m.trainIdx].pt for m in good]))


def _sampson_px(p1, p2, K, T_2_from_1) -> np.ndarray:
    """Sampson distance (pixels) of matches to the epipolar geometry of the true relative pose."""
    t = T_2_from_1[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ tx @ T_2_from_1[:3, :3] @ Kinv
    x1 = np.c_[p1, np.ones(len(p1))]
    x2 = np.c_[p2, np.ones(len(p2))]
    Fx1, Ftx2 = x1 @ F.T, x2 @ F
    num = np.sum(x2 * Fx1, axis=1) ** 2
    return np.sqrt(num / (Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2))


# ------------------------------------------------------------------------------------------ determinism


@pytest.mark.parametrize("kind", list(SceneKind))
def test_same_seed_same_bytes_other_seed_other_images(kind):
    cfg = SynthConfig(scene=kind, frames=3, width=96, height=72, seed=5, depth=True)
    a, b = generate_sequence(cfg), generate_sequence(cfg)
    assert a.images.tobytes() == b.images.tobytes()
    assert a.depth.tobytes() == b.depth.tobytes()
    assert np.array_equal(a.T_world_from_cam, b.T_world_from_cam) and np.array_equal(a.K, b.K)
    c = generate_sequence(SynthConfig(scene=kind, frames=3, width=96, height=72, seed=6))
    assert np.abs(a.images.astype(int) - c.images.astype(int)).mean() > 10
    assert np.abs(a.T_world_from_cam - c.T_world_from_cam).max() > 0.1
    w1, w2 = sample_window(11, kind, n_frames=4, size=64), sample_window(np.random.default_rng(11), kind, 4, 64)
    assert w1.images.tobytes() == w2.images.tobytes() and np.array_equal(w1.T_world_from_cam, w2.T_world_from_cam)


def test_render_views_reproduces_the_sequence(object_seq):
    again = render_views(object_seq.scene, object_seq.K, object_seq.T_world_from_cam[5:7], W, H)
    assert again.dtype == np.uint8 and again.shape == (2, H, W, 3)
    assert np.array_equal(again, object_seq.images[5:7])
    frames = list(object_seq.frames())
    assert len(frames) == 24 and frames[3].timestamp == pytest.approx(3 / 30)
    assert np.array_equal(frames[3].image, object_seq.images[3]) and frames[3].intrinsics.width == W
    np.testing.assert_array_equal(frames[3].intrinsics.K, object_seq.K)


def test_render_views_rejects_bad_cameras(object_seq):
    T = object_seq.T_world_from_cam[0].copy()
    T[:3, 3] = object_seq.scene.room_hi + 1.0
    with pytest.raises(ValueError, match="outside the room"):
        render_views(object_seq.scene, object_seq.K, T, 32, 24)
    T = object_seq.T_world_from_cam[0].copy()
    T[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="orthonormal"):
        render_views(object_seq.scene, object_seq.K, T, 32, 24)


# ------------------------------------------------------------------------------------------ images agree with poses


@pytest.mark.parametrize("family,pairs", [("object", [(0, 1), (7, 8), (12, 13), (21, 22)]),
                                          ("trajectory", [(0, 12), (20, 32), (40, 52)])])
def test_essential_matrix_recovers_true_rotation(family, pairs, object_seq, trajectory_seq):
    seq = object_seq if family == "object" else trajectory_seq
    cv2.setRNGSeed(0)
    for i, j in pairs:
        T_j_from_i = relative_pose(seq.T_world_from_cam[j], seq.T_world_from_cam[i])
        true_angle = float(geodesic_angle_deg(np.eye(3), T_j_from_i[:3, :3]))
        p1, p2 = _matches(seq.images[i], seq.images[j], "sift")
        assert len(p1) >= 100, (i, j, len(p1))
        # matches satisfy the epipolar constraint of the ground-truth pose
        assert np.median(_sampson_px(p1, p2, seq.K, T_j_from_i)) < 0.3
        E, mask = cv2.findEssentialMat(p1, p2, seq.K, method=cv2.USAC_ACCURATE, prob=0.999, threshold=0.5)
        _, R, t, _ = cv2.recoverPose(E[:3], p1, p2, seq.K, mask=mask)
        err = float(geodesic_angle_deg(R, T_j_from_i[:3, :3]))
        assert err < 0.5, f"frames {i}-{j}: rotation error {err:.3f}° (true rotation {true_angle:.1f}°)"
        assert true_angle > 2.0  # the pair really rotates, so the check has teeth
        t_true = T_j_from_i[:3, 3] / np.linalg.norm(T_j_from_i[:3, 3])
        assert np.degrees(np.arccos(np.clip(float(t.ravel() @ t_true), -1, 1))) < 10.0
        # ORB too: its matches sit on the true epipolar lines
        q1, q2 = _matches(seq.images[i], seq.images[j], "orb")
        assert len(q1) >= 80 and np.median(_sampson_px(q1, q2, seq.K, T_j_from_i)) < 1.0


def test_wrong_pose_breaks_the_epipolar_constraint(trajectory_seq):
    """The Sampson check above is discriminative: a pose off by 2° gives far larger distances."""
    seq = trajectory_seq
    T = relative_pose(seq.T_world_from_cam[12], seq.T_world_from_cam[0])
    p1, p2 = _matches(seq.images[0], seq.images[12], "sift")
    c, s = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    wrong = se3_from_Rt(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ T[:3, :3], T[:3, 3])
    assert np.median(_sampson_px(p1, p2, seq.K, wrong)) > 2.0


# ------------------------------------------------------------------------------------------ depth


def test_depth_of_the_floor_matches_the_plane_analytically(object_seq):
    """An empty room, a camera 1.5 m above the floor pitched 20° off straight down: z-depth = h / (−d_z)."""
    scene = object_seq.scene.room_only()
    centre = 0.5 * (scene.room_lo + scene.room_hi)
    h = 1.5
    tilt = np.radians(20.0)
    # camera z axis points down and tilted; x along world x
    z = np.array([0.0, np.sin(tilt), -np.cos(tilt)])
    x = np.array([1.0, 0.0, 0.0])
    R = np.stack([x, np.cross(z, x), z], axis=1)
    T = se3_from_Rt(R, np.array([centre[0], centre[1], h]))
    K = np.array([[120.0, 0, 79.5], [0, 120.0, 59.5], [0, 0, 1]])
    image, depth = render_views_and_depth(scene, K, T, 160, 120)
    v, u = np.mgrid[0:120, 0:160]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    dz_world = rays @ R[2]  # world z of each ray (camera z = 1)
    expected = h / -dz_world
    assert image.shape == (120, 160, 3)
    assert np.abs(depth - expected).max() < 1e-4 * expected.max()
    assert depth.min() > 1.0 and depth.max() < 3.0  # a tilted view: depth varies over the image


def test_depth_reprojects_into_another_frame_onto_the_same_texture(trajectory_seq):
    seq = trajectory_seq
    K, i, j = seq.K, 0, 8
    v, u = np.mgrid[0:H:2, 0:W:2]
    u, v = u.ravel().astype(float), v.ravel().astype(float)
    d = seq.depth[i][v.astype(int), u.astype(int)]
    X = np.c_[(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)] * d[:, None]
    T = relative_pose(seq.T_world_from_cam[j], seq.T_world_from_cam[i])
    Y = X @ T[:3, :3].T + T[:3, 3]
    u2, v2 = K[0, 0] * Y[:, 0] / Y[:, 2] + K[0, 2], K[1, 1] * Y[:, 1] / Y[:, 2] + K[1, 2]
    inside = (Y[:, 2] > 0) & (u2 >= 0) & (u2 <= W - 1) & (v2 >= 0) & (v2 <= H - 1)
    assert inside.mean() > 0.5
    d_j = seq.depth[j][np.round(v2[inside]).astype(int), np.round(u2[inside]).astype(int)]
    agree = np.abs(d_j - Y[inside, 2]) < 0.01 * Y[inside, 2]
    assert agree.mean() > 0.9  # the rest: occlusion and depth edges
    g_i, g_j = _gray(seq.images[i]).astype(np.float32), _gray(seq.images[j]).astype(np.float32)
    at_i = g_i[v.astype(int), u.astype(int)][inside][agree]
    at_j = cv2.remap(g_j, u2[inside][agree].astype(np.float32)[:, None], v2[inside][agree].astype(np.float32)[:, None],
                     cv2.INTER_LINEAR)[:, 0]
    diff = np.abs(at_i - at_j)
    shuffled = np.abs(at_i - np.random.default_rng(0).permutation(at_j))
    assert np.median(diff) < 2.0 and np.median(shuffled) > 15.0


def test_every_frame_sees_textured_surfaces(trajectory_seq, object_seq):
    orb = cv2.ORB_create(1000)
    for seq in (trajectory_seq, object_seq):
        assert np.isfinite(seq.depth).all() and seq.depth.min() > 0.3
        for image in seq.images:
            assert _gray(image).std() > 15
            assert len(orb.detect(_gray(image))) > 200


# ------------------------------------------------------------------------------------------ motion


def test_trajectory_moves_forward_and_turns(trajectory_seq):
    T = trajectory_seq.T_world_from_cam
    np.testing.assert_allclose(np.diff(trajectory_seq.timestamps), 1 / 30, atol=1e-12)
    axis = T[:, :3, 2]
    heading = np.unwrap(np.arctan2(axis[:, 1], axis[:, 0]))
    assert np.degrees(heading.max() - heading.min()) > 30.0
    assert np.degrees(np.abs(np.diff(heading)).max()) < 5.0  # smooth: no jumps between frames
    # displacement of each step in the previous camera's frame: mostly along +z
    step = np.einsum("nji,nj->ni", T[:-1, :3, :3], T[1:, :3, 3] - T[:-1, :3, 3])
    lateral = np.linalg.norm(step[:, :2], axis=1)
    assert (step[:, 2] > lateral).all() and np.median(step[:, 2] / lateral) > 3.0
    assert 0.3 < np.linalg.norm(step, axis=1).sum() < 3.0  # a walk: 0.5–1.5 m/s for 2 s


def test_object_orbit_looks_at_the_object(object_seq):
    T = object_seq.T_world_from_cam
    target = object_seq.scene.target
    to_target = target - T[:, :3, 3]
    dist = np.linalg.norm(to_target, axis=1)
    cos = np.einsum("ni,ni->n", T[:, :3, 2], to_target) / dist
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 6.0
    azimuth = np.unwrap(np.arctan2(T[:, 1, 3] - target[1], T[:, 0, 3] - target[0]))
    assert np.degrees(np.abs(azimuth[-1] - azimuth[0])) > 180.0
    assert dist.std() > 0.01 * dist.mean()  # the radius varies


@pytest.mark.parametrize("kind", list(SceneKind))
def test_sample_window_shapes_and_motion(kind):
    w = sample_window(3, kind, n_frames=8, size=64)
    assert w.images.shape == (8, 64, 64, 3) and w.images.dtype == np.uint8
    assert w.K.shape == (3, 3) and w.T_world_from_cam.shape == (8, 4, 4)
    assert w.K[0, 2] == 31.5 and w.K[0, 0] == w.K[1, 1]
    np.testing.assert_allclose(w.T_world_from_cam[:, :3, :3] @ w.T_world_from_cam[:, :3, :3].transpose(0, 2, 1),
                               np.broadcast_to(np.eye(3), (8, 3, 3)), atol=1e-9)
    T = w.T_world_from_cam
    if kind is SceneKind.TRAJECTORY:
        step = np.einsum("nji,nj->ni", T[:-1, :3, :3], T[1:, :3, 3] - T[:-1, :3, 3])
        assert (step[:, 2] > np.linalg.norm(step[:, :2], axis=1)).all()
    else:
        # optical axes meet near one point (the object): least-squares point nearest all axes
        c, a = T[:, :3, 3], T[:, :3, 2]
        P = np.eye(3)[None] - a[:, :, None] * a[:, None, :]
        p = np.linalg.solve(P.sum(0), np.einsum("nij,nj->i", P, c))
        off_axis = np.linalg.norm(np.einsum("nij,nj->ni", P, p - c), axis=1)
        assert off_axis.max() < 0.1 * np.linalg.norm(c - p, axis=1).min()


# ------------------------------------------------------------------------------------------ files and command line


def test_write_tum_layout_round_trip(tmp_path):
    seq = generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=5, width=64, height=48, seed=2, depth=True))
    out = write_tum_layout(seq, tmp_path / "seq")
    ts, T = read_tum(out / "groundtruth.txt")
    np.testing.assert_allclose(ts, seq.timestamps, atol=1e-6)
    np.testing.assert_allclose(T, seq.T_world_from_cam, atol=1e-6)
    rgb_rows = [ln.split() for ln in (out / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    assert [r[1] for r in rgb_rows] == [f"rgb/{i:06d}.png" for i in range(5)]
    np.testing.assert_allclose([float(r[0]) for r in rgb_rows], seq.timestamps, atol=1e-6)
    for i, (_, name) in enumerate(rgb_rows):
        decoded = cv2.cvtColor(cv2.imread(str(out / name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(decoded, seq.images[i])
    intr = yaml.safe_load((out / "intrinsics.yaml").read_text())
    assert (intr["fx"], intr["fy"], intr["cx"], intr["cy"]) == (seq.K[0, 0], seq.K[1, 1], seq.K[0, 2], seq.K[1, 2])
    assert (intr["width"], intr["height"], intr["distortion"]) == (64, 48, [])
    depth_rows = [ln.split() for ln in (out / "depth.txt").read_text().splitlines() if not ln.startswith("#")]
    d0 = cv2.imread(str(out / depth_rows[0][1]), cv2.IMREAD_UNCHANGED)
    assert d0.dtype == np.uint16
    np.testing.assert_allclose(d0 / TUM_DEPTH_FACTOR, seq.depth[0], atol=0.6 / TUM_DEPTH_FACTOR)
    with pytest.raises(OutputError, match="seq"):
        write_tum_layout(seq, out)
    # overwrite with a shorter sequence without depth: no stale frames or depth files stay behind
    (out / "notes.txt").write_text("kept")
    short = generate_sequence(SynthConfig(scene=SceneKind.OBJECT, frames=3, width=64, height=48, seed=2))
    assert write_tum_layout(short, out, overwrite=True) == out
    assert sorted(p.name for p in (out / "rgb").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert not (out / "depth.txt").exists() and not any((out / "depth").iterdir())
    assert (out / "notes.txt").read_text() == "kept"
    np.testing.assert_allclose(read_tum(out / "groundtruth.txt")[1], short.T_world_from_cam, atol=1e-6)


def test_config_and_size_errors():
    with pytest.raises(ConfigError, match="frames"):
        SynthConfig(frames=0)
    with pytest.raises(ConfigError, match="fov"):
        SynthConfig(fov_deg_range=(70.0, 40.0))
    assert parse_size("320x240") == (320, 240)
    for bad in ("320*240", "320x", "x240", "0x10", "320x240x3", "-3x4", "a x b"):
        with pytest.raises(ConfigError, match="WIDTHxHEIGHT"):
            parse_size(bad)


def test_cli_writes_a_folder(tmp_path, capsys):
    out = tmp_path / "cli"
    assert vo_main(["synth", str(out), "--scene", "object", "--frames", "3", "--size", "48x32", "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "3 object frames 48x32" in printed
    assert len(read_tum(out / "groundtruth.txt")[0]) == 3
    assert cv2.imread(str(out / "rgb" / "000002.png")).shape == (32, 48, 3)
    assert vo_main(["synth", str(out), "--frames", "2", "--size", "48x32"]) == 2  # not empty
    assert vo_main(["synth", str(tmp_path / "b"), "--size", "48by32"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
