"""``vo run`` with the default (network) front-end on real sequences (``VO_DATA``): the trajectory's Sim(3) ATE.

The bounds sit above the figures measured with the default (new_tsukuba 0.143 %, kitti_seq1 0.044 % of the path,
with the window and sequence bundle adjustments; 0.317 % and 0.089 % without the sequence one) and under the
classical front-end's figures, so a change that loses the sequence's scale fails here.
"""

from __future__ import annotations

import pytest
import torch

from vo.api import FrontendOptions, open_sequence, run_vo

torch.set_num_threads(1)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "bound"), [("new_tsukuba", 0.20), ("kitti_seq1", 0.06)])  # 0.143, 0.044 measured
def test_default_front_end_on_a_real_sequence(vo_data, tmp_path, name, bound):
    """Under the bound, and under the classical front-end's default run on the same sequence (0.229 and 0.083 %
    measured)."""
    path = vo_data / name
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    run = run_vo(open_sequence(path), FrontendOptions(), out_dir=tmp_path / name, record=False)
    ate = run.summary["metrics"]["ate"]
    assert ate["alignment"] == "sim3" and ate["count"] == len(open_sequence(path))
    assert ate["percent_of_path"] < bound, ate["percent_of_path"]
    assert run.summary["refine"]["windows"] == run.summary["windows"]  # every window was adjusted
    assert run.summary["sequence_ba"]["adjusted"] == 1
    classical = run_vo(open_sequence(path), FrontendOptions("opencv"), out_dir=tmp_path / f"{name}-cv", record=False)
    assert ate["percent_of_path"] < classical.summary["metrics"]["ate"]["percent_of_path"]


def _real_window(vo_data, source: str, rows):
    """The shipped model and frames ``rows`` of the real set ``source`` (``seq:NAME`` | ``nerf:NAME`` under
    ``VO_DATA``; skips when absent): ``(model, frames, truth)``, where ``frames(level)`` gives
    ``solve_geometry(finer=…)`` the frames ``level`` octaves finer (4^level × 256² pixels at their own aspect) as
    ``(images (1, N, 3, H, W), K (1, N, 3, 3))`` and ``truth`` the true ``T_first_from_cam`` (N, 4, 4)."""
    import numpy as np

    from models.checkpoint import load_model
    from models.data import DataOptions, load_eval_scenes
    from models.estimator import DEFAULT_CHECKPOINT
    from models.evaluation import prepare_native_frames
    from vo.geometry import se3_inverse

    kind, name = source.split(":")
    path = vo_data / name
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    scene = load_eval_scenes(f"{kind}:{path}", 256, options=DataOptions(), min_frames=8).scenes[0]
    window = scene.window(list(rows))
    model, _ = load_model(DEFAULT_CHECKPOINT)

    def frames(level):
        images, K = prepare_native_frames(window, 4 ** level * 256 ** 2)
        return torch.from_numpy(images)[None], torch.from_numpy(K.astype("float32"))[None]

    T = scene.T_world_from_cam
    return model, frames, np.stack([se3_inverse(T[rows[0]]) @ T[r] for r in rows])


def _rotation_errors_deg(geometry, truth) -> list[float]:
    """Each frame's rotation error (degrees) of a one-window solve against ``truth`` (N, 4, 4)."""
    from vo.geometry import geodesic_angle_deg

    return [float(geodesic_angle_deg(geometry.R_world_from_cam[0, i].numpy(), truth[i, :3, :3]))
            for i in range(len(truth))]


@pytest.mark.parametrize("rows", [(30, 11, 10), (30, 11, 10, 43)])
def test_a_finer_octave_keeps_no_chance_solve_on_a_wide_kitti_window(vo_data, rows):
    """kitti_seq1's evaluation sets (30, 11, 10) and (30, 11, 10, 43): 19 m of forward motion, turns under 1°.
    At 1024² (the second finer octave) frames 11 and 10 solve alone on 36 and 48 inliers, 31–36° off, beside a
    strong frame 43 (90 inliers). A finer octave keeps a weak frame only where a second solve agrees, so no frame
    of the window ends more than 5° off."""
    model, frames, truth = _real_window(vo_data, "seq:kitti_seq1", rows)
    alone = model.solve_geometry(*frames(2))
    assert max(e for e, ok in zip(_rotation_errors_deg(alone, truth), alone.solved[0], strict=True) if ok) > 25.0
    g = model.solve_geometry(*frames(0), finer=frames)
    errors = [e for e, ok in zip(_rotation_errors_deg(g, truth), g.solved[0], strict=True) if ok]
    assert max(errors) < 5.0, errors


