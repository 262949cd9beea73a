"""Images to the network's square input, with the intrinsics transformed exactly.

Two ways to make an image square: ``PAD`` (the paper's: pad the short side, image centred) and ``CROP`` (centre
crop of the long side); then resize to ``size`` × ``size``. Pixel centres sit at integer coordinates, so a resize
by ``s`` maps ``u → s·(u + 0.5) − 0.5`` (the image edges −0.5 and W − 0.5 map to −0.5 and S − 0.5). The whole
change of pixel coordinates is one affine map A, and the new calibration is ``K_sq = A · K``.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import StrEnum

import cv2
import numpy as np
import torch


class PreprocessMode(StrEnum):
    PAD = "pad"  # pad to square, centred (as the paper: full images, no crop)
    CROP = "crop"  # centre crop to square


def _square_offsets(width: int, height: int, mode: PreprocessMode) -> tuple[int, int, int]:
    """``(side, x offset, y offset)``: the square's side and where the image's pixel (0, 0) lands in it."""
    if mode == PreprocessMode.PAD:
        side = max(width, height)
        return side, (side - width) // 2, (side - height) // 2
    side = min(width, height)
    return side, -((width - side) // 2), -((height - side) // 2)


def square_transform(width: int, height: int, size: int, mode: PreprocessMode | str = PreprocessMode.PAD) -> np.ndarray:
    """The (3, 3) affine map from pixel coordinates of a ``width`` × ``height`` image to the prepared image's."""
    mode = PreprocessMode(mode)
    side, ox, oy = _square_offsets(width, height, mode)
    s = size / side
    return np.array([[s, 0.0, s * (ox + 0.5) - 0.5], [0.0, s, s * (oy + 0.5) - 0.5], [0.0, 0.0, 1.0]])


def prepare_image(
    image: np.ndarray,
    K: np.ndarray,
    size: int = 224,
    mode: PreprocessMode | str = PreprocessMode.PAD,
    pad_value: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Make ``image`` (H, W, 3) uint8 square and ``size`` × ``size``; return it and its ``K_sq`` (3, 3).

    Shrinking uses ``cv2.INTER_AREA`` (the pixel-area average, which keeps the half-pixel convention);
    enlarging uses ``cv2.INTER_LINEAR``. Padding is filled with ``pad_value``.
    """
    mode = PreprocessMode(mode)
    if not (isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8):
        raise ValueError(f"image must be an (H, W, 3) uint8 array, got {getattr(image, 'shape', None)} "
                         f"{getattr(image, 'dtype', type(image).__name__)}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    if not (isinstance(size, int | np.integer) and size > 0):
        raise ValueError(f"size must be a positive integer, got {size!r}")
    height, width = image.shape[:2]
    side, ox, oy = _square_offsets(width, height, mode)
    if mode == PreprocessMode.PAD:
        square = cv2.copyMakeBorder(image, oy, side - height - oy, ox, side - width - ox, cv2.BORDER_CONSTANT,
                                    value=(pad_value,) * 3)
    else:
        square = image[-oy : -oy + side, -ox : -ox + side]
    if side != size:
        interpolation = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
        square = cv2.resize(square, (size, size), interpolation=interpolation)
    K_sq = square_transform(width, height, size, mode) @ K
    return np.ascontiguousarray(square), K_sq


def prepare_native(image: np.ndarray, K: np.ndarray, pixels: int, multiple: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """``image`` (H, W, 3) uint8 resized at its own aspect to about ``pixels`` pixels, each side a multiple of
    ``multiple``; returns it and its ``K`` (3, 3). Nothing is cropped or padded (the network's matching sees
    the whole frame, where the square input pads a wide one)."""
    height, width = image.shape[:2]
    scale = np.sqrt(pixels / (width * height))
    w = max(multiple, int(round(width * scale / multiple)) * multiple)
    h = max(multiple, int(round(height * scale / multiple)) * multiple)
    interpolation = cv2.INTER_AREA if w < width else cv2.INTER_LINEAR
    out = cv2.resize(image, (w, h), interpolation=interpolation)
    sx, sy = w / width, h / height
    A = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return np.ascontiguousarray(out), A @ np.asarray(K, dtype=np.float64)


def images_to_tensor(images: Sequence[np.ndarray]) -> torch.Tensor:
    """Prepared images, each (S, S, 3) uint8 → one float32 tensor (N, 3, S, S) with values in [0, 1]."""
    if len(images) == 0:
        raise ValueError("images is empty")
    shape = images[0].shape
    for k, im in enumerate(images):
        if im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 3 or im.shape != shape:
            raise ValueError(f"images[{k}] must be a uint8 {shape} array like images[0], got {im.dtype} {im.shape}")
    batch = torch.from_numpy(np.stack(images))  # (N, S, S, 3) uint8
    return batch.permute(0, 3, 1, 2).to(torch.float32).div_(255.0).contiguous()  # (N, 3, S, S)
