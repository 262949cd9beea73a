"""Speed of the synthetic renderer (single process, CPU): frames/s and training windows/s.

Usage: ``.venv/bin/python benchmarks/bench_synth.py [--runs 7]``. Prints medians over runs (min–max in
brackets) of wall-clock time; the texture bank is built once before timing (about 2 s per process).
The numbers depend on what else runs on the machine: report the load beside them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from vo.synth import SceneKind, SynthConfig, generate_sequence, render_views, sample_window


def _timed(fn, runs: int) -> np.ndarray:
    fn()  # warm-up
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7, help="timed runs per row (median reported)")
    args = parser.parse_args()
    t0 = time.perf_counter()
    sample_window(0, SceneKind.OBJECT, n_frames=1, size=16)  # builds the texture bank (once per process)
    print(f"texture bank built in {time.perf_counter() - t0:.2f} s")

    print(f"\n{'what':<34}{'size':>10}{'frames/s':>12}{'ms/frame':>10}   range frames/s")
    for kind in SceneKind:
        for (w, h), frames in (((128, 128), 32), ((640, 480), 4)):
            seq = generate_sequence(SynthConfig(scene=kind, frames=frames, width=w, height=h, seed=1))

            def render(seq=seq, w=w, h=h):
                return render_views(seq.scene, seq.K, seq.T_world_from_cam, w, h)

            fps = frames / _timed(render, args.runs)
            print(f"{'render_views ' + kind.value:<34}{f'{w}x{h}':>10}{np.median(fps):>12.1f}"
                  f"{1e3 / np.median(fps):>10.2f}   [{fps.min():.1f}–{fps.max():.1f}]")

    print(f"\n{'what':<34}{'size':>10}{'windows/s':>12}{'frames/s':>10}   range windows/s")
    for kind in SceneKind:
        rng = np.random.default_rng(0)

        def window(kind=kind, rng=rng):
            return sample_window(rng, kind, n_frames=8, size=128)

        wps = 1.0 / _timed(window, max(args.runs, 20))
        print(f"{'sample_window ' + kind.value + ' (8 views)':<34}{'128x128':>10}{np.median(wps):>12.1f}"
              f"{8 * np.median(wps):>10.1f}   [{wps.min():.1f}–{wps.max():.1f}]")


if __name__ == "__main__":
    main()