def test_a_weak_solve_two_octaves_agree_on_registers_a_new_tsukuba_set(vo_data):
    """new_tsukuba's evaluation set (5, 61, 88): frame 61 is 24.6° from the reference, 88 is 33.3° from 61 and
    shares too little of the reference's view for a solve. Frame 61's solve is weak at every octave (12, 23 and
    41 inliers, 3.3°, 2.9° and 0.4° off), so a finer octave left it, and 88 with it, to the rays. The 1024² solve
    agrees with the 512² one within CONFIRM_DEG: 61 is kept and fixes the scale, and 88 takes its rotation through
    61 (77 inliers, confirmed the same way), so every frame ends within 1° (measured 0.4° and 0.4°)."""
    model, frames, truth = _real_window(vo_data, "seq:new_tsukuba", (5, 61, 88))
    g = model.solve_geometry(*frames(0), finer=frames)
    assert g.solved[0].all() and bool(g.scaled[0, 1]), g.solved
    assert max(_rotation_errors_deg(g, truth)) < 1.0, _rotation_errors_deg(g, truth)



def test_a_frame_the_cells_leave_unsolved_joins_through_the_sparse_matches_on_ngp_fox(vo_data):
    """ngp_fox's evaluation set (30, 29, 13): the cells solve frame 29 (333 inliers, 0.4° off) but not frame 13,
    31.6° round from the reference, at any octave. LighterGlue on the 512² frames solves it against both on
    hundreds of inliers, the two agreeing, so it joins within 2° of the truth (measured 0.6° on 400 inliers); its
    solve against the reference, scaled by frame 29's sparse depths of the same keypoints, puts every centre
    within 0.02 (measured 0.005; the window normalised, the farthest at 1)."""
    import numpy as np

    model, frames, truth = _real_window(vo_data, "nerf:ngp_fox", (30, 29, 13))
    cells = model.solve_geometry(*frames(0), finer=frames, sparse=False)
    assert cells.solved[0].tolist() == [True, True, False] and _rotation_errors_deg(cells, truth)[2] > 30.0
    g = model.solve_geometry(*frames(0), finer=frames)
    assert bool(g.determined[0].all())
    errors = _rotation_errors_deg(g, truth)
    assert max(errors) < 2.0 and int(g.inliers[0, 2]) >= 80, errors
    centres = truth[:, :3, 3] / np.linalg.norm(truth[:, :3, 3], axis=1).max()
    assert np.linalg.norm(g.centres[0].numpy() - centres, axis=1).max() < 0.02

@pytest.mark.parametrize(("rows", "joins"), [((30, 10), False), ((14, 0), True)])
def test_a_lone_sparse_solve_joins_only_without_a_rival_on_kitti_seq1(vo_data, monkeypatch, rows, joins):
    """kitti_seq1, 512² (the first finer octave), the second frame made unsolved so that its LighterGlue solve
    against the reference is its only candidate. Frame 10 against 30, 20 frames down the straight road: 124
    inliers but 85° off, and a rotation 15° or more from it explains as many matches (rival share measured
    0.97), so it stays unsolved; without the rival test it would join that far off. Frame 0 against 14: 393
    inliers, 0.7° off, no rival of 0.8 (measured 0.66), so it joins, within 2°."""
    import math

    import models.match_geometry as mg
    from vo.frontend.xfeat import LighterGlueMatcher

    model, frames, truth = _real_window(vo_data, "seq:kitti_seq1", rows)
    images, K = frames(1)
    matcher = LighterGlueMatcher()

    def join():
        g = model.solve_geometry(*frames(0), sparse=False)
        g.solved[0, 1], g.scaled[0, 1], g.component[0, 1] = False, False, 0
        g.R_world_from_cam[0, 1], g.centres[0, 1] = torch.eye(3, dtype=torch.float64), 0.0
        return g, mg.join_unsolved(g, 0, images[0], K[0], matcher)

    g, joined = join()
    assert joined == ([1] if joins else []) and bool(g.solved[0, 1]) == joins
    if joins:
        assert int(g.inliers[0, 1]) >= mg.CHAIN_BELOW and _rotation_errors_deg(g, truth)[1] < 2.0
    else:
        monkeypatch.setattr(mg, "RIVAL_SHARE", math.inf)
        g, joined = join()
        assert joined == [1] and int(g.inliers[0, 1]) >= mg.CHAIN_BELOW and _rotation_errors_deg(g, truth)[1] > 15.0


