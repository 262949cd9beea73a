"""Exports read back by the real tools' readers (pycolmap, the project's own transforms.json and COLMAP readers,
gtsam.readG2o), the per-edge graph errors against hand-computed values, and ``vo run`` / ``vo export-poses`` /
``vo compare graph.g2o`` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import gtsam
import numpy as np
import pytest
from rrd_rows import read_rows, with_component
from test_readers import random_poses, textured, write_rgb

from pipelines.cli import main as vo_main
from vo.errors import InputError
from vo.export.colmap import Landmarks, write_colmap_model
from vo.export.g2o import read_g2o, write_g2o
from vo.export.nerfstudio import write_transforms_json
from vo.frames import CameraIntrinsics
from vo.geometry import relative_pose, se3_from_Rt, se3_inverse, so3_exp
from vo.graph.edge_errors import edge_errors, scale_to_estimate
from vo.readers import open_sequence
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout
from vo.trajio import read_tum

W, H = 64, 48


def image_files(folder: Path, rng, n: int) -> list[Path]:
    paths = [folder / f"{k:04d}.png" for k in range(n)]
    for p in paths:
        write_rgb(p, textured(rng))
    return paths


def test_colmap_export_read_by_pycolmap_with_landmarks(tmp_path, rng):
    pycolmap = pytest.importorskip("pycolmap")
    n = 5
    images = image_files(tmp_path / "seq" / "rgb", rng, n)
    K = CameraIntrinsics(50.0, 52.0, 31.0, 23.5, W, H)
    T = random_poses(rng, n)
    T[:, :3, 3] *= 0.1
    # Landmarks in front of every camera; observations are their exact projections (OpenCV pixels).
    X = np.stack([T[k % n, :3, :3] @ np.array([0.1 * (k % 3), -0.05 * (k % 2), 3.0 + 0.1 * k]) + T[k % n, :3, 3]
                  for k in range(12)])
    obs = []
    for m, x in enumerate(X):
        for f in range(n):
            p = se3_inverse(T[f]) @ np.append(x, 1.0)
            if p[2] > 0:
                uv = K.K @ p[:3]
                obs.append((m, 100 + f, uv[0] / uv[2], uv[1] / uv[2]))
    landmarks = Landmarks(X, np.tile([10, 20, 30], (len(X), 1)), np.array(obs))
    model = write_colmap_model(tmp_path / "proj", K, images, np.arange(100, 100 + n), T, landmarks)
    assert model == tmp_path / "proj" / "sparse" / "0"
    assert (tmp_path / "proj" / "images").resolve() == (tmp_path / "seq" / "rgb").resolve()

    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_images() == n and rec.num_points3D() == len(X)
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (W, H)
    np.testing.assert_allclose(cam.params, [50.0, 52.0, 31.5, 24.0], atol=0)  # COLMAP's pixel centres at .5
    for image in rec.images.values():
        k = int(image.name.removesuffix(".png"))
        np.testing.assert_allclose(image.cam_from_world().matrix(), se3_inverse(T[k])[:3], atol=1e-12)
        assert (tmp_path / "proj" / "images" / image.name).is_file()
    assert sum(len(p.track.elements) for p in rec.points3D.values()) == len(obs)
    for pid, p in rec.points3D.items():
        np.testing.assert_allclose(p.xyz, X[pid - 1], atol=1e-12)
        assert tuple(p.color) == (10, 20, 30)
    assert rec.compute_mean_reprojection_error() < 1e-9  # poses, intrinsics and 2-D points agree

    # The project's own COLMAP reader reads the exported project back to the same cameras.
    reader = open_sequence(tmp_path / "proj")
    assert (reader.intrinsics.fx, reader.intrinsics.cx, reader.intrinsics.cy) == (50.0, 31.0, 23.5)
    for k in range(n):
        np.testing.assert_allclose(reader.ground_truth[k], T[k], atol=1e-12)


def test_colmap_export_distortion_models(tmp_path, rng):
    images = image_files(tmp_path / "i", rng, 3)
    T = random_poses(rng, 3)
    for dist, model in (((0.01, -0.02, 0.001, 0.002), "OPENCV"), ((0.01, -0.02, 0.001, 0.002, 0.003), "FULL_OPENCV")):
        K = CameraIntrinsics(50.0, 50.0, 31.5, 23.5, W, H, dist)
        root = tmp_path / model
        write_colmap_model(root, K, images, np.arange(3), T)
        line = (root / "sparse" / "0" / "cameras.txt").read_text().splitlines()[-1].split()
        assert line[1] == model
        reader = open_sequence(root)
        assert reader.source_intrinsics.distortion == dist + (0.0,) * (0 if len(dist) == 4 else 3)
        np.testing.assert_allclose(reader.ground_truth[2], T[2], atol=1e-12)


def test_nerfstudio_export_round_trip(tmp_path, rng):
    n = 4
    images = image_files(tmp_path / "seq" / "images", rng, n)
    K = CameraIntrinsics(45.0, 44.0, 31.25, 23.75, W, H, (0.01, -0.02, 0.001, 0.0005))
    T = random_poses(rng, n)
    path = write_transforms_json(tmp_path / "ns" / "transforms.json", K, images, T)
    d = json.loads(path.read_text())
    assert d["camera_model"] == "OPENCV" and (d["cx"], d["cy"]) == (31.75, 24.25)  # corner-origin pixels
    assert d["frames"][0]["file_path"] == "../seq/images/0000.png"
    gl = np.array(d["frames"][1]["transform_matrix"])
    np.testing.assert_allclose(gl[:3, 2], -T[1, :3, 2], atol=0)  # OpenGL looks down −z
    reader = open_sequence(path)
    assert reader.source_intrinsics == K
    for k in range(n):
        np.testing.assert_allclose(reader.ground_truth[k], T[k], atol=1e-14)
    assert [p.resolve() for p in reader.image_paths] == [p.resolve() for p in images]


def test_g2o_written_by_gtsam_and_read_back(tmp_path, rng):
    T = random_poses(rng, 4)
    edges = [(3, 5), (5, 9), (3, 9), (9, 12)]
    ids = [3, 5, 9, 12]
    est = dict(zip(ids, T, strict=True))
    sig = np.array([0.01, 0.02, 0.03, 0.1, 0.2, 0.3])
    meas = [(i, j, relative_pose(est[i], est[j]), sig) for i, j in edges]
    path = write_g2o(tmp_path / "graph.g2o", meas, est)
    graph, values = gtsam.readG2o(str(path), True)
    assert graph.size() == 4 and sorted(values.keys()) == ids
    for k, (i, j) in enumerate(edges):
        f = graph.at(k)
        assert list(f.keys()) == [i, j]
        np.testing.assert_allclose(f.measured().matrix(), meas[k][2], atol=2e-5)  # 6 significant digits
        np.testing.assert_allclose(f.noiseModel().sigmas(), sig, rtol=1e-5)
    m2, e2 = read_g2o(path)
    assert [(i, j) for i, j, _ in m2] == edges
    np.testing.assert_allclose(e2[9], est[9], atol=2e-5)

    bad = tmp_path / "bad.g2o"
    bad.write_text(path.read_text().replace("EDGE_SE3:QUAT 5 9", "EDGE_SE3:QUAT 5 nine", 1))
    with pytest.raises(InputError, match=r"line \d+: not a number") as err:
        read_g2o(bad)
    assert str(bad) in str(err.value)
    bad.write_text("VERTEX_SE2 0 0 0 0\n")
    with pytest.raises(InputError, match="VERTEX_SE2 is not a 3-D g2o entry"):
        read_g2o(bad)


def test_edge_errors_by_hand():
    """Ground truth, a graph at scale 2, and measurements with known errors: 3° about an axis and a translation
    off by a known vector."""
    gt = {0: np.eye(4), 1: se3_from_Rt(so3_exp(np.array([0.0, 0.2, 0.0])), np.array([1.0, 0.0, 0.0])),
          2: se3_from_Rt(so3_exp(np.array([0.1, 0.0, 0.3])), np.array([1.0, 2.0, 0.5])),
          3: se3_from_Rt(np.eye(3), np.array([0.0, 0.0, 3.0]))}
    s = 2.0
    est = {i: se3_from_Rt(T[:3, :3], s * T[:3, 3]) for i, T in gt.items()}
    assert scale_to_estimate(est, gt) == pytest.approx(s, abs=1e-12)
    true01 = relative_pose(est[0], est[1])
    bad_rot = true01.copy()
    bad_rot[:3, :3] = true01[:3, :3] @ so3_exp(np.array([0.0, 0.0, np.deg2rad(3.0)]))
    true12 = relative_pose(est[1], est[2])
    bad_t = true12.copy()
    bad_t[:3, 3] += np.array([0.3, -0.4, 0.0])  # off by 0.5 in estimate units
    meas = [(0, 1, bad_rot), (1, 2, bad_t), (2, 3, relative_pose(est[2], est[3])), (3, 7, np.eye(4))]
    errors = edge_errors(meas, gt, s)
    assert errors.skipped == 1 and errors.edges.tolist() == [[0, 1], [1, 2], [2, 3]]
    np.testing.assert_allclose(errors.rotation_deg, [3.0, 0.0, 0.0], atol=1e-9)
    length12 = s * np.linalg.norm(relative_pose(gt[1], gt[2])[:3, 3])
    np.testing.assert_allclose(errors.translation_pct, [0.0, 100 * 0.5 / length12, 0.0], atol=1e-9)
    np.testing.assert_allclose(errors.length[0], 2.0, atol=1e-12)
    assert errors.worst(1, "rotation").tolist() == [0] and errors.worst(1, "translation").tolist() == [1]
    np.testing.assert_allclose(errors.severity(), [0.6, 100 * 0.5 / length12 / 20, 0.0], atol=1e-9)
    with pytest.raises(InputError, match="covers 2 of the graph's poses"):
        scale_to_estimate({0: est[0], 1: est[1]}, gt)


# --------------------------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("run")
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=24, width=160, height=120, seed=5)
    seq = write_tum_layout(generate_sequence(cfg), root / "synthetic")
    out, rrd = root / "out", root / "x.rrd"
    rc = vo_main(["run", str(seq), "--frontend", "oracle", "--out", str(out), "--no-progress", "--save", str(rrd),
                  "--export-colmap", str(root / "colmap"), "--export-nerfstudio", str(root / "ns" / "t.json")])
    assert rc == 0
    return dict(root=root, seq=seq, out=out, rrd=rrd)


def test_run_writes_graph_and_exports(run, capsys):
    out, root = run["out"], run["root"]
    t, T = read_tum(out / "trajectory.tum")
    measurements, estimate = read_g2o(out / "graph.g2o")
    graph, _ = gtsam.readG2o(str(out / "graph.g2o"), True)
    assert graph.size() == len(measurements) == json.loads((out / "summary.json").read_text())["graph_edges"]
    np.testing.assert_allclose(np.stack([estimate[i] for i in sorted(estimate)])[:, :3, 3],
                               T[:, :3, 3], atol=1e-4 * (1 + np.abs(T[:, :3, 3]).max()))
    ns = open_sequence(root / "ns" / "t.json")
    np.testing.assert_allclose(np.stack([ns.ground_truth[k] for k in range(len(T))]), T, atol=1e-8)
    cm = open_sequence(root / "colmap")
    np.testing.assert_allclose(np.stack([cm.ground_truth[k] for k in range(len(T))]), T, atol=1e-8)

    # vo export-poses from the run folder alone writes the same model.
    assert vo_main(["export-poses", str(out), "--to", "colmap"]) == 0
    assert (out / "colmap" / "sparse" / "0" / "images.txt").read_text().splitlines()[4].split()[9] == \
        (root / "colmap" / "sparse" / "0" / "images.txt").read_text().splitlines()[4].split()[9]
    assert vo_main(["export-poses", str(out), "--to", "nerfstudio"]) == 0
    again = open_sequence(out / "transforms.json")
    np.testing.assert_allclose(again.ground_truth[5], T[5], atol=1e-8)


def test_compare_graph_with_ground_truth(run, capsys, tmp_path):
    out, seq = run["out"], run["seq"]
    capsys.readouterr()
    js = tmp_path / "edges.json"
    assert vo_main(["compare", str(out / "graph.g2o"), str(seq), "--json", str(js), "--worst", "3"]) == 0
    text = capsys.readouterr().out
    assert "worst 3 edges by rotation" in text
    d = json.loads(js.read_text())
    assert d["edges"] == len(read_g2o(out / "graph.g2o")[0]) and d["skipped"] == 0
    # The oracle's measurements are the ground truth: only the file's 6 digits remain.
    assert d["rotation_deg"]["max"] < 1e-3 and d["translation_pct"]["max"] < 1e-2
    assert d["solved"]["edges"] == d["edges"] and d["solved"]["rotation_deg"]["max"] < 1e-3
    assert "solved poses over the same edges" in text
    # A TUM ground truth is matched through frames.json.
    assert vo_main(["compare", str(out / "graph.g2o"), str(seq / "groundtruth.txt"), "--json", str(js)]) == 0
    assert json.loads(js.read_text())["edges"] == d["edges"]


def test_recording_colours_edges_by_error(run):
    rows = read_rows(run["rrd"])
    edges = with_component(rows["/world/graph/edges"], "LineStrips3D:colors")
    last = edges[-1]
    assert last["LineStrips3D:labels"] is not None and "°" in last["LineStrips3D:labels"][0]
    rot = with_component(rows["/metrics/graph/rotation_deg"], "Scalars:scalars")
    n_edges = json.loads((run["out"] / "summary.json").read_text())["graph_edges"]
    assert [r["edge"] for r in rot] == list(range(n_edges))
    assert max(r["Scalars:scalars"][0] for r in rot) < 1e-6  # oracle measurements: no error
    colours = last["LineStrips3D:colors"]
    assert all((c >> 24) & 0xFF == 0 and (c >> 16) & 0xFF == 255 for c in colours)  # all green


def test_export_bad_inputs(tmp_path, run):
    assert vo_main(["export-poses", str(tmp_path), "--to", "colmap"]) == 2
    with pytest.raises(InputError, match="no frames.json"):
        from vo.export.poses import export_run_dir

        export_run_dir(tmp_path, "colmap")
    (tmp_path / "graph.g2o").write_text((run["out"] / "graph.g2o").read_text())
    with pytest.raises(InputError, match="needs the frames.json"):
        from argparse import Namespace

        from pipelines.compare import compare_graph

        compare_graph(Namespace(est=tmp_path / "graph.g2o", gt=run["seq"] / "groundtruth.txt", format_gt=None,
                                max_diff=0.02, worst=3, sort="rotation", json=None))


def test_landmarks_triangulation_and_distortion(rng):
    import cv2

    from vo.export.landmarks import distort_observations, triangulate_dlt

    K = np.array([[300.0, 0, 160], [0, 310.0, 120], [0, 0, 1]])
    T = random_poses(rng, 4)
    X = T[0, :3, :3] @ np.array([0.2, -0.1, 4.0]) + T[0, :3, 3]
    P = np.stack([K @ se3_inverse(Ti)[:3] for Ti in T])
    x = P @ np.append(X, 1.0)
    np.testing.assert_allclose(triangulate_dlt(P, x[:, :2] / x[:, 2:]), X, atol=1e-9)
    dist = (0.05, -0.02, 0.001, 0.002)
    uv = np.array([[10.0, 20.0], [160.0, 120.0], [300.0, 200.0]])
    lm = distort_observations(Landmarks(np.zeros((1, 3)), np.zeros((1, 3), np.uint8),
                                        np.column_stack([np.zeros(3), np.zeros(3), uv])), K, dist)
    back = cv2.undistortPoints(lm.observations[:, 2:4].reshape(-1, 1, 2), K, np.array(dist), P=K).reshape(-1, 2)
    np.testing.assert_allclose(back, uv, atol=1e-3)
    np.testing.assert_allclose(lm.observations[1, 2:4], [160.0, 120.0], atol=1e-9)  # the centre stays


def test_classical_front_end_landmarks_in_points3d(tmp_path):
    """The classical front-end's tracks become COLMAP points whose reprojection agrees with the exported cameras."""
    pycolmap = pytest.importorskip("pycolmap")
    from vo.api import FrontendOptions, run_vo

    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=30, width=320, height=240, seed=3)
    seq = write_tum_layout(generate_sequence(cfg), tmp_path / "s")
    run = run_vo(seq, FrontendOptions("opencv"), out_dir=tmp_path / "o", record=False,
                 export_colmap=tmp_path / "c")
    assert run.outputs["landmarks"] == tmp_path / "o" / "landmarks.npz"
    rec = pycolmap.Reconstruction(str(tmp_path / "c" / "sparse" / "0"))
    assert rec.num_images() == 30 and rec.num_points3D() > 100 and rec.compute_mean_track_length() > 3
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1.0  # px, at 320x240
    assert vo_main(["export-poses", str(tmp_path / "o"), "--to", "colmap"]) == 0  # from the run folder alone
    again = pycolmap.Reconstruction(str(tmp_path / "o" / "colmap" / "sparse" / "0"))
    assert again.num_points3D() == rec.num_points3D()


