"""Training samples: a window of frames of one scene → square model inputs, normalised cameras and GT rays.

A :class:`Window` holds F frames (8 for training) at their native resolution with intrinsics and ground-truth
poses. :func:`prepare_window` crops each frame to the model's square input (the full image padded to a square,
as the paper, or a square around the object's bounding box, as RayDiffusion), with crop jitter as the only
augmentation and ``K`` updated exactly; normalises the cameras with all F frames (paper §4.1 / RayDiffusion:
normalise before truncating to N); and computes the ground-truth Plücker rays of the normalised cameras at the
model's patch centres. :func:`collate` stacks samples and truncates every one to the batch's N frames.

Pixel conventions as in :mod:`vo.conventions`: pixel centres at integers, an image of width W spans the edge
coordinates [0, W] (= pixel coordinates [−0.5, W − 0.5]). Crop windows are squares in edge coordinates with
integer corners, so a crop is an exact copy (zero outside the image) and the resize maps edges to edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np
import torch

from vo.errors import ConfigError
from vo.geometry import check_shape
from vo.normalize import Normalization, normalize_cameras
from vo.rays import patch_centres_px, rays_from_cameras

__all__ = [
    "BBOX_EVAL_JITTER",
    "BBOX_TRAIN_JITTER",
    "CropMode",
    "Jitter",
    "NO_JITTER",
    "PAD_TRAIN_JITTER",
    "SampleSpec",
    "Window",
    "collate",
    "crop_square",
    "prepare_window",
    "square_window",
]


class CropMode(StrEnum):
    PAD = "pad"  # the full image, zero-padded to a square (the paper: no masking, full images)
    BBOX = "bbox"  # a square around the object's mask bounding box (RayDiffusion)


@dataclass(frozen=True)
class Jitter:
    """Random crop jitter: the square's side × U(scale), its centre shifted by U(±shift)·side per axis."""

    scale: tuple[float, float] = (1.0, 1.0)
    shift: float = 0.0

    def __post_init__(self):
        lo, hi = self.scale
        if not 0 < lo <= hi or self.shift < 0:
            raise ConfigError(f"jitter needs 0 < scale[0] <= scale[1] and shift >= 0, got {self.scale}, "
                              f"{self.shift}")

    @property
    def is_identity(self) -> bool:
        return self.scale == (1.0, 1.0) and self.shift == 0.0


NO_JITTER = Jitter()
# RayDiffusion's bbox jitter for training, and its fixed 1.15 enlargement at evaluation.
BBOX_TRAIN_JITTER = Jitter((1.1, 1.2), 0.07)
BBOX_EVAL_JITTER = Jitter((1.15, 1.15), 0.0)
# Full images: a small zoom in or out and shift, so the padding border moves between samples.
PAD_TRAIN_JITTER = Jitter((0.95, 1.05), 0.03)


@dataclass
class Window:
    """F frames of one scene at native resolution.

    ``images``: F arrays ``(H_i, W_i, 3)`` uint8 RGB (sizes may differ); ``K`` ``(F, 3, 3)`` pixels of each image;
    ``T_world_from_cam`` ``(F, 4, 4)`` ground truth (OpenCV axes); ``bboxes`` ``(F, 4)`` object boxes
    ``(x0, y0, x1, y1)`` in edge coordinates, or ``None``; ``augment=False`` turns crop jitter off (sources
    rendered at the model size with random intrinsics need none); ``depth``: F z-depth maps ``(H_i, W_i)``
    (metres, 0 or inf = none), from which ground-truth correspondences are computed.
    """

    images: list[np.ndarray]
    K: np.ndarray
    T_world_from_cam: np.ndarray
    bboxes: np.ndarray | None = None
    name: str = ""
    category: str = ""
    augment: bool = True
    depth: list[np.ndarray] | None = None

    def __post_init__(self):
        F = len(self.images)
        self.K = np.broadcast_to(np.asarray(self.K, dtype=np.float64), (F, 3, 3)).copy()
        self.T_world_from_cam = np.asarray(self.T_world_from_cam, dtype=np.float64)
        if self.T_world_from_cam.shape != (F, 4, 4):
            raise ValueError(f"T_world_from_cam must be ({F}, 4, 4) for {F} images, "
                             f"got {self.T_world_from_cam.shape}")
        if self.bboxes is not None:
            self.bboxes = np.asarray(self.bboxes, dtype=np.float64)
            if self.bboxes.shape != (F, 4):
                raise ValueError(f"bboxes must be ({F}, 4), got {self.bboxes.shape}")

    def __len__(self) -> int:
        return len(self.images)