def _ours_errors(vo_data, name: str, source: str, frames: tuple[int, ...]):
    """The evaluation's `ours` predictor on the set ``frames`` (reference first) of the real sequence ``name``:
    ``(centre errors (N,) in the sequence's scale, relative rotation errors (N·(N−1)/2,) degrees)``."""
    import numpy as np

    from models.data import DataOptions, load_eval_scenes
    from models.evaluation import build_predictors, predictor_batch
    from vo.metrics import camera_centre_errors, relative_rotation_errors_deg, scene_scale

    path = vo_data / name
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    predictors, _, model = build_predictors(None, None, False, "cpu")
    scene = load_eval_scenes(f"{source}:{path}", model.cfg.image_size, options=DataOptions(), min_frames=8).scenes[0]
    order = sorted(frames)
    rows = np.array([[order.index(f) for f in frames]])  # into the window of the frames in order
    window = scene.window(np.array(order))
    T_gt = window.T_world_from_cam[rows]
    T = np.asarray(predictors[0](predictor_batch(predictors[0], window, rows, T_gt, "pad", {}))["ours"])
    return (camera_centre_errors(T[0, :, :3, 3], T_gt[0, :, :3, 3], scene_scale(scene.T_world_from_cam[:, :3, 3])),
            relative_rotation_errors_deg(T[0, :, :3, :3], T_gt[0, :, :3, :3]))


def test_a_component_takes_its_centres_together_on_kitti_seq1(vo_data):
    """kitti_seq1's evaluation set (30, 11, 10) through the evaluation's `ours` predictor: frames 11 and 10 see
    each other (394 inliers) but not the reference, and join as one component through 11's lone solve (135
    inliers, 0.2° off). Only 11 has a solve against the reference that agrees; had it alone taken the matches'
    centre, 10 would have kept the rays' centre in other units (centre errors measured 0.40, 0.02, 0.40 of the
    sequence's scale). Taken together or not at all, every centre is within 0.05 (measured 0.03) and every
    relative rotation within 1°."""
    centres, rotations = _ours_errors(vo_data, "kitti_seq1", "seq", (30, 11, 10))
    assert centres.max() < 0.05, centres
    assert rotations.max() < 1.0, rotations


def test_a_frame_solved_through_a_located_one_takes_its_scale_on_new_tsukuba(vo_data):
    """new_tsukuba's evaluation set (25, 58, 89): 89's rotation is kept through frame 58 (53 inliers at 1024²), so
    its direct solve's centre is not this rotation's. 58's cells in 3-D, tracked into 89 and triangulated again on
    that solve's unit baseline, give the distance (:func:`models.match_geometry._centre_through`); with the rays'
    centre for 89 the set's centre errors were 0.47, 0.03, 0.47 of the sequence's scale, now all under 0.05
    (measured 0.006, 0.016, 0.010), every relative rotation within 3° (measured 2.6°)."""
    centres, rotations = _ours_errors(vo_data, "new_tsukuba", "seq", (25, 58, 89))
    assert centres.max() < 0.05, centres
    assert rotations.max() < 3.0, rotations


