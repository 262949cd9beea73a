"""``vo synth``: render a synthetic sequence with exact ground truth into a TUM-style folder.

Example: ``vo synth /tmp/seq --scene trajectory --frames 30 --size 320x240 --seed 0``. The folder gets
``rgb/``, ``rgb.txt``, ``groundtruth.txt``, ``intrinsics.yaml`` (and ``depth/``, ``depth.txt`` with ``--depth``).
"""

from __future__ import annotations

import argparse
import re

from vo.errors import ConfigError

_SIZE = re.compile(r"^([1-9][0-9]*)x([1-9][0-9]*)$")


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` → ``(W, H)``; anything else (``640*480``, ``0x10``, ``640x``) is a :class:`ConfigError`."""
    m = _SIZE.match(text.strip().lower())
    if m is None:
        raise ConfigError(f"--size must be WIDTHxHEIGHT in pixels, e.g. 640x480, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", help="output folder (must be empty or absent unless --overwrite)")
    parser.add_argument("--scene", choices=["object", "trajectory"], default="trajectory",
                        help="object: orbit around an object (CO3D-like); trajectory: hand-held walk (VO-like)")
    parser.add_argument("--frames", type=int, default=60, help="number of frames (default 60)")
    parser.add_argument("--size", default="640x480", help="image size WIDTHxHEIGHT (default 640x480)")
    parser.add_argument("--seed", type=int, default=0, help="random seed: same seed, same bytes (default 0)")
    parser.add_argument("--fov", type=float, default=None,
                        help="horizontal field of view in degrees (default: drawn from 35-65)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate for the timestamps (default 30)")
    parser.add_argument("--depth", action="store_true", help="also write 16-bit depth (TUM factor 5000)")
    parser.add_argument("--overwrite", action="store_true", help="write into a non-empty folder")


def check_arguments(args: argparse.Namespace) -> None:
    from pipelines.options import check_float, check_int

    check_int(args, "--frames", lo=1)
    check_int(args, "--seed", lo=0)
    check_float(args, "--fov", lo=0.0, hi=179.0, lo_open=True)
    check_float(args, "--fps", lo=0.0, lo_open=True)
    parse_size(args.size)


def main(args: argparse.Namespace) -> int:
    check_arguments(args)
    from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout

    width, height = parse_size(args.size)
    cfg = SynthConfig(scene=SceneKind(args.scene), frames=args.frames, width=width, height=height, seed=args.seed,
                      fov_deg=args.fov, depth=args.depth, fps=args.fps)
    seq = generate_sequence(cfg)
    out = write_tum_layout(seq, args.out_dir, overwrite=args.overwrite)
    centres = seq.T_world_from_cam[:, :3, 3]
    path_m = float(((centres[1:] - centres[:-1]) ** 2).sum(-1).__pow__(0.5).sum()) if len(centres) > 1 else 0.0
    print(out)
    print(f"{cfg.frames} {cfg.scene.value} frames {width}x{height}, fx {seq.K[0, 0]:.1f} px, "
          f"path {path_m:.2f} m over {seq.timestamps[-1]:.2f} s, seed {cfg.seed}" + (", depth" if cfg.depth else ""))
    return 0
