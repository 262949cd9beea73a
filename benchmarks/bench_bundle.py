"""The bundle adjustment's two solvers side by side (vo/frontend/schur.py): time per adjustment, iterations and
final cost, on synthetic problems the size of a window's (16 cameras, ~300 landmarks) and of a sequence's.

Each problem: a walk of V cameras 0.12 apart turning 0.5° each; every landmark seen by 3–16 consecutive frames
at 3–8 m with 0.5 px of noise; the start 0.3° and 1 cm off, landmarks triangulated from it; the first two poses
fixed (as a window on the chain). The solvers alternate within each repeat, so the ratio is measured side by side.

    .venv/bin/python benchmarks/bench_bundle.py [--views 8 16 48] [--landmarks 300] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from vo.frontend.bundle import triangulate_tracks
from vo.frontend.schur import Gauge, Problem, cost, solve_dense, solve_gtsam
from vo.geometry import se3_from_Rt, se3_inverse, so3_exp


def problem(V: int, n_landmarks: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    T_true = np.stack([se3_from_Rt(so3_exp(np.radians([0, 0.5 * k, 0])), np.array([0.12 * k, 0, 0]))
                       for k in range(V)])
    views, landmarks, pixels, points = [], [], [], []
    while len(points) < n_landmarks:
        m = int(rng.integers(3, min(16, V) + 1))
        first = int(rng.integers(0, V - m + 1))
        c = T_true[first + m // 2]
        x = c[:3, :3] @ rng.uniform([-3, -2, 3], [3, 2, 8]) + c[:3, 3]
        obs = [K @ (se3_inverse(T_true[k])[:3] @ np.append(x, 1.0)) for k in range(first, first + m)]
        uv = np.array([o[:2] / o[2] for o in obs]) + rng.normal(0, 0.5, (m, 2))
        if (uv < 0).any() or (uv[:, 0] > 640).any() or (uv[:, 1] > 480).any():
            continue
        views.append(np.arange(first, first + m))
        landmarks.append(np.full(m, len(points)))
        pixels.append(uv)
        points.append(x)
    T0 = T_true.copy()
    for k in range(2, V):
        T0[k, :3, :3] = T0[k, :3, :3] @ so3_exp(np.radians(rng.normal(0, 0.3, 3)))
        T0[k, :3, 3] += rng.normal(0, 0.01, 3)
    tracks = [(v, p) for v, p in zip(views, pixels, strict=True)]
    X0, _ = triangulate_tracks(K, np.stack([se3_inverse(T) for T in T0]), tracks)
    p = Problem(K, np.concatenate(views), np.concatenate(landmarks), np.concatenate(pixels), Gauge(fixed=(0, 1)),
                1.0, 1.345)
    return p, T0, X0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[8, 16, 48])
    ap.add_argument("--landmarks", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--iterations", type=int, default=8, help="LM iterations (the windows' default)")
    args = ap.parse_args()
    print("| cameras | landmarks | observations | dense ms | GTSAM ms | GTSAM / dense | iterations d / G | "
          "cost d / G |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for V in args.views:
        p, T0, X0 = problem(V, args.landmarks * max(1, V // 16))
        times = {"dense": [], "gtsam": []}
        for _ in range(args.repeats):
            for name, fn in (("dense", solve_dense), ("gtsam", solve_gtsam)):
                t = time.perf_counter()
                out = fn(p, T0, X0, args.iterations, 1e-4)
                times[name].append(time.perf_counter() - t)
                if name == "dense":
                    dense = out
                else:
                    ref = out
        d, g = (statistics.median(times[k]) * 1e3 for k in ("dense", "gtsam"))
        print(f"| {V} | {len(X0)} | {len(p.views)} | {d:.1f} | {g:.1f} | {g / d:.2f} | "
              f"{dense.iterations} / {ref.iterations} | "
              f"{cost(p, dense.T_ref_from_cam, dense.points):.1f} / {cost(p, ref.T_ref_from_cam, ref.points):.1f} |")


if __name__ == "__main__":
    main()