@dataclass(frozen=True)
class SampleSpec:
    """How windows become model inputs: square ``image_size``, ``grid_size``² patches, normalisation, crop.

    ``jitter`` ``None`` means the training default of the crop mode (:data:`PAD_TRAIN_JITTER` or
    :data:`BBOX_TRAIN_JITTER`); pass :data:`NO_JITTER` (or :data:`BBOX_EVAL_JITTER`) for evaluation.
    """

    image_size: int
    grid_size: int
    normalization: Normalization
    crop: CropMode = CropMode.PAD
    jitter: Jitter | None = None
    match_stride: int | None = None  # cell size of ground-truth correspondences (windows with depth only)

    @property
    def effective_jitter(self) -> Jitter:
        if self.jitter is not None:
            return self.jitter
        return BBOX_TRAIN_JITTER if self.crop is CropMode.BBOX else PAD_TRAIN_JITTER

    def to_dict(self) -> dict:
        j = self.effective_jitter
        return {"image_size": self.image_size, "grid_size": self.grid_size,
                "normalization": Normalization(self.normalization).value, "crop": CropMode(self.crop).value,
                "jitter": {"scale": list(j.scale), "shift": j.shift}}


# --------------------------------------------------------------------------------------------- cropping


def square_window(width: int, height: int, bbox: np.ndarray | None = None) -> tuple[float, float, float]:
    """``(cx, cy, side)`` in edge coordinates: the square around the image, or the bbox's (its longer side)."""
    if bbox is None:
        return width / 2.0, height / 2.0, float(max(width, height))
    x0, y0, x1, y1 = (float(v) for v in bbox)
    return (x0 + x1) / 2.0, (y0 + y1) / 2.0, max(x1 - x0, y1 - y0, 1.0)


def jitter_window(window: tuple[float, float, float], jitter: Jitter,
                  rng: np.random.Generator) -> tuple[float, float, float]:
    """The window scaled by U(jitter.scale), shifted by U(±jitter.shift)·side per axis (side before scaling)."""
    cx, cy, side = window
    if jitter.is_identity:
        return window
    dx, dy = rng.uniform(-jitter.shift, jitter.shift, size=2) * side
    return cx + dx, cy + dy, side * rng.uniform(*jitter.scale)


def crop_square(image: np.ndarray, K: np.ndarray, window: tuple[float, float, float],
                size: int) -> tuple[np.ndarray, np.ndarray]:
    """Crop the square ``window`` (cx, cy, side, edge coordinates) of ``image`` and resize it to ``size``².

    The window is rounded to integer corners, copied with zeros outside the image, and resized with area
    averaging (downscaling) or bilinear interpolation (upscaling), both of which map edges to edges. Returns
    ``(image (size, size, 3) uint8, K' (3, 3))`` with ``K'`` exact for the returned image.
    """
    check_shape(K, (3, 3), "K")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3), got {image.shape}")
    H, W = image.shape[:2]
    cx, cy, side = window
    side_px = max(1, int(round(side)))
    x0 = int(math.floor(cx - side_px / 2.0 + 0.5))
    y0 = int(math.floor(cy - side_px / 2.0 + 0.5))
    if x0 == 0 and y0 == 0 and side_px == W == H:
        crop = image
    else:
        crop = np.zeros((side_px, side_px, 3), dtype=image.dtype)
        sx0, sy0 = max(x0, 0), max(y0, 0)
        sx1, sy1 = min(x0 + side_px, W), min(y0 + side_px, H)
        if sx1 > sx0 and sy1 > sy0:
            crop[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = image[sy0:sy1, sx0:sx1]
    if side_px != size:
        interp = cv2.INTER_AREA if side_px > size else cv2.INTER_LINEAR
        crop = cv2.resize(crop, (size, size), interpolation=interp)
    s = size / side_px
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, :] *= s  # fx, skew, and cx scale about the window's top-left edge
    K2[1, :] *= s
    K2[0, 2] = s * (K[0, 2] + 0.5 - x0) - 0.5
    K2[1, 2] = s * (K[1, 2] + 0.5 - y0) - 0.5
    K2[2] = (0.0, 0.0, 1.0)
    return np.ascontiguousarray(crop), K2


