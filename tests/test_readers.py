"""Sequence readers on small sequences written here in each format's real layout."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from vo.errors import ConfigError, InputError
from vo.geometry import quat_wxyz_from_rotmat, quat_xyzw_from_rotmat, se3_from_Rt, so3_exp
from vo.readers import SequenceFormat, detect_format, open_sequence
from vo.readers.tum import FREIBURG_INTRINSICS

W, H = 64, 48


def textured(rng: np.random.Generator, w: int = W, h: int = H, channels: int = 3) -> np.ndarray:
    """A smooth random image (compresses well, survives JPEG)."""
    small = rng.integers(0, 256, size=(max(h // 8, 2), max(w // 8, 2), channels), dtype=np.uint8)
    image = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return image.reshape(h, w, channels) if channels > 1 else image.reshape(h, w)


def write_rgb(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    out = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    assert cv2.imwrite(str(path), out)


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    R = so3_exp(rng.normal(scale=0.5, size=(n, 3)))
    return se3_from_Rt(R, rng.normal(size=(n, 3)))


def write_yaml(path: Path, d: dict) -> Path:
    path.write_text(yaml.safe_dump(d))
    return path


def assert_names(err: pytest.ExceptionInfo, path: Path) -> None:
    message = str(err.value)
    assert str(path) in message and "\n" not in message, message


# --------------------------------------------------------------------------------------------- TUM


def write_tum(folder: Path, rng, n=5, size=(W, H), gt_times=None, gt_poses=None, frame_times=None):
    images = [textured(rng, *size) for _ in range(n)]
    times = frame_times if frame_times is not None else 1305031102.0 + 0.033 * np.arange(n)
    lines = ["# color images", "# file: 'rgbd_dataset_freiburg1_xyz.bag'", "# timestamp filename"]
    for t, im in zip(times, images, strict=True):
        write_rgb(folder / "rgb" / f"{t:.6f}.png", im)
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (folder / "rgb.txt").write_text("\n".join(lines) + "\n")
    if gt_times is not None:
        gt = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        for t, T in zip(gt_times, gt_poses, strict=True):
            q = quat_xyzw_from_rotmat(T[:3, :3])
            gt.append(f"{t:.4f} " + " ".join(f"{v:.12f}" for v in (*T[:3, 3], *q)))
        (folder / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return images, times


def test_tum_association_and_freiburg_intrinsics(tmp_path, rng):
    folder = tmp_path / "rgbd_dataset_freiburg1_xyz"
    frame_times = 1305031102.0 + 0.1 * np.arange(5)
    # Poses at 100 Hz, 3 ms off the camera clock, with a gap from 102.25 to 102.35 s (no pose near frame 3).
    gt_times = np.round(1305031101.953 + 0.01 * np.arange(55), 4)
    gt_times = gt_times[(gt_times < 1305031102.25) | (gt_times > 1305031102.35)]
    gt_poses = random_poses(rng, len(gt_times))
    images, _ = write_tum(folder, rng, 5, size=(640, 480), gt_times=gt_times, gt_poses=gt_poses,
                          frame_times=frame_times)
    reader = open_sequence(folder)
    assert reader.format == SequenceFormat.TUM and len(reader) == 5
    np.testing.assert_allclose(reader.timestamps, frame_times, atol=1e-6)
    assert reader.source_intrinsics == FREIBURG_INTRINSICS[1]
    assert reader.intrinsics.distortion == () and reader.intrinsics.fx == 517.3 and reader.undistorted
    assert sorted(reader.ground_truth) == [0, 1, 2, 4]  # frame 3 is >= 0.05 s from the nearest pose
    for i in (0, 1, 2, 4):
        j = int(np.argmin(np.abs(gt_times - frame_times[i])))
        assert abs(gt_times[j] - frame_times[i] - 0.003) < 1e-6  # the nearest pose, 3 ms later
        np.testing.assert_allclose(reader.ground_truth[i], gt_poses[j], atol=1e-9)
    frames = list(reader)
    assert frames[3].T_world_from_cam is None
    np.testing.assert_allclose(frames[4].T_world_from_cam, reader.ground_truth[4])
    # Undistorted with the published coefficients (compared with OpenCV's one-call undistort).
    K, D = FREIBURG_INTRINSICS[1].K, np.array(FREIBURG_INTRINSICS[1].distortion)
    expected = cv2.undistort(images[2], K, D, None, K)
    assert np.abs(frames[2].image.astype(int) - expected).mean() < 1.0
    assert np.abs(frames[2].image.astype(int) - images[2]).mean() > 5.0  # the distortion is not negligible

    assert sorted(open_sequence(folder, max_time_diff=0.004).ground_truth) == [0, 1, 2, 4]
    with pytest.raises(InputError, match="covers no frame") as err:
        open_sequence(folder, max_time_diff=0.002)  # every pose is 3 ms from its frame
    assert_names(err, folder / "groundtruth.txt")


def test_tum_intrinsics_yaml_takes_precedence(tmp_path, rng):
    folder = tmp_path / "rgbd_dataset_freiburg2_desk"
    write_tum(folder, rng, 3)
    write_yaml(folder / "intrinsics.yaml", {"fx": 50.0, "fy": 51.0, "cx": 31.5, "cy": 23.5, "width": W, "height": H,
                                            "distortion": []})
    reader = open_sequence(folder)
    assert (reader.intrinsics.fx, reader.intrinsics.fy, reader.intrinsics.cx) == (50.0, 51.0, 31.5)
    assert not reader.undistorted and reader.ground_truth == {}


def test_tum_bad_timestamps_and_coverage(tmp_path, rng):
    folder = tmp_path / "rgbd_dataset_freiburg3_x"
    write_tum(folder, rng, 3, frame_times=np.array([10.0, 10.2, 10.1]))
    write_yaml(folder / "intrinsics.yaml", {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0})
    with pytest.raises(InputError, match="non-monotonic") as err:
        open_sequence(folder)
    assert_names(err, folder / "rgb.txt")

    other = tmp_path / "rgbd_dataset_freiburg3_y"
    write_tum(other, rng, 3, frame_times=np.array([10.0, 10.1, 10.2]), gt_times=np.array([50.0, 50.1]),
              gt_poses=random_poses(rng, 2))
    write_yaml(other / "intrinsics.yaml", {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0})
    with pytest.raises(InputError, match="covers no frame") as err:
        open_sequence(other)
    assert_names(err, other / "groundtruth.txt")


def test_tum_missing_intrinsics(tmp_path, rng):
    folder = tmp_path / "my_recording"
    write_tum(folder, rng, 2)
    with pytest.raises(InputError, match="missing intrinsics") as err:
        open_sequence(folder)
    assert_names(err, folder)


# --------------------------------------------------------------------------------------------- KITTI


K_KITTI = np.array([[60.0, 0.0, 31.2], [0.0, 60.0, 23.7], [0.0, 0.0, 1.0]])


def kitti_P(t_cam_from_cam0: np.ndarray) -> np.ndarray:
    return K_KITTI @ np.hstack([np.eye(3), t_cam_from_cam0[:, None]])


def write_kitti(folder: Path, rng, n=4, labelled=True, image_dir="image_0", times=None, poses_at="poses.txt"):
    images = [textured(rng) for _ in range(n)]
    for i, im in enumerate(images):
        write_rgb(folder / image_dir / f"{i:06d}.png", im)
    Ps = [kitti_P(np.zeros(3)), kitti_P(np.array([-0.54, 0, 0])), kitti_P(np.array([0.06, -0.0003, 0.0027])),
          kitti_P(np.array([-0.47, 0.002, 0.003]))]
    if labelled:
        lines = [f"P{k}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)) for k, P in enumerate(Ps)]
        lines.append("Tr: " + " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]))
    else:
        lines = [" ".join(f"{v:.12e}" for v in P.reshape(-1)) for P in Ps[:2]]
    (folder / "calib.txt").write_text("\n".join(lines) + "\n")
    poses = random_poses(rng, n)
    if poses_at is not None:
        target = folder / poses_at
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text("\n".join(" ".join(f"{v:.12e}" for v in T[:3].reshape(-1)) for T in poses))
    if times is not None:
        (folder / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    return images, poses, Ps


@pytest.mark.parametrize("labelled", [True, False])
def test_kitti_calib_labels_and_times(tmp_path, rng, labelled):
    folder = tmp_path / "seq"
    times = np.array([0.0, 0.1036, 0.2072, 0.3108]) if labelled else None
    images, poses, _ = write_kitti(folder, rng, labelled=labelled, image_dir="image_0" if labelled else "image_l",
                                   times=times)
    reader = open_sequence(folder)
    assert reader.format == SequenceFormat.KITTI and len(reader) == 4
    np.testing.assert_allclose(reader.intrinsics.K, K_KITTI, atol=1e-9)
    assert (reader.intrinsics.width, reader.intrinsics.height) == (W, H)
    np.testing.assert_allclose(reader.timestamps, times if labelled else 0.1 * np.arange(4), atol=1e-9)
    for i in range(4):
        np.testing.assert_allclose(reader.ground_truth[i], poses[i], atol=1e-9)
    frames = list(reader)
    assert all(np.array_equal(f.image, im) for f, im in zip(frames, images, strict=True))


def test_kitti_official_tree_and_colour_camera_offset(tmp_path, rng):
    folder = tmp_path / "dataset" / "sequences" / "07"
    _, poses, Ps = write_kitti(folder, rng, image_dir="image_2", poses_at="../../poses/07.txt")
    reader = open_sequence(folder)
    np.testing.assert_allclose(reader.intrinsics.K, K_KITTI, atol=1e-9)
    # A world point projects through P2 (from cam0 coordinates) exactly where cam2's pose and K put it.
    X = np.array([0.3, -0.2, 5.0, 1.0])
    for i in range(4):
        x0 = np.linalg.inv(poses[i]) @ X
        expected = Ps[2] @ x0
        x2 = np.linalg.inv(reader.ground_truth[i]) @ X
        got = K_KITTI @ x2[:3]
        np.testing.assert_allclose(got[:2] / got[2], expected[:2] / expected[2], atol=1e-9)


def test_kitti_bad_inputs(tmp_path, rng):
    folder = tmp_path / "seq"
    write_kitti(folder, rng, times=np.array([0.0, 0.1, 0.1, 0.3]))
    with pytest.raises(InputError, match="duplicate") as err:
        open_sequence(folder)
    assert_names(err, folder / "times.txt")
    (folder / "times.txt").unlink()
    (folder / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="1 poses for 4 images") as err:
        open_sequence(folder)
    assert_names(err, folder / "poses.txt")
    (folder / "poses.txt").unlink()
    (folder / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(InputError, match="12 numbers") as err:
        open_sequence(folder)
    assert_names(err, folder / "calib.txt")


# --------------------------------------------------------------------------------------------- EuRoC


SENSOR_YAML = """\
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [{T_BS}]

