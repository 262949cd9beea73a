"""Evaluation protocol: accuracies on predictions we control (ground truth → 100 %, one camera rotated by 20° →
1 − 2/N), the scene scale of the full sequence, per-category-then-average, table/JSON shapes, and `vo eval`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from models.data import FrameSet, load_eval_scenes
from models.evaluation import (
    CENTRE_METRIC,
    NUM_SETS,
    ROTATION_METRIC,
    EvalOptions,
    ModelPredictor,
    NoMotionPredictor,
    evaluate,
    orderings,
    write_outputs,
)
from pipelines.cli import main as vo
from vo.geometry import Sim3, se3_from_Rt, so3_exp
from vo.metrics import camera_centre_errors, scene_scale

torch.set_num_threads(1)
TINY = {"image_size": 32, "grid_size": 4, "encoder": {"cnn_widths": [8, 16, 32]},
        "dit": {"depth": 1, "hidden": 32, "heads": 2}, "pose": {"hidden": 32},
        "render": {"hidden": 32, "heads": 2, "layers": 1}}
NS = (2, 3, 4, 5, 6, 7, 8)


def _scene(name: str, category: str, n: int = 12, radius: float = 3.0, value: int | None = None,
           seed: int = 0) -> FrameSet:
    rng = np.random.default_rng(seed)
    T = []
    for k in range(n):
        a = 2 * np.pi * k / n + 0.1 * rng.standard_normal()
        c = np.array([radius * np.cos(a), radius * np.sin(a), 0.4 + 0.2 * rng.standard_normal()])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        T.append(se3_from_Rt(np.stack([x, np.cross(z, x), z], axis=1), c))
    images = [np.full((24, 20, 3), value, np.uint8) if value is not None
              else rng.integers(0, 256, (24, 20, 3), dtype=np.uint8) for _ in range(n)]
    return FrameSet(name, category, images, np.array([[20.0, 0, 9.5], [0, 20.0, 11.5], [0, 0, 1]]), np.stack(T))


class Oracle:
    """The ground truth in another world frame (a similarity), camera 0 of each set optionally rotated by
    ``angle_deg`` about its optical axis — only for sets whose images are brighter than ``only_bright``."""

    image_size = 16

    def __init__(self, name: str = "oracle", angle_deg: float = 0.0, only_bright: float | None = None,
                 centre_noise: float = 0.0):
        self.methods = (name,)
        self.angle = np.deg2rad(angle_deg)
        self.only_bright = only_bright
        self.centre_noise = centre_noise
        self.rng = np.random.default_rng(5)
        self.world = Sim3(2.5, so3_exp(np.array([0.3, -0.2, 0.9])), np.array([1.0, -4.0, 2.0]))

    def __call__(self, batch):
        T = batch["T_world_from_cam"].numpy().copy()  # (B, N, 4, 4)
        for b in range(len(T)):
            if self.only_bright is None or float(batch["images"][b].mean()) > self.only_bright:
                T[b, 0, :3, :3] = T[b, 0, :3, :3] @ so3_exp(np.array([0.0, 0.0, self.angle]))
        T[..., :3, 3] += self.centre_noise * self.rng.standard_normal(T[..., :3, 3].shape)
        return {self.methods[0]: self.world.apply_to_poses(T)}


def test_ground_truth_scores_100_percent_with_table_and_json_shapes(tmp_path):
    scenes = [_scene("a1", "apple", seed=1), _scene("a2", "apple", seed=2), _scene("b1", "ball", n=9, seed=3)]
    res = evaluate(scenes, [Oracle()], EvalOptions())
    js = res.to_json()
    assert set(js) == {"oracle"} and set(js["oracle"]) == {ROTATION_METRIC, CENTRE_METRIC, NUM_SETS}
    for metric in (ROTATION_METRIC, CENTRE_METRIC):
        assert js["oracle"][metric] == {str(n): 1.0 for n in NS}
    assert js["oracle"][NUM_SETS] == {str(n): 15 for n in NS}
    assert res.windows == 3 * 5 * 7
    write_outputs(res, tmp_path / "out" / "eval.json", tmp_path / "out" / "eval.md")
    assert json.loads((tmp_path / "out" / "eval.json").read_text()) == js
    md = (tmp_path / "out" / "eval.md").read_text()
    assert "| Number of images | 2 | 3 | 4 | 5 | 6 | 7 | 8 |" in md
    assert md.count("| oracle | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 |") == 2
    assert "Sets per N: 2: 15" in md and "2 categories" in md


@pytest.mark.parametrize(("angle", "expected"), [(20.0, lambda n: 1 - 2 / n), (10.0, lambda n: 1.0)])
def test_one_rotated_camera_per_set_gives_the_expected_fraction(angle, expected):
    # Camera 0 of each set is off by `angle` relative to all others: 2(N − 1) of the N(N − 1) ordered pairs.
    res = evaluate([_scene("s", "cat", seed=4)], [Oracle(angle_deg=angle)], EvalOptions())
    rot = res.table["oracle"][ROTATION_METRIC]
    for n in NS:
        assert rot[n] == pytest.approx(expected(n), abs=1e-12)
    assert res.table["oracle"][CENTRE_METRIC] == {n: 1.0 for n in NS}


def test_centre_errors_use_the_scale_of_the_full_sequence():
    # Frames 0–5 sit close together, 6–11 far away: a set's own extent differs from the sequence's.
    scene = _scene("s", "cat", n=12, seed=6)
    scene.T_world_from_cam[6:, :3, 3] *= 4.0
    opts = EvalOptions(num_frames=(3, 5, 8))
    oracle = Oracle(centre_noise=1.0)
    res = evaluate([scene], [oracle], opts)
    # The same noise, drawn in the same order, scored directly with vo.metrics.
    replay = Oracle(centre_noise=1.0)
    scale = scene_scale(scene.T_world_from_cam[:, :3, 3])
    orders = orderings(scene.name, 12, opts.orderings, opts.seed)
    differs = False
    for n in opts.num_frames:
        gt = np.stack([scene.T_world_from_cam[o[:n]] for o in orders])
        batch = {"T_world_from_cam": torch.from_numpy(gt), "images": torch.zeros(len(gt), n, 3, 2, 2)}
        pred = replay(batch)["oracle"]
        errs = np.concatenate([camera_centre_errors(pred[b, :, :3, 3], gt[b, :, :3, 3], scale)
                               for b in range(len(gt))])
        assert res.table["oracle"][CENTRE_METRIC][n] == pytest.approx(float(np.mean(errs < 0.1)), abs=1e-12)
        assert 0.0 < res.table["oracle"][CENTRE_METRIC][n] < 1.0
        own = np.concatenate([camera_centre_errors(pred[b, :, :3, 3], gt[b, :, :3, 3],
                                                   scene_scale(gt[b, :, :3, 3])) for b in range(len(gt))])
        differs |= float(np.mean(own < 0.1)) != res.table["oracle"][CENTRE_METRIC][n]
    assert differs  # the sets' own scales would have given other numbers


def test_categories_are_pooled_then_averaged_with_equal_weight():
    # One dark "apple" scene scored perfectly, three bright "ball" scenes with one camera off by 20°.
    scenes = [_scene("a", "apple", value=20)] + [_scene(f"b{i}", "ball", value=230, seed=i) for i in range(3)]
    oracle = Oracle(angle_deg=20.0, only_bright=0.5)
    res = evaluate(scenes, [oracle], EvalOptions(), groups={"apple": "seen", "ball": "unseen"})
    for n in NS:
        assert res.table["oracle"][ROTATION_METRIC][n] == pytest.approx((1.0 + (1 - 2 / n)) / 2, abs=1e-12)
        assert res.group_table("seen")["oracle"][ROTATION_METRIC][n] == 1.0
        assert res.group_table("unseen")["oracle"][ROTATION_METRIC][n] == pytest.approx(1 - 2 / n, abs=1e-12)
    assert res.per_category["ball"]["oracle"][ROTATION_METRIC][4] == pytest.approx(0.5)
    js = res.to_json()
    assert js["oracle"]["rotation@15:unseen"]["2"] == 0.0 and js["oracle"]["num_sets:seen"]["8"] == 5
    md = res.to_markdown()
    assert "| *Seen categories* |" in md and "| *Unseen categories* |" in md
    assert "| oracle | 0.0 | 33.3 | 50.0 | 60.0 | 66.7 | 71.4 | 75.0 |" in md


def test_short_scenes_skip_large_n():
    res = evaluate([_scene("s", "cat", n=4)], [Oracle()], EvalOptions())
    assert res.table["oracle"][NUM_SETS] == {2: 5, 3: 5, 4: 5, 5: 0, 6: 0, 7: 0, 8: 0}
    assert np.isnan(res.table["oracle"][ROTATION_METRIC][5])
    assert res.to_json()["oracle"][ROTATION_METRIC]["5"] is None


def test_a_network_as_predictor():
    from models.network import CameraRayTokenNet
    from models.training import build_model_config

    torch.manual_seed(0)
    model = CameraRayTokenNet(build_model_config("small", TINY))
    pred = ModelPredictor(model)
    assert pred.methods == ("ours", "classical") and pred.image_size == 32
    scenes = [_scene("s", "cat", seed=1), _scene("t", "cat", seed=2)]
    res = evaluate(scenes, [pred], EvalOptions(num_frames=(2, 3)))
    tab = res.table
    for m in ("ours", "classical"):
        assert tab[m][CENTRE_METRIC][2] == 1.0  # two centres always align exactly
        assert 0.0 <= tab[m][ROTATION_METRIC][3] <= 1.0
    assert pred.last_rays.shape == (5, 3, 16, 6) and res.windows == 2 * 5 * 2


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> tuple[Path, Path]:
    from models.training import TrainOptions, train

    root = tmp_path_factory.mktemp("ckpt")
    ours = train(TrainOptions(out_dir=root / "ours", steps=1, model_overrides=TINY, batch_size=1)).checkpoint
    base = train(TrainOptions(out_dir=root / "rr", steps=1, model_overrides=TINY, batch_size=1,
                              pose_head=False)).checkpoint
    return ours, base


def test_vo_eval_on_synthetic_scenes(tmp_path, checkpoints):
    ours, base = checkpoints
    out_json, out_md, rec = tmp_path / "e.json", tmp_path / "e.md", tmp_path / "e.rrd"
    code = vo(["eval", "--checkpoint", str(ours), "--baseline-checkpoint", str(base), "--data", "synthetic:0-1",
               "--orderings", "2", "--synthetic-frames", "10", "--json", str(out_json), "--markdown", str(out_md),
               "--save", str(rec), "--no-progress"])
    assert code == 0
    js = json.loads(out_json.read_text())
    assert set(js) == {"ours", "classical", "ray_regression*"}
    for m in js:
        assert js[m][NUM_SETS] == {str(n): 4 for n in NS}
        assert js[m][CENTRE_METRIC]["2"] == 1.0
        assert all(0.0 <= v <= 1.0 for v in js[m][ROTATION_METRIC].values())
    md = out_md.read_text()
    assert "Ours (pose head)" in md and "Ray Regression*" in md and "Ours, classical conversion" in md
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(rec).stream()}
    assert "/world/ours/pred/0" in paths and "/world/ours/gt/7" in paths and "/fields/direction" in paths


def test_vo_eval_errors(tmp_path, checkpoints, capsys):
    assert vo(["eval", "--checkpoint", str(tmp_path / "nope.pt"), "--data", "synthetic:0-0"]) == 2
    err = capsys.readouterr().err
    assert "nope.pt: model checkpoint not found" in err
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert vo(["eval", "--checkpoint", str(tmp_path / "junk.pt"), "--data", "synthetic:0-0"]) == 2
    assert "junk.pt: corrupt or truncated checkpoint" in capsys.readouterr().err
    assert vo(["eval", "--checkpoint", str(checkpoints[0]), "--data", "synthetic:3-1"]) == 2
    assert "is empty" in capsys.readouterr().err


def test_nerf_set_is_one_scene_padded_to_square(vo_data):
    ev = load_eval_scenes(f"nerf:{vo_data / 'ngp_fox'}", 32, min_frames=8)
    (scene,) = ev.scenes
    assert scene.num_frames == 67 and scene.images[0].shape == (64, 36, 3)
    res = evaluate([scene], [Oracle()], EvalOptions(num_frames=(2, 8)))
    assert res.table["oracle"][ROTATION_METRIC] == {2: 1.0, 8: 1.0}
    assert list(res.per_category) == ["ngp_fox"]
    from models.evaluation import prepare_frames

    images, K = prepare_frames(scene.window([0, 1]), 32, "pad")
    # Portrait 36×64 → 18×32 centred in 32×32: 7 black columns each side.
    assert (images[:, :, :, :7] == 0).all() and (images[:, :, :, -7:] == 0).all()
    assert images[:, :, :, 7:25].mean() > 0.1
    assert K[0, 0, 0] == pytest.approx(scene.K[0, 0, 0] / 2)


def test_no_motion_reference_scores_the_fraction_of_small_true_rotations():
    from vo.metrics import relative_rotation_errors_deg

    scene = _scene("orbit", "c", n=24)  # 15° between neighbours: only a few pairs are within 15°
    result = evaluate([scene], [NoMotionPredictor(16)], EvalOptions(num_frames=(2, 8)))
    table = result.to_json()["no_motion"][ROTATION_METRIC]
    # By hand: identical predicted rotations score each pair by the size of its true relative rotation.
    T = scene.T_world_from_cam
    for n in (2, 8):
        hits = total = 0
        for o in orderings(scene.name, 24, 5):
            e = relative_rotation_errors_deg(np.tile(np.eye(3), (n, 1, 1)), T[o[:n], :3, :3])
            hits, total = hits + int((e < 15).sum()), total + e.size
        assert table[str(n)] == pytest.approx(hits / total)
    assert table["8"] < 0.2


def test_slot_mean_reference_is_the_mean_normalised_pose_of_each_slot():
    from models.data.windows import Window
    from models.evaluation import SlotMeanPredictor
    from vo.normalize import Normalization, normalize_sequence

    scenes = [_scene("a", "c", n=8, seed=1), _scene("b", "c", n=8, seed=2)]

    class TwoWindows:  # a training source that alternates between two fixed windows
        k = 0

        def sample(self, rng, frames):
            s = scenes[self.k % 2]
            self.k += 1
            return Window(list(s.images), s.K, s.T_world_from_cam)

    pred = SlotMeanPredictor(16, Normalization.SEQUENCE, source=TwoWindows(), windows=2)
    T = np.stack([normalize_sequence(s.T_world_from_cam)[0] for s in scenes])
    np.testing.assert_allclose(pred.T_slot[:, :3, 3] - 1e-3 * np.arange(8)[:, None] * [0, 0, 1],
                               T[..., :3, 3].mean(axis=0), atol=1e-12)
    R = pred.T_slot[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.tile(np.eye(3), (8, 1, 1)), atol=1e-12)
    # The chordal mean of two rotations is their geodesic midpoint.
    from vo.geometry import geodesic_angle_deg

    a, b = geodesic_angle_deg(R, T[0, :, :3, :3]), geodesic_angle_deg(R, T[1, :, :3, :3])
    np.testing.assert_allclose(a, b, atol=1e-6)
    out = pred({"images": torch.zeros(3, 5, 3, 16, 16)})["slot_mean"]
    assert out.shape == (3, 5, 4, 4) and np.array_equal(out[2], pred.T_slot[:5])


def test_opencv_reference_row_recovers_synthetic_walks():
    from models.data import load_eval_scenes
    from models.evaluation import OpenCVPredictor

    scenes = load_eval_scenes("synthetic-walk:3-4", 64, synthetic_frames=8)
    assert scenes.scenes[0].category == "synthetic_trajectory"
    result = evaluate(scenes.scenes, [OpenCVPredictor(128), NoMotionPredictor(64)],
                      EvalOptions(num_frames=(4,), orderings=2))
    table = result.to_json()
    assert table["opencv"][ROTATION_METRIC]["4"] >= 0.9
    assert table["opencv"][CENTRE_METRIC]["4"] > table["no_motion"][CENTRE_METRIC]["4"]


class _NativeProbe:
    """A predictor that asks for the frames at their own aspect and records the batch it gets."""

    methods = ("probe",)
    image_size = 16
    native_pixels = 16 * 16

    def __call__(self, batch):
        self.batch = batch
        B, N = batch["images"].shape[:2]
        return {"probe": np.tile(np.eye(4), (B, N, 1, 1))}


def test_a_predictor_asking_for_native_frames_gets_them_unpadded():
    from models.evaluation import predictor_batch

    scene = _scene("wide", "c", n=4)  # 20×24 portrait frames
    window = scene.window([0, 1, 2, 3])
    rows = np.array([[0, 1, 2], [3, 2, 1]])
    probe = _NativeProbe()
    batch = predictor_batch(probe, window, rows, window.T_world_from_cam[rows], "pad", {})
    assert batch["images"].shape == (2, 3, 3, 16, 16)
    assert batch["native_images"].shape == (2, 3, 3, 16, 16)  # 20×24 at 256 px: multiples of 8 → 16×16
    scene = FrameSet("wide", "c", [np.full((16, 48, 3), 100 + k, np.uint8) for k in range(4)],
                     np.array([[40.0, 0, 23.5], [0, 40.0, 7.5], [0, 0, 1]]), scene.T_world_from_cam)
    window = scene.window([0, 1, 2, 3])
    batch = predictor_batch(probe, window, rows, window.T_world_from_cam[rows], "pad", {})
    native = batch["native_images"]
    assert native.shape == (2, 3, 3, 8, 24)  # 3:1 at about 256 px, no padding: every pixel is the frame's
    assert float(native[1, 0].amin()) == pytest.approx(103 / 255)
    K = batch["native_K"][0, 0].double().numpy()
    np.testing.assert_allclose(K[:2, :2], np.diag([40.0 * 24 / 48, 40.0 * 8 / 16]))
    np.testing.assert_allclose(K[:2, 2], [(23.5 + 0.5) * 24 / 48 - 0.5, (7.5 + 0.5) * 8 / 16 - 0.5])
    # The finer octaves are prepared only when asked, once per window: 4× and 16× the pixels, same rows.
    prepared = {}
    batch = predictor_batch(probe, window, rows, window.T_world_from_cam[rows], "pad", prepared)
    assert ("native", 4 * 256) not in prepared
    batch["finer"](1)
    assert ("native", 4 * 256) in prepared and ("native", 16 * 256) not in prepared
    for level in (1, 2):
        fine, K_fine = batch["finer"](level)
        h, w = fine.shape[-2:]
        assert fine.shape[:3] == (2, 3, 3) and h % 8 == 0 and w % 8 == 0
        assert 0.7 < h * w / (4 ** level * 256) < 1.3  # about 4^level × the pixels
        assert float(fine[1, 0].amin()) == pytest.approx(103 / 255, abs=1e-6)
        np.testing.assert_allclose(K_fine[0, 0, 0, 0].item(), 40.0 * w / 48, rtol=1e-6)
    probe.native_pixels = 0
    assert "native_images" not in predictor_batch(probe, window, rows, window.T_world_from_cam[rows], "pad", {})


def test_a_match_geometry_model_asks_for_native_frames_and_a_rays_model_does_not():
    from models.config import PoseGeometry, get_preset
    from models.evaluation import ModelPredictor
    from models.network import CameraRayTokenNet

    cfg = get_preset("small")
    assert cfg.pose.geometry is PoseGeometry.MATCHES
    assert ModelPredictor(CameraRayTokenNet(cfg)).native_pixels == cfg.image_size ** 2
    cfg.pose.geometry = PoseGeometry.RAYS
    assert ModelPredictor(CameraRayTokenNet(cfg)).native_pixels == 0
