"""The sparse join's stages on one 512² frame pair: XFeat keypoints, LighterGlue matching, the solve, the rival test.

    .venv/bin/python benchmarks/bench_sparse.py [--repeats 7] [--threads 1] [--samples 500]

The pair is a held-out synthetic walk pair (seed 7, 512², the first finer octave of the 256-px model, where the
join runs), so the figures need no data. Prints the median ms of each stage over the repeats, run one after the
other in each repeat so machine load hits all alike, and the matches, inliers and rival share they give.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--samples", type=int, default=500, help="minimal samples of the rival test")
    args = p.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from models.match_geometry import INLIER_PX, RIVAL_DEG, _bearings, _grey, _solve_pair
    from vo.frontend.geometry import rival_share
    from vo.frontend.xfeat import LighterGlueMatcher
    from vo.synth import sample_window

    window = sample_window(7, "trajectory", n_frames=2, size=512, stride_range=(10, 10))
    grey = _grey(torch.from_numpy(window.images).permute(0, 3, 1, 2).float() / 255)
    K = np.asarray(window.K, np.float64)
    size = tuple(grey.shape[-2:])
    matcher = LighterGlueMatcher()
    times: dict[str, list[float]] = {"keypoints (per frame)": [], "LighterGlue match": [], "solve": [],
                                     "rival test": []}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        f0, f1 = matcher.features(grey[0]), matcher.features(grey[1])
        t1 = time.perf_counter()
        pairs = matcher.match(f0, f1, size, size)
        t2 = time.perf_counter()
        uv_1, uv_0 = f1[0][pairs[:, 1]], f0[0][pairs[:, 0]]
        fit = _solve_pair(uv_1, uv_0, K, K, pairs[:, 0])
        t3 = time.perf_counter()
        share = rival_share(_bearings(uv_1, K), _bearings(uv_0, K), fit.R, INLIER_PX / K[0, 0], away_deg=RIVAL_DEG,
                            samples=args.samples)
        t4 = time.perf_counter()
        for key, dt in zip(times, ((t1 - t0) / 2, t2 - t1, t3 - t2, t4 - t3), strict=True):
            times[key].append(1000 * dt)
    print(f"512² pair, {len(f0[0])} / {len(f1[0])} keypoints, {len(pairs)} matches, {fit.inliers} inliers, "
          f"rival share {share:.2f}; {args.threads} thread(s), median of {args.repeats}\n")
    print("| stage | ms |\n|---|---:|")
    for key, values in times.items():
        print(f"| {key} | {statistics.median(values):.1f} |")


if __name__ == "__main__":
    main()
