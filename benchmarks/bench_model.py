"""Forward time per window of the Camera Ray Token network on the CPU, with FLOPs and achieved throughput.

For each preset and N = 2, 4, 8: the median forward time of one window (batch 1, eval mode, no gradients,
no rendering), its FLOPs (``torch.utils.flop_counter``), and the achieved GFLOP/s as a fraction of this
machine's measured float32 matmul peak (median of timed large matmuls). Weights are random: time does not
depend on them.

    .venv/bin/python benchmarks/bench_model.py [--presets small paper] [--runs 5] [--threads 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.config import get_preset  # noqa: E402
from models.network import CameraRayTokenNet, window_flops  # noqa: E402


def matmul_peak_gflops(n: int = 2048, runs: int = 7) -> float:
    """Median GFLOP/s of an n×n float32 matmul."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def forward_ms(model: CameraRayTokenNet, n_images: int, runs: int) -> float:
    S = model.cfg.image_size
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(1, n_images, 3, S, S, generator=gen)
    f = 0.8 * S
    K = torch.tensor([[f, 0.0, (S - 1) / 2], [0.0, f, (S - 1) / 2], [0.0, 0.0, 1.0]]).expand(1, n_images, 3, 3)
    times = []
    with torch.no_grad():
        model(images, K, render_rays=0)  # warm-up
        for _ in range(runs):
            t0 = time.perf_counter()
            model(images, K, render_rays=0)
            times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["small", "paper"])
    p.add_argument("--images", type=int, nargs="+", default=[2, 4, 8])
    p.add_argument("--runs", type=int, default=5, help="timed runs per point (the paper preset uses at most 3)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    peak = matmul_peak_gflops()
    rows = []
    for name in args.presets:
        cfg = get_preset(name)
        with torch.device("meta"):
            meta_model = CameraRayTokenNet(cfg, load_pretrained=False).eval()
        model = CameraRayTokenNet(cfg, load_pretrained=False).eval()
        params = model.parameter_counts()["all"]["total"]
        runs = min(args.runs, 3) if name == "paper" else args.runs
        for n in args.images:
            flops = window_flops(meta_model, n)
            ms = forward_ms(model, n, runs)
            gflops = flops / (ms / 1000) / 1e9
            rows.append({"preset": name, "params": params, "N": n, "ms": ms, "gflop": flops / 1e9,
                         "gflop_per_s": gflops, "runs": runs})
        del model, meta_model

    # The machine may be shared: the better of two peak measurements (before and after) is the reference.
    peak = max(peak, matmul_peak_gflops())
    for r in rows:
        r["fraction_of_peak"] = r["gflop_per_s"] / peak

    if args.json:
        print(json.dumps({"threads": args.threads, "matmul_peak_gflop_per_s": peak, "rows": rows}, indent=2))
        return 0
    print(f"torch {torch.__version__}, {args.threads} threads, float32 matmul peak {peak:.1f} GFLOP/s")
    print(f"{'preset':<8}{'params':>12}{'N':>4}{'ms/window':>12}{'GFLOP':>10}{'GFLOP/s':>10}{'% peak':>8}")
    for r in rows:
        print(f"{r['preset']:<8}{r['params']:>12,}{r['N']:>4}{r['ms']:>12.1f}{r['gflop']:>10.2f}"
              f"{r['gflop_per_s']:>10.1f}{100 * r['fraction_of_peak']:>7.0f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
