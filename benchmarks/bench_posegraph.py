"""Pose-graph timings: ISAM2 update per window as the graph grows, and batch LM on 1000 poses / ~3000 factors.

Each ISAM2 update mimics one front-end window: 8 poses of which ``--stride`` are new, with a between factor for
every pair in the window at most 5 frames apart that involves a new pose (19 factors for stride 4). The median
update time should stay flat as the graph grows (ISAM2 only re-eliminates the affected part of the tree).

    .venv/bin/python benchmarks/bench_posegraph.py [--poses 10000] [--stride 4] [--runs 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from vo.geometry import se3_from_Rt, se3_inverse, so3_exp
from vo.graph.posegraph import GraphConfig, PoseGraph

WINDOW = 8
MAX_GAP = 5


def ground_truth(rng: np.random.Generator, n: int) -> np.ndarray:
    steps = se3_from_Rt(
        so3_exp(rng.normal(scale=0.02, size=(n, 3))), rng.normal(scale=0.02, size=(n, 3)) + [0, 0, 0.1]
    )
    T = np.empty((n, 4, 4))
    T[0] = np.eye(4)
    for i in range(1, n):
        T[i] = T[i - 1] @ steps[i]
    return T


def noisy(rng: np.random.Generator, T: np.ndarray) -> np.ndarray:
    return T @ se3_from_Rt(so3_exp(rng.normal(scale=0.002, size=3)), rng.normal(scale=0.005, size=3))


def isam2_update_times(n_poses: int, stride: int) -> list[tuple[int, float, int]]:
    """``(graph size after the update, seconds, factors added)`` of every ISAM2 update up to ``n_poses``."""
    rng = np.random.default_rng(0)
    T = ground_truth(rng, n_poses)
    g = PoseGraph(GraphConfig())
    g.add_initial(0, T[0])
    g.add_prior(0, T[0])
    known = 1
    times: list[tuple[int, float, int]] = []  # (graph size after the update, seconds, factors added)
    pose: dict[int, np.ndarray] = {0: T[0]}  # guesses not yet given to ISAM2
    while known < n_poses:
        new = list(range(known, min(known + stride, n_poses)))
        lo = max(0, new[-1] - WINDOW + 1)
        n_factors = 0
        for j in new:
            for i in range(j - 1, max(lo, j - MAX_GAP) - 1, -1):  # j − 1 first: it sets the guess
                m = noisy(rng, se3_inverse(T[i]) @ T[j])
                # Initial guess: the latest estimate of the previous pose, as a front-end would make it.
                if i == j - 1:
                    pose[j] = (pose[i] if i in pose else g.pose(i)) @ m
                    g.add_initial(j, pose[j])
                g.add_between(i, j, m)
                n_factors += 1
        t0 = time.perf_counter()
        g.update()
        times.append((new[-1] + 1, time.perf_counter() - t0, n_factors))
        pose.clear()
        known = new[-1] + 1
    return times


def bench_isam2(n_poses: int, stride: int, checkpoints: list[int]) -> None:
    times = isam2_update_times(n_poses, stride)
    print(
        f"ISAM2, window {WINDOW} poses, {stride} new per update, "
        f"{statistics.median(f for _, _, f in times):.0f} factors per update (median)"
    )
    print(f"{'poses':>8} {'median update (ms)':>20} {'p90 (ms)':>10}")
    for size in checkpoints:
        around = [s for n, s, _ in times if size - 25 * stride < n <= size]
        if around:
            print(
                f"{size:>8} {1e3 * statistics.median(around):>20.3f} {1e3 * np.percentile(around, 90):>10.3f}"
            )
    print(f"total {sum(s for _, s, _ in times):.2f} s for {len(times)} updates")


def bench_lm(n_poses: int, runs: int) -> None:
    rng = np.random.default_rng(1)
    T = ground_truth(rng, n_poses)
    meas = [
        (i - k, i, noisy(rng, se3_inverse(T[i - k]) @ T[i]))
        for i in range(1, n_poses)
        for k in (1, 2, 3)
        if i - k >= 0
    ]
    init = [T[0]]
    for i, j, m in meas:
        if j == i + 1:
            init.append(init[i] @ m)
    secs, iters = [], []
    for _ in range(runs):
        g = PoseGraph(GraphConfig())
        for i in range(n_poses):
            g.add_initial(i, init[i])
        g.add_prior(0, T[0])
        for i, j, m in meas:
            g.add_between(i, j, m)
        stats = g.optimize_batch()
        secs.append(stats.seconds)
        iters.append(stats.iterations)
    print(
        f"LM, {n_poses} poses / {g.num_factors} factors: median {1e3 * statistics.median(secs):.1f} ms "
        f"over {runs} runs ({statistics.median(iters):.0f} iterations, from dead reckoning)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=10_000)
    parser.add_argument("--stride", type=int, default=4)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    bench_isam2(args.poses, args.stride, [c for c in (100, 1000, 5000, 10_000) if c <= args.poses])
    bench_lm(1000, args.runs)


if __name__ == "__main__":
    main()