# --------------------------------------------------------------------------------------------- samples


def prepare_window(window: Window, spec: SampleSpec,
                   rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """Model inputs of all F frames of ``window`` (numpy; :func:`collate` makes tensors).

    Returns ``images`` ``(F, 3, S, S)`` float32 in [0, 1], ``K`` ``(F, 3, 3)``, ``T_world_from_cam``
    ``(F, 4, 4)`` normalised with all F cameras (``spec.normalization``), ``rays`` ``(F, P, 6)`` of the
    normalised cameras at :func:`vo.rays.patch_centres_px` ``(G, S)``; all float32. ``rng`` drives the crop
    jitter (``None``: no jitter). Raises :class:`vo.errors.DegenerateGeometryError` when the cameras cannot be
    normalised (e.g. parallel optical axes under the object normalisation).
    """
    S, G = spec.image_size, spec.grid_size
    crop = CropMode(spec.crop)
    if crop is CropMode.BBOX and window.bboxes is None:
        raise ConfigError(f"bbox crops need object boxes (masks), which {window.name or 'this source'} lacks")
    jitter = spec.effective_jitter if (rng is not None and window.augment) else NO_JITTER
    F = len(window)
    images = np.empty((F, 3, S, S), dtype=np.float32)
    K_out = np.empty((F, 3, 3), dtype=np.float64)
    for i, image in enumerate(window.images):
        H, W = image.shape[:2]
        bbox = window.bboxes[i] if crop is CropMode.BBOX else None
        win = jitter_window(square_window(W, H, bbox), jitter, rng)
        img, K_out[i] = crop_square(image, window.K[i], win, S)
        images[i] = img.transpose(2, 0, 1).astype(np.float32) / 255.0  # (3, S, S)
    T_norm, _ = normalize_cameras(window.T_world_from_cam, Normalization(spec.normalization))
    uv = patch_centres_px(G, S)  # (P, 2)
    rays = rays_from_cameras(K_out, T_norm, uv)  # (F, P, 6)
    sample = {
        "images": images,
        "K": K_out.astype(np.float32),
        "T_world_from_cam": T_norm.astype(np.float32),
        "rays": rays.astype(np.float32),
    }
    if spec.match_stride is not None and window.depth is not None:
        if not jitter.is_identity or any(d.shape != (S, S) for d in window.depth):
            raise ConfigError("ground-truth correspondences need depth at the model's input size, without crop jitter")
        sample["match_uv"], sample["match_valid"] = reference_matches(
            np.stack(window.depth), K_out, window.T_world_from_cam, spec.match_stride)
    return sample


def reference_matches(depth: np.ndarray, K: np.ndarray, T_world_from_cam: np.ndarray, stride: int,
                      rel_tol: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth reference pixel of every ``stride``-pixel cell centre of every frame.

    ``depth`` ``(F, S, S)`` z-depth, ``K`` ``(F, 3, 3)``, ``T_world_from_cam`` ``(F, 4, 4)``; frame 0 is the
    reference. Each cell centre is unprojected with its (bilinear) depth, moved into the reference camera and
    projected. Valid where the depth is finite and positive, the point lands inside the reference image in front
    of it, and the reference sees that point (its depth there agrees within ``rel_tol``: not occluded).
    Returns ``match_uv`` ``(F, C, 2)`` float32 pixels and ``valid`` ``(F, C)`` float32, C = (S/stride)².
    """
    from models.matching import cell_centres_px

    S = depth.shape[1]
    uv = cell_centres_px(S // stride, stride).numpy()  # (C, 2)
    # Bilinear depth at the cell centres (they lie between pixels); any invalid neighbour invalidates.
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    au, av = uv[:, 0] - u0, uv[:, 1] - v0
    u1, v1 = np.minimum(u0 + 1, S - 1), np.minimum(v0 + 1, S - 1)
    d = depth.astype(np.float64)
    z = ((1 - au) * (1 - av) * d[:, v0, u0] + au * (1 - av) * d[:, v0, u1]
         + (1 - au) * av * d[:, v1, u0] + au * av * d[:, v1, u1])  # (F, C)
    ok = np.isfinite(z) & (z > 0)
    ok &= np.isfinite(d[:, v0, u0]) & np.isfinite(d[:, v1, u1]) & (d[:, v0, u0] > 0) & (d[:, v1, u1] > 0)
    z = np.where(ok, z, 1.0)
    rays = np.einsum("fij,cj->fci", np.linalg.inv(K), np.concatenate([uv, np.ones((len(uv), 1))], axis=1))
    X_cam = rays * z[..., None]  # (F, C, 3)
    T_ref_from_cam = np.linalg.inv(T_world_from_cam[0])[None] @ T_world_from_cam  # (F, 4, 4)
    X_ref = np.einsum("fij,fcj->fci", T_ref_from_cam[:, :3, :3], X_cam) + T_ref_from_cam[:, None, :3, 3]
    zr = X_ref[..., 2]
    ok &= zr > 1e-6
    p = np.einsum("ij,fcj->fci", K[0], X_ref / np.where(zr > 1e-6, zr, 1.0)[..., None])[..., :2]
    inside = (p[..., 0] >= -0.5) & (p[..., 0] <= S - 0.5) & (p[..., 1] >= -0.5) & (p[..., 1] <= S - 0.5)
    ok &= inside
    pu = np.clip(np.rint(p[..., 0]).astype(int), 0, S - 1)
    pv = np.clip(np.rint(p[..., 1]).astype(int), 0, S - 1)
    z_seen = d[0][pv, pu]
    ok &= np.isfinite(z_seen) & (np.abs(z_seen - zr) <= rel_tol * np.maximum(zr, 1e-6))
    return p.astype(np.float32), ok.astype(np.float32)


SAMPLE_KEYS = ("images", "K", "T_world_from_cam", "rays")
OPTIONAL_KEYS = ("match_uv", "match_valid")


def collate(samples: list[dict[str, np.ndarray]], num_frames: int) -> dict[str, torch.Tensor]:
    """Stack samples into a batch, each truncated to its first ``num_frames`` frames.

    ``images`` ``(B, N, 3, S, S)``, ``K`` ``(B, N, 3, 3)``, ``T_world_from_cam`` ``(B, N, 4, 4)``, ``rays``
    ``(B, N, P, 6)``, float32 tensors; ``match_uv`` ``(B, N, C, 2)`` / ``match_valid`` ``(B, N, C)`` when every
    sample has them.
    """
    if not samples:
        raise ValueError("samples is empty")
    have = min(len(s["images"]) for s in samples)
    if not 1 <= num_frames <= have:
        raise ValueError(f"num_frames must be in [1, {have}], got {num_frames}")
    keys = SAMPLE_KEYS + tuple(k for k in OPTIONAL_KEYS if all(k in s for s in samples))
    return {k: torch.from_numpy(np.stack([s[k][:num_frames] for s in samples])) for k in keys}