def test_a_centre_known_in_direction_only_stays_on_its_half_line_on_new_tsukuba(vo_data):
    """new_tsukuba's evaluation set (5, 61, 88): 61 is solved against the reference on 41 inliers (at 1024²) and
    seeds the scale; 88 only through 61 (77 inliers), and the cells 61 shares with the reference are out of 88's
    view (1 of 28 tracks into it), so the three views fix 88's direction from 61 but not its distance. With the
    rays' centre for 88 the set's centre errors were 0.60, 0.03, 0.60 of the sequence's scale; projected onto
    that half-line (:meth:`MatchGeometry.centres_given`) they are all under 0.2 (measured 0.00, 0.14, 0.14), with
    every relative rotation within 1° (measured 0.4°)."""
    centres, rotations = _ours_errors(vo_data, "new_tsukuba", "seq", (5, 61, 88))
    assert centres.max() < 0.2, centres
    assert rotations.max() < 1.0, rotations


FOX_ROWS = (64, 18, 32, 34, 21, 24, 27, 17)  # an ngp_fox evaluation set: two far frames (32, 34), five well seen


@pytest.fixture(scope="module")
def fox_geometry(vo_data):
    """The match geometry of :data:`FOX_ROWS` at the finer octaves and its errors against the truth:
    ``(geometry, rotation errors (8,) degrees, centre errors (8,))``, the centres in frame 0's frame with the
    farthest at 1 (the geometry's normalisation)."""
    import numpy as np

    model, frames, truth = _real_window(vo_data, "nerf:ngp_fox", FOX_ROWS)
    g = model.solve_geometry(*frames(0), finer=frames)
    centres = truth[:, :3, 3] / np.linalg.norm(truth[:, :3, 3], axis=1).max()
    return g, np.array(_rotation_errors_deg(g, truth)), np.linalg.norm(g.centres[0].numpy() - centres, axis=1)


def test_a_well_seen_frame_is_located_through_a_better_seen_one_on_ngp_fox(fox_geometry):
    """Solved against the reference alone, frames 18 and 17 of :data:`FOX_ROWS` come out 15° and 19° off on 95
    and 86 inliers (the true pose explains as many matches). A frame the reference sees 1.5× better (21, 24 and
    27: 129–267 inliers, right within 1.3°) that sees them 1.5× better too disagrees, so they take that path and
    end within 3° (measured 0.1° and 1.7°)."""
    g, errors, _ = fox_geometry
    well_seen = [1, 4, 5, 6, 7]  # frames 18, 21, 24, 27, 17
    assert g.solved[0, well_seen].all() and max(errors[i] for i in well_seen) < 3.0, errors


def test_far_frames_are_registered_through_the_located_poses_on_ngp_fox(fox_geometry):
    """The far frames 32 and 34 of :data:`FOX_ROWS` (under 80 inliers) are registered by triangulating through
    the well-seen frames. Through frame 21's direct solve (1.2° off, confirmed by the wider path within 3°) they
    came out 37.5° and 67.3° off, the farthest centre 1.1 off; through its located pose 1.6° and 2.2°, and every
    centre within 0.04 (bounds: 3° and 0.1, the evaluation's centre threshold)."""
    g, errors, centre_errors = fox_geometry
    assert g.determined[0].all()
    assert errors[2] < 3.0 and errors[3] < 3.0, errors
    assert centre_errors.max() < 0.1, centre_errors


def test_a_window_determined_on_weak_frames_is_solved_again_finer_on_ngp_fox(vo_data):
    """ngp_fox's set (64, 18, 21, 27): at 256² every frame is solved and scaled, but two on 48–49 inliers, and all
    6–8° off (18 too, on 147: the solve is ill-conditioned). A window with a frame under CHAIN_BELOW inliers is
    solved again finer; at 512² and 1024² the frames are strong and within 1.2° (measured 0.2°, 1.2°, 0.2°), so
    the retry ends with every frame trusted and within 2°."""
    model, frames, truth = _real_window(vo_data, "nerf:ngp_fox", (64, 18, 21, 27))
    coarse = model.solve_geometry(*frames(0))
    errors = _rotation_errors_deg(coarse, truth)
    assert coarse.determined.all() and not coarse.trusted.all() and max(errors) > 5.0, errors
    g = model.solve_geometry(*frames(0), finer=frames)
    errors = _rotation_errors_deg(g, truth)
    assert g.trusted.all() and max(errors) < 2.0, errors