# Camera specific definitions.
rate_hz: 20
resolution: [{w}, {h}]
camera_model: pinhole
intrinsics: [45.8654, 45.7296, 30.7215, 22.8375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""


def write_euroc(root: Path, rng, n=6):
    mav0 = root / "mav0"
    cam = mav0 / "cam0"
    stamps = 1403636579763555584 + 50_000_000 * np.arange(n, dtype=np.int64)
    images = [textured(rng) for _ in range(n)]
    rows = ["#timestamp [ns],filename"]
    for s, im in zip(stamps, images, strict=True):
        write_rgb(cam / "data" / f"{s}.png", im)
        rows.append(f"{s},{s}.png")
    (cam / "data.csv").write_text("\r\n".join(rows) + "\r\n")  # EuRoC's files have CRLF line ends
    T_BS = se3_from_Rt(so3_exp(np.array([0.01, -0.02, 1.57])), np.array([-0.0216, -0.0647, 0.0098]))
    (cam / "sensor.yaml").write_text(
        SENSOR_YAML.format(T_BS=", ".join(repr(float(v)) for v in T_BS.reshape(-1)), w=W, h=H))
    # Body poses at 200 Hz, offset by 1.3 ms from the camera clock, starting after the first camera frame.
    gt_stamps = stamps[0] + 20_000_000 + 1_300_000 + 5_000_000 * np.arange(60, dtype=np.int64)
    T_wb = random_poses(rng, len(gt_stamps))
    q = quat_wxyz_from_rotmat(T_wb[:, :3, :3])
    gt_rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
               "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
               "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
               "b_a_RS_S_z [m s^-2]"]
    for s, T, qq in zip(gt_stamps, T_wb, q, strict=True):
        gt_rows.append(",".join([str(s), *(repr(float(v)) for v in (*T[:3, 3], *qq)), *(["0.0"] * 9)]))
    gt = mav0 / "state_groundtruth_estimate0" / "data.csv"
    gt.parent.mkdir(parents=True)
    gt.write_text("\n".join(gt_rows) + "\n")
    return stamps, images, T_BS, gt_stamps, T_wb


