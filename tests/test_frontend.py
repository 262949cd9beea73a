"""The classical front-end: KLT tracks, PoseLib / OpenCV geometry, degenerate windows, and whole runs against the
plain frame-to-frame VO."""

from __future__ import annotations

import numpy as np
import pytest

from vo.frames import CameraIntrinsics, Frame
from vo.frontend.baseline import frame_to_frame_vo
from vo.frontend.geometry import GeometrySolver, absolute_pose, relative_pose, rival_share
from vo.frontend.tracks import FeatureKind, KLTTracker, TrackerConfig
from vo.frontend.window import TrackWindowEstimator
from vo.geometry import geodesic_angle_deg, se3_from_Rt, se3_inverse, so3_exp
from vo.metrics import Alignment, ate
from vo.odometry import WindowQuality
from vo.synth import SceneKind, SynthConfig, generate_sequence, render_views


@pytest.fixture(scope="module")
def walk():
    return generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=60, width=320, height=240, seed=3))


def _texture(rng, h=240, w=320):
    import cv2

    img = rng.random((h // 8, w // 8)).astype(np.float32)
    return (cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)


def test_klt_tracks_follow_a_known_shift_and_keep_their_ids(rng):
    import cv2

    img = _texture(rng)
    M = np.float32([[1, 0, 2.5], [0, 1, -1.5]])
    moved = cv2.warpAffine(img, M, (320, 240), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    tr = KLTTracker(TrackerConfig(max_corners=300))
    tr.process(0, img)
    tr.process(1, moved)
    ids, a, b = tr.tracks.common(0, 1)
    inside = (a[:, 0] > 30) & (a[:, 0] < 290) & (a[:, 1] > 30) & (a[:, 1] < 210)
    assert len(ids) > 150 and tr.last_survival > 0.8
    # Sub-pixel: the flow of interior corners is the shift to 0.05 px (median).
    assert np.median(np.abs(b[inside] - a[inside] - [2.5, -1.5])) < 0.05


def test_klt_forward_backward_check_drops_tracks_on_a_changed_region(rng):
    img = _texture(rng)
    other = img.copy()
    other[:, 160:] = _texture(np.random.default_rng(99))[:, 160:]  # the right half is a different scene
    tr = KLTTracker(TrackerConfig(max_corners=300, redetect_fraction=0.0))
    tr.process(0, img)
    tr.process(1, other)
    _, a, _ = tr.tracks.common(0, 1)
    left = (a[:, 0] < 150).sum()
    right = (a[:, 0] > 170).sum()
    assert left > 80 and right < 0.1 * left


def _matches(rng, n=300, outliers=0.3, noise_px=0.3):
    K = np.array([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]])
    X = rng.uniform([-3, -2, 4], [3, 2, 10], (n, 3))
    T_b_from_a = se3_from_Rt(so3_exp(np.array([0.02, -0.15, 0.01])), np.array([0.5, 0.05, 0.1]))

    def project(T, X):
        x = (X @ T[:3, :3].T + T[:3, 3]) @ K.T
        return x[:, :2] / x[:, 2:]

    pa = project(np.eye(4), X) + rng.normal(0, noise_px, (n, 2))
    pb = project(T_b_from_a, X) + rng.normal(0, noise_px, (n, 2))
    bad = rng.random(n) < outliers
    pb[bad] = rng.uniform([0, 0], [640, 480], (bad.sum(), 2))
    return K, X, T_b_from_a, pa, pb, bad


@pytest.mark.parametrize("solver", list(GeometrySolver))
def test_relative_and_absolute_pose_with_outliers(solver):
    K, X, T, pa, pb, bad = _matches(np.random.default_rng(5))
    fit = relative_pose(pa, pb, K, (640, 480), solver, 1.0)
    assert geodesic_angle_deg(fit.T_b_from_a[:3, :3], T[:3, :3]) < 0.1
    t_dir = T[:3, 3] / np.linalg.norm(T[:3, 3])
    assert np.degrees(np.arccos(np.clip(fit.T_b_from_a[:3, 3] @ t_dir, -1, 1))) < 1.0
    assert (fit.inliers & bad).sum() < 0.03 * bad.sum() and (fit.inliers & ~bad).mean() > 0.5 * (~bad).mean()
    pnp = absolute_pose(pb, X, K, (640, 480), solver, 2.0)
    assert geodesic_angle_deg(pnp.T_b_from_a[:3, :3], T[:3, :3]) < 0.1
    assert np.linalg.norm(pnp.T_b_from_a[:3, 3] - T[:3, 3]) < 0.01


def _bearing_matches(rng, X, T_b_from_a, K, outliers=0.3, noise_px=0.3):
    """Unit-focal matches of points ``X`` (M, 3) in frame a, seen from a and from ``T_b_from_a``."""
    def project(T):
        x = (X @ T[:3, :3].T + T[:3, 3]) @ K.T
        return x[:, :2] / x[:, 2:] + rng.normal(0, noise_px, (len(X), 2))

    pa, pb = project(np.eye(4)), project(T_b_from_a)
    bad = rng.random(len(X)) < outliers
    pb[bad] = rng.uniform([0, 0], [640, 480], (bad.sum(), 2))
    return (pa - K[:2, 2]) / K[0, 0], (pb - K[:2, 2]) / K[0, 0]


def test_a_rotation_the_matches_tell_apart_has_no_rival_and_a_plane_gives_one():
    """A box of points seen across a sideways baseline (30 % outliers): no rotation 15° away is supported by
    a third of the true one's inliers (measured 0.25), and a rotation 28° off the truth, which no hypothesis
    comes near, has one (the truth). A plane seen across a third of its distance: its homography's second
    decomposition, 19° from the truth, explains the matches about as well (measured 0.85), so the true pose
    has a rival."""
    import cv2

    from models.match_geometry import RIVAL_SHARE

    rng = np.random.default_rng(5)
    K = np.array([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]])
    T = se3_from_Rt(so3_exp(np.array([0.02, -0.15, 0.01])), np.array([0.5, 0.05, 0.1]))
    xa, xb = _bearing_matches(rng, rng.uniform([-3, -2, 4], [3, 2, 10], (300, 3)), T, K)
    assert rival_share(xa, xb, T[:3, :3], 1.0 / 400) < 0.35
    assert rival_share(xa, xb, so3_exp(np.array([0.0, 0.5, 0.0])) @ T[:3, :3], 1.0 / 400) > 1.0

    T = se3_from_Rt(T[:3, :3], np.array([2.0, 0.0, 0.0]))
    X = np.c_[rng.uniform([-3, -2], [3, 2], (300, 2)), np.full(300, 6.0)]  # the plane z = 6
    _, R_alt, _, _ = cv2.decomposeHomographyMat(K @ (T[:3, :3] + np.outer(T[:3, 3], [0, 0, 1 / 6])) @ np.linalg.inv(K), K)
    assert max(geodesic_angle_deg(R, T[:3, :3]) for R in R_alt) > 15.0  # 19.2°
    xa, xb = _bearing_matches(rng, X, T, K)
    assert rival_share(xa, xb, T[:3, :3], 1.0 / 400) >= RIVAL_SHARE


def _frames(images, K, T=None):
    h, w = images.shape[1:3]
    intr = CameraIntrinsics.from_K(K, w, h)
    return [Frame(i, i / 30.0, im, intr, None if T is None else T[i]) for i, im in enumerate(images)]


def test_pure_rotation_window_gives_rotations_only(walk):
    # Eight views from one centre, panning by 0.8° per frame: no parallax, rotations from the homography.
    T0 = walk.T_world_from_cam[0]
    T = np.stack([T0 @ se3_from_Rt(so3_exp(np.array([0.0, np.radians(0.8) * k, 0.0])), np.zeros(3))
                  for k in range(8)])
    frames = _frames(render_views(walk.scene, walk.K, T, 320, 240), walk.K)
    est = TrackWindowEstimator(8, FeatureKind.KLT).estimate(frames)
    assert est.quality is WindowQuality.ROTATION_ONLY and est.warnings
    assert np.allclose(est.T_win_from_cam[:, :3, 3], 0.0)
    for k in range(8):
        R_true = T0[:3, :3].T @ T[k, :3, :3]
        assert geodesic_angle_deg(est.T_win_from_cam[k, :3, :3], R_true) < 0.2


def test_static_and_blank_windows_are_held(walk):
    still = _frames(np.repeat(walk.images[:1], 8, axis=0), walk.K)
    est = TrackWindowEstimator(8, FeatureKind.KLT).estimate(still)
    assert est.quality is WindowQuality.HELD and "no motion" in est.warnings[0]
    assert np.allclose(est.T_win_from_cam, np.eye(4))
    blank = _frames(np.full((8, 240, 320, 3), 128, np.uint8), walk.K)
    est = TrackWindowEstimator(8, FeatureKind.KLT).estimate(blank)
    assert est.quality is WindowQuality.HELD and "too few tracks" in est.warnings[0]


def test_moving_window_matches_ground_truth(walk):
    frames = _frames(walk.images[:8], walk.K)
    est = TrackWindowEstimator(8, FeatureKind.KLT).estimate(frames)
    assert est.quality is WindowQuality.OK
    T_gt = np.stack([se3_inverse(walk.T_world_from_cam[0]) @ T for T in walk.T_world_from_cam[:8]])
    for k in range(8):
        assert geodesic_angle_deg(est.T_win_from_cam[k, :3, :3], T_gt[k, :3, :3]) < 0.2
    r = ate(est.T_win_from_cam, T_gt, Alignment.SIM3)
    assert r.rmse / r.path_length < 0.02


def test_klt_run_beats_the_frame_to_frame_baseline(walk, tmp_path):
    from vo.odometry import KeyframePolicy, OdometryConfig
    from vo.readers import open_sequence
    from vo.runner import run_sequence
    from vo.synth import write_tum_layout

    write_tum_layout(walk, tmp_path / "seq")
    res = run_sequence(open_sequence(tmp_path / "seq"), TrackWindowEstimator(8, FeatureKind.KLT), tmp_path / "o",
                       OdometryConfig(keyframes=KeyframePolicy.TRACKS))
    ours = res.comparison.ate.percent_of_path
    _, T = frame_to_frame_vo(iter(open_sequence(tmp_path / "seq")), FeatureKind.SIFT)
    r = ate(T, walk.T_world_from_cam, Alignment.SIM3)
    base = r.rmse / r.path_length * 100
    assert ours < 2.0 and ours < 0.5 * base


class _PerturbedGroundTruth:
    """Ground-truth window poses with a seeded error (0.7° rotation, 3 % of the span in position per frame)."""

    def __init__(self, seed: int = 0):
        from vo.odometry import GroundTruthEstimator

        self.inner = GroundTruthEstimator(8)
        self.window_size = 8
        self.rng = np.random.default_rng(seed)

    def estimate(self, frames):
        from vo.odometry import WindowEstimate

        T = self.inner.estimate(frames).T_win_from_cam.copy()
        span = np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1).max()
        for k in range(1, len(T)):
            T[k, :3, :3] = T[k, :3, :3] @ so3_exp(self.rng.normal(0.0, np.radians(0.7), 3))
            T[k, :3, 3] += self.rng.normal(0.0, 0.03 * span, 3)
        return WindowEstimate([f.index for f in frames], T)


