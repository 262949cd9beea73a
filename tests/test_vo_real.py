"""``vo run`` with the default (network) front-end on real sequences (``VO_DATA``): the trajectory's Sim(3) ATE.

The bounds sit above the figures measured when the default was chosen (new_tsukuba 0.46 %, kitti_seq1 0.14 % of
the path, with the local bundle adjustment; 1.24 % and 0.19 % without it) and at or under the project's targets,
so a change that loses the window-to-window scale fails here.
"""

from __future__ import annotations

import pytest
import torch

from vo.api import FrontendOptions, open_sequence, run_vo

torch.set_num_threads(1)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "bound"), [("new_tsukuba", 0.75), ("kitti_seq1", 0.25)])
def test_default_front_end_on_a_real_sequence(vo_data, tmp_path, name, bound):
    path = vo_data / name
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    run = run_vo(open_sequence(path), FrontendOptions(), out_dir=tmp_path / name, record=False)
    ate = run.summary["metrics"]["ate"]
    assert ate["alignment"] == "sim3" and ate["count"] == len(open_sequence(path))
    assert ate["percent_of_path"] < bound, ate["percent_of_path"]
    assert run.summary["refine"]["windows"] == run.summary["windows"]  # every window was adjusted


@pytest.mark.parametrize("rows", [(30, 11, 10), (30, 11, 10, 43)])
def test_a_finer_octave_keeps_no_chance_solve_on_a_wide_kitti_window(vo_data, rows):
    """kitti_seq1's evaluation sets (30, 11, 10) and (30, 11, 10, 43): 19 m of forward motion, turns under 1°.
    At 1024² (the second finer octave) frames 11 and 10 solve alone on 36 and 48 inliers, 31–36° off, beside a
    strong frame 43 (90 inliers). A finer octave keeps a weak frame only where a second solve agrees, so no frame
    of the window ends more than 5° off."""
    from models.checkpoint import load_model
    from models.data import DataOptions, load_eval_scenes
    from models.estimator import DEFAULT_CHECKPOINT
    from models.evaluation import prepare_native_frames
    from vo.geometry import geodesic_angle_deg, se3_inverse

    path = vo_data / "kitti_seq1"
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    scene = load_eval_scenes(f"seq:{path}", 256, options=DataOptions(), min_frames=8).scenes[0]
    window = scene.window(list(rows))
    model, _ = load_model(DEFAULT_CHECKPOINT)

    def frames(level):
        images, K = prepare_native_frames(window, 4 ** level * 256 ** 2)
        return torch.from_numpy(images)[None], torch.from_numpy(K.astype("float32"))[None]

    alone = model.solve_geometry(*frames(2))
    T = scene.T_world_from_cam
    truth = [se3_inverse(T[rows[0]]) @ T[r] for r in rows]
    assert max(float(geodesic_angle_deg(alone.R_world_from_cam[0, i].numpy(), truth[i][:3, :3]))
               for i in range(1, len(rows)) if alone.solved[0, i]) > 25.0
    g = model.solve_geometry(*frames(0), finer=frames)
    errors = [float(geodesic_angle_deg(g.R_world_from_cam[0, i].numpy(), truth[i][:3, :3]))
              for i in range(1, len(rows)) if g.solved[0, i]]
    assert max(errors, default=0.0) < 5.0, errors


def test_a_well_seen_frame_is_located_through_a_better_seen_one_on_ngp_fox(vo_data):
    """ngp_fox's evaluation set (64, 18, 32, 34, 21, 24, 27, 17), finished at the finer octaves. Solved against
    the reference alone, frames 18 and 17 come out 15° and 19° off on 95 and 86 inliers (the true pose explains as
    many matches). A frame the reference sees 1.5× better (21, 24 and 27: 129–267 inliers, right within 1.3°)
    that sees them 1.5× better too disagrees, so they take that path and end within 3° (measured 0.1° and 1.7°).
    (The far frames 32 and 34, on 46 and 39 inliers, stay 37° and 67° off.)"""
    from models.checkpoint import load_model
    from models.data import DataOptions, load_eval_scenes
    from models.estimator import DEFAULT_CHECKPOINT
    from models.evaluation import prepare_native_frames
    from vo.geometry import geodesic_angle_deg, se3_inverse

    path = vo_data / "ngp_fox"
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    scene = load_eval_scenes(f"nerf:{path}", 256, options=DataOptions(), min_frames=8).scenes[0]
    rows = [64, 18, 32, 34, 21, 24, 27, 17]
    window = scene.window(rows)
    model, _ = load_model(DEFAULT_CHECKPOINT)

    def frames(level):
        images, K = prepare_native_frames(window, 4 ** level * 256 ** 2)
        return torch.from_numpy(images)[None], torch.from_numpy(K.astype("float32"))[None]

    g = model.solve_geometry(*frames(0), finer=frames)
    T = scene.T_world_from_cam
    truth = [se3_inverse(T[rows[0]]) @ T[r] for r in rows]
    errors = [float(geodesic_angle_deg(g.R_world_from_cam[0, i].numpy(), truth[i][:3, :3])) for i in range(8)]
    well_seen = [1, 4, 5, 6, 7]  # frames 18, 21, 24, 27, 17
    assert g.solved[0, well_seen].all() and max(errors[i] for i in well_seen) < 3.0, errors