def test_euroc_camera_from_body_ground_truth(tmp_path, rng):
    root = tmp_path / "MH_01_easy"
    stamps, images, T_BS, gt_stamps, T_wb = write_euroc(root, rng)
    reader = open_sequence(root)
    assert reader.format == SequenceFormat.EUROC and reader.name == "MH_01_easy" and len(reader) == 6
    np.testing.assert_allclose(reader.timestamps, stamps * 1e-9, rtol=0, atol=1e-6)
    src = reader.source_intrinsics
    assert (src.fx, src.fy, src.cx, src.cy) == (45.8654, 45.7296, 30.7215, 22.8375)
    assert src.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    assert reader.undistorted and reader.intrinsics.distortion == ()
    assert sorted(reader.ground_truth) == [1, 2, 3, 4, 5]  # frame 0 precedes the ground truth by 21.3 ms
    for i in range(1, 6):
        j = int(np.argmin(np.abs(gt_stamps - stamps[i])))
        assert abs(int(gt_stamps[j]) - int(stamps[i])) == 1_300_000
        np.testing.assert_allclose(reader.ground_truth[i], T_wb[j] @ T_BS, rtol=0, atol=1e-9)
    # mav0 itself opens the same sequence; max_time_diff below the clock offset leaves no ground truth.
    assert sorted(open_sequence(root / "mav0", "euroc").ground_truth) == [1, 2, 3, 4, 5]
    with pytest.raises(InputError, match="covers no frame") as err:
        open_sequence(root, max_time_diff=0.001)
    assert_names(err, root / "mav0" / "state_groundtruth_estimate0" / "data.csv")
    # Without undistortion the frames are the files' pixels.
    raw = open_sequence(root, undistort=False)
    assert raw.intrinsics.has_distortion
    assert all(np.array_equal(f.image, im) for f, im in zip(raw, images, strict=True))