def test_video_frames_are_written_for_the_exports(tmp_path):
    import cv2
    import yaml

    seq = generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=16, width=160, height=120, seed=2))
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (160, 120))
    for image in seq.images:
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    writer.release()
    K = seq.K
    (tmp_path / "walk.yaml").write_text(yaml.safe_dump({"fx": float(K[0, 0]), "fy": float(K[1, 1]),
                                                        "cx": float(K[0, 2]), "cy": float(K[1, 2])}))
    out = tmp_path / "out"
    assert vo_main(["run", str(video), "--frontend", "opencv", "--out", str(out), "--no-record", "--no-progress",
                    "--export-nerfstudio", str(tmp_path / "ns" / "transforms.json")]) == 0
    _, T = read_tum(out / "trajectory.tum")
    ns = open_sequence(tmp_path / "ns" / "transforms.json")
    assert len(ns) == 16 and ns.intrinsics.fx == K[0, 0]
    np.testing.assert_allclose(np.stack([ns.ground_truth[k] for k in range(16)]), T, atol=1e-8)
    frame5 = [f for f in ns][5].image
    cap = cv2.VideoCapture(str(video))
    for _ in range(6):
        ok, bgr = cap.read()
    np.testing.assert_array_equal(frame5, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))  # the video's own frame 5
    # frames.json now points at the written frames: the run folder alone exports again.
    assert vo_main(["export-poses", str(out), "--to", "colmap"]) == 0
    assert open_sequence(out / "colmap").ground_truth[3] is not None


