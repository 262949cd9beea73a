"""``vo eval``: camera-pose accuracy for N = 2…8 images (rotation @15°, camera centre @0.1), Tables 1–2 layout.

Examples::

    vo eval --data synthetic:0-19 --json eval.json --markdown eval.md
    vo eval --checkpoint runs/paper/checkpoint.pt --baseline-checkpoint runs/rr/checkpoint.pt \
        --data co3d:/data/co3d
    vo eval --data nerf:../shared/data/ngp_fox --save fox_eval.rrd
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, metavar="PATH",
                        help="model checkpoint (default: the shipped models/weights/small.pt)")
    parser.add_argument("--data", required=True, metavar="SOURCE",
                        help="synthetic:SEED0-SEED1 (object scenes, inclusive) | synthetic-walk:SEED0-SEED1 "
                             "(hand-held walks through rooms) | co3d:ROOT (test split) | "
                             "nerf:PATH (transforms.json set, one scene) | seq:PATH (any sequence with "
                             "ground truth) | pairs:FILE (two-view pairs file: pose AUC @5/10/20°)")
    parser.add_argument("--images", type=Path, metavar="DIR",
                        help="pairs: folder the image names are relative to (default: the pairs file's)")
    parser.add_argument("--no-motion", action="store_true",
                        help="add the reference row of a predictor that puts every camera at the same pose")
    parser.add_argument("--slot-mean", action="store_true",
                        help="add the row of the training data's mean pose per window slot (reads no image)")
    parser.add_argument("--opencv", action="store_true",
                        help="add the row of the OpenCV window estimator (SIFT) on the same sets")
    parser.add_argument("--baselines", action="store_true",
                        help="all three reference rows: --no-motion --slot-mean --opencv")
    parser.add_argument("--baseline-checkpoint", type=Path, metavar="PATH",
                        help="a model trained without the pose head: adds the 'ray_regression*' rows")
    parser.add_argument("--json", type=Path, metavar="OUT", help="write {method: {metric: {N: value}}} as JSON")
    parser.add_argument("--markdown", type=Path, metavar="OUT", help="write the tables as Markdown")
    parser.add_argument("--orderings", type=int, default=5, help="random orderings per scene (default: 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the orderings (default: 0)")
    parser.add_argument("--crop", choices=("pad", "bbox"), default="pad",
                        help="full images padded to square (default) or mask-bbox crops (CO3D only)")
    parser.add_argument("--categories", metavar="LIST",
                        help="CO3D categories: all (default) | seen | unseen | comma-separated names")
    parser.add_argument("--synthetic-frames", type=int, default=16,
                        help="frames per synthetic scene (default: 16)")
    parser.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    parser.add_argument("--save", type=Path, metavar="REC.rrd",
                        help="Rerun recording: input images, aligned predicted and GT cameras, ray fields "
                             "per set")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def check_arguments(args: argparse.Namespace) -> None:
    from pipelines.options import check_device, check_int

    check_int(args, "--orderings", lo=1)
    check_int(args, "--synthetic-frames", lo=2)
    check_int(args, "--seed", lo=0)
    check_device(args.device)


def main(args: argparse.Namespace) -> int:
    check_arguments(args)
    from models.data import CropMode, DataOptions
    from models.evaluation import EvalOptions, evaluate_checkpoint, write_outputs

    cats = args.categories
    if cats is not None and cats not in ("seen", "unseen", "all"):
        cats = tuple(c.strip() for c in cats.split(",") if c.strip())
    options = EvalOptions(orderings=args.orderings, seed=args.seed, crop=CropMode(args.crop))
    data_options = DataOptions(crop=CropMode(args.crop), co3d_categories=cats)
    if args.data.startswith("pairs:") or args.images is not None:
        from models.twoview import evaluate_pairs_checkpoint

        if not args.data.startswith("pairs:"):
            from vo.errors import ConfigError

            raise ConfigError("--images is only for --data pairs:FILE")
        if args.save is not None:
            from vo.errors import ConfigError

            raise ConfigError("--save records camera sets; --data pairs:FILE has none to record")
        result = evaluate_pairs_checkpoint(args.data, args.checkpoint, baseline_checkpoint=args.baseline_checkpoint,
                                           no_motion=args.no_motion or args.baselines, images_dir=args.images,
                                           device=args.device, progress=not args.no_progress,
                                           slot_mean=args.slot_mean or args.baselines,
                                           opencv=args.opencv or args.baselines)
    else:
        result = evaluate_checkpoint(args.data, args.checkpoint, baseline_checkpoint=args.baseline_checkpoint,
                                     options=options, data_options=data_options,
                                     device=args.device, record=args.save, progress=not args.no_progress,
                                     synthetic_frames=args.synthetic_frames,
                                     no_motion=args.no_motion or args.baselines,
                                     slot_mean=args.slot_mean or args.baselines,
                                     opencv=args.opencv or args.baselines)
    print(result.to_markdown(), end="")
    rate = result.windows / result.seconds if result.seconds > 0 else float("nan")
    print(f"{result.windows} windows in {result.seconds:.1f} s ({rate:.1f} windows/s)")
    write_outputs(result, args.json, args.markdown)
    return 0
