"""Evaluation throughput: windows/s of the protocol (all N = 2…8, 5 orderings per scene) on synthetic scenes.

Reports the whole loop (image preparation, network, classical conversion, metrics) and the network part
alone, median over runs, for a checkpoint (default: the shipped ``models/weights/small.pt`` if present,
else a randomly initialised ``small`` preset — the speed does not depend on the weights).

    .venv/bin/python benchmarks/bench_eval.py [--checkpoint PATH] [--scenes 4] [--runs 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.config import get_preset  # noqa: E402
from models.data import synthetic_scenes  # noqa: E402
from models.estimator import DEFAULT_CHECKPOINT  # noqa: E402
from models.evaluation import EvalOptions, ModelPredictor, evaluate  # noqa: E402
from models.network import CameraRayTokenNet  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ckpt = args.checkpoint or (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None)
    if ckpt is not None:
        from models.checkpoint import load_model

        model, _ = load_model(ckpt)
        what = str(ckpt)
    else:
        torch.manual_seed(0)
        model = CameraRayTokenNet(get_preset("small"))
        what = "small preset, random weights"
    t0 = time.perf_counter()
    scenes = synthetic_scenes(range(args.scenes), model.cfg.image_size, 16)
    render_s = time.perf_counter() - t0
    totals, nets, windows = [], [], 0
    for _ in range(args.runs):
        pred = ModelPredictor(model)
        res = evaluate(scenes, [pred], EvalOptions())
        totals.append(res.seconds)
        nets.append(pred.forward_s)
        windows = res.windows
    total, net = statistics.median(totals), statistics.median(nets)
    print(f"{what}: {args.scenes} scenes × 16 frames rendered in {render_s:.1f} s; {windows} windows "
          f"(N = 2…8, 5 orderings) in {total:.2f} s = {windows / total:.1f} windows/s overall, "
          f"{windows / net:.1f} windows/s in the network + classical conversion ({args.threads} thread(s))")
    return 0


if __name__ == "__main__":
    sys.exit(main())
