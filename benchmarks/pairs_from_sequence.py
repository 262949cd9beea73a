"""A two-view pairs file (SuperGlue's format) from any sequence with ground truth, for ``vo eval --data pairs:``.

Pairs (k, k + gap) for every ``step``-th frame; image names relative to the pairs file's folder; the sequence's
K is written, so a sequence with lens distortion is refused (the format has none).

    .venv/bin/python benchmarks/pairs_from_sequence.py SEQUENCE OUT.txt [--gap 5] [--step 5]
    vo eval --data pairs:OUT.txt --no-motion
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vo.readers import open_sequence  # noqa: E402
from vo.twoview import pairs_from_poses, write_pairs  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequence", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--gap", type=int, default=5)
    parser.add_argument("--step", type=int, default=5)
    args = parser.parse_args()
    reader = open_sequence(args.sequence)
    if reader.source_intrinsics.has_distortion:
        sys.exit(f"{args.sequence}: the images are distorted; the pairs format has no distortion")
    ids = [int(i) for i in reader.indices if int(i) in reader.ground_truth]
    root = args.out.resolve().parent
    names = [os.path.relpath(reader.image_paths[i], root) for i in ids]
    T = [reader.ground_truth[i] for i in ids]
    pairs = pairs_from_poses(names, reader.intrinsics.K, T, args.gap, args.step)
    write_pairs(args.out, pairs)
    print(f"{len(pairs)} pairs → {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