def test_euroc_duplicate_timestamp(tmp_path, rng):
    root = tmp_path / "V1_01"
    stamps, *_ = write_euroc(root, rng, n=3)
    csv = root / "mav0" / "cam0" / "data.csv"
    csv.write_text(f"#timestamp [ns],filename\n{stamps[0]},{stamps[0]}.png\n{stamps[0]},{stamps[1]}.png\n")
    with pytest.raises(InputError, match="duplicate") as err:
        open_sequence(root)
    assert_names(err, csv)


# --------------------------------------------------------------------------------------------- folders


def test_folder_natural_order_yaml_and_grey(tmp_path, rng):
    folder = tmp_path / "frames"
    names = ["frame10.png", "frame2.png", "frame1.png", "Frame3.png"]
    images = {}
    for name in names:
        images[name] = textured(rng, channels=1)
        write_rgb(folder / name, images[name])
    (folder / "notes.txt").write_text("not an image")
    write_yaml(folder / "intrinsics.yaml", {"fx": 40.0, "fy": 41.0, "cx": 32.0, "cy": 24.0})
    reader = open_sequence(folder)
    assert reader.format == SequenceFormat.FOLDER
    frames = list(reader)
    assert [Path(f.path).name for f in frames] == ["frame1.png", "frame2.png", "Frame3.png", "frame10.png"]
    np.testing.assert_array_equal(reader.timestamps, [0, 1, 2, 3])
    for f in frames:
        grey = images[Path(f.path).name]
        assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
        for c in range(3):
            np.testing.assert_array_equal(f.image[..., c], grey)
    assert reader.intrinsics.K[0, 0] == 40.0 and reader.intrinsics.width == W