def test_bundle_adjustment_repairs_perturbed_window_poses(walk, tmp_path):
    from vo.frontend.bundle import BundleAdjustedEstimator
    from vo.readers import open_sequence
    from vo.runner import run_sequence
    from vo.synth import write_tum_layout

    write_tum_layout(walk, tmp_path / "seq")
    noisy = run_sequence(open_sequence(tmp_path / "seq"), _PerturbedGroundTruth(0), tmp_path / "a")
    adjuster = BundleAdjustedEstimator(_PerturbedGroundTruth(0))
    ba = run_sequence(open_sequence(tmp_path / "seq"), adjuster, tmp_path / "b")
    before, after = noisy.comparison.ate.percent_of_path, ba.comparison.ate.percent_of_path
    assert after < 0.3 * before, (before, after)
    r = ba.summary["refine"]
    assert r["windows"] == ba.summary["windows"]
    # "before" is the adjustment's start, where the frames the held frames' tracks contradict already stand at
    # their PnP poses (the estimator's 0.7° is about 4 px here; 0.15 → 0.12 px measured).
    assert r["median_reproj_after_px"] < 0.5 and r["median_reproj_after_px"] < r["median_reproj_before_px"]
    assert sum(w["placed_frames"] for w in adjuster.windows) > 0


def test_the_context_pass_holds_the_scale_over_a_longer_baseline(walk, tmp_path):
    """Each window adjusted again with the 8 refined frames before it as constants: the chain's scale rests on
    landmarks seen over 16 frames, not 8, and the trajectory drifts less."""
    from vo.frontend.bundle import BundleAdjustedEstimator, BundleConfig
    from vo.readers import open_sequence
    from vo.runner import run_sequence
    from vo.synth import write_tum_layout

    write_tum_layout(walk, tmp_path / "seq")
    runs = {}
    for n in (0, 8):
        # Without the PnP start, which repairs most of what the context does here (with it: 0.34 → 0.26 %).
        ba = BundleAdjustedEstimator(_PerturbedGroundTruth(0), BundleConfig(context_frames=n, pnp_start=False))
        runs[n] = run_sequence(open_sequence(tmp_path / "seq"), ba, tmp_path / str(n))
        contexts = [w.get("context_frames", 0) for w in ba.windows]
        assert contexts[:2] == [0, 4 * (n > 0)] and set(contexts[2:]) == {n}  # window 2 has 4 frames before it
    alone, context = (runs[n].comparison.ate.percent_of_path for n in (0, 8))
    assert context < 0.5 * alone, (alone, context)  # measured 0.94 → 0.27 %


