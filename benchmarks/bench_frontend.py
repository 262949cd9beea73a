"""Classical front-end configurations against the plain frame-to-frame VO, side by side in one run.

    .venv/bin/python benchmarks/bench_frontend.py [--data $VO_DATA] [--synth 1 2 3] [--repeats 3] \
        [--configs klt klt/opencv orb sift xfeat klt+ba klt+seq] [--baselines orb sift]

Sequences: every sequence folder under ``--data`` (default ``$VO_DATA``) and synthetic hand-held walks with turns
(``vo synth --scene trajectory``, 150 frames, 640×480, one per ``--synth`` seed, rendered into a temporary
folder). For each sequence and repeat the baselines (features + essential matrix + recoverPose, unit steps:
``vo.frontend.baseline``) and the configurations (``vo run --frontend opencv``, no recording) run one after the
other, so machine load hits all alike. A configuration is ``FEATURES[/GEOMETRY][+ba][+seq]``
(``klt/opencv+ba+seq``: KLT tracks, OpenCV estimators, ``--refine ba``, ``--sequence-ba``). Prints per sequence
the median over the repeats of Sim(3) ATE (% of the path length) and frames/s end to end (decode included), and the ratio ATE / ATE of the SIFT
baseline.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from pipelines.cli import main as vo_main
from vo.frontend.baseline import frame_to_frame_vo
from vo.metrics import Alignment, compare_trajectories
from vo.readers import open_sequence
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout


def run_config(sequence: Path, config: str, out: Path) -> tuple[float, float, dict]:
    """(ATE % of path, frames/s, summary) of one ``vo run`` with configuration ``config``."""
    features, *stages = config.split("+")  # "klt/opencv+ba+seq": --geometry opencv --refine ba --sequence-ba
    features, _, geometry = features.partition("/")
    argv = ["run", str(sequence), "--frontend", "opencv", "--features", features, "--out", str(out),
            "--no-record", "--no-progress"]
    if geometry:
        argv += ["--geometry", geometry]
    for stage in stages:
        argv += ["--sequence-ba"] if stage == "seq" else ["--refine", stage]
    with contextlib.redirect_stdout(io.StringIO()):
        rc = vo_main(argv)
    if rc != 0:
        raise SystemExit(f"vo {' '.join(argv)} failed with exit code {rc}")
    s = json.loads((out / "summary.json").read_text())
    return s["metrics"]["ate"]["percent_of_path"], s["frames_per_s"], s


def run_baseline(sequence: Path, features: str) -> tuple[float, float]:
    reader = open_sequence(sequence)
    t0 = time.perf_counter()
    t, T = frame_to_frame_vo(iter(reader), features)
    fps = len(t) / (time.perf_counter() - t0)
    gt_ids = sorted(reader.ground_truth)
    ts_of = dict(zip(reader.indices.tolist(), reader.timestamps.tolist(), strict=True))
    c = compare_trajectories(t, T, np.array([ts_of[i] for i in gt_ids]),
                             np.stack([reader.ground_truth[i] for i in gt_ids]), Alignment.SIM3, max_diff=1e-6)
    return c.ate.percent_of_path, fps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=Path(os.environ["VO_DATA"]) if "VO_DATA" in os.environ else None)
    p.add_argument("--sequences", nargs="*", default=None, help="names under --data (default: all)")
    p.add_argument("--synth", type=int, nargs="*", default=[1, 2, 3], help="seeds of synthetic walks")
    p.add_argument("--synth-frames", type=int, default=150)
    p.add_argument("--configs", nargs="+", default=["klt", "klt+ba", "klt/opencv", "orb", "sift"])
    p.add_argument("--baselines", nargs="+", default=["orb", "sift"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=None, help="also write the medians here")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sequences: dict[str, Path] = {}
        if args.data is not None:
            for d in sorted(args.data.iterdir()):
                if d.is_dir() and (args.sequences is None or d.name in args.sequences):
                    sequences[d.name] = d
        for seed in args.synth:
            cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=args.synth_frames, width=640, height=480, seed=seed)
            sequences[f"walk{seed}"] = write_tum_layout(generate_sequence(cfg), tmp / f"walk{seed}")
        rows = {}
        for name, seq in sequences.items():
            res: dict[str, list[tuple[float, float]]] = {}
            for k in range(args.repeats):
                for b in args.baselines:
                    res.setdefault(f"f2f-{b}", []).append(run_baseline(seq, b))
                for c in args.configs:
                    ate, fps, _ = run_config(seq, c, tmp / f"{name}-{c.replace('/', '_')}-{k}")
                    res.setdefault(c, []).append((ate, fps))
            rows[name] = {c: (statistics.median(a for a, _ in v), statistics.median(f for _, f in v))
                          for c, v in res.items()}
            ref = rows[name].get("f2f-sift", (None,))[0]
            print(f"\n{name} (median of {args.repeats})")
            for c, (ate, fps) in rows[name].items():
                ratio = f"{ate / ref:6.2f}× f2f-sift" if ref else ""
                print(f"  {c:16s} ATE {ate:8.3f} % {fps:7.1f} frames/s  {ratio}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
