"""``vo run`` end to end: frames/s and where the time goes, with and without the Rerun recording.

    .venv/bin/python benchmarks/bench_vo.py [--frames 120] [--size 320x240] [--repeats 3] [--frontends ...]

Renders one synthetic sequence (TUM layout, exact ground truth), then runs ``vo run`` in-process
(``pipelines.cli.main``) for each front-end (oracle, opencv, and network when ``models/weights/small.pt``
exists), recording to an .rrd and with ``--no-record``, alternating the two so drift hits both alike. Prints
medians over the repeats of: frames/s from summary.json (the pipeline: decode → front-end → graph → outputs →
recording), frames/s of the whole command (wall clock, also closing the .rrd and plotting comparison.png), the
stage breakdown of summary.json ``time_s`` in ms per frame, the .rrd size, and the recording overhead as the
ratio of the medians (recorded / not recorded). The pose graph alone: benchmarks/bench_posegraph.py.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from models.estimator import DEFAULT_CHECKPOINT
from pipelines.cli import main as vo_main
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout

STAGES = ("decode", "network", "keyframes", "graph", "sequence_ba", "output", "record")


def run_once(sequence: Path, frontend: str, out: Path, record: bool) -> dict:
    """One ``vo run``; returns summary.json plus the wall clock of the whole command and the .rrd size."""
    rrd = out / "run.rrd"
    argv = ["run", str(sequence), "--frontend", frontend, "--out", str(out), "--no-progress"]
    argv += ["--save", str(rrd)] if record else ["--no-record"]
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc = vo_main(argv)
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"vo {' '.join(argv)} failed with exit code {rc}")
    summary = json.loads((out / "summary.json").read_text())
    summary["wall_s"] = wall
    summary["rrd_bytes"] = rrd.stat().st_size if record else 0
    return summary


def median_of(runs: list[dict]) -> dict:
    frames = runs[0]["frames"]
    med = lambda xs: statistics.median(xs)  # noqa: E731
    return {
        "frames": frames,
        "fps": med([r["frames_per_s"] for r in runs]),
        "fps_wall": med([frames / r["wall_s"] for r in runs]),
        "total_s": med([r["time_s"]["total"] for r in runs]),
        "wall_s": med([r["wall_s"] for r in runs]),
        "stages_ms": {s: 1000.0 * med([r["time_s"].get(s, 0.0) for r in runs]) / frames for s in STAGES},
        "rrd_mib": med([r["rrd_bytes"] for r in runs]) / 2**20,
        "ate": runs[0].get("metrics", {}).get("ate", {}).get("percent_of_path"),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--size", default="320x240", help="WxH")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--frontends", nargs="+", default=None, help="default: oracle opencv [network]")
    args = p.parse_args()
    torch.set_num_threads(1)
    width, height = (int(v) for v in args.size.lower().split("x"))
    frontends = args.frontends or ["oracle", "opencv"] + (["network"] if DEFAULT_CHECKPOINT.is_file() else [])
    if "network" not in frontends:
        print(f"(network front-end skipped: no {DEFAULT_CHECKPOINT})")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=args.frames, width=width, height=height,
                          seed=args.seed)
        sequence = write_tum_layout(generate_sequence(cfg), tmp / "synthetic")
        print(f"synthetic sequence: {args.frames} frames {width}x{height} (seed {args.seed}), "
              f"rendered in {time.perf_counter() - t0:.1f} s; median of {args.repeats} runs each, 1 torch thread")

        results: dict[tuple[str, bool], dict] = {}
        for frontend in frontends:
            runs: dict[bool, list[dict]] = {True: [], False: []}
            run_once(sequence, frontend, tmp / "warmup", record=True)  # imports, caches, lazy inits
            for k in range(args.repeats):
                for record in (True, False) if k % 2 == 0 else (False, True):
                    runs[record].append(run_once(sequence, frontend, tmp / f"{frontend}-{record}-{k}", record))
            for record in (True, False):
                results[frontend, record] = median_of(runs[record])

    header = (f"{'front-end':10s} {'record':>6s} {'frames/s':>9s} {'e2e f/s':>8s} | "
              + " ".join(f"{s:>9s}" for s in STAGES) + f" | {'.rrd MiB':>8s} {'ATE %':>7s}")
    print("\nframes/s: summary.json (pipeline) and whole command (wall clock); stages in ms per frame")
    print(header)
    print("-" * len(header))
    for (frontend, record), r in results.items():
        ate = "" if r["ate"] is None else f"{r['ate']:7.2f}"
        print(f"{frontend:10s} {'yes' if record else 'no':>6s} {r['fps']:9.1f} {r['fps_wall']:8.1f} | "
              + " ".join(f"{r['stages_ms'][s]:9.2f}" for s in STAGES) + f" | {r['rrd_mib']:8.2f} {ate:>7s}")
    print("\nrecording overhead (median time recorded / not recorded):")
    for frontend in frontends:
        rec, norec = results[frontend, True], results[frontend, False]
        print(f"  {frontend:10s} pipeline {rec['total_s'] / norec['total_s']:5.2f}x   "
              f"whole command {rec['wall_s'] / norec['wall_s']:5.2f}x   "
              f"(record stage {rec['stages_ms']['record']:.2f} ms/frame)")


if __name__ == "__main__":
    main()
