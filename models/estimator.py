"""The network as a VO window estimator: N frames → N camera poses in the window's normalised frame."""

from __future__ import annotations

import time
from enum import StrEnum
from pathlib import Path

import numpy as np
import torch

from models.match_geometry import FINER_OCTAVES, FINER_PIXELS, FrameMemo
from models.network import CameraRayTokenNet
from vo.frames import Frame
from vo.geometry import orthonormalised_pose, se3_from_Rt, so3_exp
from vo.odometry import WindowEstimate
from vo.preprocess import PreprocessMode, images_to_tensor, prepare_image, prepare_native

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "small.pt"


class PoseSource(StrEnum):
    HEAD = "head"  # the end-to-end pose head ("ours")
    CLASSICAL = "classical"  # the classical conversion of the predicted rays ("ray regression")


class NetworkWindowEstimator:
    """Runs :class:`CameraRayTokenNet` on each window (float32, no gradients, on ``device``).

    ``render_every``: every k-th window also renders the current (last) frame and a novel view between the
    last two cameras with the render head, for the recording (0: never). ``finer_octaves``: how many octaves
    finer a window with weak frames is solved again (:meth:`CameraRayTokenNet.solve_geometry`; 0: never).
    ``turns``: a pair the upright descriptors barely match is matched again with one frame turned in its plane.
    """

    def __init__(self, model: CameraRayTokenNet, window_size: int | None = None,
                 pose_source: PoseSource = PoseSource.HEAD, mode: PreprocessMode = PreprocessMode.PAD,
                 device: str | torch.device = "cpu", render_every: int = 0, finer_octaves: int = FINER_OCTAVES,
                 turns: bool = True):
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
        if finer_octaves < 0:
            raise ValueError(f"finer_octaves must be ≥ 0, got {finer_octaves}")
        self.finer_octaves = finer_octaves
        self.turns = bool(turns)
        self.windows = 0
        # Per frame (index, timestamp, pixel sample): the square input, its features and, for a head that starts
        # from the match geometry, the frame at its own aspect and its features.
        self._cache: dict[tuple, dict] = {}
        self._memo = FrameMemo()  # the frames' finer descriptors, and their pairs' matches and solves
        self._native_geometry = self.pose_source is PoseSource.HEAD and model.uses_match_geometry

    @torch.no_grad()
    def estimate(self, frames: list[Frame]) -> WindowEstimate:
        t0 = time.perf_counter()
        S = self.cfg.image_size
        # Frames shared with the previous window keep their pre-processed image and encoder features; the key
        # includes a sample of the pixels, so another frame under the same index is never taken for it.
        keys = [(f.index, f.timestamp, hash(f.image[::16, ::16].tobytes())) for f in frames]
        self._cache = {k: v for k, v in self._cache.items() if k in set(keys)}
        self._memo.keep(keys)
        new = [j for j, k in enumerate(keys) if k not in self._cache]
        for j in new:
            f = frames[j]
            entry = {"square": prepare_image(f.image, f.intrinsics.K, S, self.mode)}
            if self._native_geometry:
                entry["native"] = prepare_native(f.image, f.intrinsics.K, S * S)
            self._cache[keys[j]] = entry
        entries = [self._cache[k] for k in keys]
        images = images_to_tensor([e["square"][0] for e in entries])[None].to(self.device)  # (1, N, 3, S, S)
        K = torch.as_tensor(np.stack([e["square"][1] for e in entries]), dtype=torch.float32, device=self.device)[None]
        t1 = time.perf_counter()
        if new:
            feats = self.model.encode(images[0, new])  # (M, C, h, w)
            for i, j in enumerate(new):
                entries[j]["features"] = feats[i]
        features = torch.stack([e["features"] for e in entries])  # (N, C, h, w)
        geometry = None
        if self._native_geometry:
            sizes = {e["native"][0].shape for e in entries}
            if len(sizes) == 1:  # one camera: the frames at their own aspect (else the square input)
                native = images_to_tensor([e["native"][0] for e in entries])[None].to(self.device)
                missing = [j for j, e in enumerate(entries) if "native_features" not in e]
                if missing:
                    nf = self.model.encode(native[0, missing])
                    for i, j in enumerate(missing):
                        entries[j]["native_features"] = nf[i]
                K_native = torch.as_tensor(np.stack([e["native"][1] for e in entries]), device=self.device)[None]

                def finer(level: int):  # the frames octaves finer, prepared only for a window that needs them
                    key = f"finer{level}"
                    for e, f in zip(entries, frames, strict=True):
                        if key not in e:
                            e[key] = prepare_native(f.image, f.intrinsics.K, FINER_PIXELS ** level * S * S)
                    return (images_to_tensor([e[key][0] for e in entries])[None].to(self.device),
                            torch.as_tensor(np.stack([e[key][1] for e in entries]), device=self.device)[None])

                geometry = self.model.solve_geometry(native, K_native,
                                                     torch.stack([e["native_features"] for e in entries]), finer,
                                                     frame_keys=[keys], memo=self._memo, octaves=self.finer_octaves,
                                                     turns=self.turns)
        out = self.model(images, K, render_rays=0, features=features, geometry=geometry)
        if self.pose_source is PoseSource.HEAD:
            T = out.T_world_from_cam[0].double()
        else:
            T = self.model.classical_poses(out, K)[0]
        T = orthonormalised_pose(T.cpu().numpy())  # float32-rounded rotations back onto SO(3)
        t2 = time.perf_counter()
        est = WindowEstimate([f.index for f in frames], T, rays=out.rays[0].double().cpu().numpy(),
                             grid_size=self.cfg.grid_size,
                             timings={"preprocess": t1 - t0, "network": t2 - t1})
        if self.pose_source is PoseSource.HEAD and out.geometry is not None:
            # Frames the match geometry could not solve keep the rays' conversion: the back-end trusts them less.
            est.reliable = out.geometry.determined[0].cpu().numpy()
            if not est.reliable.all():
                unsolved = ", ".join(str(f.index) for f, ok in zip(frames, est.reliable, strict=True) if not ok)
                est.warnings.append(f"window at frame {frames[0].index}: the match geometry did not solve frames "
                                    f"{unsolved}; their poses are the rays' and their edges are weakened")
        if self.render_every and self.model.render_head is not None and self.windows % self.render_every == 0:
            K0 = K[0, -1]
            T_last = torch.as_tensor(T[-1])
            est.renders["input"] = entries[-1]["square"][0]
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
