"""``vo train``: train the Camera Ray Token network (single process, or multi-GPU / multi-node under torchrun).

Examples::

    vo train --preset small --out runs/small --steps 2000
    vo train --out runs/small --steps 4000 --resume
    torchrun --nproc_per_node 4 -m pipelines.cli train --preset paper --data co3d:/data/co3d --out runs/paper
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="small", help="model preset: small | medium (GPU) | paper | small_cnn (default: small)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="run folder: checkpoint.pt, metrics.csv")
    parser.add_argument("--steps", type=int, default=1000, help="train until this step (default: 1000)")
    parser.add_argument("--resume", action="store_true",
                        help="continue DIR/checkpoint.pt (architecture, optimiser, random and data state)")
    parser.add_argument("--data", nargs="+", action="extend", metavar="SOURCE",
                        help="training data, mixed equally: synthetic | co3d:ROOT | nerf:PATH | seq:PATH "
                             "(default: synthetic)")
    parser.add_argument("--object-ratio", type=float,
                        help="share of object scenes in synthetic data (default: 0.5)")
    parser.add_argument("--crop", choices=("pad", "bbox"),
                        help="full images padded to square (the paper, default) or mask-bbox crops "
                             "(RayDiffusion)")
    parser.add_argument("--co3d-categories", metavar="LIST",
                        help="CO3D training categories: seen (default) | all | comma-separated names")
    parser.add_argument("--lr", type=float, help="Adam learning rate, constant (default: 1e-4)")
    parser.add_argument("--batch-size", type=int, help="windows per process and step (default: 4)")
    parser.add_argument("--ckpt-every", type=int, default=1000, metavar="K", help="checkpoint every K steps")
    parser.add_argument("--log-every", type=int, default=1, metavar="K", help="metrics row every K steps")
    parser.add_argument("--seed", type=int, help="seed of the initial weights and the data stream (default: 0)")
    parser.add_argument("--no-pose-head", action="store_true",
                        help="rays only: the 'ray regression*' baseline (poses by the classical conversion)")
    parser.add_argument("--pose-block", type=int, choices=(1, 2), help="pose head block (paper Fig. 2)")
    parser.add_argument("--no-tanh", action="store_true", help="no tanh at the end of the rotation branch")
    parser.add_argument("--render-weight", type=float, metavar="W", help="weight of L_render (0 turns it off)")
    parser.add_argument("--clip-grad", type=float, metavar="G", help="clip the gradient norm to G")
    parser.add_argument("--model-config", type=Path, metavar="FILE",
                        help="JSON/YAML dict merged into the preset's config (e.g. {\"image_size\": 64})")
    parser.add_argument("--workers", type=int, default=0, help="data-loading processes per rank (default: 0)")
    parser.add_argument("--device", help="torch device (default: cuda:LOCAL_RANK if available, else cpu)")
    parser.add_argument("--no-amp", action="store_true", help="no mixed precision on CUDA")
    parser.add_argument("--record", type=Path, metavar="PATH.rrd", help="log the training curves to a Rerun file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _read_overrides(path: Path | None) -> dict:
    from vo.errors import InputError

    if path is None:
        return {}
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"cannot read model config ({e.strerror or e})", path) from None
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            d = yaml.safe_load(text)
        else:
            d = json.loads(text)
    except Exception as e:
        raise InputError(f"not valid JSON/YAML ({e.__class__.__name__})", path) from None
    if not isinstance(d, dict):
        raise InputError("the model config must be a mapping", path)
    return d


def check_arguments(args: argparse.Namespace) -> None:
    from pipelines.options import check_device, check_float, check_int

    check_int(args, "--steps", lo=1)
    check_int(args, "--batch-size", lo=1)
    check_int(args, "--ckpt-every", lo=1)
    check_int(args, "--log-every", lo=1)
    check_int(args, "--seed", lo=0)
    check_int(args, "--workers", lo=0)
    check_float(args, "--lr", lo=0.0, lo_open=True)
    check_float(args, "--object-ratio", lo=0.0, hi=1.0)
    check_float(args, "--render-weight", lo=0.0)
    check_float(args, "--clip-grad", lo=0.0, lo_open=True)
    check_device(args.device)


def main(args: argparse.Namespace) -> int:
    import signal

    check_arguments(args)
    from models.data import DataOptions
    from models.training import TrainOptions, train

    cats = args.co3d_categories
    if cats is not None and cats not in ("seen", "unseen", "all"):
        cats = tuple(c.strip() for c in cats.split(",") if c.strip())
    opts = TrainOptions(
        out_dir=args.out,
        steps=args.steps,
        resume=args.resume,
        preset=args.preset,
        model_overrides=_read_overrides(args.model_config),
        pose_head=False if args.no_pose_head else None,
        pose_block=args.pose_block,
        tanh=False if args.no_tanh else None,
        render_weight=args.render_weight,
        data=args.data,
        object_ratio=args.object_ratio,
        crop=args.crop,
        lr=args.lr,
        batch_size=args.batch_size,
        seed=args.seed,
        clip_grad=args.clip_grad,
        data_options=DataOptions(co3d_categories=cats),
        ckpt_every=args.ckpt_every,
        log_every=args.log_every,
        workers=args.workers,
        record=args.record,
        device=args.device,
        amp=not args.no_amp,
        progress=not args.no_progress,
    )
    result = train(opts)
    if result.checkpoint is None:  # not rank 0
        return 0 if result.interrupted is None else 128 + result.interrupted
    if result.interrupted is not None:
        name = signal.Signals(result.interrupted).name
        print(f"stopped by {name} at step {result.step}; checkpoint {result.checkpoint} "
              f"(continue with --resume)")
        return 128 + result.interrupted
    last = f", last loss {result.losses[-1]:.5f}" if result.losses else ""
    print(f"trained to step {result.step}{last}; checkpoint {result.checkpoint}, metrics {result.metrics}")
    return 0