def test_the_sequence_adjustment_ties_the_whole_walk_together(walk, tmp_path):
    """One adjustment of the whole trajectory at the end, over the window adjuster's own tracks (kept for the
    run, not tracked twice), in the pose graph's frame (first pose and scale kept), with fewer reprojection pixels
    after than before. On this short 320×240 walk it does not beat the chain of window adjustments (0.27 → 0.32 %
    measured: frame-to-frame KLT tracks drift over their length); on the real sequences it halves their error."""
    from vo.frontend.bundle import BundleAdjustedEstimator, SequenceAdjuster
    from vo.readers import open_sequence
    from vo.runner import run_sequence
    from vo.synth import write_tum_layout

    write_tum_layout(walk, tmp_path / "seq")
    chain = run_sequence(open_sequence(tmp_path / "seq"), BundleAdjustedEstimator(_PerturbedGroundTruth(0)),
                         tmp_path / "chain")
    ba = BundleAdjustedEstimator(_PerturbedGroundTruth(0))
    adjuster = SequenceAdjuster(ba)
    assert adjuster.tracker is None and adjuster.tracks is ba.tracks
    run = run_sequence(open_sequence(tmp_path / "seq"), ba, tmp_path / "seq_ba", sequence_ba=adjuster)
    assert all(i in ba.tracks for i in range(len(walk.images)))  # every frame's tracks kept to the end
    before, after = chain.comparison.ate.percent_of_path, run.comparison.ate.percent_of_path
    assert after < 0.45 and before < 0.45, (before, after)
    s = run.summary["sequence_ba"]
    assert s["adjusted"] == 1 and s["frames"] == len(walk.images) and s["landmarks"] > 500
    assert s["reproj_after_px"] < s["reproj_before_px"] and s["reproj_after_px"] < 0.5
    T0, T1 = chain.trajectory.T_world_from_cam, run.trajectory.T_world_from_cam
    np.testing.assert_allclose(T1[0], T0[0], atol=1e-5)  # the gauge: the first pose held, and the scale
    d0, d1 = (np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1) for T in (T0, T1))
    assert abs(d1[np.argmax(d0)] - d0.max()) < 1e-4 * d0.max()
    assert run.summary["time_s"]["sequence_ba"] == s["time_s"] > 0


