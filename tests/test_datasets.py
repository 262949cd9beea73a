"""Training windows: exact crops and K, normalisation with all 8 frames, GT rays, the deterministic stream,
synthetic mixing, NeRF sets and sequence windows."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from models.data import (
    BBOX_TRAIN_JITTER,
    NO_JITTER,
    PAD_TRAIN_JITTER,
    CropMode,
    DataSpec,
    FrameSet,
    Jitter,
    SampleSpec,
    SceneSource,
    SyntheticSource,
    Window,
    WindowBatches,
    collate,
    crop_square,
    load_frame_set,
    prepare_window,
    square_window,
)
from models.data.scenes import resize_max_side
from models.data.windows import jitter_window
from vo.conventions import FLIP_YZ
from vo.errors import ConfigError, InputError
from vo.geometry import se3_from_Rt, so3_exp
from vo.normalize import Normalization, normalize_cameras
from vo.preprocess import PreprocessMode, prepare_image
from vo.rays import camera_centre_from_rays, patch_centres_px, rays_from_cameras

torch.set_num_threads(1)


def _ramp(H: int, W: int) -> tuple[np.ndarray, tuple[float, float, float]]:
    """A float32 image that is linear in the pixel coordinates (resampling preserves it exactly)."""
    a, b, c = 0.37, -0.21, 80.0
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    img = (a * u + b * v + c).astype(np.float32)
    return np.repeat(img[..., None], 3, axis=2), (a, b, c)


def _orbit_poses(n: int, radius: float = 3.0, jitter: float = 0.0, seed: int = 0) -> np.ndarray:
    """Cameras on a circle looking at the origin (OpenCV axes), world z up."""
    rng = np.random.default_rng(seed)
    T = []
    for k in range(n):
        a = 2 * np.pi * k / n + jitter * rng.standard_normal()
        c = np.array([radius * np.cos(a), radius * np.sin(a), 0.5])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T.append(se3_from_Rt(np.stack([x, y, z], axis=1), c))
    return np.stack(T)


def _frame_set(n: int = 12, size: tuple[int, int] = (40, 30), seed: int = 0) -> FrameSet:
    rng = np.random.default_rng(seed)
    W, H = size
    images = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(n)]
    K = np.array([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]])
    return FrameSet("orbit", "toy", images, K, _orbit_poses(n, jitter=0.05, seed=seed))


# --------------------------------------------------------------------------------------------- crops


def test_crop_without_jitter_equals_vo_preprocess_pad():
    rng = np.random.default_rng(0)
    for H, W in ((30, 50), (51, 20), (32, 32), (1920 // 16, 1080 // 16)):
        image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        K = np.array([[40.0, 0, W / 2 - 3.2], [0, 41.0, H / 2 + 1.7], [0, 0, 1]])
        ours, K_ours = crop_square(image, K, square_window(W, H), 32)
        ref, K_ref = prepare_image(image, K, 32, PreprocessMode.PAD)
        assert np.array_equal(ours, ref)
        np.testing.assert_allclose(K_ours, K_ref, atol=1e-12)


@pytest.mark.parametrize("size", [24, 64, 96])
def test_crop_K_is_exact_for_jittered_windows(size):
    """Pixel values of a linear ramp after crop + resize equal the ramp at K'·K⁻¹-mapped source pixels."""
    H, W = 180, 260
    image, (a, b, c) = _ramp(H, W)
    K = np.array([[200.0, 0.0, 131.0], [0.0, 190.0, 87.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(3)
    for _ in range(5):
        win = (rng.uniform(100, 160), rng.uniform(80, 100), rng.uniform(60.3, 75.9))  # inside the image
        out, K2 = crop_square(image, K, win, size)
        A_inv = K @ np.linalg.inv(K2)  # output pixel → source pixel
        v, u = np.mgrid[0:size, 0:size].astype(np.float64)
        src = np.stack([u, v, np.ones_like(u)], -1) @ A_inv.T
        expected = a * src[..., 0] + b * src[..., 1] + c
        # Skip the border row/column where bilinear upscaling clamps at the crop's edge. The ramp rises ~1 per
        # output pixel at size 24: 0.05 allows OpenCV's approximate area weights, a half-pixel error in K is 0.5.
        np.testing.assert_allclose(out[1:-1, 1:-1, 0], expected[1:-1, 1:-1], atol=0.05)
        assert K2[0, 0] / K[0, 0] == pytest.approx(size / round(win[2]))


def test_crop_pads_with_zeros_outside_the_image():
    image = np.full((20, 40, 3), 200, dtype=np.uint8)
    out, K2 = crop_square(image, np.eye(3), square_window(40, 20), 40)  # 40x40 window, 10 rows pad each side
    assert (out[:10] == 0).all() and (out[30:] == 0).all() and (out[10:30] == 200).all()
    assert K2[1, 2] == pytest.approx(10.0) and K2[0, 2] == pytest.approx(0.0)


def test_jitter_ranges_match_raydiffusion():
    rng = np.random.default_rng(0)
    base = (100.0, 80.0, 50.0)
    wins = np.array([jitter_window(base, BBOX_TRAIN_JITTER, rng) for _ in range(2000)])
    ratio = wins[:, 2] / base[2]
    assert ratio.min() >= 1.1 and ratio.max() <= 1.2 and ratio.max() - ratio.min() > 0.09
    shift = np.abs(wins[:, :2] - np.array(base[:2])) / base[2]
    assert shift.max() <= 0.07 and shift.max() > 0.065
    assert jitter_window(base, NO_JITTER, rng) == base
    with pytest.raises(ConfigError):
        Jitter((1.2, 1.1), 0.0)


def test_square_window_of_bbox_takes_the_longer_side():
    assert square_window(100, 50, np.array([10.0, 20.0, 30.0, 60.0])) == (20.0, 40.0, 40.0)
    assert square_window(100, 50) == (50.0, 25.0, 100.0)


# --------------------------------------------------------------------------------------------- samples


def test_prepare_window_normalises_with_all_frames_and_rays_match_cameras():
    fs = _frame_set(8)
    window = fs.window(range(8))
    spec = SampleSpec(32, 4, Normalization.OBJECT, CropMode.PAD)
    s = prepare_window(window, spec, rng=None)
    assert s["images"].shape == (8, 3, 32, 32) and s["images"].dtype == np.float32
    assert 0.0 <= s["images"].min() and s["images"].max() <= 1.0
    T_ref, _ = normalize_cameras(window.T_world_from_cam, Normalization.OBJECT)
    np.testing.assert_allclose(s["T_world_from_cam"], T_ref, atol=1e-6)
    np.testing.assert_allclose(s["T_world_from_cam"][0, :3, :3], np.eye(3), atol=1e-6)
    assert np.linalg.norm(s["T_world_from_cam"][0, :3, 3]) == pytest.approx(1.0, abs=1e-6)
    uv = patch_centres_px(4, 32)
    np.testing.assert_allclose(s["rays"], rays_from_cameras(s["K"].astype(np.float64), T_ref, uv), atol=1e-5)
    # The rays pass through their camera centres.
    centres = camera_centre_from_rays(s["rays"].astype(np.float64))
    np.testing.assert_allclose(centres, T_ref[:, :3, 3], atol=1e-4)
    # Truncation keeps the 8-frame normalisation: the first N cameras are not re-normalised (sequence
    # normalisation: over 8 orbit frames the farthest camera is the opposite one, over 3 it is frame 2).
    seq = prepare_window(window, SampleSpec(32, 4, Normalization.SEQUENCE), rng=None)
    T8, _ = normalize_cameras(window.T_world_from_cam, Normalization.SEQUENCE)
    T3, _ = normalize_cameras(window.T_world_from_cam[:3], Normalization.SEQUENCE)
    batch = collate([seq, seq], 3)
    assert tuple(batch["images"].shape) == (2, 3, 3, 32, 32) and tuple(batch["rays"].shape) == (2, 3, 16, 6)
    np.testing.assert_allclose(batch["T_world_from_cam"][1].numpy(), T8[:3], atol=1e-6)
    assert np.abs(T8[:3, :3, 3] - T3[:, :3, 3]).max() > 0.1


def test_bbox_crop_needs_boxes_and_uses_them():
    fs = _frame_set(8, size=(60, 40))
    window = fs.window(range(8))
    with pytest.raises(ConfigError, match="bbox"):
        prepare_window(window, SampleSpec(16, 4, Normalization.OBJECT, CropMode.BBOX), None)
    window.bboxes = np.tile([10.0, 5.0, 30.0, 25.0], (8, 1))
    s = prepare_window(window, SampleSpec(20, 4, Normalization.OBJECT, CropMode.BBOX, NO_JITTER), None)
    # A 20 px box at scale 1 onto 20 px: K is only shifted by the box corner.
    np.testing.assert_allclose(s["K"][0, :2, 2], fs.K[0, :2, 2] - [10.0, 5.0], atol=1e-5)
    expected = fs.images[0][5:25, 10:30].transpose(2, 0, 1).astype(np.float32) / 255.0
    np.testing.assert_allclose(s["images"][0], expected, atol=1e-6)


# --------------------------------------------------------------------------------------------- stream


def _stream(seed=0, rank=0, batch_size=2, start=0) -> WindowBatches:
    src = SceneSource([_frame_set(10, seed=1), _frame_set(12, seed=2)], "random", name="toy")
    spec = SampleSpec(16, 4, Normalization.OBJECT, CropMode.PAD)
    return WindowBatches([src], spec, batch_size, seed=seed, rank=rank, start_batch=start)


def _equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_stream_is_deterministic_per_seed_rank_and_batch():
    s = _stream()
    b0 = s.batch(0)
    assert _equal(b0, _stream().batch(0))
    assert not torch.equal(b0["images"][:, :2], _stream(rank=1).batch(0)["images"][:, :2])
    assert not torch.equal(b0["images"][:, :2], s.batch(1)["images"][:, :2])
    assert not torch.equal(b0["images"][:, :2], _stream(seed=5).batch(0)["images"][:, :2])
    # One N per batch, all of 2…8 drawn.
    ns = [s.num_frames_of(i) for i in range(300)]
    assert set(ns) == set(range(2, 9))
    assert s.batch(7)["images"].shape[1] == ns[7]
    # Resuming = starting the stream at the next batch.
    assert _equal(next(iter(_stream(start=4))), s.batch(4))


def test_stream_order_is_the_same_for_any_number_of_workers():
    ref = [_stream().batch(i) for i in range(5)]
    loader = DataLoader(_stream(), batch_size=None, num_workers=2, generator=torch.Generator().manual_seed(0))
    it = iter(loader)
    got = [next(it) for _ in range(5)]
    del it
    assert all(_equal(a, b) for a, b in zip(ref, got, strict=True))


def test_degenerate_windows_are_redrawn_and_counted():
    # Forward-moving cameras (parallel optical axes) cannot be object-normalised.
    images = [np.zeros((16, 16, 3), np.uint8)] * 10
    T_line = np.stack([se3_from_Rt(np.eye(3), np.array([0.0, 0.0, 0.1 * k])) for k in range(10)])
    line = FrameSet("line", "toy", images, np.diag([16.0, 16.0, 1.0]), T_line)
    good = _frame_set(10)
    spec = SampleSpec(16, 4, Normalization.OBJECT)
    s = WindowBatches([SceneSource([line], name="line"), SceneSource([good], name="orbit")], spec, 4, seed=0)
    batch = s.batch(0)
    assert batch["images"].shape[0] == 4 and s.redraws > 0
    only_line = WindowBatches([SceneSource([line], name="line")], spec, 1, max_redraws=2)
    with pytest.raises(Exception, match="could not be normalised"):
        only_line.batch(0)


def test_synthetic_source_mixes_families_by_ratio():
    rng = np.random.default_rng(0)
    cats = [SyntheticSource(16, 0.5).sample(rng, 8).category for _ in range(30)]
    assert 5 <= cats.count("synthetic_object") <= 25 and set(cats) == {"synthetic_object", "synthetic_trajectory"}
    w = SyntheticSource(16, 1.0).sample(np.random.default_rng(1), 8)
    assert w.category == "synthetic_object" and len(w) == 8 and w.images[0].shape == (16, 16, 3)
    assert not w.augment
    assert SyntheticSource(16, 0.0).sample(np.random.default_rng(1), 8).category == "synthetic_trajectory"
    with pytest.raises(ConfigError):
        SyntheticSource(16, 1.5)


def test_sequence_windows_are_contiguous_with_bounded_stride():
    n = 40
    T = np.stack([se3_from_Rt(so3_exp(np.array([0.0, 0.02 * k, 0.0])), np.array([float(k), 0.0, 0.0]))
                  for k in range(n)])
    fs = FrameSet("walk", "seq", [np.zeros((8, 8, 3), np.uint8)] * n, np.diag([8.0, 8.0, 1.0]), T)
    src = SceneSource([fs], "contiguous", max_stride=3)
    rng = np.random.default_rng(0)
    strides = set()
    for _ in range(50):
        idx = src.sample(rng, 8).T_world_from_cam[:, 0, 3]
        d = np.diff(idx)
        assert (d == d[0]).all() and 1 <= d[0] <= 3 and idx.min() >= 0 and idx.max() <= n - 1
        strides.add(int(d[0]))
    assert strides == {1, 2, 3}
    with pytest.raises(InputError, match="no scene has 8 frames"):
        SceneSource([_frame_set(5)]).sample(rng, 8)


# --------------------------------------------------------------------------------------------- files


def _write_nerf(folder, n=10, W=48, H=64):
    rng = np.random.default_rng(0)
    (folder / "images").mkdir(parents=True)
    T_cv = _orbit_poses(n, jitter=0.05)
    frames = []
    for k in range(n):
        name = f"images/{k:04d}.png"
        cv2.imwrite(str(folder / name), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        frames.append({"file_path": name, "transform_matrix": (T_cv[k] @ FLIP_YZ).tolist()})
    meta = {"fl_x": 50.0, "fl_y": 51.0, "cx": W / 2, "cy": H / 2, "w": W, "h": H, "frames": frames}
    (folder / "transforms.json").write_text(json.dumps(meta))
    return T_cv


def test_nerf_set_loads_with_opencv_poses_and_downscaled_exactly(tmp_path):
    T_cv = _write_nerf(tmp_path / "set")
    fs = load_frame_set(tmp_path / "set", "nerf", max_side=32)
    assert fs.num_frames == 10 and fs.images[0].shape == (32, 24, 3)
    np.testing.assert_allclose(fs.T_world_from_cam, T_cv, atol=1e-9)
    # transforms.json cx = W/2 is the image centre: OpenCV (W − 1)/2, halved by the downscale.
    np.testing.assert_allclose(fs.K[0], [[25.0, 0, 11.5], [0, 25.5, 15.5], [0, 0, 1]], atol=1e-9)
    spec = SampleSpec(16, 4, Normalization.OBJECT)
    batch = WindowBatches([SceneSource([fs], "random")], spec, 2).batch(0)
    assert batch["rays"].shape[2:] == (16, 6)
    with pytest.raises(InputError, match="at least 20"):
        load_frame_set(tmp_path / "set", "nerf", min_frames=20)


def test_resize_max_side_keeps_K_exact():
    image, (a, b, c) = _ramp(90, 150)
    K = np.array([[100.0, 0, 74.5], [0, 100.0, 44.5], [0, 0, 1]])
    out, K2 = resize_max_side(image, K, 50)
    assert out.shape[:2] == (30, 50)
    A_inv = K @ np.linalg.inv(K2)
    v, u = np.mgrid[0:30, 0:50].astype(np.float64)
    src = np.stack([u, v, np.ones_like(u)], -1) @ A_inv.T
    np.testing.assert_allclose(out[..., 0], a * src[..., 0] + b * src[..., 1] + c, atol=0.05)


def test_data_spec_parsing():
    assert DataSpec.parse("synthetic") == DataSpec("synthetic")
    assert str(DataSpec.parse("co3d:/data/co3d")) == "co3d:/data/co3d"
    assert DataSpec.parse("nerf:a/b").path.name == "b"
    for bad in ("imagenet:/x", "co3d", "seq:"):
        with pytest.raises(ConfigError):
            DataSpec.parse(bad)


def test_window_validates_shapes():
    with pytest.raises(ValueError, match="T_world_from_cam"):
        Window([np.zeros((4, 4, 3), np.uint8)] * 2, np.eye(3), np.eye(4)[None])
    assert PAD_TRAIN_JITTER.scale[0] < 1 < PAD_TRAIN_JITTER.scale[1]