def test_compare_graph_with_kitti_ground_truth_and_sim3_graph(run, tmp_path, capsys):
    from vo.trajio import write_kitti

    seq = open_sequence(run["seq"])
    write_kitti(tmp_path / "gt.kitti", np.stack([seq.ground_truth[i] for i in range(len(seq))]))
    js = tmp_path / "e.json"
    assert vo_main(["compare", str(run["out"] / "graph.g2o"), str(tmp_path / "gt.kitti"), "--json", str(js)]) == 0
    d = json.loads(js.read_text())
    assert d["skipped"] == 0 and d["rotation_deg"]["max"] < 1e-3
    # A Sim(3) graph is written with the rigid part of its measurements and poses.
    out = tmp_path / "sim3"
    assert vo_main(["run", str(run["seq"]), "--frontend", "oracle", "--sim3", "--out", str(out), "--no-record",
                    "--no-progress"]) == 0
    graph, values = gtsam.readG2o(str(out / "graph.g2o"), True)
    assert graph.size() == json.loads((out / "summary.json").read_text())["graph_edges"] and values.size() > 0
    assert vo_main(["compare", str(out / "graph.g2o"), str(run["seq"]), "--json", str(js)]) == 0
    assert json.loads(js.read_text())["translation_pct"]["max"] < 1e-2


