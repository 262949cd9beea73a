"""Rerun recordings: log a small synthetic run, read the .rrd back, check entities, timelines and values."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning
from rrd_rows import read_rows, with_component

from vo.errors import OutputError
from vo.export.mcap import ns_from_seconds, seconds_from_ns
from vo.export.recording import (
    COLOR_GRAPH_LOOP,
    COLOR_GRAPH_ODOMETRY,
    GT_ALPHA,
    PALETTE,
    ImageEncoding,
    Recorder,
    RecorderOptions,
    direction_field_rgb,
    moment_field_rgb,
    repair_rrd,
)
from vo.frames import CameraIntrinsics
from vo.geometry import se3_from_Rt

REPO = Path(__file__).resolve().parents[1]
RERUN_CLI = Path(sys.executable).parent / "rerun"
NUM_FRAMES = 10
G = 8
W, H = 96, 64
INTR = CameraIntrinsics(fx=80.0, fy=80.0, cx=47.5, cy=31.5, width=W, height=H)


# --------------------------------------------------------------------------------------------- helpers




def look_at_circle(n: int, radius: float = 2.0) -> np.ndarray:
    """(n, 4, 4) T_world_from_cam on a circle in the x-z plane, looking at the origin (OpenCV axes)."""
    T = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([radius * np.cos(a), 0.3 * np.sin(3 * a), radius * np.sin(a)])
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T.append(se3_from_Rt(np.stack([x, y, z], axis=1), c))
    return np.array(T)


def smooth_image(k: int) -> np.ndarray:
    """A smooth (JPEG-friendly) (H, W, 3) uint8 image that differs per frame."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.stack([127 + 100 * np.sin(u / 15 + k), 127 + 100 * np.cos(v / 11 - k), 40 + 2 * u], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


