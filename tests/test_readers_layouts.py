"""NeRF-synthetic splits, 7-Scenes sequences and COLMAP models, written here in each dataset's real layout."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_readers import assert_names, look_at_opengl, random_poses, textured, write_rgb, write_yaml

from vo.errors import ConfigError, InputError
from vo.geometry import quat_wxyz_from_rotmat, se3_inverse
from vo.readers import SequenceFormat, detect_format, open_sequence

REPO = Path(__file__).resolve().parents[1]
W, H = 64, 48


# --------------------------------------------------------------------------------------------- NeRF-synthetic


def write_nerf_synthetic(folder: Path, rng, counts=None) -> dict[str, list[np.ndarray]]:
    """Blender layout: transforms_<split>.json with camera_angle_x, ./<split>/r_<k> without extension, RGBA."""
    counts = counts or {"train": 3, "val": 2, "test": 2}
    poses = {}
    for split, n in counts.items():
        frames, Ts = [], []
        for k in range(n):
            rgba = np.dstack([textured(rng), np.full((H, W), 255, np.uint8)])
            rgba[: H // 2, :, 3] = 0  # transparent top half (Blender writes black there)
            rgba[: H // 2, :, :3] = 0
            rgba[H // 2:, : W // 4, 3] = 128  # half-transparent strip
            (folder / split).mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(folder / split / f"r_{k}.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
            eye = np.array([4.0 * np.cos(k + len(split)), 4.0 * np.sin(k + len(split)), 1.0 + 0.1 * k])
            T = look_at_opengl(eye, np.zeros(3))
            Ts.append(T)
            frames.append({"file_path": f"./{split}/r_{k}", "rotation": 0.0126, "transform_matrix": T.tolist()})
        (folder / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.6911, "frames": frames}))
        poses[split] = Ts
    return poses


def test_nerf_synthetic_splits_and_white_background(tmp_path, rng):
    poses = write_nerf_synthetic(tmp_path / "lego", rng)
    assert detect_format(tmp_path / "lego") is SequenceFormat.NERF
    reader = open_sequence(tmp_path / "lego")  # train by default
    assert reader.name == "lego-train" and len(reader) == 3
    K = reader.intrinsics
    assert K.fx == pytest.approx(0.5 * W / np.tan(0.5 * 0.6911), abs=1e-12) and (K.cx, K.cy) == (31.5, 23.5)
    for k in range(3):
        np.testing.assert_allclose(reader.ground_truth[k], poses["train"][k] @ np.diag([1.0, -1, -1, 1]),
                                   atol=1e-12)
    frame = next(iter(reader))
    raw = cv2.cvtColor(cv2.imread(str(tmp_path / "lego" / "train" / "r_0.png"), cv2.IMREAD_UNCHANGED),
                       cv2.COLOR_BGRA2RGBA)
    assert (frame.image[: H // 2] == 255).all()  # transparent → white
    np.testing.assert_array_equal(frame.image[H // 2:, W // 4:], raw[H // 2:, W // 4:, :3])  # opaque unchanged
    a = 128 / 255
    expected = np.rint(raw[H // 2:, : W // 4, :3] * a + 255 * (1 - a))
    np.testing.assert_array_equal(frame.image[H // 2:, : W // 4], expected)  # rgb·a + white·(1 − a)

    test = open_sequence(tmp_path / "lego", split="test")
    assert test.name == "lego-test" and len(test) == 2
    np.testing.assert_allclose(test.ground_truth[1], poses["test"][1] @ np.diag([1.0, -1, -1, 1]), atol=1e-12)
    every = open_sequence(tmp_path / "lego", split="all")
    assert len(every) == 7 and every.name == "lego-all"
    np.testing.assert_allclose(every.ground_truth[3], poses["val"][0] @ np.diag([1.0, -1, -1, 1]), atol=1e-12)
    assert [Path(p).parent.name for p in every.image_paths] == ["train"] * 3 + ["val"] * 2 + ["test"] * 2


def test_nerf_synthetic_bad_inputs(tmp_path, rng):
    write_nerf_synthetic(tmp_path / "s", rng, {"train": 2, "test": 1})
    with pytest.raises(InputError, match=r"no transforms_val.json \(has train, test\)") as err:
        open_sequence(tmp_path / "s", split="val")
    assert_names(err, tmp_path / "s")
    with pytest.raises(ConfigError, match="unknown split 'dev'"):
        open_sequence(tmp_path / "s", split="dev")
    with pytest.raises(ConfigError, match="--split needs a folder"):
        open_sequence(tmp_path / "s" / "transforms_train.json", split="train")
    d = json.loads((tmp_path / "s" / "transforms_test.json").read_text())
    d["camera_angle_x"] = 0.5
    (tmp_path / "s" / "transforms_test.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="intrinsics differ from transforms_train.json") as err:
        open_sequence(tmp_path / "s", split="all")
    assert_names(err, tmp_path / "s" / "transforms_test.json")
    (tmp_path / "s" / "train" / "r_1.png").unlink()
    with pytest.raises(InputError, match=r"frame 1: image ./train/r_1 not found") as err:
        open_sequence(tmp_path / "s")
    assert_names(err, tmp_path / "s" / "transforms_train.json")


def test_eval_nerf_source_reads_a_split_folder(tmp_path, rng):
    from models.data.sources import load_eval_scenes

    write_nerf_synthetic(tmp_path / "lego", rng, {"train": 8, "val": 1, "test": 1})
    scenes = load_eval_scenes(f"nerf:{tmp_path / 'lego'}", 32, min_frames=8)
    assert len(scenes.scenes) == 1 and scenes.scenes[0].num_frames == 8


# --------------------------------------------------------------------------------------------- 7-Scenes


def write_seven_scenes(folder: Path, rng, n=4, suffix=".png", noise=5e-4) -> np.ndarray:
    """seq-01 layout: frame-XXXXXX.color.png, .depth.png (16-bit), .pose.txt (printed as the dataset does)."""
    folder.mkdir(parents=True)
    T = random_poses(rng, n)
    for k in range(n):
        write_rgb(folder / f"frame-{k:06d}.color{suffix}", textured(rng, 640, 480))
        cv2.imwrite(str(folder / f"frame-{k:06d}.depth.png"), np.full((480, 640), 1500, np.uint16))
        M = T[k].copy()
        M[:3, :3] += rng.normal(scale=noise, size=(3, 3))  # not quite orthonormal, as in the dataset
        (folder / f"frame-{k:06d}.pose.txt").write_text(
            "\n".join("\t".join(f"{v:.7e}" for v in row) + "\t" for row in M) + "\n")
    return T


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_seven_scenes_sequence(tmp_path, rng, suffix):
    seq = tmp_path / "chess" / "seq-01"
    T = write_seven_scenes(seq, rng, suffix=suffix)
    assert detect_format(seq) is SequenceFormat.SEVEN_SCENES
    reader = open_sequence(seq)
    assert reader.name == "chess-seq-01" and len(reader) == 4
    K = reader.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (525.0, 525.0, 320.0, 240.0, 640, 480)
    for k in range(4):
        R = reader.ground_truth[k][:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)  # re-orthonormalised
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(reader.ground_truth[k], T[k], atol=3e-3)
    frames = list(reader)
    assert [Path(f.path).name for f in frames] == [f"frame-{k:06d}.color{suffix}" for k in range(4)]  # no depth

    own = write_yaml(tmp_path / "k.yaml", {"fx": 585.0, "fy": 585.0, "cx": 319.5, "cy": 239.5})
    assert open_sequence(seq, intrinsics=own).intrinsics.fx == 585.0


def test_seven_scenes_bad_inputs(tmp_path, rng, caplog):
    seq = tmp_path / "seq-02"
    write_seven_scenes(seq, rng, n=3)
    (seq / "frame-000001.pose.txt").write_text("-inf -inf -inf -inf\n" * 4)
    reader = open_sequence(seq)
    assert sorted(reader.ground_truth) == [0, 2] and "not finite" in caplog.text  # lost tracking: no GT
    assert reader.warnings == [f"{seq}: 1 pose files are not finite (lost tracking): those frames have no ground "
                               "truth"]
    (seq / "frame-000002.pose.txt").unlink()
    assert sorted(open_sequence(seq).ground_truth) == [0]
    (seq / "frame-000000.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(InputError, match="expected a 4x4 matrix") as err:
        open_sequence(seq)
    assert_names(err, seq / "frame-000000.pose.txt")
    (seq / "frame-000000.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 x 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="line 3: 'x' is not a number") as err:
        open_sequence(seq)
    (seq / "frame-000000.pose.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="rotation is not orthonormal") as err:
        open_sequence(seq)
    assert_names(err, seq / "frame-000000.pose.txt")
    small = tmp_path / "small"
    small.mkdir()
    write_rgb(small / "frame-000000.color.png", textured(rng, 320, 240))
    with pytest.raises(InputError, match="calibration is for 640x480 images but the images are 320x240") as err:
        open_sequence(small)
    assert_names(err, small / "frame-000000.color.png")


# --------------------------------------------------------------------------------------------- COLMAP


def write_colmap(root: Path, rng, n=4, binary=False, model="PINHOLE", params=(50.0, 52.0, 32.0, 24.0)):
    """A real COLMAP project written by pycolmap: images/ + sparse/0 (text or binary), images in shuffled ids."""
    pycolmap = pytest.importorskip("pycolmap")
    T = random_poses(rng, n)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=W, height=H, params=list(params),
                                                    camera_id=1))
    order = rng.permutation(n)  # image ids are not the name order
    for image_id, k in enumerate(order, start=1):
        name = f"frame{k + 1}.jpg"  # natural order: frame2 < frame10
        write_rgb(root / "images" / name, textured(rng))
        T_cw = se3_inverse(T[k])
        q = quat_wxyz_from_rotmat(T_cw[:3, :3])
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), T_cw[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id), cam_from_world)
    (root / "sparse" / "0").mkdir(parents=True)
    (rec.write_binary if binary else rec.write_text)(str(root / "sparse" / "0"))
    return T


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_model_as_input(tmp_path, rng, binary):
    T = write_colmap(tmp_path / "proj", rng, binary=binary)
    assert detect_format(tmp_path / "proj") is SequenceFormat.COLMAP
    reader = open_sequence(tmp_path / "proj")
    assert reader.format is SequenceFormat.COLMAP and len(reader) == 4
    K = reader.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == (50.0, 52.0, 31.5, 23.5)  # COLMAP's pixel centres at .5
    assert [p.name for p in reader.image_paths] == ["frame1.jpg", "frame2.jpg", "frame3.jpg", "frame4.jpg"]
    for k in range(4):
        np.testing.assert_allclose(reader.ground_truth[k], T[k], atol=1e-12)
    assert len(list(reader)) == 4


def test_colmap_camera_models_and_bad_inputs(tmp_path, rng):
    write_colmap(tmp_path / "r", rng, model="SIMPLE_RADIAL", params=(50.0, 32.0, 24.0, 0.01))
    reader = open_sequence(tmp_path / "r")
    assert reader.source_intrinsics.distortion == (0.01, 0.0, 0.0, 0.0) and reader.intrinsics.fy == 50.0
    write_colmap(tmp_path / "f", rng, model="OPENCV_FISHEYE", params=(50, 50, 32, 24, 0.1, 0, 0, 0))
    with pytest.raises(InputError, match="camera model OPENCV_FISHEYE is not supported") as err:
        open_sequence(tmp_path / "f")
    assert_names(err, tmp_path / "f" / "sparse" / "0" / "cameras.txt")

    write_colmap(tmp_path / "b", rng, binary=True)
    images_bin = tmp_path / "b" / "sparse" / "0" / "images.bin"
    images_bin.write_bytes(images_bin.read_bytes()[:-30])
    with pytest.raises(InputError, match="truncated file") as err:
        open_sequence(tmp_path / "b")
    assert_names(err, images_bin)

    write_colmap(tmp_path / "p", rng)
    cams = tmp_path / "p" / "sparse" / "0" / "cameras.txt"
    cams.write_text("1 PINHOLE 64 48 50 52 32\n")
    with pytest.raises(InputError, match="line 1: PINHOLE has 4 parameters, got 3") as err:
        open_sequence(tmp_path / "p")
    assert_names(err, cams)
    cams.write_text("1 PINHOLE 64 48 50 52 32 24\n2 PINHOLE 64 48 60 52 32 24\n")
    lines = (cams.parent / "images.txt").read_text().replace(" 1 frame2.jpg", " 2 frame2.jpg")
    (cams.parent / "images.txt").write_text(lines)
    with pytest.raises(InputError, match="another camera than frame1.jpg"):
        open_sequence(tmp_path / "p")

    write_colmap(tmp_path / "m", rng)
    (tmp_path / "m" / "images" / "frame3.jpg").unlink()
    with pytest.raises(InputError, match="image frame3.jpg of the model is not in images/"):
        open_sequence(tmp_path / "m")
    write_colmap(tmp_path / "t", rng)
    txt = tmp_path / "t" / "sparse" / "0" / "images.txt"
    lines = txt.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    lines[k] = lines[k].replace(lines[k].split()[1], "nan", 1)
    txt.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=f"line {k + 1}: pose is not a finite unit quaternion") as err:
        open_sequence(tmp_path / "t")
    assert_names(err, txt)


def test_detect_new_layouts(tmp_path, rng):
    write_nerf_synthetic(tmp_path / "n", rng, {"train": 1})
    write_seven_scenes(tmp_path / "s", rng, n=1)
    write_colmap(tmp_path / "c", rng, n=1)
    assert {d: detect_format(tmp_path / d).value for d in "nsc"} == {"n": "nerf", "s": "7scenes", "c": "colmap"}
    write_seven_scenes(tmp_path / "chess" / "seq-02", rng, n=1)
    write_seven_scenes(tmp_path / "chess" / "seq-01", rng, n=1)
    with pytest.raises(InputError, match=r"a 7-Scenes scene: pass one of its sequences \(seq-01, seq-02\)"):
        open_sequence(tmp_path / "chess")
    (tmp_path / "e").mkdir()
    with pytest.raises(InputError, match="transforms_train.json, cam_traj_truth.txt, sparse/"):
        detect_format(tmp_path / "e")


def test_vo_run_on_each_layout_without_flags(tmp_path, rng):
    """``vo run PATH`` with no other flag on the layouts that carry their calibration (oracle front-end, so the
    trajectory is the ground truth and the ATE is ~0)."""
    write_seven_scenes(tmp_path / "7scenes", rng, n=8)
    write_colmap(tmp_path / "colmap", rng, n=8)
    write_nerf_synthetic(tmp_path / "nerf", rng, {"train": 8, "test": 1})
    for name in ("7scenes", "colmap", "nerf"):
        out = tmp_path / f"out-{name}"
        proc = subprocess.run([sys.executable, "-m", "pipelines.cli", "run", str(tmp_path / name), "--frontend",
                               "oracle", "--out", str(out), "--no-record", "--no-progress"],
                              capture_output=True, text=True, cwd=REPO, timeout=300)
        assert proc.returncode == 0, proc.stderr
        summary = json.loads((out / "summary.json").read_text())
        assert summary["format"] == name and summary["frames"] == 8
        assert summary["metrics"]["ate"]["rmse"] < 1e-6


# --------------------------------------------------------------------------------------------- no intrinsics file


def write_jpegs(folder: Path, rng, exif_ifd: dict | None, n=3) -> None:
    from PIL import Image

    folder.mkdir(parents=True)
    for k in range(n):
        im = Image.fromarray(textured(rng))
        exif = Image.Exif()
        if exif_ifd:
            exif.get_ifd(0x8769).update(exif_ifd)
        im.save(folder / f"img{k}.jpg", exif=exif)


def test_exif_focal_length_and_fov(tmp_path, rng, caplog):
    write_jpegs(tmp_path / "f35", rng, {0xA405: 28})  # FocalLengthIn35mmFilm
    reader = open_sequence(tmp_path / "f35")
    K = reader.intrinsics
    assert K.fx == K.fy == pytest.approx(28 * W / 36, abs=1e-12) and (K.cx, K.cy) == ((W - 1) / 2, (H - 1) / 2)
    assert "EXIF" in caplog.text and "28 mm (35 mm equivalent)" in caplog.text
    assert len(reader.warnings) == 1 and "28 mm (35 mm equivalent)" in reader.warnings[0]  # kept for the summary
    write_jpegs(tmp_path / "plane", rng, {0x920A: 4.2, 0xA20E: 2000.0, 0xA210: 3})  # 2000 px per cm
    assert open_sequence(tmp_path / "plane").intrinsics.fx == pytest.approx(4.2 * 2000 / 10, abs=1e-9)

    reader = open_sequence(tmp_path / "f35", fov_deg=90.0)  # an explicit field of view wins over EXIF
    assert reader.intrinsics.fx == pytest.approx(W / 2, abs=1e-12)
    write_yaml(tmp_path / "f35" / "intrinsics.yaml", {"fx": 40.0, "fy": 40.0, "cx": 30.0, "cy": 20.0})
    assert open_sequence(tmp_path / "f35").intrinsics.fx == 40.0  # a file wins over EXIF
    with pytest.raises(ConfigError, match="--intrinsics or --fov, not both"):
        open_sequence(tmp_path / "f35", fov_deg=60.0, intrinsics=tmp_path / "f35" / "intrinsics.yaml")
    with pytest.raises(ConfigError, match=r"--fov must be .* in \(0, 180\)"):
        open_sequence(tmp_path / "f35", fov_deg=180.0)


def test_no_intrinsics_at_all_names_both_options(tmp_path, rng):
    write_jpegs(tmp_path / "plain", rng, None)
    with pytest.raises(InputError, match="no EXIF focal length") as err:
        open_sequence(tmp_path / "plain")
    assert "--intrinsics FILE" in str(err.value) and "--fov DEG" in str(err.value)
    assert_names(err, tmp_path / "plain")
    proc = subprocess.run([sys.executable, "-m", "pipelines.cli", "run", str(tmp_path / "plain"), "--no-record",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--fov DEG" in proc.stderr

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    for _ in range(3):
        writer.write(textured(rng))
    writer.release()
    with pytest.raises(InputError, match="beside the video, or pass --intrinsics FILE"):
        open_sequence(video)
    assert open_sequence(video, fov_deg=60.0).intrinsics.fx == pytest.approx(W / 2 / np.tan(np.pi / 6), abs=1e-9)


def test_vo_run_with_no_flag_at_all(tmp_path, rng):
    """``vo run PATH`` alone (network front-end, shipped checkpoint, default outputs under the current folder)."""
    import os

    write_seven_scenes(tmp_path / "data" / "office" / "seq-01", rng, n=8)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # A hang guard, not a speed target (207 s measured with two other jobs on the 2 cores).
    proc = subprocess.run([sys.executable, "-m", "pipelines.cli", "run", "data/office/seq-01"], capture_output=True,
                          text=True, cwd=tmp_path, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr
    out = next((tmp_path / "runs").iterdir())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["format"] == "7scenes" and summary["frames"] == 8 and "metrics" in summary
    assert len(list((tmp_path / "recordings").glob("office-seq-01-*.rrd"))) == 1


def test_exif_guess_is_in_the_summary(tmp_path, rng):
    from PIL import Image

    from vo.api import run_vo
    from vo.synth import SceneKind, SynthConfig, generate_sequence

    seq = generate_sequence(SynthConfig(scene=SceneKind.TRAJECTORY, frames=10, width=160, height=120, seed=4))
    (tmp_path / "photos").mkdir()
    for k, image in enumerate(seq.images):
        exif = Image.Exif()
        exif.get_ifd(0x8769)[0xA405] = 35
        Image.fromarray(image).save(tmp_path / "photos" / f"p{k}.jpg", exif=exif, quality=95)
    from vo.odometry import KeyframePolicy, OdometryConfig

    run = run_vo(tmp_path / "photos", "opencv", odometry=OdometryConfig(keyframes=KeyframePolicy.ALL),
                 out_dir=tmp_path / "out", record=False)
    assert any("EXIF" in w and "35 mm (35 mm equivalent)" in w for w in run.summary["warnings"])