def test_a_long_run_is_adjusted_in_overlapping_pieces(walk, tmp_path):
    """Past ``max_frames`` the run is adjusted in pieces that share ``overlap`` frames, each holding the frames
    the previous one adjusted, and the poses after a piece follow it: the same accuracy as one piece, no jump at
    a seam."""
    from vo.frontend.bundle import BundleAdjustedEstimator, SequenceAdjuster
    from vo.readers import open_sequence
    from vo.runner import run_sequence
    from vo.synth import write_tum_layout

    assert SequenceAdjuster().pieces(600) == [(0, 300), (250, 550), (500, 600)]
    assert SequenceAdjuster().pieces(300) == [(0, 300)]
    with pytest.raises(ValueError, match="overlap"):
        SequenceAdjuster(max_frames=10, overlap=10)
    write_tum_layout(walk, tmp_path / "seq")
    runs = {}
    for name, kw in (("one", {}), ("pieces", {"max_frames": 30, "overlap": 10})):
        ba = BundleAdjustedEstimator(_PerturbedGroundTruth(0))
        adjuster = SequenceAdjuster(ba, **kw)
        runs[name] = run_sequence(open_sequence(tmp_path / "seq"), ba, tmp_path / name, sequence_ba=adjuster)
    s = runs["pieces"].summary["sequence_ba"]
    assert s["pieces"] == s["adjusted"] == 3 and runs["one"].summary["sequence_ba"]["pieces"] == 1
    one, pieces = (runs[n].comparison.ate.percent_of_path for n in ("one", "pieces"))
    assert pieces < 1.3 * one + 0.02, (one, pieces)
    # From frame to frame the error against the aligned truth changes at a seam no more than elsewhere (the
    # poses after a piece once followed a centres-only similarity, free in roll: a jump 9× the largest change
    # elsewhere).
    change = np.abs(np.diff(runs["pieces"].comparison.ate.errors))
    seams = [29, 49]  # the last frame of a piece → the first frame only the next piece adjusted
    assert change[seams].max() < 1.5 * np.delete(change, seams).max(), change[seams]


