"""``vo model-info``: parameters (total and trainable, per part) and FLOPs per window of a preset or checkpoint.

The model is built on PyTorch's ``meta`` device, so even the ``paper`` preset (≈228 M parameters) is counted
without allocating or computing anything; FLOPs come from ``torch.utils.flop_counter`` for N = 2, 4, 8.
"""

from __future__ import annotations

import argparse
import json

DEFAULT_IMAGES = (2, 4, 8)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--preset", default=None, help="model preset (paper, small); default: small")
    src.add_argument("--checkpoint", default=None, help="a checkpoint file: describe its stored config")
    parser.add_argument("--images", type=int, nargs="+", default=list(DEFAULT_IMAGES),
                        help="window sizes N to count FLOPs for (default: 2 4 8)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def model_info(preset: str | None = None, checkpoint: str | None = None,
               images: tuple[int, ...] = DEFAULT_IMAGES) -> dict:
    """``{"source", "preset", "image_size", "grid_size", "parameters": {part: {total, trainable}},
    "flops_per_window": {N: flops}}``."""
    import torch

    from models.checkpoint import load_checkpoint
    from models.config import ModelConfig, get_preset
    from models.network import CameraRayTokenNet, window_flops
    from vo.errors import CheckpointError, ConfigError

    if checkpoint is not None:
        payload = load_checkpoint(checkpoint)
        try:
            cfg = ModelConfig.from_dict(payload["config"])
        except ConfigError as e:
            raise CheckpointError(f"{checkpoint}: invalid stored config ({e})") from e
        source = str(checkpoint)
    else:
        cfg = get_preset(preset or "small")
        source = f"preset {cfg.preset}"
    for n in images:
        if not 2 <= n <= cfg.max_images:
            raise ConfigError(f"--images: N must be in [2, {cfg.max_images}], got {n}")
    with torch.device("meta"):
        model = CameraRayTokenNet(cfg, load_pretrained=False).eval()
    return {
        "source": source,
        "preset": cfg.preset,
        "image_size": cfg.image_size,
        "grid_size": cfg.grid_size,
        "parameters": model.parameter_counts(),
        "flops_per_window": {int(n): window_flops(model, int(n)) for n in images},
    }


def format_info(info: dict) -> str:
    lines = [f"{info['source']}: {info['image_size']}×{info['image_size']} input, "
             f"{info['grid_size']}×{info['grid_size']} patches"]
    lines.append(f"{'part':<14}{'parameters':>14}{'trainable':>14}")
    for part, c in info["parameters"].items():
        lines.append(f"{part:<14}{c['total']:>14,}{c['trainable']:>14,}")
    lines.append(f"{'N':<14}{'GFLOP/window':>14}   (forward to rays and poses; rendering not included)")
    for n, flops in info["flops_per_window"].items():
        lines.append(f"{n:<14}{flops / 1e9:>14.2f}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    info = model_info(args.preset, args.checkpoint, tuple(args.images))
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0
