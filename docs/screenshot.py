"""Make ``docs/recording.png``: a screenshot of the Rerun viewer showing a ``vo run`` recording.

    .venv/bin/python docs/screenshot.py [--rrd FILE.rrd] [--frontend auto|network|opencv] [--out docs/recording.png]

Needs a Vulkan driver for the viewer; with no GPU, Mesa's software one (lavapipe)::

    apt-get install -y mesa-vulkan-drivers

Steps:

1. Without ``--rrd``: ``vo demo`` renders its synthetic sequence (120 frames, 320x240, seed 7) and runs
   ``vo run`` on it, saving the recording; the front-end is the network when ``models/weights/small.pt``
   exists, else OpenCV ORB (``--frontend`` overrides).
2. The viewer that ships with rerun-sdk starts headless (no window, ``--headless --renderer vulkan``),
   listening on 127.0.0.1 only.
3. The recording's chunks are streamed into it (``RecordingStream.send_chunks``), followed by a blueprint for
   the picture: the layout of :func:`vo.export.recording.vo_blueprint` without the views this recording has no data
   for, side panels collapsed, the 3D eye framing the trajectory, line widths in UI points.
4. Time cursor on the last frame; once the picture stops changing (chunks in, notifications faded) the
   viewer takes the screenshot (``rerun.experimental.ViewerClient``).
5. The PNG is reduced to a 256-colour palette so it stays small.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

LAVAPIPE_ICD = Path("/usr/share/vulkan/icd.d/lvp_icd.x86_64.json")
WINDOW = (1600, 1000)
# 2D views of vo_blueprint(): origin → title.
IMAGE_VIEWS = {
    "world/camera/est/image": "input",
    "render/current": "render (current)",
    "render/novel": "render (novel view)",
    "fields/direction": "ray directions",
    "fields/moment": "ray moments",
}


@dataclass
class Contents:
    """What a recording holds: entities with temporal data, the last frame, the final estimated path."""

    application_id: str
    recording_id: str
    entities: set[str]
    last_frame: int
    positions: np.ndarray  # (M, 3) of the last world/trajectory/est strip, world frame
    raw_image: bool  # the input image logged as rr.Image (RecorderOptions RAW), not JPEG


def read_contents(rrd: Path) -> Contents:
    reader = RrdReader(rrd)
    entry = reader.recordings()[0]
    entities: set[str] = set()
    last_frame = 0
    raw_image = False
    strips: list[tuple[bytes, list]] = []  # (row id, strip) of world/trajectory/est
    for chunk in reader.stream().to_chunks():
        if chunk.is_static:
            continue
        entities.add(chunk.entity_path.strip("/"))
        rb = chunk.to_record_batch()
        if "frame" in rb.schema.names:
            last_frame = max(last_frame, max(v for v in rb.column("frame").to_pylist() if v is not None))
        raw_image |= chunk.entity_path == "/world/camera/est/image" and "Image:buffer" in rb.schema.names
        if chunk.entity_path == "/world/trajectory/est" and "LineStrips3D:strips" in rb.schema.names:
            ids = rb.column("rerun.controls.RowId").to_pylist()
            strips += [(i, s) for i, s in zip(ids, rb.column("LineStrips3D:strips").to_pylist(), strict=True)
                       if s is not None]
    if not strips:
        raise SystemExit(f"{rrd}: no world/trajectory/est in the recording: not a vo run recording")
    positions = np.array(max(strips, key=lambda item: item[0])[1][0], dtype=np.float64)
    return Contents(entry.application_id, entry.recording_id, entities, int(last_frame), positions, raw_image)


def has_data(contents: Contents, origin: str, exclude: str | None = None) -> bool:
    return any((e == origin or e.startswith(origin + "/")) and not (exclude and e.startswith(exclude))
               for e in contents.entities)


def eye_for(positions: np.ndarray) -> rrb.EyeControls3D:
    """Looking down on the path at about 40°, from behind its start. World = first camera, OpenCV axes:
    up is −y, the walk goes along +z."""
    centre = 0.5 * (positions.min(0) + positions.max(0))
    extent = float(np.linalg.norm(positions.max(0) - positions.min(0)))
    direction = np.array([0.35, -0.75, -0.9])
    direction /= np.linalg.norm(direction)
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=centre + 0.95 * extent * direction,
                             look_target=centre, eye_up=[0.0, -1.0, 0.0])


def screenshot_blueprint(contents: Contents) -> rrb.Blueprint:
    """vo_blueprint()'s layout, keeping only views with data; side panels collapsed."""
    extent = float(np.linalg.norm(np.ptp(contents.positions, axis=0)))
    world = rrb.Spatial3DView(
        origin="world", name="world", eye_controls=eye_for(contents.positions),
        overrides={
            # Frusta a few camera steps deep; the ground truth's wireframe in UI points (the recording gives
            # 1.0, which Rerun takes as scene units). The estimate's entity lists its image visualizer too:
            # an override names every visualizer the entity keeps.
            "world/camera/gt/image": rr.Pinhole.from_fields(line_width=-1.0, image_plane_distance=0.07 * extent),
            "world/camera/est/image": [rr.Pinhole.from_fields(image_plane_distance=0.07 * extent),
                                       (rr.Image if contents.raw_image else rr.EncodedImage).from_fields(
                                           opacity=1.0)],
            "world/trajectory/est": rr.LineStrips3D.from_fields(radii=-2.0),
            "world/trajectory/gt": rr.LineStrips3D.from_fields(radii=-1.5),
            "world/graph/edges": rr.LineStrips3D.from_fields(radii=-0.5),
        },
    )
    images = [rrb.Spatial2DView(origin=o, name=n) for o, n in IMAGE_VIEWS.items() if has_data(contents, o)]
    right: list = []
    shares: list[float] = []
    if images:
        right.append(rrb.Grid(*images, grid_columns=2) if len(images) > 1 else images[0])
        shares.append(3.0 if len(images) > 2 else 2.0)
    if has_data(contents, "metrics", exclude="metrics/timing"):
        right.append(rrb.TimeSeriesView(origin="metrics", contents=["+ $origin/**", "- $origin/timing/**"],
                                        name="errors"))
        shares.append(1.2)
    if has_data(contents, "metrics/timing"):
        right.append(rrb.TimeSeriesView(origin="metrics/timing", name="timings [ms]"))
        shares.append(1.0)
    if has_data(contents, "log"):
        right.append(rrb.TextLogView(origin="log", name="log"))
        shares.append(0.6)
    layout = rrb.Horizontal(world, rrb.Vertical(*right, row_shares=shares), column_shares=[3, 2]) if right \
        else world
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="frame"),
        rrb.TopPanel(state="hidden"),
    )


