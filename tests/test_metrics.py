"""Trajectory and camera-set metrics: hand-computed cases, identities, and evo as the oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vo.errors import ConfigError, InputError
from vo.geometry import Sim3, quat_wxyz_from_rotmat, se3_from_Rt, se3_inverse, so3_exp
from vo.metrics import (
    Alignment,
    DeltaUnit,
    align_trajectory,
    associate,
    ate,
    camera_centre_errors,
    centre_accuracy,
    compare_trajectories,
    relative_rotation_errors_deg,
    rotation_accuracy,
    rpe,
    rpe_pairs,
    scene_scale,
)

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo.core import sync, trajectory  # noqa: E402
from evo.main_ape import ape as evo_ape  # noqa: E402
from evo.main_rpe import rpe as evo_rpe  # noqa: E402

EVO_ALIGN = {
    Alignment.SIM3: {"align": True, "correct_scale": True},
    Alignment.SE3: {"align": True, "correct_scale": False},
    Alignment.SCALE: {"align": False, "correct_scale": True},
    Alignment.NONE: {"align": False, "correct_scale": False},
}


def Rz(deg: float) -> np.ndarray:
    return so3_exp(np.array([0.0, 0.0, math.radians(deg)]))


def random_trajectory(rng: np.random.Generator, m: int = 80) -> np.ndarray:
    """A smooth random walk of poses (m, 4, 4): ~0.1 m and ~3° per step."""
    T = np.empty((m, 4, 4))
    T[0] = se3_from_Rt(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    for k in range(1, m):
        step = se3_from_Rt(
            so3_exp(rng.normal(scale=0.05, size=3)), rng.normal(scale=0.1, size=3) + [0, 0, 0.1]
        )
        T[k] = T[k - 1] @ step
    return T


def noisy_copy(rng: np.random.Generator, T: np.ndarray, rot_sigma=0.02, trans_sigma=0.05) -> np.ndarray:
    noise = se3_from_Rt(
        so3_exp(rng.normal(scale=rot_sigma, size=(len(T), 3))),
        rng.normal(scale=trans_sigma, size=(len(T), 3)),
    )
    return T @ noise


def evo_traj(t: np.ndarray, T: np.ndarray) -> trajectory.PoseTrajectory3D:
    return trajectory.PoseTrajectory3D(
        positions_xyz=T[:, :3, 3].copy(),
        orientations_quat_wxyz=quat_wxyz_from_rotmat(T[:, :3, :3]),
        timestamps=t.copy(),
    )


@pytest.fixture
def pair():
    rng = np.random.default_rng(7)
    T_gt = random_trajectory(rng)
    S = Sim3(0.37, so3_exp(np.array([0.3, -1.1, 0.6])), np.array([4.0, -2.0, 1.0]))
    T_est = S.inverse().apply_to_poses(noisy_copy(rng, T_gt))  # a scaled, moved, noisy estimate
    t = np.arange(len(T_gt)) * 0.05 + 100.0
    return t, T_est, T_gt


# --------------------------------------------------------------------------------------------- association


def test_associate_nearest_within_max_diff():
    t_est = np.array([0.0, 0.1, 0.2, 0.35])
    t_gt = np.array([0.005, 0.1, 0.19, 0.3])
    ie, ig = associate(t_est, t_gt, max_diff=0.02)
    assert ie.tolist() == [0, 1, 2] and ig.tolist() == [0, 1, 2]
    ie, ig = associate(t_est, t_gt, max_diff=0.06)
    assert ie.tolist() == [0, 1, 2, 3] and ig.tolist() == [0, 1, 2, 3]


def test_associate_is_one_to_one():
    # Both estimated stamps are nearest to gt stamp 0; only the closer one (est 1, 1 ms away) keeps it.
    ie, ig = associate(np.array([0.0, 0.004]), np.array([0.003, 1.0, 2.0]), max_diff=0.02)
    assert ie.tolist() == [1] and ig.tolist() == [0]


def test_associate_matches_evo_on_jittered_stamps():
    rng = np.random.default_rng(3)
    t_gt = np.cumsum(rng.uniform(0.008, 0.012, size=300))
    t_est = np.sort(rng.choice(t_gt, size=90, replace=False) + rng.normal(scale=0.004, size=90))
    T = random_trajectory(rng, 300)
    ref_sync, est_sync = sync.associate_trajectories(
        evo_traj(t_gt, T), evo_traj(t_est, T[:90]), max_diff=0.01
    )
    # evo pairs a few ground-truth stamps twice here; one-to-one keeps the closer of each such pair.
    stamps = {}
    for te, tg in zip(est_sync.timestamps, ref_sync.timestamps, strict=True):
        if tg not in stamps or abs(te - tg) < abs(stamps[tg] - tg):
            stamps[tg] = te
    assert 0 < len(est_sync.timestamps) - len(stamps) < 10
    ie, ig = associate(t_est, t_gt, max_diff=0.01)
    np.testing.assert_array_equal(t_gt[ig], sorted(stamps))
    np.testing.assert_array_equal(t_est[ie], [stamps[k] for k in sorted(stamps)])
    # Without duplicates (an estimate at a third of the rate) both agree pair for pair.
    t_est = t_gt[::3][:90] + rng.normal(scale=0.003, size=90)
    ref_sync, est_sync = sync.associate_trajectories(
        evo_traj(t_gt, T), evo_traj(t_est, T[:90]), max_diff=0.004
    )
    ie, ig = associate(t_est, t_gt, max_diff=0.004)
    np.testing.assert_array_equal(t_est[ie], est_sync.timestamps)
    np.testing.assert_array_equal(t_gt[ig], ref_sync.timestamps)


# --------------------------------------------------------------------------------------------- ATE / RPE vs evo


@pytest.mark.parametrize("alignment", list(Alignment))
def test_ate_matches_evo(pair, alignment):
    t, T_est, T_gt = pair
    result = ate(T_est, T_gt, alignment)
    ev = evo_ape(
        evo_traj(t, T_gt),
        evo_traj(t, T_est),
        evo_metrics.PoseRelation.translation_part,
        **EVO_ALIGN[alignment],
    )
    for key in ("rmse", "mean", "median", "max", "std", "min"):
        assert getattr(result.stats, key) == pytest.approx(ev.stats[key], abs=1e-6), key
    np.testing.assert_allclose(result.errors, ev.np_arrays["error_array"], atol=1e-6)
    assert result.alignment is alignment


def test_ate_sim3_is_zero_for_a_similarity_copy(pair):
    _, _, T_gt = pair
    S = Sim3(2.5, so3_exp(np.array([0.4, 0.2, -0.9])), np.array([1.0, 2.0, 3.0]))
    result = ate(S.apply_to_poses(T_gt), T_gt, Alignment.SIM3)
    assert result.rmse < 1e-9
    assert result.transform.scale == pytest.approx(1 / 2.5, rel=1e-9)
    assert ate(S.apply_to_poses(T_gt), T_gt, Alignment.SE3).rmse > 0.1


def test_ate_percent_of_path_hand_computed():
    # GT: 11 poses along x, 1 m apart (10 m path); estimate 0.1 m off in y everywhere, no alignment.
    T_gt = np.stack([se3_from_Rt(np.eye(3), np.array([float(k), 0.0, 0.0])) for k in range(11)])
    T_est = T_gt.copy()
    T_est[:, 1, 3] += 0.1
    result = ate(T_est, T_gt, Alignment.NONE)
    assert result.rmse == pytest.approx(0.1)
    assert result.path_length == pytest.approx(10.0)
    assert result.percent_of_path == pytest.approx(1.0)


@pytest.mark.parametrize("alignment", list(Alignment))
@pytest.mark.parametrize("delta", [1, 4])
def test_rpe_frames_matches_evo(pair, alignment, delta):
    t, T_est, T_gt = pair
    result = rpe(T_est, T_gt, delta=delta, unit=DeltaUnit.FRAMES, alignment=alignment)
    assert len(result.pairs) == len(T_gt) - delta
    for relation, ours in (
        (evo_metrics.PoseRelation.translation_part, result.trans_errors),
        (evo_metrics.PoseRelation.rotation_angle_deg, result.rot_errors_deg),
    ):
        ev = evo_rpe(
            evo_traj(t, T_gt), evo_traj(t, T_est), relation,
            delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=True, **EVO_ALIGN[alignment],
        )  # fmt: skip
        np.testing.assert_allclose(ours, ev.np_arrays["error_array"], atol=1e-6)
    assert result.trans.rmse == pytest.approx(math.sqrt(np.mean(result.trans_errors**2)))


@pytest.mark.parametrize("all_pairs", [True, False])
@pytest.mark.parametrize("from_ref", [True, False])
def test_rpe_metres_matches_evo(pair, all_pairs, from_ref):
    t, T_est, T_gt = pair
    result = rpe(
        T_est, T_gt, delta=0.8, unit=DeltaUnit.METERS, alignment=Alignment.SIM3,
        all_pairs=all_pairs, pairs_from_reference=from_ref,
    )  # fmt: skip
    assert len(result.pairs) > 5
    for relation, ours in (
        (evo_metrics.PoseRelation.translation_part, result.trans_errors),
        (evo_metrics.PoseRelation.rotation_angle_deg, result.rot_errors_deg),
    ):
        ev = evo_rpe(
            evo_traj(t, T_gt), evo_traj(t, T_est), relation, delta=0.8, delta_unit=evo_metrics.Unit.meters,
            all_pairs=all_pairs, pairs_from_reference=from_ref, align=True, correct_scale=True,
        )  # fmt: skip
        np.testing.assert_allclose(ours, ev.np_arrays["error_array"], atol=1e-6)


def test_rpe_pairs_hand_computed():
    p = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2.5, 0, 0], [4, 0, 0]], dtype=float)
    assert rpe_pairs(p, 2).tolist() == [[0, 2], [1, 3], [2, 4]]
    assert rpe_pairs(p, 2, all_pairs=False).tolist() == [[0, 2], [2, 4]]
    # 2 m ± 10 %: 0 → 2 (2.0 m); 1 → nearest is 3 (1.5 m), rejected; 2 → 4 (2.0 m); 3 → 4 (1.5 m), rejected.
    assert rpe_pairs(p, 2.0, DeltaUnit.METERS).tolist() == [[0, 2], [2, 4]]
    with pytest.raises(ConfigError):
        rpe(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (3, 1, 1)), delta=5, alignment=Alignment.NONE)


def test_compare_trajectories_matches_evo_on_unsynced_stamps(pair):
    t, T_est, T_gt = pair
    rng = np.random.default_rng(11)
    t_est = t[::2] + rng.normal(scale=0.003, size=len(t[::2]))  # half rate, jittered
    T_est = T_est[::2]
    cmp = compare_trajectories(t_est, T_est, t, T_gt, Alignment.SIM3, max_diff=0.01)
    ref_sync, est_sync = sync.associate_trajectories(evo_traj(t, T_gt), evo_traj(t_est, T_est), max_diff=0.01)
    ev = evo_ape(
        ref_sync, est_sync, evo_metrics.PoseRelation.translation_part, align=True, correct_scale=True
    )
    assert cmp.ate.rmse == pytest.approx(ev.stats["rmse"], abs=1e-6)
    d = cmp.to_dict()
    assert d["n_matched"] == len(est_sync.timestamps) and d["ate"]["alignment"] == "sim3"
    with pytest.raises(InputError, match="within 0.01 s"):
        compare_trajectories(t_est + 50.0, T_est, t, T_gt, max_diff=0.01)


# --------------------------------------------------------------------------------------------- identities


def test_identities_and_inputs_unchanged(pair):
    t, T_est, T_gt = pair
    np.testing.assert_allclose(T_gt @ se3_inverse(T_gt), np.tile(np.eye(4), (len(T_gt), 1, 1)), atol=1e-12)
    before = (T_est.copy(), T_gt.copy(), t.copy())
    ate(T_est, T_gt, Alignment.SIM3)
    rpe(T_est, T_gt, delta=2, alignment=Alignment.SCALE)
    align_trajectory(T_est, T_gt, Alignment.SE3)
    compare_trajectories(t, T_est, t, T_gt)
    for a, b in zip(before, (T_est, T_gt, t), strict=True):
        np.testing.assert_array_equal(a, b)
    self_ate = ate(T_gt, T_gt, Alignment.NONE)
    self_rpe = rpe(T_gt, T_gt, delta=3, alignment=Alignment.NONE)
    assert self_ate.rmse == 0.0 and self_rpe.trans.max < 1e-12 and self_rpe.rot_deg.max < 1e-6


def test_align_trajectory_returns_the_similarity_it_applied(pair):
    _, T_est, T_gt = pair
    for alignment in Alignment:
        T_al, S = align_trajectory(T_est, T_gt, alignment)
        np.testing.assert_allclose(T_al, S.apply_to_poses(T_est), atol=1e-12)
        if alignment is Alignment.SCALE:
            np.testing.assert_array_equal(S.R, np.eye(3))
            assert np.all(S.t == 0)
    T_al, S = align_trajectory(T_est, T_gt, Alignment.SIM3)
    assert S.scale == pytest.approx(0.37, rel=0.05)  # recovers the fixture's similarity despite the noise


# --------------------------------------------------------------------------------------------- camera sets


def test_relative_rotation_errors_14_and_16_degrees():
    rng = np.random.default_rng(0)
    R_gt = so3_exp(rng.normal(size=(3, 3)))
    G = so3_exp(np.array([0.5, -0.3, 2.0]))  # the prediction lives in another world frame
    angles = [0.0, 14.0, -2.0]  # pair errors: |0−14| = 14, |0+2| = 2, |14+2| = 16
    R_pred = np.stack([G @ Rz(a) @ R for a, R in zip(angles, R_gt, strict=True)])
    err = relative_rotation_errors_deg(R_pred, R_gt)
    # ordered pairs row-major: (0,1) (0,2) (1,0) (1,2) (2,0) (2,1)
    np.testing.assert_allclose(err, [14, 2, 14, 16, 2, 16], atol=1e-9)
    assert rotation_accuracy(err, 15.0) == pytest.approx(4 / 6)
    assert rotation_accuracy(err, 16.5) == 1.0


def test_relative_rotation_error_equals_the_pytorch3d_formula():
    # The protocol's formula on PyTorch3D row-vector rotations R = R_world_from_cam · F, arccos of the trace.
    rng = np.random.default_rng(5)
    R_gt = so3_exp(rng.normal(size=(6, 3)))
    R_pred = R_gt @ so3_exp(rng.normal(scale=0.3, size=(6, 3)))
    F = np.diag([-1.0, -1.0, 1.0])
    want = []
    for i in range(6):
        for j in range(6):
            if i != j:
                rel_gt = (R_gt[i] @ F).T @ (R_gt[j] @ F)
                rel_pred = (R_pred[i] @ F).T @ (R_pred[j] @ F)
                cos = (np.trace(rel_gt @ rel_pred.T) - 1) / 2
                want.append(math.degrees(math.acos(np.clip(cos, -1, 1))))
    np.testing.assert_allclose(relative_rotation_errors_deg(R_pred, R_gt), want, atol=1e-6)


def test_centre_accuracy_of_a_similarity_copy_is_full():
    rng = np.random.default_rng(2)
    c_gt = rng.normal(size=(8, 3))
    S = Sim3(3.0, so3_exp(np.array([1.0, 0.2, -0.4])), np.array([5.0, 0.0, -1.0]))
    err = camera_centre_errors(S.apply_to_points(c_gt), c_gt, scene_scale(c_gt))
    assert err.max() < 1e-9 and centre_accuracy(err) == 1.0


def test_two_cameras_always_score_full_centre_accuracy():
    rng = np.random.default_rng(4)
    for _ in range(5):
        err = camera_centre_errors(rng.normal(size=(2, 3)), rng.normal(size=(2, 3)), 1.0)
        assert err.max() < 1e-9 and centre_accuracy(err) == 1.0


def test_scene_scale_and_centre_errors_use_the_full_sequence():
    square = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float)
    c_gt_all = np.vstack([square, [[0, 0, 3]]])  # centroid (0, 0, 0.6): farthest frame 2.4 away
    assert scene_scale(c_gt_all) == pytest.approx(2.4)
    assert scene_scale(np.array([[0, 0, 0], [2, 0, 0], [1, 3, 0], [1, -1, 0]], dtype=float)) == pytest.approx(
        2.5
    )
    # Stretched x, squeezed y: Umeyama keeps R = I, t = 0 and picks s = 1/1.04, so the errors are
    # |1 − 1.2/1.04| = 0.16/1.04 for the x cameras and |1 − 0.8/1.04| = 0.24/1.04 for the y cameras.
    c_pred = square * [1.2, 0.8, 1.0]
    err = camera_centre_errors(c_pred, square, scene_scale(c_gt_all))
    np.testing.assert_allclose(err, np.array([0.16, 0.16, 0.24, 0.24]) / 1.04 / 2.4, atol=1e-12)
    assert centre_accuracy(err, 0.1) == 1.0
    # Scaled by the subset alone (scale 1) the same prediction would fail everywhere.
    assert centre_accuracy(camera_centre_errors(c_pred, square, scene_scale(square)), 0.1) == 0.0


def test_coincident_predicted_centres_collapse_to_the_centroid():
    c_gt = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0]], dtype=float)
    err = camera_centre_errors(np.ones((3, 3)), c_gt, 1.0)
    np.testing.assert_allclose(err, np.linalg.norm(c_gt - c_gt.mean(0), axis=1))


def test_bad_arguments_are_value_errors():
    with pytest.raises(ValueError, match="T_est"):
        ate(np.eye(4)[None].repeat(3, 0), np.eye(4)[None].repeat(4, 0))
    with pytest.raises(ValueError, match="R_pred"):
        relative_rotation_errors_deg(np.full((2, 3, 3), np.nan), np.eye(3)[None].repeat(2, 0))
    with pytest.raises(ValueError, match="scene_scale"):
        camera_centre_errors(np.zeros((2, 3)), np.zeros((2, 3)), 0.0)
