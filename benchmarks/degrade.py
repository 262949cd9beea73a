"""A degraded copy of a sequence, for robustness runs: every image blurred, re-exposed and noised; everything else
linked to the original, so `vo run` reads the copy with the original's reader, intrinsics and ground truth.

Per frame k (seeded): linear motion blur of ``--blur`` px at a random angle, exposure gain 1 + ``--gain``·sin(k/7)
(a slow auto-exposure drift), Gaussian noise of ``--noise`` grey levels, JPEG files written again at quality 80.
Hand-held capture suffers all of them; the renderer's frames and the real sequences here have none.

    .venv/bin/python benchmarks/degrade.py SEQUENCE OUT [--blur 7] [--gain 0.25] [--noise 6] [--seed 0]
    vo run OUT --out runs/degraded && vo run OUT --frontend opencv --out runs/degraded_cv
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


def degrade(image: np.ndarray, k: int, rng: np.random.Generator, blur: int, gain: float, noise: float) -> np.ndarray:
    out = image.astype(np.float32)
    if blur > 1:
        kernel = np.zeros((blur, blur), np.float32)
        kernel[blur // 2] = 1.0
        turn = cv2.getRotationMatrix2D(((blur - 1) / 2, (blur - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, turn, (blur, blur))
        out = cv2.filter2D(out, -1, kernel / kernel.sum())
    out = out * (1.0 + gain * np.sin(k / 7.0)) + rng.normal(0.0, noise, out.shape)
    return np.clip(out, 0, 255).astype(image.dtype)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("out", type=Path, help="must not exist")
    ap.add_argument("--blur", type=int, default=7)
    ap.add_argument("--gain", type=float, default=0.25)
    ap.add_argument("--noise", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not args.sequence.is_dir():
        print(f"error: {args.sequence}: not a folder", file=sys.stderr)
        return 2
    if args.out.exists():
        print(f"error: {args.out}: exists (the copy goes to a new folder)", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    n = 0
    for src in sorted(args.sequence.rglob("*")):
        dst = args.out / src.relative_to(args.sequence)
        if src.is_dir():
            dst.mkdir(parents=True, exist_ok=True)
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        image = cv2.imread(str(src), cv2.IMREAD_UNCHANGED) if src.suffix.lower() in IMAGE_SUFFIXES else None
        if image is None or image.dtype != np.uint8:  # not an 8-bit image (depth, masks): the original
            os.symlink(src.resolve(), dst)
            continue
        digits = re.findall(r"\d+", src.stem)
        k = int(digits[-1]) if digits else n
        params = [cv2.IMWRITE_JPEG_QUALITY, 80] if src.suffix.lower() in {".jpg", ".jpeg"} else []
        cv2.imwrite(str(dst), degrade(image, k, rng, args.blur, args.gain, args.noise), params)
        n += 1
    print(f"{n} images degraded into {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
