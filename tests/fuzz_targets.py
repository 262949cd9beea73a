"""Property-based fuzzing of every parser: whatever the bytes, a parser returns or raises the project's own
:class:`vo.errors.VOError` — never another exception.

Each target writes a generated file (or folder) and calls the real parser on it. Inputs are drawn both freely
(lines of number-like tokens, JSON values, bytes) and as mutations of a valid file, so most examples get past
the first line. ``tests/test_fuzz.py`` runs each target with a few hundred examples;
``benchmarks/fuzz.py`` runs ≥ 10 000 per target.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st

from vo.errors import VOError

# ----------------------------------------------------------------------------------------------- strategies

NUMBERS = ["0", "1", "-1", "0.5", "1e3", "-0", "3.14159", "1e-9", "2", "10", "100", "1000000000"]
ODD = ["nan", "NaN", "inf", "-inf", "1e309", "-1e309", "0x10", "1_000", "", "abc", "#", ",", ":", "P0:", "P2:",
       "Tr:", "é", "\x00", "1,2", "99999999999999999999999999", "１", "1e", "--1", "+1", ".", "None", "null", "[]"]
token = st.one_of(
    st.sampled_from(NUMBERS), st.sampled_from(ODD), st.integers(-10**20, 10**20).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr), st.text(max_size=4),
)
SEPARATORS = [" ", "\t", ",", ", ", "  "]


def lines(fields: int, max_lines: int = 6) -> st.SearchStrategy[str]:
    """Text of up to ``max_lines`` rows of about ``fields`` tokens (fewer, more), maybe comments and CRLF."""
    row = st.tuples(st.lists(token, min_size=max(0, fields - 2), max_size=fields + 2), st.sampled_from(SEPARATORS))
    text_rows = st.lists(row.map(lambda r: r[1].join(r[0])), max_size=max_lines)
    return st.tuples(text_rows, st.sampled_from(["\n", "\r\n", "\r"]), st.booleans()).map(
        lambda t: ("# header\n" if t[2] else "") + t[1].join(t[0]))


def mutated(valid: str | bytes) -> st.SearchStrategy:
    """``valid`` with a few characters replaced, deleted or inserted, and maybe truncated."""
    is_bytes = isinstance(valid, bytes)
    piece = st.binary(max_size=4) if is_bytes else st.one_of(token, st.text(max_size=3))
    edit = st.tuples(st.integers(0, max(len(valid), 1)), st.sampled_from(["replace", "delete", "insert"]), piece)

    def apply(args):
        edits, cut = args
        out = valid
        for pos, op, p in edits:
            pos = min(pos, len(out))
            if op == "replace":
                out = out[:pos] + p + out[pos + len(p):]
            elif op == "delete":
                out = out[:pos] + out[pos + 1 + len(p):]
            else:
                out = out[:pos] + p + out[pos:]
        return out[:cut] if cut is not None else out

    return st.tuples(st.lists(edit, min_size=1, max_size=4), st.none() | st.integers(0, len(valid))).map(apply)


def text_of(fields: int, valid: str) -> st.SearchStrategy[str]:
    return st.one_of(lines(fields), mutated(valid), st.just(valid))


json_value = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**12) | st.floats() | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)


def json_like(valid: dict) -> st.SearchStrategy[str]:
    """JSON text: the valid dict with values swapped for odd ones, free JSON values, or mutated text."""
    def perturb(args):
        replacements, drop = args
        d = json.loads(json.dumps(valid))
        for key, value in replacements:
            _set_path(d, key, value)
        for key in drop:
            d.pop(key, None)
        return json.dumps(d, allow_nan=True)

    keys = _paths(valid)
    structured = st.tuples(st.lists(st.tuples(st.sampled_from(keys), json_value), max_size=3),
                           st.lists(st.sampled_from(list(valid)), max_size=2)).map(perturb)
    return st.one_of(structured, json_value.map(lambda v: json.dumps(v, allow_nan=True)),
                     mutated(json.dumps(valid)))


def _paths(d: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(d, dict):
        for k, v in d.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d[:3]):
            out += _paths(v, (*prefix, i))
    return out


def _set_path(d: Any, path: tuple, value: Any) -> None:
    """``d[p0][p1]… = value`` where that path still exists (an earlier replacement may have removed it)."""
    with contextlib.suppress(KeyError, IndexError, TypeError):
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value


# ----------------------------------------------------------------------------------------------- targets


@dataclass
class Target:
    """``setup(workdir)`` once, then ``check(workdir, example)`` per generated ``strategy`` example."""

    strategy: st.SearchStrategy
    check: Callable[[Path, Any], None]
    valid: Any  # an example that must parse: the strategies mutate it
    setup: Callable[[Path], None] = lambda workdir: None


W, H = 24, 18
TUM_VALID = "1.0 0 0 0 0 0 0 1\n2.0 0.1 0 0 0 0 0.0998 0.995\n3.0 0.2 0.1 0 0 0 0 1\n"
KITTI_VALID = "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1 0.1\n1 0 0 1 0 1 0 0 0 0 1 0.2\n"
CALIB_VALID = "P0: 20 0 12 0 0 20 9 0 0 0 1 0\nP1: 20 0 12 -5 0 20 9 0 0 0 1 0\nTr: 1 0 0 0 0 1 0 0 0 0 1 0\n"
TIMES_VALID = "0.0\n0.1\n0.2\n"
TSUKUBA_VALID = "0 0 0 1 0 0 0 1 0 0 0 1\n10 0 0 1 0 0 0 1 0 0 0 1\n20 0 5 1 0 0 0 1 0 0 0 1\n"
POSE_VALID = "1 0 0 0\n0 1 0 0\n0 0 1 0.5\n0 0 0 1\n"
EUROC_CSV_VALID = "#timestamp [ns],filename\n1000000000,0.png\n1050000000,1.png\n1100000000,2.png\n"
EUROC_GT_VALID = ("#t,px,py,pz,qw,qx,qy,qz,vx,vy,vz\n1000000000,0,0,0,1,0,0,0,0,0,0\n"
                  "1050000000,0.1,0,0,1,0,0,0,0,0,0\n1100000000,0.2,0,0,1,0,0,0,0,0,0\n")
SENSOR_VALID = ("camera_model: pinhole\nintrinsics: [20, 20, 12, 9]\nresolution: [24, 18]\n"
                "distortion_model: radial-tangential\ndistortion_coefficients: [0.01, 0, 0, 0]\n"
                "T_BS:\n  rows: 4\n  cols: 4\n  data: [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n")
INTRINSICS_VALID = {"fx": 20.0, "fy": 20.0, "cx": 12.0, "cy": 9.0, "width": W, "height": H, "distortion": [0.01, 0, 0, 0]}
NERF_VALID = {"camera_angle_x": 0.9, "w": W, "h": H,
              "frames": [{"file_path": f"images/{i}.png", "transform_matrix":
                          [[1, 0, 0, 0.1 * i], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]} for i in range(3)]}


def _images(folder: Path, names: list[str]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for n in names:
        cv2.imwrite(str(folder / n), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))


def _write(path: Path, content: str | bytes) -> Path:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        with open(path, "w", encoding="utf-8", errors="surrogateescape", newline="") as f:
            f.write(content)
    return path


def _open_and_read(path: Path) -> None:
    """Open a sequence and decode its first frame (the parse and the first use of what was parsed)."""
    from vo.readers import open_sequence

    reader = open_sequence(path, undistort=True)
    for frame in reader:
        assert frame.image.ndim == 3
        break


def _traj(check_fn):
    def check(workdir: Path, text: str) -> None:
        check_fn(_write(workdir / "traj.txt", text))
    return check


def _tum_setup(workdir: Path) -> None:
    _images(workdir / "tum" / "rgb", ["0.png", "1.png", "2.png"])
    _write(workdir / "tum" / "intrinsics.yaml", "fx: 20\nfy: 20\ncx: 12\ncy: 9\n")


def _tum_check(workdir: Path, example: tuple[str, str]) -> None:
    rgb, gt = example
    _write(workdir / "tum" / "rgb.txt", rgb)
    _write(workdir / "tum" / "groundtruth.txt", gt)
    _open_and_read(workdir / "tum")


def _kitti_setup(workdir: Path) -> None:
    _images(workdir / "kitti" / "image_0", ["000000.png", "000001.png", "000002.png"])


def _kitti_check(workdir: Path, example: tuple[str, str, str]) -> None:
    calib, times, poses = example
    root = workdir / "kitti"
    _write(root / "calib.txt", calib)
    _write(root / "times.txt", times)
    _write(root / "poses.txt", poses)
    _open_and_read(root)


def _euroc_setup(workdir: Path) -> None:
    _images(workdir / "euroc" / "mav0" / "cam0" / "data", ["0.png", "1.png", "2.png"])
    (workdir / "euroc" / "mav0" / "state_groundtruth_estimate0").mkdir(parents=True)


def _euroc_check(workdir: Path, example: tuple[str, str, str]) -> None:
    csv, sensor, gt = example
    mav = workdir / "euroc" / "mav0"
    _write(mav / "cam0" / "data.csv", csv)
    _write(mav / "cam0" / "sensor.yaml", sensor)
    _write(mav / "state_groundtruth_estimate0" / "data.csv", gt)
    _open_and_read(workdir / "euroc")


def _intrinsics_check(workdir: Path, example: tuple[str, str]) -> None:
    from vo.readers.base import load_intrinsics_file

    suffix, text = example
    load_intrinsics_file(_write(workdir / f"K{suffix}", text), (W, H))


def _nerf_setup(workdir: Path) -> None:
    _images(workdir / "nerf" / "images", ["0.png", "1.png", "2.png"])


def _nerf_check(workdir: Path, text: str) -> None:
    _write(workdir / "nerf" / "transforms.json", text)
    _open_and_read(workdir / "nerf")


def _tsukuba_check(workdir: Path, text: str) -> None:
    from vo.readers.tsukuba import read_cam_traj_truth

    read_cam_traj_truth(_write(workdir / "cam_traj_truth.txt", text))


def _pose_check(workdir: Path, text: str) -> None:
    from vo.readers.sevenscenes import read_pose

    read_pose(_write(workdir / "frame-000000.pose.txt", text))


def _compare_check(workdir: Path, example: tuple[str, str, list[str]]) -> None:
    from pipelines.cli import main as vo_main

    est, gt, extra = example
    argv = ["compare", str(_write(workdir / "est.txt", est)), str(_write(workdir / "gt.txt", gt)), *extra]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = vo_main(argv)
    assert rc in (0, 2), rc
    if rc == 2:
        raise VOError("rejected")  # counted with the parsers' errors


# MCAP: JSON-encoded foxglove messages whose fields are generated, in a file written with the real writer.
MCAP_SCHEMAS = ("foxglove.RawImage", "foxglove.CompressedImage", "foxglove.CameraCalibration")


def _png_b64() -> str:
    ok, data = cv2.imencode(".png", np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8))
    return base64.b64encode(data.tobytes()).decode()


def _raw_b64(encoding_bytes: int = 3) -> str:
    return base64.b64encode(bytes(W * H * encoding_bytes)).decode()


MCAP_VALID = {
    "foxglove.RawImage": {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "cam", "width": W, "height": H,
                          "encoding": "rgb8", "step": W * 3, "data": _raw_b64()},
    "foxglove.CompressedImage": {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "cam", "format": "png",
                                 "data": _png_b64()},
    "foxglove.CameraCalibration": {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "cam", "width": W, "height": H,
                                   "distortion_model": "plumb_bob", "D": [0.01, 0, 0, 0, 0],
                                   "K": [20, 0, 12, 0, 20, 9, 0, 0, 1]},
}


def _mcap_bytes(image_schema: str, messages: list[str], calibration: str | None) -> bytes:
    from mcap.writer import Writer

    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    sid = w.register_schema(name=image_schema, encoding="jsonschema", data=b"{}")
    ch = w.register_channel(topic="/cam/image", message_encoding="json", schema_id=sid)
    if calibration is not None:
        cid = w.register_channel(topic="/cam/calibration", message_encoding="json", schema_id=w.register_schema(
            name="foxglove.CameraCalibration", encoding="jsonschema", data=b"{}"))
        w.add_message(cid, log_time=1, publish_time=1, data=calibration.encode("utf-8", "surrogateescape"))
    for k, m in enumerate(messages):
        w.add_message(ch, log_time=10 + k, publish_time=10 + k, data=m.encode("utf-8", "surrogateescape"))
    w.finish()
    return buf.getvalue()


def _mcap_messages_strategy() -> st.SearchStrategy:
    def of(schema: str):
        msgs = st.lists(json_like(MCAP_VALID[schema]), min_size=1, max_size=3)
        return st.tuples(st.just(schema), msgs, st.none() | json_like(MCAP_VALID["foxglove.CameraCalibration"]))
    return st.one_of(of("foxglove.RawImage"), of("foxglove.CompressedImage"))


def _mcap_check(workdir: Path, example: tuple[str, list[str], str | None]) -> None:
    schema, messages, calibration = example
    path = workdir / "m.mcap"
    path.write_bytes(_mcap_bytes(schema, messages, calibration))
    for p in (path.with_suffix(".yaml"),):
        p.unlink(missing_ok=True)
    if calibration is None:
        _write(path.with_suffix(".yaml"), "fx: 20\nfy: 20\ncx: 12\ncy: 9\n")
    _open_and_read(path)


MCAP_FILE_VALID = _mcap_bytes(
    "foxglove.CompressedImage",
    [json.dumps({**MCAP_VALID["foxglove.CompressedImage"], "timestamp": {"sec": 1, "nsec": k}}) for k in range(2)],
    json.dumps(MCAP_VALID["foxglove.CameraCalibration"]))


def _mcap_file_check(workdir: Path, data: bytes) -> None:
    path = workdir / "f.mcap"
    path.write_bytes(data)
    _open_and_read(path)


# Checkpoints: the header fields of a real (tiny) checkpoint replaced, and the file's bytes damaged.
def _checkpoint_payload() -> dict:
    import torch

    from models.checkpoint import FORMAT_VERSION
    from models.config import get_preset

    cfg = get_preset("small").to_dict()
    return {"format_version": FORMAT_VERSION, "config": cfg, "step": 10,
            "model": {"encoder.w": torch.zeros(2)}, "extra": {}}


def _checkpoint_header_strategy() -> st.SearchStrategy:
    payload = _checkpoint_payload()
    keys = [k for k in payload if k != "model"]
    cfg_keys = sorted(payload["config"])
    change = st.one_of(
        st.tuples(st.just("top"), st.sampled_from(keys), json_value),
        st.tuples(st.just("config"), st.sampled_from(cfg_keys), json_value),
        st.tuples(st.just("drop"), st.sampled_from(keys + ["model"]), st.none()),
    )
    return st.lists(change, min_size=1, max_size=3)


def _checkpoint_header_check(workdir: Path, changes: list) -> None:
    import torch

    from models.checkpoint import load_checkpoint
    from models.config import ModelConfig
    from vo.errors import CheckpointError, ConfigError

    payload = _checkpoint_payload()
    for where, key, value in changes:
        if where == "top":
            payload[key] = value
        elif where == "config":
            if isinstance(payload.get("config"), dict):
                payload["config"][key] = value
        else:
            payload.pop(key, None)
    path = workdir / "c.pt"
    torch.save(payload, path)
    meta = load_checkpoint(path)
    try:  # what load_model does next with the header (without building a possibly huge model)
        ModelConfig.from_dict(meta["config"])
    except ConfigError as e:
        raise CheckpointError(f"{path}: invalid stored config ({e})") from e


def _checkpoint_bytes_valid() -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(_checkpoint_payload(), buf)
    return buf.getvalue()


def _checkpoint_bytes_check(workdir: Path, data: bytes) -> None:
    from models.checkpoint import load_checkpoint

    load_checkpoint(_write(workdir / "b.pt", data))


def _targets() -> dict[str, Target]:
    from vo.trajio import read_kitti, read_trajectory, read_tum

    traj = st.one_of(text_of(8, TUM_VALID), text_of(12, KITTI_VALID))
    compare_opts = st.lists(st.sampled_from(["--align=se3", "--align=none", "--align=scale", "--delta-unit=m",
                                             "--delta=2", "--max-diff=10", "--format-est=kitti",
                                             "--format-gt=tum"]), max_size=2, unique=True)
    tum_rgb = "1.0 rgb/0.png\n1.1 rgb/1.png\n1.2 rgb/2.png\n"
    mcap_valid = ("foxglove.CompressedImage", [json.dumps(MCAP_VALID["foxglove.CompressedImage"])],
                  json.dumps(MCAP_VALID["foxglove.CameraCalibration"]))
    return {
        "tum_trajectory": Target(text_of(8, TUM_VALID), _traj(read_tum), TUM_VALID),
        "kitti_trajectory": Target(text_of(12, KITTI_VALID), _traj(read_kitti), KITTI_VALID),
        "trajectory_autodetect": Target(traj, _traj(read_trajectory), KITTI_VALID),
        "compare_inputs": Target(st.tuples(traj, traj, compare_opts), _compare_check, (TUM_VALID, TUM_VALID, [])),
        "tum_sequence": Target(st.tuples(text_of(2, tum_rgb), text_of(8, TUM_VALID)), _tum_check,
                               (tum_rgb, TUM_VALID), _tum_setup),
        "kitti_sequence": Target(st.tuples(text_of(13, CALIB_VALID), text_of(1, TIMES_VALID),
                                           text_of(12, KITTI_VALID)), _kitti_check,
                                 (CALIB_VALID, TIMES_VALID, KITTI_VALID), _kitti_setup),
        "euroc_sequence": Target(st.tuples(text_of(2, EUROC_CSV_VALID), st.one_of(mutated(SENSOR_VALID), lines(2)),
                                           text_of(11, EUROC_GT_VALID)), _euroc_check,
                                 (EUROC_CSV_VALID, SENSOR_VALID, EUROC_GT_VALID), _euroc_setup),
        "intrinsics_file": Target(st.tuples(st.sampled_from([".json", ".yaml"]), json_like(INTRINSICS_VALID)),
                                  _intrinsics_check, (".json", json.dumps(INTRINSICS_VALID))),
        "transforms_json": Target(json_like(NERF_VALID), _nerf_check, json.dumps(NERF_VALID), _nerf_setup),
        "tsukuba_poses": Target(text_of(12, TSUKUBA_VALID), _tsukuba_check, TSUKUBA_VALID),
        "sevenscenes_pose": Target(text_of(4, POSE_VALID), _pose_check, POSE_VALID),
        "mcap_messages": Target(_mcap_messages_strategy(), _mcap_check, mcap_valid),
        "mcap_file": Target(mutated(MCAP_FILE_VALID), _mcap_file_check, MCAP_FILE_VALID),
        "checkpoint_header": Target(_checkpoint_header_strategy(), _checkpoint_header_check, []),
        "checkpoint_bytes": Target(mutated(_checkpoint_bytes_valid()), _checkpoint_bytes_check,
                                   _checkpoint_bytes_valid()),
    }


TARGET_NAMES = ("tum_trajectory", "kitti_trajectory", "trajectory_autodetect", "compare_inputs", "tum_sequence",
                "kitti_sequence", "euroc_sequence", "intrinsics_file", "transforms_json", "tsukuba_poses",
                "sevenscenes_pose", "mcap_messages", "mcap_file", "checkpoint_header", "checkpoint_bytes")


def run_target(name: str, examples: int, seed: int = 0) -> dict:
    """Fuzz one target with ``examples`` generated inputs; raises the first non-``VOError`` failure (shrunk).

    Returns ``{"examples": run, "ok": parsed, "errors": VOErrors raised}``. The target's valid example is
    parsed first (a strategy that mutates a file the parser rejects would test nothing).
    """
    target = _targets()[name]
    counts = {"examples": 0, "ok": 0, "errors": 0}
    with tempfile.TemporaryDirectory(prefix=f"fuzz-{name}-") as d:
        workdir = Path(d)
        target.setup(workdir)
        old = os.getcwd()
        os.chdir(workdir)
        try:
            target.check(workdir, target.valid)
        finally:
            os.chdir(old)

        @hypothesis_seed(seed)
        @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(target.strategy)
        def check(example):
            counts["examples"] += 1
            try:
                target.check(workdir, example)
                counts["ok"] += 1
            except VOError as e:
                assert "\n" not in str(e), f"multi-line error: {e!r}"
                counts["errors"] += 1

        old = os.getcwd()
        os.chdir(workdir)  # relative paths in generated files resolve inside the sandbox
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # overflow warnings of absurd numbers, which are then rejected
                check()
        finally:
            os.chdir(old)
    return counts
