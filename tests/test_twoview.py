"""Two-view pairs evaluation: the pairs format, quarter turns, pose errors and AUC against hand computations,
and ``vo eval --data pairs:FILE`` end to end."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipelines.cli import main as vo_main
from vo.errors import InputError
from vo.geometry import se3_from_Rt, se3_inverse, so3_exp
from vo.synth import SceneKind, SynthConfig, generate_sequence
from vo.twoview import (
    Pair,
    inplane_rotation,
    pose_auc,
    pose_errors_deg,
    read_pairs,
    rotate_intrinsics,
    rotated_pair,
)


def test_pose_auc_by_hand():
    errors = [7.0, 1.0, np.inf, 3.0, 30.0, 12.0]  # one failed pair (inf)
    # Recall rises linearly between the sorted errors (0,0) (1,1/6) (3,2/6) (7,3/6) (12,4/6) and stays at the
    # last recall below the threshold up to it.
    auc5 = (1 * (0 + 1 / 6) / 2 + 2 * (1 / 6 + 2 / 6) / 2 + 2 * (2 / 6)) / 5
    auc10 = (1 / 12 + 1 / 2 + 4 * (2 / 6 + 3 / 6) / 2 + 3 * (3 / 6)) / 10
    auc20 = (1 / 12 + 1 / 2 + 5 / 3 + 5 * (3 / 6 + 4 / 6) / 2 + 8 * (4 / 6)) / 20
    np.testing.assert_allclose(pose_auc(errors), [auc5, auc10, auc20], rtol=0, atol=1e-12)
    assert (auc5, auc10, auc20) == pytest.approx((0.25, 0.375, 0.525), abs=1e-12)
    assert pose_auc([0.0, 0.0]) == [1.0, 1.0, 1.0] and pose_auc([np.inf]) == [0.0, 0.0, 0.0]


def test_pose_errors_by_hand():
    T_gt = se3_from_Rt(so3_exp(np.array([0.1, -0.2, 0.3])), np.array([1.0, 0.0, 0.0]))
    R_err = so3_exp(np.array([0.0, np.deg2rad(4.0), 0.0]))
    t_30 = np.array([np.cos(np.deg2rad(30)), np.sin(np.deg2rad(30)), 0.0]) * 2.5  # 30° off, another length
    T_pred = se3_from_Rt(T_gt[:3, :3] @ R_err, t_30)
    r, t = pose_errors_deg(T_pred, T_gt)
    assert r == pytest.approx(4.0, abs=1e-9) and t == pytest.approx(30.0, abs=1e-9)
    flipped = se3_from_Rt(T_gt[:3, :3], -T_gt[:3, 3])  # the sign of an essential matrix's translation
    assert pose_errors_deg(flipped, T_gt)[1] == pytest.approx(0.0, abs=1e-6)
    r, t = pose_errors_deg(T_pred, se3_from_Rt(T_gt[:3, :3], np.zeros(3)))  # no true translation
    assert t == 0.0


@pytest.mark.parametrize("rot", [0, 1, 2, 3])
def test_quarter_turns_move_pixels_with_the_camera(rot):
    """A point's projection in the turned image, through the turned K and pose, lands on the pixel that
    np.rot90 moved its original pixel to."""
    W, H = 40, 30
    K = np.array([[50.0, 0, 18.0], [0, 52.0, 13.0], [0, 0, 1]])
    ids = np.arange(W * H).reshape(H, W)
    u0, v0 = 7, 21
    X = 2.5 * np.linalg.inv(K) @ np.array([u0, v0, 1.0])  # camera-frame point seen at pixel (u0, v0)
    turned = np.rot90(ids, rot)
    v1, u1 = np.argwhere(turned == ids[v0, u0])[0]
    K_t = rotate_intrinsics(K, W, H, rot)
    p = K_t @ (inplane_rotation(rot) @ np.append(X, 1.0))[:3]
    np.testing.assert_allclose(p[:2] / p[2], [u1, v1], atol=1e-12)
    # The relative pose of a pair follows both turns: a point seen by camera 0 projects into turned camera 1.
    T = se3_from_Rt(so3_exp(np.array([0.0, 0.1, 0.05])), np.array([0.2, 0.0, 0.1]))
    pair = Pair("a", "b", rot, (rot + 1) % 4, K, K, T, 1)
    K0, K1, T_t = rotated_pair(pair, (W, H), (W, H))
    X0_t = inplane_rotation(rot) @ np.append(X, 1.0)
    X1 = T @ np.append(X, 1.0)
    expected = K1 @ (inplane_rotation(pair.rot1) @ X1)[:3]
    got = K1 @ (T_t @ X0_t)[:3]
    np.testing.assert_allclose(got[:2] / got[2], expected[:2] / expected[2], atol=1e-12)


def pairs_line(name0, name1, rot0, rot1, K0, K1, T) -> str:
    values = [*K0.reshape(-1), *K1.reshape(-1), *T.reshape(-1)]
    return f"{name0} {name1} {rot0} {rot1} " + " ".join(repr(float(v)) for v in values)


def test_pairs_file_bad_inputs(tmp_path):
    K = np.array([[50.0, 0, 20], [0, 50, 15], [0, 0, 1]])
    good = pairs_line("a.png", "b.png", 0, 1, K, K, np.eye(4))
    path = tmp_path / "pairs.txt"
    path.write_text(good + "\n" + good.rsplit(" ", 1)[0] + "\n")
    with pytest.raises(InputError, match="line 2: expected 38 fields") as err:
        read_pairs(path)
    assert str(path) in str(err.value)
    path.write_text(good.replace(" 0 1 ", " 0 5 ", 1) + "\n")
    with pytest.raises(InputError, match="line 1: rot0 and rot1 are quarter turns"):
        read_pairs(path)
    path.write_text(pairs_line("a.png", "b.png", 0, 0, K, K, np.diag([2.0, 1, 1, 1])) + "\n")
    with pytest.raises(InputError, match="line 1: T_0to1 is not a rigid transform"):
        read_pairs(path)
    path.write_text(good + "\n")
    assert read_pairs(path)[0].rot1 == 1
    assert vo_main(["eval", "--data", f"pairs:{path}", "--no-progress"]) == 2  # images missing: one line


@pytest.fixture(scope="module")
def pairs_fixture(tmp_path_factory):
    """Pairs of a rendered sequence in SuperGlue's format, some images stored turned (rot ≠ 0 undoes it)."""
    root = tmp_path_factory.mktemp("pairs")
    seq = generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=12, width=96, height=72, seed=7))
    (root / "img").mkdir()
    K = seq.K
    H, W = seq.images.shape[1:3]
    stored_turn = {0: 0, 3: 1, 6: 2, 9: 3}  # frame → turns applied when storing (the file's rot undoes them)
    lines, T_true = [], []
    for a, b in ((0, 3), (3, 6), (6, 9), (0, 9), (3, 9)):
        T_1_from_0 = se3_inverse(seq.T_world_from_cam[b]) @ seq.T_world_from_cam[a]
        names, Ks, rots = [], [], []
        for f in (a, b):
            q = stored_turn[f]
            image = np.rot90(seq.images[f], -q)  # stored turned clockwise q times
            cv2.imwrite(str(root / "img" / f"{f}.png"), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
            names.append(f"img/{f}.png")
            # K of the stored image: turning it back (rot = q) must give the original K.
            Ks.append(rotate_intrinsics(K, W, H, (4 - q) % 4))
            rots.append(q)
        # Pose of the stored (turned) cameras: turned-back = inplane(q) · stored, so stored = inplane(q)⁻¹ · orig.
        T_stored = se3_inverse(inplane_rotation(rots[1])) @ T_1_from_0 @ inplane_rotation(rots[0])
        lines.append(pairs_line(*names, *rots, Ks[0], Ks[1], T_stored))
        T_true.append(T_1_from_0)
    (root / "pairs.txt").write_text("# name0 name1 rot0 rot1 K0 K1 T_0to1\n" + "\n".join(lines) + "\n")
    return root, np.stack(T_true), K


def test_pairs_undo_stored_turns(pairs_fixture):
    root, T_true, K = pairs_fixture
    from vo.readers import read_image

    for k, pair in enumerate(read_pairs(root / "pairs.txt")):
        sizes = [read_image(root / n).shape[1::-1] for n in (pair.name0, pair.name1)]
        K0, K1, T = rotated_pair(pair, *sizes)
        np.testing.assert_allclose(K0, K, atol=1e-12)
        np.testing.assert_allclose(K1, K, atol=1e-12)
        np.testing.assert_allclose(T, T_true[k], atol=1e-12)


def test_vo_eval_pairs_auc_matches_hand_computation(pairs_fixture, tmp_path, capsys):
    root, T_true, _ = pairs_fixture
    out = tmp_path / "auc.json"
    assert vo_main(["eval", "--data", f"pairs:{root / 'pairs.txt'}", "--no-motion", "--no-progress",
                    "--json", str(out), "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "@5°" in text and "All cameras equal" in text
    d = json.loads(out.read_text())
    assert set(d) == {"ours", "classical", "no_motion"} and d["ours"]["pairs"] == 5
    # The no-motion row predicts R = I and camera 1 a step along camera 0's optical axis: by hand, its error is
    # max(angle of R_true, angle between t_true and the optical axis folded to [0, 90°]).
    R = T_true[:, :3, :3]
    t = T_true[:, :3, 3]
    rot = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    ang = np.degrees(np.arccos(np.abs(t[:, 2]) / np.linalg.norm(t, axis=1)))
    err = np.sort(np.maximum(rot, ang))
    n = len(err)
    for thr in (5, 10, 20):
        below = err[err < thr]
        xs = np.concatenate([[0.0], below, [thr]])
        ys = np.concatenate([[0.0], np.arange(1, len(below) + 1) / n, [len(below) / n]])
        area = sum((xs[i + 1] - xs[i]) * (ys[i + 1] + ys[i]) / 2 for i in range(len(xs) - 1))
        assert d["no_motion"][f"auc@{thr}"] == pytest.approx(area / thr, abs=1e-9)


def test_images_option_moves_the_root(pairs_fixture, tmp_path):
    root, _, _ = pairs_fixture
    moved = tmp_path / "elsewhere" / "pairs.txt"
    moved.parent.mkdir()
    moved.write_text((root / "pairs.txt").read_text())
    out = tmp_path / "a.json"
    assert vo_main(["eval", "--data", f"pairs:{moved}", "--images", str(root), "--no-progress", "--json",
                    str(out)]) == 0
    assert json.loads(out.read_text())["ours"]["pairs"] == 5
    assert vo_main(["eval", "--data", f"pairs:{moved}", "--no-progress"]) == 2  # images not beside the file


def test_write_pairs_round_trip(rng):
    import tempfile

    from vo.twoview import pairs_from_poses, write_pairs

    T = np.stack([se3_from_Rt(so3_exp(rng.normal(size=3) * 0.3), rng.normal(size=3)) for _ in range(7)])
    K = np.array([[500.0, 0, 319.5], [0, 505.0, 239.5], [0, 0, 1]])
    pairs = pairs_from_poses([f"im{k}.png" for k in range(7)], K, T, gap=2, step=2)
    assert [(p.name0, p.name1) for p in pairs] == [("im0.png", "im2.png"), ("im2.png", "im4.png"),
                                                    ("im4.png", "im6.png")]
    with tempfile.TemporaryDirectory() as d:
        back = read_pairs(write_pairs(f"{d}/p.txt", pairs))
    for p, q in zip(pairs, back, strict=True):
        np.testing.assert_allclose(q.T_cam1_from_cam0, p.T_cam1_from_cam0, atol=1e-15)
        np.testing.assert_array_equal(q.K0, K)
    np.testing.assert_allclose(back[1].T_cam1_from_cam0, se3_inverse(T[4]) @ T[2], atol=1e-15)