def test_the_sequence_adjustment_tracks_for_itself_and_gives_up_without_texture(walk, tmp_path):
    """Beside a front-end without its own KLT tracks it tracks every frame itself and repairs the perturbed
    windows; on textureless frames it finds no landmark and hands the trajectory back unchanged."""
    from vo.frontend.bundle import SequenceAdjuster
    from vo.readers import open_sequence
    from vo.runner import run_sequence
    from vo.synth import write_tum_layout

    write_tum_layout(walk, tmp_path / "seq")
    noisy = run_sequence(open_sequence(tmp_path / "seq"), _PerturbedGroundTruth(0), tmp_path / "a")
    adjuster = SequenceAdjuster(_PerturbedGroundTruth(0))
    assert adjuster.tracker is not None
    run = run_sequence(open_sequence(tmp_path / "seq"), _PerturbedGroundTruth(0), tmp_path / "b",
                       sequence_ba=adjuster)
    before, after = noisy.comparison.ate.percent_of_path, run.comparison.ate.percent_of_path
    # 3.86 → 0.57 % measured (1.92 % when a pass stopped at 20 iterations, still crawling along the scale's range)
    assert after < 0.25 * before, (before, after)
    assert 20 < adjuster.stats["iterations"] <= 2 * adjuster.max_iterations

    blank = SequenceAdjuster()
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    for f in _frames(np.full((6, 240, 320, 3), 128, np.uint8), K):
        blank.observe(f)
    T = np.stack([se3_from_Rt(np.eye(3), np.array([0.1 * k, 0, 0])) for k in range(6)])
    np.testing.assert_array_equal(blank.adjust(np.arange(6), T), T)
    assert blank.stats["adjusted"] == 0 and blank.stats["landmarks"] == 0


