"""Training throughput (samples/s) on this machine: the data stream alone, and full optimiser steps.

For each preset: the median time to build one batch from the synthetic stream (rendering, crops,
normalisation, GT rays), and the median time of one training step (forward, losses, backward, Adam) at a
fixed N, from which samples/s = batch / step time. The ``paper`` preset (frozen DINOv2 ViT-S/14 + DiT
8×1152, ~200 M parameters, random weights) is run for a couple of steps at batch 1 only.

    .venv/bin/python benchmarks/bench_train.py [--presets small paper] [--steps 5] [--threads 1] [--json]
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
from models.data import SampleSpec, SyntheticSource, WindowBatches, collate  # noqa: E402
from models.losses import compute_losses  # noqa: E402
from models.network import CameraRayTokenNet  # noqa: E402

SETTINGS = {"small": {"batch": 4, "ns": (2, 8)}, "small_cnn": {"batch": 4, "ns": (2, 8)},
            "paper": {"batch": 1, "ns": (2, 8)}}


def bench_preset(name: str, steps: int, batch: int, ns: tuple[int, ...]) -> dict:
    cfg = get_preset(name)
    torch.manual_seed(0)
    model = CameraRayTokenNet(cfg).train()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    matches = cfg.matching.enabled and cfg.loss.flow_weight > 0  # as vo train: depth for the flow loss
    spec = SampleSpec(cfg.image_size, cfg.grid_size, cfg.normalization, match_stride=8 if matches else None)
    stream = WindowBatches([SyntheticSource(cfg.image_size, 0.5, depth=matches)], spec, batch, seed=0,
                           frames_per_window=cfg.max_images)
    stream.batch(0)  # the texture bank of the renderer is built once per process
    data_s = []
    for i in range(max(3, steps)):
        t0 = time.perf_counter()
        stream.batch(i + 1)
        data_s.append(time.perf_counter() - t0)
    out = {"preset": name, "batch": batch, "parameters": sum(p.numel() for p in model.parameters()),
           "data_batch_s": statistics.median(data_s), "data_samples_per_s": batch / statistics.median(data_s)}
    samples = [stream.sample(100, i) for i in range(batch)]
    for n in ns:
        b = collate(samples, n)
        times = []
        for k in range(steps + 1):
            t0 = time.perf_counter()
            res = model(b["images"], b["K"])
            loss = compute_losses(res, b, cfg.loss)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if k:  # the first step warms up the allocator and Adam's state
                times.append(time.perf_counter() - t0)
        step = statistics.median(times)
        out[f"N{n}_step_s"] = step
        out[f"N{n}_samples_per_s"] = batch / step
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["small", "paper"], choices=sorted(SETTINGS))
    parser.add_argument("--steps", type=int, default=5, help="timed steps per N (paper: at most 2)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for name in args.presets:
        s = SETTINGS[name]
        steps = min(args.steps, 2) if name == "paper" else args.steps
        r = bench_preset(name, steps, s["batch"], s["ns"])
        results.append(r)
        line = (f"{name:9s} {r['parameters'] / 1e6:6.1f} M params, batch {r['batch']}: data "
                f"{r['data_samples_per_s']:6.1f} samples/s")
        for n in s["ns"]:
            line += f" | N={n}: step {r[f'N{n}_step_s'] * 1e3:8.1f} ms, {r[f'N{n}_samples_per_s']:6.2f} samples/s"
        print(line, flush=True)
    if args.json:
        print(json.dumps({"threads": args.threads, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