def test_export_frames_gives_pinhole_cameras_for_distorted_inputs(run, tmp_path):
    import yaml

    seq = open_sequence(run["seq"])
    K = seq.intrinsics
    calib = tmp_path / "calib.yaml"
    calib.write_text(yaml.safe_dump({"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
                                     "distortion": [0.05, -0.01, 0.0, 0.0]}))
    base = ["run", str(run["seq"]), "--frontend", "oracle", "--intrinsics", str(calib), "--no-record",
            "--no-progress"]
    assert vo_main([*base, "--out", str(tmp_path / "raw"), "--export-colmap", str(tmp_path / "c_raw")]) == 0
    line = (tmp_path / "c_raw" / "sparse" / "0" / "cameras.txt").read_text().splitlines()[-1].split()
    assert line[1] == "OPENCV" and [float(v) for v in line[8:]] == [0.05, -0.01, 0.0, 0.0]  # the files as they are
    assert vo_main([*base, "--out", str(tmp_path / "und"), "--export-colmap", str(tmp_path / "c_und"),
                    "--export-frames"]) == 0
    line = (tmp_path / "c_und" / "sparse" / "0" / "cameras.txt").read_text().splitlines()[-1].split()
    assert line[1] == "PINHOLE" and float(line[4]) == K.fx
    written = sorted((tmp_path / "und" / "images").glob("frame_*.png"))
    assert len(written) == len(seq)
    undistorted = next(iter(open_sequence(run["seq"], intrinsics=calib))).image
    np.testing.assert_array_equal(next(iter(open_sequence(tmp_path / "c_und"))).image, undistorted)