def _chain_problem(V: int = 12, seed: int = 0):
    """A synthetic chain for the adjustments: ``V`` cameras 0.1 apart turning 0.57° each, 60 points seen by each
    run of 4 frames at 4–6 m, 0.2 px of noise. Returns ``K``, the true poses and the tracks."""
    rng = np.random.default_rng(seed)
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    T_true = np.stack([se3_from_Rt(so3_exp(np.array([0, 0.01 * k, 0])), np.array([0.1 * k, 0, 0]))
                       for k in range(V)])
    tracks = []
    for s in range(V - 3):  # 60 points seen by frames s … s+3
        for x in rng.uniform([-1.5, -1, 4], [2.5, 1, 6], (60, 3)):
            views = np.arange(s, s + 4)
            p = np.stack([K @ (se3_inverse(T_true[k])[:3] @ np.append(x, 1.0)) for k in views])
            tracks.append((views, p[:, :2] / p[:, 2:] + rng.normal(0, 0.2, (4, 2))))
    return K, T_true, tracks


def test_frames_the_gate_leaves_bare_keep_their_best_tracks():
    """Two frames of a 12-frame chain 4° off: every track through them reprojects beyond the 3 px gate, so the
    gate alone leaves them without a landmark and the adjustment cannot move them (they stay 4.1° off; the
    classical front-end's 300-frame walk through the sequence adjustment: 0.27 → 6.1 % of the path). Each frame
    keeps its best-fitting tracks up to ``min_frame_landmarks``, and the two come back (measured 0.34° and 0.29°,
    1.4 and 1.2 cm; tracks of 4 views at 4–6 m and 0.2 px of noise)."""
    from vo.frontend.bundle import BundleConfig, bundle_adjust
    from vo.frontend.schur import Gauge

    K, T_true, tracks = _chain_problem()
    V = len(T_true)
    T_init = T_true.copy()
    for k in (5, 6):
        T_init[k, :3, :3] = T_init[k, :3, :3] @ so3_exp(np.radians([0, 4.0, 1.0]))
    priors = Gauge(fixed=(0, V - 1))

    def errors(per_frame: int):
        T, stats = bundle_adjust(K, T_init, tracks, priors, BundleConfig(min_frame_landmarks=per_frame))
        return ([geodesic_angle_deg(T[k, :3, :3], T_true[k, :3, :3]) for k in (5, 6)],
                [np.linalg.norm(T[k, :3, 3] - T_true[k, :3, 3]) for k in (5, 6)], stats["landmarks"])

    rot, pos, landmarks = errors(20)
    assert max(rot) < 0.6 and max(pos) < 0.03 and landmarks == 240 + 20, (rot, pos, landmarks)
    rot, _, landmarks = errors(0)  # the gate alone: 240 landmarks, none in frames 5 and 6
    assert min(rot) > 4.0 and landmarks == 240, (rot, landmarks)