def rays_for(T: np.ndarray, K: np.ndarray, grid: int) -> np.ndarray:
    """(N, G*G, 6) Plücker rays (unit world direction, moment c × d) through a row-major grid of pixels."""
    s = np.linspace(0, 1, grid, endpoint=False) + 0.5 / grid
    uu, vv = np.meshgrid(s * W - 0.5, s * H - 0.5)
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(grid * grid)], axis=-1)  # (P, 3)
    d_cam = pix @ np.linalg.inv(K).T
    d = np.einsum("nij,pj->npi", T[:, :3, :3], d_cam)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    m = np.cross(T[:, None, :3, 3], d)
    return np.concatenate([d, m], axis=-1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 10-frame synthetic VO run with every kind of data, saved and closed; returns its inputs and rows."""
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    rng = np.random.default_rng(0)
    T_gt = look_at_circle(NUM_FRAMES)
    T_est = T_gt.copy()
    T_est[:, :3, 3] += 0.01 * rng.standard_normal((NUM_FRAMES, 3))
    timestamps = 1305031102.175304 + 0.033 * np.arange(NUM_FRAMES)
    images = [smooth_image(k) for k in range(NUM_FRAMES)]
    rays = rays_for(T_est[:3], INTR.K, G)
    optimised = T_est[:, :3, 3] + 0.001 * rng.standard_normal((NUM_FRAMES, 3))
    graph = {k: T_est[k, :3, 3] for k in range(NUM_FRAMES)}
    edges = [(k, k + 1) for k in range(NUM_FRAMES - 1)] + [(0, NUM_FRAMES - 1)]
    render = rng.random((H, W, 3))
    with Recorder(path, recording_name="synthetic", options=RecorderOptions(flush_interval_s=0.0)) as rec:
        rec.log_static_setup(INTR, (W, H))
        for k in range(NUM_FRAMES):
            rec.log_frame(k, timestamps[k], images[k], INTR.K, T_est[k], T_gt[k])
            rec.log_trajectory("est", T_est[: k + 1, :3, 3], np.arange(k + 1))
            rec.log_trajectory("gt", T_gt[: k + 1, :3, 3], np.arange(k + 1))
            rec.log_scalars({"error/translation_m": 0.1 * k, "timing/track": 2.0 + k})
            rec.log_render("current", render)
            rec.log_render("novel", images[k])
        rec.log_rays(T_est[:3], rays, G, subsample=2, length=0.5)
        rec.log_pose_graph(graph, edges, loop_edges=[(NUM_FRAMES - 1, 0)])
        rec.log_trajectory("est", optimised, np.arange(NUM_FRAMES))  # after the final optimisation
        rec.log_warning("tracking weak at frame 9")
    return dict(path=path, rows=read_rows(path), T_est=T_est, T_gt=T_gt, timestamps=timestamps, images=images,
                rays=rays, optimised=optimised, edges=edges, render=render)


# --------------------------------------------------------------------------------------------- VO run


def test_entity_paths_and_components(run):
    rows = run["rows"]
    expected = {
        "/world": "ViewCoordinates:xyz",
        "/world/camera/est": "Transform3D:mat3x3",
        "/world/camera/gt": "Transform3D:translation",
        "/world/camera/est/image": "Pinhole:image_from_camera",
        "/world/camera/gt/image": "Pinhole:resolution",
        "/world/trajectory/est": "LineStrips3D:strips",
        "/world/trajectory/gt": "LineStrips3D:strips",
        "/world/graph/edges": "LineStrips3D:strips",
        "/world/graph/nodes": "Points3D:positions",
        "/world/rays": "Arrows3D:vectors",
        "/fields/direction": "Image:buffer",
        "/fields/moment": "Image:buffer",
        "/render/current": "EncodedImage:blob",
        "/render/novel": "EncodedImage:blob",
        "/metrics/error/translation_m": "Scalars:scalars",
        "/metrics/timing/track": "Scalars:scalars",
        "/log": "TextLog:text",
    }
    for entity, component in expected.items():
        assert entity in rows, f"missing entity {entity}"
        assert with_component(rows[entity], component), f"{entity} has no {component}"
    assert with_component(rows["/world/camera/est/image"], "EncodedImage:blob")
    assert rows["/world"][0]["static"] and rows["/world"][0]["ViewCoordinates:xyz"]
    series = with_component(rows["/metrics/timing/track"], "SeriesLines:names")
    assert len(series) == 1 and series[0]["static"] and series[0]["SeriesLines:names"] == ["track"]
    # The blueprint is its own store in the file.
    assert [b.kind for b in RrdReader(run["path"]).blueprints()] == ["blueprint"]


def test_frame_and_time_timelines(run):
    rows = run["rows"]
    images = with_component(rows["/world/camera/est/image"], "EncodedImage:blob")
    assert sorted(r["frame"] for r in images) == list(range(NUM_FRAMES))
    for entity in ("/world/camera/est", "/world/camera/gt", "/metrics/error/translation_m", "/render/novel"):
        assert len({r["frame"] for r in rows[entity] if not r["static"]}) == NUM_FRAMES, entity
    # The `time` timeline is the sensor timestamp, exact to the nanosecond of the float.
    stamp_ns = {r["frame"]: r["time"] for r in images}
    assert [stamp_ns[k] for k in range(NUM_FRAMES)] == [ns_from_seconds(t) for t in run["timestamps"]]
    assert [seconds_from_ns(stamp_ns[k]) for k in range(NUM_FRAMES)] == list(run["timestamps"])


def test_camera_transforms_and_pinhole(run):
    rows = run["rows"]
    for entity, T in (("/world/camera/est", run["T_est"]), ("/world/camera/gt", run["T_gt"])):
        tf = {r["frame"]: r for r in with_component(rows[entity], "Transform3D:translation")}
        for k in range(NUM_FRAMES):
            np.testing.assert_allclose(tf[k]["Transform3D:translation"][0], T[k, :3, 3], atol=1e-6)
            R = np.array(tf[k]["Transform3D:mat3x3"][0]).reshape(3, 3).T  # stored column-major
            np.testing.assert_allclose(R, T[k, :3, :3], atol=1e-6)
            assert tf[k]["Transform3D:relation"] == [1]  # ParentFromChild: world_from_camera
    pinholes = with_component(rows["/world/camera/est/image"], "Pinhole:image_from_camera")
    assert len(pinholes) == 1  # the intrinsics never changed
    K = np.array(pinholes[0]["Pinhole:image_from_camera"][0]).reshape(3, 3).T
    np.testing.assert_allclose(K, INTR.K, atol=1e-5)
    assert pinholes[0]["Pinhole:resolution"] == [[W, H]]


def test_images_decode_to_the_input(run):
    encoded = with_component(run["rows"]["/world/camera/est/image"], "EncodedImage:blob")
    images = {r["frame"]: r for r in encoded}
    for k in (0, NUM_FRAMES - 1):
        assert images[k]["EncodedImage:media_type"] == ["image/jpeg"]
        blob = np.frombuffer(bytes(images[k]["EncodedImage:blob"][0]), np.uint8)
        bgr = cv2.imdecode(blob, cv2.IMREAD_COLOR)
        rgb = bgr[..., ::-1].astype(np.float64)
        mse = np.mean((rgb - run["images"][k]) ** 2)
        assert 10 * np.log10(255**2 / mse) > 30.0  # PSNR in dB
    render = with_component(run["rows"]["/render/current"], "EncodedImage:blob")[-1]
    bgr = cv2.imdecode(np.frombuffer(bytes(render["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)
    assert bgr.shape == (H, W, 3)


def test_last_estimate_trajectory_is_the_optimised_one(run):
    strips = with_component(run["rows"]["/world/trajectory/est"], "LineStrips3D:strips")
    assert len(strips) == NUM_FRAMES + 1
    last = np.array(strips[-1]["LineStrips3D:strips"][0])
    assert last.shape == (NUM_FRAMES, 3)
    np.testing.assert_array_equal(last, run["optimised"].astype(np.float32))
    # Both states sit at the last frame; the optimised one was logged later.
    assert strips[-1]["frame"] == strips[-2]["frame"] == NUM_FRAMES - 1
    assert not np.allclose(np.array(strips[-2]["LineStrips3D:strips"][0]), last, atol=1e-4)
    gt = np.array(with_component(run["rows"]["/world/trajectory/gt"], "LineStrips3D:strips")[-1]
                  ["LineStrips3D:strips"][0])
    np.testing.assert_array_equal(gt, run["T_gt"][:, :3, 3].astype(np.float32))


def test_rays_and_fields(run):
    rows = run["rows"]
    arrows = with_component(rows["/world/rays"], "Arrows3D:vectors")[-1]
    vectors = np.array(arrows["Arrows3D:vectors"])
    origins = np.array(arrows["Arrows3D:origins"])
    n_cams, per_cam = 3, (G // 2) ** 2
    assert vectors.shape == (n_cams * per_cam, 3)
    sub = run["rays"].reshape(n_cams, G, G, 6)[:, ::2, ::2].reshape(-1, 6)
    np.testing.assert_allclose(vectors, 0.5 * sub[:, :3], atol=1e-6)
    np.testing.assert_allclose(origins, np.repeat(run["T_est"][:3, :3, 3], per_cam, axis=0), atol=1e-6)

    for entity, field, to_rgb in (("/fields/direction", run["rays"][..., :3], direction_field_rgb),
                                  ("/fields/moment", run["rays"][..., 3:], moment_field_rgb)):
        img = with_component(rows[entity], "Image:buffer")[-1]
        fmt = img["Image:format"][0]
        assert (fmt["width"], fmt["height"]) == (n_cams * G, G)
        pixels = np.array(img["Image:buffer"][0], dtype=np.uint8).reshape(G, n_cams * G, 3)
        expected = to_rgb(field)  # (N, P, 3), normalised over the whole set
        np.testing.assert_array_equal(pixels[:, G:2 * G].reshape(-1, 3), expected[1])
    d0 = run["rays"][0, 0, :3]
    np.testing.assert_array_equal(direction_field_rgb(d0), np.round((0.5 + 0.5 * d0) * 255).astype(np.uint8))


def test_pose_graph(run):
    rows = run["rows"]
    edges = with_component(rows["/world/graph/edges"], "LineStrips3D:strips")[-1]
    segs = np.array(edges["LineStrips3D:strips"])
    assert segs.shape == (len(run["edges"]), 2, 3)
    P = run["T_est"][:, :3, 3]
    for seg, (i, j) in zip(segs, run["edges"], strict=True):
        np.testing.assert_allclose(seg, P[[i, j]], atol=1e-6)
    colors = edges["LineStrips3D:colors"]
    pack = lambda c: (c[0] << 24) | (c[1] << 16) | (c[2] << 8) | 255  # noqa: E731 - Rerun's RGBA u32
    assert colors[0] == pack(COLOR_GRAPH_ODOMETRY) and colors[-1] == pack(COLOR_GRAPH_LOOP)
    nodes = with_component(rows["/world/graph/nodes"], "Points3D:positions")[-1]
    np.testing.assert_allclose(np.array(nodes["Points3D:positions"]), P, atol=1e-6)


def test_scalars_and_warning(run):
    rows = run["rows"]
    series = with_component(rows["/metrics/error/translation_m"], "Scalars:scalars")
    got = {r["frame"]: r["Scalars:scalars"][0] for r in series}
    assert got == {k: pytest.approx(0.1 * k) for k in range(NUM_FRAMES)}
    log = with_component(rows["/log"], "TextLog:text")
    texts = [(r["TextLog:text"], r["TextLog:level"]) for r in log]
    assert texts == [(["tracking weak at frame 9"], ["WARN"])]


def test_rrd_verify_accepts_the_closed_file(run):
    out = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(run["path"])], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr


# --------------------------------------------------------------------------------------------- options, sinks


def test_raw_images_and_image_scale(tmp_path):
    path = tmp_path / "raw.rrd"
    opts = RecorderOptions(image_encoding=ImageEncoding.RAW, image_scale=0.5)
    img = smooth_image(3)
    with Recorder(path, options=opts) as rec:
        rec.log_static_setup(INTR)
        rec.log_frame(0, 0.0, img, None, np.eye(4))
        rec.log_frame(1, 0.1, img, None, np.eye(4))  # same camera: no new Pinhole
        zoomed = CameraIntrinsics(160.0, 160.0, 47.5, 31.5, W, H)
        rec.log_frame(2, 0.2, img, zoomed.K, np.eye(4))  # a new Pinhole from frame 2 on
    all_rows = read_rows(path)
    assert "/world/camera/gt/image" not in all_rows  # no ground truth, no frustum at the origin
    rows = all_rows["/world/camera/est/image"]
    assert [r["frame"] for r in with_component(rows, "Pinhole:image_from_camera")] == [0, 2]
    raw = with_component(rows, "Image:buffer")[0]
    assert (raw["Image:format"][0]["width"], raw["Image:format"][0]["height"]) == (W // 2, H // 2)
    pixels = np.array(raw["Image:buffer"][0], np.uint8).reshape(H // 2, W // 2, 3)
    np.testing.assert_array_equal(pixels, cv2.resize(img, (W // 2, H // 2), interpolation=cv2.INTER_AREA))
    K = np.array(with_component(rows, "Pinhole:image_from_camera")[0]["Pinhole:image_from_camera"][0])
    K = K.reshape(3, 3).T
    # Half size, pixel centres at integers: f/2 and (c + 0.5)/2 − 0.5.
    np.testing.assert_allclose(K[[0, 1, 0, 1], [0, 1, 2, 2]], [40.0, 40.0, 23.5, 15.5], atol=1e-5)


def test_camera_set(tmp_path):
    path = tmp_path / "eval.rrd"
    T_gt = look_at_circle(4)
    T_pred = T_gt.copy()
    T_pred[:, :3, 3] += 0.05
    images = np.stack([smooth_image(k) for k in range(4)])
    opts = RecorderOptions(camera_set_image_max_side=48)
    with Recorder(path, application_id="vo-eval", options=opts) as rec:
        rec.set_index("sample", 7)
        rec.log_cameras_set("eval/seq0", T_pred, T_gt, INTR.K, images)
    rows = read_rows(path)
    for i in range(4):
        pred = with_component(rows[f"/eval/seq0/pred/{i}"], "Transform3D:translation")[0]
        np.testing.assert_allclose(pred["Transform3D:translation"][0], T_pred[i, :3, 3], atol=1e-6)
        assert pred["sample"] == 7
        gt = with_component(rows[f"/eval/seq0/gt/{i}"], "Transform3D:translation")[0]
        np.testing.assert_allclose(gt["Transform3D:translation"][0], T_gt[i, :3, 3], atol=1e-6)
        pin_pred = with_component(rows[f"/eval/seq0/pred/{i}/image"], "Pinhole:color")[0]
        pin_gt = with_component(rows[f"/eval/seq0/gt/{i}/image"], "Pinhole:color")[0]
        c = PALETTE[i].astype(np.uint32)
        rgb = (int(c[0]) << 24) | (int(c[1]) << 16) | (int(c[2]) << 8)
        assert pin_pred["Pinhole:color"] == [rgb | 255] and pin_gt["Pinhole:color"] == [rgb | GT_ALPHA]
        assert pin_pred["Pinhole:resolution"] == [[48, 32]]  # downscaled 96x64 image
        assert with_component(rows[f"/eval/seq0/pred/{i}/image"], "EncodedImage:blob")
        assert not with_component(rows[f"/eval/seq0/gt/{i}/image"], "EncodedImage:blob")


def test_two_recorders_coexist(tmp_path):
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    with Recorder(a, application_id="A") as ra, Recorder(b, application_id="B") as rb:
        for k in range(3):
            ra.set_index("frame", k)
            rb.set_index("frame", 10 + k)
            ra.log_scalars({"x": float(k)})
            rb.log_scalars({"y": -float(k)})
    rows_a, rows_b = read_rows(a), read_rows(b)
    assert "/metrics/x" in rows_a and "/metrics/y" not in rows_a
    assert [r["frame"] for r in with_component(rows_b["/metrics/y"], "Scalars:scalars")] == [10, 11, 12]
    assert [e.application_id for e in RrdReader(a).recordings()] == ["A"]


def test_unwritable_path_raises_output_error_at_construction(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="a_file"):
        Recorder(blocker / "sub" / "run.rrd")
    with pytest.raises(OutputError, match="directory"):
        Recorder(tmp_path)


def test_disabled_recorder_is_a_no_op(tmp_path):
    path = tmp_path / "off.rrd"
    rec = Recorder(path, enabled=False)
    rec.log_static_setup(INTR)
    rec.log_frame(0, 0.0, smooth_image(0), INTR.K, np.eye(4))
    rec.log_scalars({"x": 1.0})
    rec.close()
    assert not rec.enabled and not path.exists() and rec.overhead_s == 0.0


def test_bad_arguments_raise_value_error(tmp_path):
    with Recorder(tmp_path / "bad.rrd") as rec:
        with pytest.raises(ValueError, match="image"):
            rec.log_frame(0, 0.0, np.zeros((H, W), np.uint8), INTR.K)
        with pytest.raises(ValueError, match="T_world_from_cam_est"):
            rec.log_frame(0, 0.0, smooth_image(0), INTR.K, np.full((4, 4), np.nan))
        with pytest.raises(ValueError, match="disagree"):
            rec.log_trajectory("est", np.zeros((3, 3)), np.arange(4))
        with pytest.raises(ValueError, match="rays"):
            rec.log_rays(np.eye(4)[None], np.zeros((1, G * G - 1, 6)), G)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_to_absent_viewer_raises_output_error():
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    with pytest.raises(OutputError, match="no Rerun viewer"):
        Recorder(None, connect=url)


EXPECTED = [0.0, 1.0, 2.0, 3.0, 4.0]


def _scalars(path: Path) -> list[float] | None:
    """The values logged under ``/metrics/x`` in a recording, None while it cannot be read (being written)."""
    try:
        series = with_component(read_rows(path)["/metrics/x"], "Scalars:scalars")
    except Exception:  # a partly written file raises whatever its reader raises
        return None
    return [r["Scalars:scalars"][0] for r in series]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # `rerun --save` ends on SIGINT, footer-less
def test_stream_to_live_viewer_and_file(tmp_path):
    """`rerun --save` is a real gRPC receiver: the recorder tees to it and to its own file."""
    port, received, own = _free_port(), tmp_path / "received.rrd", tmp_path / "own.rrd"
    server = subprocess.Popen([str(RERUN_CLI), "--save", str(received), "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "rerun --save did not start listening"
                time.sleep(0.05)
        with Recorder(own, connect=f"rerun+http://127.0.0.1:{port}/proxy") as rec:
            for k in range(5):
                rec.set_index("frame", k)
                rec.log_scalars({"x": float(k)})
        deadline = time.monotonic() + 30  # the receiver streams to its file: wait until all five are there
        while _scalars(received) != EXPECTED and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:  # it once ignored SIGINT for over 60 s in a full CI run; the file has it all
            server.kill()
            server.wait(timeout=20)
    for path in (received, own):
        assert _scalars(path) == EXPECTED, path


# --------------------------------------------------------------------------------------------- crash safety

KILLED_RUN = """
import sys, time
import numpy as np
from vo.export.recording import Recorder, RecorderOptions
from vo.frames import CameraIntrinsics
intr = CameraIntrinsics(80.0, 80.0, 47.5, 31.5, 96, 64)
rec = Recorder(sys.argv[1], options=RecorderOptions(flush_interval_s=0.0))
rec.log_static_setup(intr)
img = np.full((64, 96, 3), 128, np.uint8)
for k in range(100000):
    T = np.eye(4); T[0, 3] = 0.1 * k
    rec.log_frame(k, 0.05 * k, img, intr.K, T)
    rec.log_scalars({"k": float(k)})
    print(k, flush=True)
    time.sleep(0.01)
"""


def test_killed_run_leaves_a_readable_recording(tmp_path):
    path = tmp_path / "killed.rrd"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RUN, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    reported = -1
    try:
        while reported < 5:
            line = proc.stdout.readline()
            assert line, f"logger died early: {proc.stderr.read()[-2000:]}"
            reported = int(line)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=20)
    assert proc.returncode == -signal.SIGKILL

    # No footer: `rerun rrd verify` refuses the file, but the chunk stream is all there.
    verify = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(path)], capture_output=True, text=True,
                            timeout=60)
    assert verify.returncode != 0 and "footer" in verify.stderr
    with pytest.warns(RerunWarning, match="footer"):
        rows = read_rows(path)
    frames = {r["frame"] for r in with_component(rows["/world/camera/est/image"], "EncodedImage:blob")}
    assert set(range(reported + 1)) <= frames
    tf = {r["frame"]: r["Transform3D:translation"][0][0]
          for r in with_component(rows["/world/camera/est"], "Transform3D:translation")}
    assert all(tf[k] == pytest.approx(0.1 * k, abs=1e-6) for k in range(reported + 1))

    repaired = tmp_path / "repaired.rrd"
    assert repair_rrd(path, repaired) > 0
    verify = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(repaired)], capture_output=True, text=True,
                            timeout=60)
    assert verify.returncode == 0, verify.stderr
    frames = {r["frame"] for r in with_component(read_rows(repaired)["/world/camera/est/image"],
                                                 "EncodedImage:blob")}
    assert set(range(reported + 1)) <= frames
