"""``vo export-poses RUN_DIR --to colmap|nerfstudio``: a run's trajectory for the tools used next."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, help="output folder of `vo run` (trajectory.tum + frames.json)")
    parser.add_argument("--to", required=True, choices=("colmap", "nerfstudio"),
                        help="colmap: a text model in OUT/sparse/0 (OUT/images links to the images); "
                             "nerfstudio: a transforms.json (nerfstudio, instant-ngp)")
    parser.add_argument("--out", type=Path, default=None,
                        help="destination (default RUN_DIR/colmap or RUN_DIR/transforms.json)")


def main(args: argparse.Namespace) -> int:
    from vo.export.poses import export_run_dir

    path = export_run_dir(args.run_dir, args.to, args.out)
    print(f"wrote {path}")
    return 0