def test_folder_json_beside_and_excerpt(tmp_path, rng):
    folder = tmp_path / "shots" / "images"
    for i in range(10):
        write_rgb(folder / f"{i:03d}.jpg", textured(rng))
    (tmp_path / "shots" / "intrinsics.json").write_text(json.dumps(
        {"fx": 40.0, "fy": 40.0, "cx": 31.5, "cy": 23.5, "width": W, "height": H, "distortion": [0.1, 0, 0, 0]}))
    reader = open_sequence(folder, start=2, end=9, stride=3)
    np.testing.assert_array_equal(reader.indices, [2, 5, 8])
    frames = list(reader)
    assert [f.index for f in frames] == [2, 5, 8]
    assert [Path(f.path).name for f in frames] == ["002.jpg", "005.jpg", "008.jpg"]
    assert reader.undistorted and frames[0].intrinsics.distortion == ()
    with pytest.raises(InputError, match="selects no frame"):
        open_sequence(folder, start=10)
    with pytest.raises(ConfigError, match="stride"):
        open_sequence(folder, stride=0)


def test_folder_bad_intrinsics_and_images(tmp_path, rng):
    folder = tmp_path / "imgs"
    folder.mkdir()
    with pytest.raises(InputError, match="unknown sequence format") as err:
        open_sequence(folder)
    assert_names(err, folder)
    with pytest.raises(InputError, match="no images") as err:
        open_sequence(folder, "folder")
    assert_names(err, folder)

    for i in range(3):
        write_rgb(folder / f"{i}.png", textured(rng))
    with pytest.raises(InputError, match="missing intrinsics") as err:
        open_sequence(folder)
    assert_names(err, folder)
    yml = write_yaml(folder / "intrinsics.yaml", {"fx": 40.0, "fy": 40.0, "cx": 70.0, "cy": 24.0})
    with pytest.raises(InputError, match="outside") as err:
        open_sequence(folder)
    assert_names(err, yml)
    write_yaml(yml, {"fx": 40.0, "fy": 40.0, "cx": 32.0, "cy": 24.0, "width": 640, "height": 480})
    with pytest.raises(InputError, match="do not match") as err:
        open_sequence(folder)
    assert_names(err, yml)
    write_yaml(yml, {"fx": 40.0, "cx": 32.0, "cy": 24.0})
    with pytest.raises(InputError, match="'fy'") as err:
        open_sequence(folder)
    assert_names(err, yml)

    write_yaml(yml, {"fx": 40.0, "fy": 40.0, "cx": 32.0, "cy": 24.0})
    data = (folder / "1.png").read_bytes()
    (folder / "1.png").write_bytes(data[: len(data) // 2])  # truncated: found when decoded
    reader = open_sequence(folder)
    frames = iter(reader)
    assert next(frames).index == 0
    with pytest.raises(InputError, match="truncated") as err:
        next(frames)
    assert_names(err, folder / "1.png")

    jpeg = folder / "2.png"
    ok, enc = cv2.imencode(".jpg", textured(rng))
    jpeg.write_bytes(enc.tobytes()[:-200])  # a JPEG cut before its end marker
    (folder / "1.png").write_bytes(data)
    with pytest.raises(InputError, match="truncated") as err:
        list(open_sequence(folder))
    assert_names(err, jpeg)
    jpeg.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(InputError, match="cannot decode") as err:
        list(open_sequence(folder))
    assert_names(err, jpeg)
    write_rgb(jpeg, textured(rng, w=W + 2))
    with pytest.raises(InputError, match="66x48") as err:
        list(open_sequence(folder))
    assert_names(err, jpeg)


def test_unknown_format(tmp_path):
    f = tmp_path / "data.xyz"
    f.write_text("?")
    with pytest.raises(InputError, match="unknown sequence format") as err:
        open_sequence(f)
    assert_names(err, f)
    with pytest.raises(InputError, match="unknown format 'bogus'") as err:
        open_sequence(tmp_path, "bogus")
    assert_names(err, tmp_path)
    with pytest.raises(InputError, match="no such file") as err:
        open_sequence(tmp_path / "missing")
    assert_names(err, tmp_path / "missing")


# --------------------------------------------------------------------------------------------- video


def test_video_mjpg(tmp_path, rng):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (W, H))
    assert writer.isOpened()
    images = [cv2.GaussianBlur(textured(rng), (7, 7), 2.0) for _ in range(12)]  # chroma-subsampling friendly
    for im in images:
        writer.write(cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    writer.release()
    write_yaml(tmp_path / "clip.yaml", {"fx": 40.0, "fy": 40.0, "cx": 31.5, "cy": 23.5, "width": W, "height": H})
    reader = open_sequence(path)
    assert reader.format == SequenceFormat.VIDEO and len(reader) == 12 and reader.fps == 20.0
    np.testing.assert_allclose(reader.timestamps, 0.05 * np.arange(12), atol=1e-9)
    frames = list(reader)
    for f, im in zip(frames, images, strict=True):
        assert f.image.shape == (H, W, 3)
        assert np.abs(f.image.astype(int) - im).mean() < 10.0  # MJPG is lossy (two frames differ by ~65)
    # An excerpt decodes the right frames: each is closest to its own original.
    part = list(open_sequence(path, start=3, stride=4))
    assert [f.index for f in part] == [3, 7, 11]
    for f in part:
        errors = [np.abs(f.image.astype(int) - im).mean() for im in images]
        assert int(np.argmin(errors)) == f.index
    path.with_suffix(".yaml").unlink()
    with pytest.raises(InputError, match="missing intrinsics") as err:
        open_sequence(path)
    assert_names(err, path)
    broken = tmp_path / "broken.avi"
    broken.write_bytes(path.read_bytes()[:300])
    with pytest.raises(InputError, match="cannot open video") as err:
        open_sequence(broken)
    assert_names(err, broken)


# --------------------------------------------------------------------------------------------- NeRF


def look_at_opengl(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world with OpenGL camera axes (x right, y up, looking along −z) looking at ``target``, z up."""
    up = np.array([0.0, 0.0, 1.0])
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, cam_up, back, eye
    return T


def test_nerf_opengl_to_opencv(tmp_path, rng):
    target = np.array([0.2, -0.1, 0.3])
    eyes = [np.array([3.0, 0.0, 1.0]), np.array([0.0, 3.0, 1.5]), np.array([-2.0, -2.0, 0.5])]
    frames = []
    for k, eye in enumerate(eyes):
        write_rgb(tmp_path / "images" / f"{k:04d}.jpg", textured(rng))
        frames.append({"file_path": f"images/{k:04d}.jpg", "sharpness": 30.0,
                       "transform_matrix": look_at_opengl(eye, target).tolist()})
    d = {"camera_angle_x": 1.0, "fl_x": 45.0, "fl_y": 44.0, "cx": 32.5, "cy": 24.5, "w": float(W), "h": float(H),
         "k1": 0.01, "k2": -0.02, "p1": 0.001, "p2": 0.0, "aabb_scale": 4, "frames": frames}
    (tmp_path / "transforms.json").write_text(json.dumps(d))
    reader = open_sequence(tmp_path)
    assert reader.format == SequenceFormat.NERF and len(reader) == 3
    K = reader.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == (45.0, 44.0, 32.0, 24.0)  # corner-origin principal point → OpenCV
    assert reader.source_intrinsics.distortion == (0.01, -0.02, 0.001, 0.0) and reader.undistorted
    above = target + np.array([0.0, 0.0, 0.5])  # world z is up
    for k in range(3):
        T = reader.ground_truth[k]
        np.testing.assert_allclose(T[:3, 3], eyes[k], atol=1e-12)
        p = np.linalg.inv(T) @ np.append(target, 1.0)
        assert p[2] > 0  # in front of the camera (OpenCV: +z forward)
        uv = K.K @ p[:3]
        np.testing.assert_allclose(uv[:2] / uv[2], [K.cx, K.cy], atol=1e-9)  # on the optical axis
        q = np.linalg.inv(T) @ np.append(above, 1.0)
        assert q[1] < 0  # a point above the target is up in the image: OpenCV y points down

    # Blender-style: camera_angle_x only and file paths without extension.
    for f in d["frames"]:
        f["file_path"] = f["file_path"].removesuffix(".jpg")
    blender = {"camera_angle_x": 2 * np.arctan(0.5 * W / 45.0), "frames": d["frames"]}
    (tmp_path / "transforms.json").write_text(json.dumps(blender))
    reader = open_sequence(tmp_path / "transforms.json")
    assert reader.intrinsics.fx == pytest.approx(45.0) and reader.intrinsics.fy == pytest.approx(45.0)
    assert (reader.intrinsics.cx, reader.intrinsics.cy) == ((W - 1) / 2, (H - 1) / 2)

    d["frames"][1]["file_path"] = "images/missing"
    (tmp_path / "transforms.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="images/missing not found") as err:
        open_sequence(tmp_path)
    assert_names(err, tmp_path / "transforms.json")


# --------------------------------------------------------------------------------------------- Tsukuba


def test_tsukuba_layout(tmp_path, rng):
    n = 4
    images = [textured(rng, 640, 480) for _ in range(n)]
    for k, im in enumerate(images):
        write_rgb(tmp_path / "images" / f"image{k + 1:04d}.jpg", im)
    T_wc = random_poses(rng, n)
    F = np.diag([1.0, -1.0, -1.0])
    lines = []
    for T in T_wc:
        R_file = F @ T[:3, :3].T @ F  # T_wc = [F·R_fileᵀ·F | t]
        lines.append(" ".join(f"{v:.15f}" for v in (*T[:3, 3], *R_file.T.reshape(-1))) + " ")  # column by column
    (tmp_path / "cam_traj_truth.txt").write_text("\n".join(lines) + "\n")
    reader = open_sequence(tmp_path)
    assert reader.format == SequenceFormat.TSUKUBA and len(reader) == n
    assert (reader.intrinsics.fx, reader.intrinsics.cx, reader.intrinsics.cy) == (615.0, 320.0, 240.0)
    np.testing.assert_array_equal(reader.timestamps, np.arange(n))
    for k in range(n):
        np.testing.assert_allclose(reader.ground_truth[k], T_wc[k], atol=1e-12)
    frames = list(reader)
    assert [Path(f.path).name for f in frames] == [f"image{k + 1:04d}.jpg" for k in range(n)]
    assert np.abs(frames[2].image.astype(int) - images[2]).mean() < 3.0
    (tmp_path / "cam_traj_truth.txt").write_text("\n".join(lines[:3]) + "\n")
    with pytest.raises(InputError, match="3 poses for 4 images") as err:
        open_sequence(tmp_path)
    assert_names(err, tmp_path / "cam_traj_truth.txt")


def test_detect_format(tmp_path, rng):
    write_tum(tmp_path / "t", rng, 1)
    write_kitti(tmp_path / "k", rng, n=1)
    write_euroc(tmp_path / "e", rng, n=1)
    (tmp_path / "n").mkdir()
    (tmp_path / "n" / "transforms.json").write_text("{}")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "cam_traj_truth.txt").write_text("")
    (tmp_path / "x.mcap").write_bytes(b"")
    (tmp_path / "v.mp4").write_bytes(b"")
    expected = {"t": "tum", "k": "kitti", "e": "euroc", "e/mav0": "euroc", "n": "nerf", "n/transforms.json": "nerf",
                "c": "tsukuba", "x.mcap": "mcap", "v.mp4": "video", "k/image_0": "folder"}
    assert {name: detect_format(tmp_path / name).value for name in expected} == expected
