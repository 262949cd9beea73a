"""``vo demo``: render a synthetic VO sequence (nothing downloaded), run ``vo run`` on it, print ATE/RPE."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (sequence + trajectory)")
    p.add_argument("--frames", type=int, default=120, help="frames to render")
    p.add_argument("--size", default="320x240", help="image size WxH")
    p.add_argument("--seed", type=int, default=7, help="scene and trajectory seed")
    p.add_argument("--frontend", choices=["network", "opencv", "oracle"], default="network")
    p.add_argument("--checkpoint", type=Path, default=None, help="model checkpoint (default: the shipped one)")
    p.add_argument("--save", type=Path, default=Path("recordings/demo.rrd"), help="recording path")
    p.add_argument("--no-record", action="store_true", help="no Rerun recording")


def main(args: argparse.Namespace) -> int:
    from pipelines import run_vo
    from pipelines.options import check_int
    from pipelines.synth import parse_size
    from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout

    check_int(args, "--frames", lo=16)
    check_int(args, "--seed", lo=0)
    width, height = parse_size(args.size)
    seq_dir = args.out / "sequence"
    run_vo.check_writable_dir(args.out)
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=args.frames, width=width, height=height, seed=args.seed)
    print(f"rendering {args.frames} synthetic frames ({width}x{height}, seed {args.seed}) into {seq_dir}")
    write_tum_layout(generate_sequence(cfg), seq_dir, overwrite=True)
    argv = [str(seq_dir), "--out", str(args.out), "--frontend", args.frontend, "--save", str(args.save)]
    if args.checkpoint is not None:
        argv += ["--checkpoint", str(args.checkpoint)]
    if args.no_record:
        argv.append("--no-record")
    parser = argparse.ArgumentParser(prog="vo run")
    run_vo.add_arguments(parser)
    return run_vo.main(parser.parse_args(argv))
