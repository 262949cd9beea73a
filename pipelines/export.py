"""``vo export SRC DST``: an inference checkpoint without the optimiser state (what ships in the package)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", type=Path, help="training checkpoint")
    p.add_argument("dst", type=Path, help="inference checkpoint to write")
    p.add_argument("--note", default=None, help="free text kept in the checkpoint (e.g. the training command)")
    p.add_argument("--zero-residual", action="store_true",
                   help="set a geometric pose head's learned residual to the identity: the head outputs its start")


def main(args: argparse.Namespace) -> int:
    from models.checkpoint import export_checkpoint

    out = export_checkpoint(args.src, args.dst, args.note, zero_residual=args.zero_residual)
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB)")
    return 0