def make_recording(tmp: Path, frontend: str) -> Path:
    from models.estimator import DEFAULT_CHECKPOINT
    from pipelines.cli import main as vo_main

    if frontend == "auto":
        frontend = "network" if DEFAULT_CHECKPOINT.is_file() else "opencv"
    rrd = tmp / f"demo-{frontend}.rrd"
    rc = vo_main(["demo", "--frontend", frontend, "--out", str(tmp / "demo"), "--save", str(rrd)])
    if rc != 0:
        raise SystemExit(f"vo demo --frontend {frontend} failed with exit code {rc}")
    return rrd


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_viewer(port: int, log_path: Path) -> subprocess.Popen:
    """The rerun-sdk viewer binary, headless, software Vulkan when there is no other driver."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).parent / "rerun"  # the binary itself: the `rerun` script would fork it
    env = dict(os.environ)
    if "VK_ICD_FILENAMES" not in env and LAVAPIPE_ICD.is_file():
        env["VK_ICD_FILENAMES"] = str(LAVAPIPE_ICD)
    runtime = log_path.parent / "xdg"
    runtime.mkdir(mode=0o700, exist_ok=True)
    env.setdefault("XDG_RUNTIME_DIR", str(runtime))
    cmd = [str(exe), "--headless", "--bind", "127.0.0.1", "--port", str(port), "--renderer", "vulkan",
           "--hide-welcome-screen", "--window-size", f"{WINDOW[0]}x{WINDOW[1]}"]
    return subprocess.Popen(cmd, env=env, stdout=open(log_path, "w"), stderr=subprocess.STDOUT,  # noqa: SIM115
                            start_new_session=True)


def connect(url: str, viewer: subprocess.Popen, log_path: Path, timeout_s: float = 30.0):
    from rerun.experimental import ViewerClient

    deadline = time.monotonic() + timeout_s
    while True:
        if viewer.poll() is not None:
            raise SystemExit(f"the viewer exited ({viewer.returncode}); its log:\n{log_path.read_text()[-3000:]}")
        try:
            client = ViewerClient.connect(url)
            client.get_state()
            return client
        except Exception:  # noqa: BLE001 - not listening yet
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def stable_screenshot(client, t0: float, min_wait_s: float = 14.0, timeout_s: float = 90.0) -> bytes:
    """The first screenshot equal to the one before it, no earlier than ``min_wait_s`` after ``t0`` (the
    viewer's start: its notifications must have faded)."""
    previous = None
    while True:
        png = client.take_screenshot()
        digest = hashlib.sha1(png).digest()
        if digest == previous and time.monotonic() - t0 >= min_wait_s:
            return png
        if time.monotonic() - t0 > timeout_s:
            print("warning: the picture never settled; taking the last one", file=sys.stderr)
            return png
        previous = digest
        time.sleep(1.0)


def screenshot(rrd: Path, out: Path, tmp: Path) -> None:
    from PIL import Image

    contents = read_contents(rrd)
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    log_path = tmp / "viewer.log"
    t_start = time.monotonic()
    viewer = start_viewer(port, log_path)
    try:
        client = connect(url, viewer, log_path)
        rec = rr.RecordingStream(contents.application_id, recording_id=contents.recording_id,
                                 send_properties=False)
        rec.set_sinks(rr.GrpcSink(url))
        rec.send_chunks(RrdReader(rrd).stream())
        rec.send_blueprint(screenshot_blueprint(contents), make_active=True, make_default=True)
        rec.flush()
        deadline = time.monotonic() + 30.0
        while not any(t.name == "frame" and t.end == contents.last_frame
                      for r in client.get_state().recordings for t in r.timelines):
            if time.monotonic() > deadline:
                raise SystemExit("the recording did not arrive in the viewer")
            time.sleep(0.5)
        client.set_time("frame", sequence=contents.last_frame, play_state="paused")
        png = stable_screenshot(client, t_start)
        rec.disconnect()
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)
        viewer.wait(timeout=10)
    image = Image.open(io.BytesIO(png)).convert("RGB")
    image = image.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    out.parent.mkdir(parents=True, exist_ok=True)
    image.save(out, optimize=True)
    print(f"{out}: {image.width}x{image.height}, {out.stat().st_size / 1024:.0f} KiB "
          f"(recording {rrd}, {len(contents.entities)} entities, last frame {contents.last_frame})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rrd", type=Path, default=None, help="a vo run recording (default: make one with vo demo)")
    p.add_argument("--frontend", choices=["auto", "network", "opencv", "oracle"], default="auto")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "recording.png")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rrd = args.rrd or make_recording(tmp, args.frontend)
        screenshot(rrd, args.out, tmp)


if __name__ == "__main__":
    main()
