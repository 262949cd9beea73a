"""The network as a VO window estimator: N frames → N camera poses in the window's normalised frame."""

from __future__ import annotations

import time
from enum import StrEnum
from pathlib import Path

import numpy as np
import torch

from models.network import CameraRayTokenNet
from vo.frames import Frame
from vo.geometry import orthonormalised_pose, se3_from_Rt, so3_exp
from vo.odometry import WindowEstimate
from vo.preprocess import PreprocessMode, images_to_tensor, prepare_image

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "small.pt"


class PoseSource(StrEnum):
    HEAD = "head"  # the end-to-end pose head ("ours")
    CLASSICAL = "classical"  # the classical conversion of the predicted rays ("ray regression")


class NetworkWindowEstimator:
    """Runs :class:`CameraRayTokenNet` on each window (float32, no gradients, on ``device``).

    ``render_every``: every k-th window also renders the current (last) frame and a novel view between the
    last two cameras with the render head, for the recording (0: never).
    """

    def __init__(self, model: CameraRayTokenNet, window_size: int | None = None,
                 pose_source: PoseSource = PoseSource.HEAD, mode: PreprocessMode = PreprocessMode.PAD,
                 device: str | torch.device = "cpu", render_every: int = 0):
        self.model = model.eval().to(device)
        self.cfg = model.cfg
        self.window_size = int(window_size or self.cfg.max_images)
        if not 2 <= self.window_size <= self.cfg.max_images:
            raise ValueError(f"window_size must be in [2, {self.cfg.max_images}], got {self.window_size}")
        self.pose_source = PoseSource(pose_source)
        if self.pose_source is PoseSource.HEAD and model.pose_head is None:
            self.pose_source = PoseSource.CLASSICAL  # a rays-only model has nothing else
        self.mode = PreprocessMode(mode)
        self.device = torch.device(device)
        self.render_every = render_every
        self.windows = 0
        self._cache: dict[tuple, tuple[tuple[np.ndarray, np.ndarray], torch.Tensor]] = {}

    @torch.no_grad()
    def estimate(self, frames: list[Frame]) -> WindowEstimate:
        t0 = time.perf_counter()
        S = self.cfg.image_size
        # Frames shared with the previous window keep their pre-processed image and encoder features; the key
        # includes a sample of the pixels, so another frame under the same index is never taken for it.
        keys = [(f.index, f.timestamp, hash(f.image[::16, ::16].tobytes())) for f in frames]
        self._cache = {k: v for k, v in self._cache.items() if k in set(keys)}
        prepared = [self._cache[k][0] if k in self._cache else prepare_image(f.image, f.intrinsics.K, S, self.mode)
                    for k, f in zip(keys, frames, strict=True)]
        images = images_to_tensor([p[0] for p in prepared])[None].to(self.device)  # (1, N, 3, S, S)
        K = torch.as_tensor(np.stack([p[1] for p in prepared]), dtype=torch.float32, device=self.device)[None]
        t1 = time.perf_counter()
        new = [j for j, k in enumerate(keys) if k not in self._cache]
        if new:
            feats = self.model.encode(images[0, new])  # (M, C, h, w)
            for i, j in enumerate(new):
                self._cache[keys[j]] = (prepared[j], feats[i])
        features = torch.stack([self._cache[k][1] for k in keys])  # (N, C, h, w)
        out = self.model(images, K, render_rays=0, features=features)
        if self.pose_source is PoseSource.HEAD:
            T = out.T_world_from_cam[0].double()
        else:
            T = self.model.classical_poses(out, K)[0]
        T = orthonormalised_pose(T.cpu().numpy())  # float32-rounded rotations back onto SO(3)
        t2 = time.perf_counter()
        est = WindowEstimate([f.index for f in frames], T, rays=out.rays[0].double().cpu().numpy(),
                             grid_size=self.cfg.grid_size,
                             timings={"preprocess": t1 - t0, "network": t2 - t1})
        if self.render_every and self.model.render_head is not None and self.windows % self.render_every == 0:
            K0 = K[0, -1]
            T_last = torch.as_tensor(T[-1])
            est.renders["input"] = prepared[-1][0]
            est.renders["current"] = _to_u8(self.model.render(out, K0, T_last, S, S))
            est.renders["novel"] = _to_u8(self.model.render(out, K0, torch.as_tensor(_novel_view(T)), S, S))
            est.timings["render"] = time.perf_counter() - t2
        self.windows += 1
        return est


def _novel_view(T: np.ndarray) -> np.ndarray:
    """A camera halfway between the last two, turned by 5° about its y axis: a view nobody captured."""
    a, b = T[-2], T[-1]
    R = b[:3, :3] @ so3_exp(np.array([0.0, np.deg2rad(5.0), 0.0]))
    return se3_from_Rt(R, 0.5 * (a[:3, 3] + b[:3, 3]))


def _to_u8(image: torch.Tensor) -> np.ndarray:
    return (image.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