def test_refine_ba_with_any_front_end_records_before_and_after(walk, tmp_path):
    import json
    import sys

    from pipelines.cli import main as vo_main
    from vo.synth import write_tum_layout

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from rrd_rows import read_rows, with_component

    write_tum_layout(walk, tmp_path / "seq")
    rrd = tmp_path / "x.rrd"
    assert vo_main(["run", str(tmp_path / "seq"), "--frontend", "oracle", "--refine", "ba", "--out",
                    str(tmp_path / "o"), "--save", str(rrd), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["refine"]["windows"] == summary["windows"]
    # Exact initial values move only by what the tracks' noise lets drift through the chain of windows.
    assert summary["metrics"]["ate"]["percent_of_path"] < 0.5
    rows = read_rows(rrd)
    before = [r["Scalars:scalars"][0] for r in with_component(rows["/metrics/refine/reproj_before_px"],
                                                               "Scalars:scalars")]
    after = [r["Scalars:scalars"][0] for r in with_component(rows["/metrics/refine/reproj_after_px"],
                                                              "Scalars:scalars")]
    assert len(before) == len(after) == summary["windows"]
    assert all(a <= b + 1e-9 for a, b in zip(after, before, strict=True))
    assert "sequence_ba" not in summary  # the oracle's default: its windows as they are


def test_sequence_ba_is_a_run_option_of_every_front_end(walk, tmp_path):
    """``--sequence-ba`` beside the classical front-end: its figures in summary.json and in the recording."""
    import json
    import sys

    from pipelines.cli import main as vo_main
    from vo.synth import write_tum_layout

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from rrd_rows import read_rows, with_component

    write_tum_layout(walk, tmp_path / "seq")
    rrd = tmp_path / "x.rrd"
    assert vo_main(["run", str(tmp_path / "seq"), "--frontend", "opencv", "--sequence-ba", "--out",
                    str(tmp_path / "o"), "--save", str(rrd), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    s = summary["sequence_ba"]
    assert s["adjusted"] == 1 and s["frames"] == len(walk.images) and s["reproj_after_px"] < s["reproj_before_px"]
    assert summary["metrics"]["ate"]["percent_of_path"] < 1.0
    rows = read_rows(rrd)
    for name in ("reproj_before_px", "reproj_after_px", "landmarks"):
        logged = [r["Scalars:scalars"][0] for r in with_component(rows[f"/metrics/sequence_ba/{name}"],
                                                                  "Scalars:scalars")]
        assert logged == [s[name]], name


def test_window_on_a_single_wall_is_posed_right():
    # Tracks of 400 points on one wall seen by 8 cameras sliding and turning (0.2 px noise): the homography's
    # twisted solution enters as a second candidate, and the window must still come out right.
    rng = np.random.default_rng(2)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-4, 4, 400), rng.uniform(-3, 3, 400), np.full(400, 6.0)]  # the plane z = 6
    T_world_from_cam = [se3_from_Rt(so3_exp(np.array([0.0, 0.02 * k, 0.01 * k])),
                                    np.array([0.12 * k, 0.02 * k, 0.05 * k])) for k in range(8)]
    est = TrackWindowEstimator(8, FeatureKind.KLT)
    for k, T in enumerate(T_world_from_cam):
        T_cam = se3_inverse(T)
        x = (X @ T_cam[:3, :3].T + T_cam[:3, 3]) @ K.T
        est.tracks.add(k, np.arange(400), x[:, :2] / x[:, 2:] + rng.normal(0, 0.2, (400, 2)))
    est._last_index = 7  # the tracks above stand for the tracker's
    frames = _frames(np.zeros((8, 480, 640, 3), np.uint8), K)
    out = est.estimate(frames)
    assert out.quality is WindowQuality.OK
    for k in range(8):
        assert geodesic_angle_deg(out.T_win_from_cam[k, :3, :3], T_world_from_cam[k][:3, :3]) < 0.3
    r = ate(out.T_win_from_cam, np.stack(T_world_from_cam), Alignment.SIM3)
    assert r.rmse / r.path_length < 0.02


def test_frames_the_known_frames_tracks_contradict_are_placed_by_pnp_and_the_others_kept(walk):
    """Odd frames 1.5° off (about 9 px) between even frames at their true poses are placed by PnP on the tracks
    the even frames triangulate, to within 0.03° and 5 % of a step (0.023° and 4.2 % measured); an odd frame that
    already fits is kept as it was."""
    from vo.frontend.bundle import BundleConfig, place_by_pnp

    tracker = KLTTracker(TrackerConfig())
    for i, image in enumerate(walk.images[:30]):
        tracker.process(i, image)
    T_true = walk.T_world_from_cam[:30]
    T = T_true.copy()
    known = np.arange(30) % 2 == 0
    for k in np.flatnonzero(~known):
        T[k, :3, :3] = T[k, :3, :3] @ so3_exp(np.radians([0.0, 1.5, 0.0]))
    T[15] = T_true[15]
    placed = place_by_pnp(walk.K, (320, 240), tracker.tracks, list(range(30)), T, known, BundleConfig(), near=2,
                          keep_within_px=3.0)
    assert np.array_equal(np.flatnonzero(placed), [k for k in range(1, 30, 2) if k != 15])
    np.testing.assert_array_equal(T[15], T_true[15])
    np.testing.assert_array_equal(T[known], T_true[known])
    step = np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1).mean()
    for k in np.flatnonzero(placed):
        assert geodesic_angle_deg(T[k, :3, :3], T_true[k, :3, :3]) < 0.03
        assert np.linalg.norm(T[k, :3, 3] - T_true[k, :3, 3]) < 0.05 * step


def test_frames_between_keyframes_enter_the_sequence_adjustment_placed_by_pnp(walk, tmp_path):
    """A keyframe every third frame: the frames between start the sequence adjustment from PnP on the keyframes'
    tracks, not from the poses interpolated between keyframes, whose landmarks fail the initial gate (measured:
    0.40 % of the path on 18 286 observations; interpolated, 2.65 % on 4 639)."""
    from vo.frontend.bundle import BundleAdjustedEstimator, BundleConfig, SequenceAdjuster
    from vo.odometry import KeyframePolicy, OdometryConfig
    from vo.readers import open_sequence
    from vo.runner import run_sequence
    from vo.synth import write_tum_layout

    write_tum_layout(walk, tmp_path / "seq")
    every_third = OdometryConfig(keyframes=KeyframePolicy.PARALLAX, min_parallax_px=float("inf"), max_frame_gap=3)
    runs = {}
    for pnp in (True, False):
        cfg = BundleConfig(pnp_start=pnp)
        ba = BundleAdjustedEstimator(_PerturbedGroundTruth(0), cfg)
        adjuster = SequenceAdjuster(ba, cfg)
        run = run_sequence(open_sequence(tmp_path / "seq"), ba, tmp_path / str(pnp), every_third, sequence_ba=adjuster)
        assert run.summary["keyframes"] == 21
        runs[pnp] = (run.comparison.ate.percent_of_path, adjuster.stats)
    (placed, s_placed), (interpolated, s_interpolated) = runs[True], runs[False]
    assert s_placed["registered"] >= 10 and "registered" not in s_interpolated
    assert s_placed["observations"] > 3 * s_interpolated["observations"]
    assert placed < 0.6 and interpolated > 4 * placed, (placed, interpolated)


def test_a_window_pose_the_held_frames_contradict_starts_from_pnp(walk, tmp_path):
    """Exact windows but one that bends (its last four frames turned 2°): only that window's four frames start its
    adjustment from PnP on the held frames' tracks, and every step of the run ends within 0.1° of the truth."""
    from vo.frontend.bundle import BundleAdjustedEstimator
    from vo.odometry import GroundTruthEstimator, WindowEstimate
    from vo.readers import open_sequence
    from vo.runner import run_sequence
    from vo.synth import write_tum_layout

    class Bent(GroundTruthEstimator):
        def estimate(self, frames):
            T = super().estimate(frames).T_win_from_cam.copy()
            if frames[0].index == 12:
                T[4:, :3, :3] = T[4:, :3, :3] @ so3_exp(np.radians([0.0, 2.0, 0.0]))
            return WindowEstimate([f.index for f in frames], T)

    write_tum_layout(walk, tmp_path / "seq")
    ba = BundleAdjustedEstimator(Bent(8))
    run = run_sequence(open_sequence(tmp_path / "seq"), ba, tmp_path / "run")
    placed = [w.get("placed_frames", 0.0) for w in ba.windows]
    assert placed[3] == 4 and sum(placed) == 4, placed  # the window at frame 12 (stride 4)
    T, T_true = run.trajectory.T_world_from_cam, walk.T_world_from_cam
    steps = [geodesic_angle_deg(T[a, :3, :3].T @ T[a + 1, :3, :3], T_true[a, :3, :3].T @ T_true[a + 1, :3, :3])
             for a in range(len(T) - 1)]
    assert max(steps) < 0.1, max(steps)
