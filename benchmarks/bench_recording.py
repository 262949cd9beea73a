"""Cost of Rerun recording: per call on synthetic data, and as a share of a real VO run.

    .venv/bin/python benchmarks/bench_recording.py [--data ../shared/data] [--repeats 3]

Part 1 times each Recorder call on a 640×480 frame (medians over many calls). Part 2 runs ``vo run``'s
``run_sequence`` (OpenCV front-end) on new_tsukuba and kitti_seq1 with and without a recording and reports
the medians of total time, time inside the recorder and the .rrd size. Target: recording ≤ 10 % of a run.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from vo.export.recording import ImageEncoding, Recorder, RecorderOptions
from vo.frames import CameraIntrinsics

REPO = Path(__file__).resolve().parents[1]


def _natural_image(k: int, w: int = 640, h: int = 480) -> np.ndarray:
    """A textured but compressible image (JPEG of pure noise would be unrealistically expensive)."""
    rng = np.random.default_rng(k)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    base = 120 + 60 * np.sin(u / 23 + k * 0.1) * np.cos(v / 31) + rng.normal(0, 6, (h, w)).astype(np.float32)
    return np.clip(np.stack([base, base * 0.9 + 10, base * 0.8 + 20], -1), 0, 255).astype(np.uint8)


def bench_calls(n: int = 60) -> None:
    intr = CameraIntrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)
    images = [_natural_image(k) for k in range(8)]
    T = np.eye(4)
    rng = np.random.default_rng(0)
    rays = rng.standard_normal((8, 256, 6))
    rays[..., :3] /= np.linalg.norm(rays[..., :3], axis=-1, keepdims=True)
    cases = {
        "log_frame jpeg q75": RecorderOptions(),
        "log_frame jpeg q75, flush every frame": RecorderOptions(flush_interval_s=0.0),
        "log_frame jpeg q75, image_scale 0.5": RecorderOptions(image_scale=0.5),
        "log_frame raw": RecorderOptions(image_encoding=ImageEncoding.RAW),
    }
    print(f"Per call, 640x480 RGB, median of {n} calls [ms]:")
    with tempfile.TemporaryDirectory() as tmp:
        for name, opts in cases.items():
            path = Path(tmp) / "b.rrd"
            times = []
            with Recorder(path, options=opts) as rec:
                rec.log_static_setup(intr)
                for k in range(n):
                    t0 = time.perf_counter()
                    rec.log_frame(k, 0.05 * k, images[k % 8], intr.K, T, T)
                    times.append(time.perf_counter() - t0)
            kib = path.stat().st_size / n / 1024
            print(f"  {name:42s} {1000 * statistics.median(times):7.2f}   ({kib:.0f} KiB/frame)")

        path = Path(tmp) / "c.rrd"
        others = {"log_trajectory 1000 points": [], "log_pose_graph 300 nodes/600 edges": [],
                  "log_rays 8x256 (subsample 2)": [], "log_render 224x224": [], "log_scalars 6 series": []}
        pos = rng.standard_normal((1000, 3))
        graph = {i: rng.standard_normal(3) for i in range(300)}
        edges = [(i, i + 1) for i in range(299)] + [(i, i + 2) for i in range(298)]
        Ts = np.broadcast_to(np.eye(4), (8, 4, 4)).copy()
        Ts[:, 0, 3] = np.arange(8)
        render = rng.random((224, 224, 3))
        with Recorder(path) as rec:
            rec.log_static_setup(intr)
            for k in range(n):
                rec.set_index("frame", k)
                calls = (
                    ("log_trajectory 1000 points", lambda: rec.log_trajectory("est", pos, np.arange(1000))),
                    ("log_pose_graph 300 nodes/600 edges", lambda: rec.log_pose_graph(graph, edges)),
                    ("log_rays 8x256 (subsample 2)", lambda: rec.log_rays(Ts, rays, 16)),
                    ("log_render 224x224", lambda: rec.log_render("current", render)),
                    ("log_scalars 6 series", lambda: rec.log_scalars({f"m/{j}": 1.0 for j in range(6)})),
                )
                for key, fn in calls:
                    t0 = time.perf_counter()
                    fn()
                    others[key].append(time.perf_counter() - t0)
        for key, times in others.items():
            print(f"  {key:42s} {1000 * statistics.median(times):7.2f}")


def _one_run(seq: Path, rrd: Path | None, out: Path) -> tuple[float, float, float, int]:
    """(total s, s inside the recorder, .rrd MiB, frames) of one OpenCV-ORB VO run."""
    from vo.frontend.opencv import FeatureKind, OpenCVWindowEstimator
    from vo.odometry import OdometryConfig
    from vo.readers import open_sequence
    from vo.runner import run_sequence

    reader = open_sequence(seq)
    rec = Recorder(rrd, enabled=rrd is not None)
    t0 = time.perf_counter()
    try:
        estimator = OpenCVWindowEstimator(8, FeatureKind.ORB)
        result = run_sequence(reader, estimator, out, OdometryConfig(), recorder=rec)
    finally:
        rec.close()
    total = time.perf_counter() - t0
    size = rrd.stat().st_size / 2**20 if rrd is not None else 0.0
    return total, rec.overhead_s, size, result.summary["frames"]


def bench_runs(data: Path, repeats: int) -> None:
    print(f"\nVO runs (OpenCV ORB front-end, window 8), median of {repeats}:")
    print(f"  {'sequence':14s} {'frames':>6s} {'no rec [s]':>10s} {'rec [s]':>8s} {'in recorder [s]':>15s} "
          f"{'share':>6s} {'rrd [MiB]':>9s}")
    for name in ("new_tsukuba", "kitti_seq1"):
        seq = data / name
        if not seq.exists():
            print(f"  {name}: not found under {data}, skipped")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            try:
                plain = [_one_run(seq, None, Path(tmp) / "out") for _ in range(repeats)]
                recorded = [_one_run(seq, Path(tmp) / "run.rrd", Path(tmp) / "out") for _ in range(repeats)]
            except Exception as exc:  # a front-end failure is not what this measures
                print(f"  {name}: the VO run failed ({type(exc).__name__}: {str(exc)[:100]}), skipped")
                continue
        base = statistics.median(r[0] for r in plain)
        total, inside, size = (statistics.median(r[j] for r in recorded) for j in range(3))
        print(f"  {name:14s} {recorded[0][3]:6d} {base:10.2f} {total:8.2f} {inside:15.3f} "
              f"{inside / total:6.1%} {size:9.1f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--calls", type=int, default=60)
    args = p.parse_args()
    bench_calls(args.calls)
    bench_runs(args.data, args.repeats)


if __name__ == "__main__":
    main()
