"""The Camera Ray Token network: encoder → ray DiT → direction/moment branches → pose head (+ render head).

``CameraRayTokenNet(cfg).forward(images, K)`` predicts, for a window of N images, the Plücker ray of every
patch centre (RayDiffusion's ray regression) **and** each camera's pose directly from the pose head (the
paper's end-to-end path). :meth:`CameraRayTokenNet.classical_poses` converts the same predicted rays to poses
the classical way (Procrustes rotation with the known K + least-squares centre), so "ray regression" and the
pose head are compared on identical predictions.

Poses are ``T_world_from_cam`` in the window's normalised frame (OpenCV camera axes). ``K`` is in pixels of
the S×S network input.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from models.config import ModelConfig, PoseGeometry
from models.dit import RayDiT
from models.encoders import build_encoder
from models.heads import PoseHead, RayBranches, RenderHead
from models.match_geometry import (
    FINER_OCTAVES,
    FrameMemo,
    MatchGeometry,
    join_unsolved,
    match_geometry,
    place_unscaled,
)
from models.matching import CrossFrameMatcher, MatchEvidence
from vo.geometry import rotmat_from_unit_quat_wxyz, se3_from_Rt
from vo.rays import camera_directions, cameras_from_rays, patch_centres_px, rays_from_cameras

log = logging.getLogger(__name__)

# Pixel range tolerance of the [0, 1] image check (resampling overshoot).
IMAGE_RANGE_TOL = 1e-3


@dataclass
class RayTokenOutput:
    """Outputs of one forward pass over a batch of windows (B windows, N images, P = G² patches)."""

    rays: torch.Tensor  # (B, N, P, 6): (direction, moment) per patch centre, row-major; directions not unit
    dit_features: torch.Tensor  # (B, N, P, C_dit)
    direction_features: torch.Tensor  # (B, N, P, C_branch)
    moment_features: torch.Tensor  # (B, N, P, C_branch)
    quat_wxyz: torch.Tensor | None = None  # (B, N, 4) unit quaternion of R_world_from_cam (pose head)
    t: torch.Tensor | None = None  # (B, N, 3) camera centre = translation of T_world_from_cam (pose head)
    T_world_from_cam: torch.Tensor | None = None  # (B, N, 4, 4) from the pose head
    render_uv: torch.Tensor | None = None  # (B, N, R, 2) integer pixel coordinates sampled for L_render
    render_rgb: torch.Tensor | None = None  # (B, N, R, 3) predicted colours at render_uv
    evidence: MatchEvidence | None = None  # the cross-frame matching, when the model has it
    geometry: MatchGeometry | None = None  # the pose head's robust start, when it starts from the matches

    @property
    def directions(self) -> torch.Tensor:
        return self.rays[..., :3]

    @property
    def moments(self) -> torch.Tensor:
        return self.rays[..., 3:]


@dataclass
class PosePrediction:
    """Both pose estimates of a window, float64: the pose head's and the classical conversion of the rays."""

    T_world_from_cam_head: torch.Tensor | None  # (B, N, 4, 4); None without a pose head
    T_world_from_cam_classical: torch.Tensor  # (B, N, 4, 4)
    rays: torch.Tensor  # (B, N, P, 6)


class CameraRayTokenNet(nn.Module):
    """The network of a :class:`ModelConfig`. ``load_pretrained``: read the encoder's weights file, if set
    (a checkpoint rebuild passes False: its own state dict holds the encoder weights)."""

    def __init__(self, cfg: ModelConfig, load_pretrained: bool = True):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.encoder = build_encoder(cfg, load_weights=load_pretrained)
        self.matcher = (CrossFrameMatcher(cfg.matching, self.encoder.out_dim, cfg.image_size, cfg.grid_size)
                        if cfg.matching.enabled else None)
        token_dim = self.matcher.out_dim if self.matcher is not None else self.encoder.out_dim
        self.dit = RayDiT(cfg.dit, token_dim, cfg.grid_size)
        branch_dim = cfg.dit.branch_hidden or cfg.dit.hidden
        self.ray_branches = RayBranches(cfg.dit.hidden, branch_dim, cfg.dit.branch_layers)
        self.pose_head = PoseHead(cfg.pose, branch_dim) if cfg.pose_head else None
        self.render_head = RenderHead(cfg.render, cfg.dit.hidden) if cfg.render_head else None
        uv = torch.as_tensor(patch_centres_px(cfg.grid_size, cfg.image_size, cfg.image_size), dtype=torch.float32)
        self.register_buffer("patch_uv", uv, persistent=False)  # (P, 2) pixel centres of the patches
        self._sparse_matcher = None  # LighterGlue for the frames the cells leave unsolved, loaded when first needed

    # ------------------------------------------------------------------------------------------ forward

    def check_inputs(self, images: torch.Tensor, K: torch.Tensor | None) -> None:
        """Raise ``ValueError`` naming the argument for inputs the network cannot take."""
        S, cfg = self.cfg.image_size, self.cfg
        name = cfg.preset or "custom"
        if not isinstance(images, torch.Tensor) or not images.is_floating_point():
            raise ValueError(f"images must be a float tensor in [0, 1], got {getattr(images, 'dtype', type(images))}")
        if images.dim() != 5 or images.shape[2] != 3 or images.shape[3:] != (S, S):
            raise ValueError(f"images must be (B, N, 3, {S}, {S}) for model '{name}', got {tuple(images.shape)}")
        N = images.shape[1]
        if not 2 <= N <= cfg.max_images:
            raise ValueError(f"images: the window must hold N in [2, {cfg.max_images}] images, got N = {N}")
        if K is None:
            raise ValueError("K (B, N, 3, 3) intrinsics in pixels of the network input are required")
        if not isinstance(K, torch.Tensor) or tuple(K.shape) != (*images.shape[:2], 3, 3):
            raise ValueError(f"K must be ({images.shape[0]}, {N}, 3, 3), got {tuple(getattr(K, 'shape', ()))}")
        if images.device.type == "meta":  # shapes only (FLOP counting)
            return
        if not bool(torch.isfinite(images).all()):
            raise ValueError("images contain NaN or inf")
        lo, hi = float(images.detach().amin()), float(images.detach().amax())  # a range check: no gradient
        if lo < -IMAGE_RANGE_TOL or hi > 1 + IMAGE_RANGE_TOL:
            raise ValueError(f"images must be in [0, 1], got values in [{lo:.3g}, {hi:.3g}]")
        if not bool(torch.isfinite(K).all()):
            raise ValueError("K contains NaN or inf")
        if bool((K[..., 0, 0] <= 0).any()) or bool((K[..., 1, 1] <= 0).any()):
            raise ValueError("K must have positive focal lengths")

    @property
    def uses_match_geometry(self) -> bool:
        """The pose head starts from the robust solve on the encoder's matches (``pose.geometry = matches``)."""
        pose = self.cfg.pose
        return self.pose_head is not None and pose.geometric and pose.geometry is PoseGeometry.MATCHES

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Encoder features of images ``(M, 3, S, S)`` → ``(M, C, h, w)`` (G×G, or the descriptor cells)."""
        if images.requires_grad or any(p.requires_grad for p in self.encoder.parameters()):
            return self.encoder(images)
        with torch.no_grad():  # a frozen encoder needs no activations kept for backward
            return self.encoder(images)

    def forward(self, images: torch.Tensor, K: torch.Tensor, render_rays: int | None = None,
                features: torch.Tensor | None = None, geometry: MatchGeometry | None = None) -> RayTokenOutput:
        """Predict rays and poses of B windows.

        Args:
            images: ``(B, N, 3, S, S)`` float in [0, 1], ``2 ≤ N ≤ max_images``.
            K: ``(B, N, 3, 3)`` intrinsics in pixels of the S×S input.
            render_rays: pixels per camera to render for L_render; None: ``cfg.loss.render_rays_per_image`` in
                training mode when the render loss is on, else 0.
            features: ``(B·N, C, h, w)`` = :meth:`encode` of the images, when the caller has them already (a
                sliding window shares frames with the previous one).
            geometry: the pose head's start (``pose.geometry = matches``) when the caller solved it already
                (:meth:`solve_geometry` on the frames at their own aspect); None: solved on ``images``.
        """
        self.check_inputs(images, K)
        cfg = self.cfg
        B, N = images.shape[:2]
        P = cfg.num_patches
        feats = self.encode(images.flatten(0, 1)) if features is None else features  # (B·N, C, h, w)
        evidence = None
        if self.matcher is not None:
            evidence = self.matcher(feats.reshape(B, N, *feats.shape[1:]), K)  # cells (B, N, 64, Hc, Wc) → tokens
            d0 = evidence.initial_directions  # (B, N, P, 3)
            dit_features = self.dit(evidence.tokens, torch.cat([d0, torch.zeros_like(d0)], dim=-1))
        else:
            feats = feats.flatten(2).transpose(1, 2).reshape(B, N, P, -1)  # (B, N, P, C), row-major patches
            dit_features = self.dit(feats)  # (B, N, P, hidden)
        fd, d, fm, m = self.ray_branches(dit_features)
        if evidence is not None and cfg.matching.residual_rays:
            d = d + evidence.initial_directions
        out = RayTokenOutput(torch.cat([d, m], dim=-1), dit_features, fd, fm, evidence=evidence)
        if self.pose_head is not None:
            K_f = K.to(d)
            patch_rays = camera_directions(K_f, self.patch_uv.to(d))  # (B, N, P, 3) unit, camera frame
            if geometry is None and self.uses_match_geometry and images.device.type != "meta":
                geometry = match_geometry(feats.reshape(B, N, *feats.shape[1:]), images, K)
            out.geometry = geometry
            quat, t = self.pose_head(fd, d, fm, m, patch_rays, geometry)
            out.quat_wxyz, out.t = quat, t
            out.T_world_from_cam = se3_from_Rt(rotmat_from_unit_quat_wxyz(quat), t)  # (B, N, 4, 4)
        if render_rays is None:
            on = self.training and self.render_head is not None and cfg.loss.render_weight > 0
            render_rays = cfg.loss.render_rays_per_image if on else 0
        if render_rays > 0:
            if self.render_head is None:
                raise ValueError("render_rays > 0 needs a model with render_head")
            S = cfg.image_size
            uv = torch.randint(0, S, (B, N, render_rays, 2), device=images.device).to(d)  # pixel centres
            query = rays_from_cameras(K.to(d), out.T_world_from_cam, uv, validate=False)  # (B, N, R, 6)
            rgb = self.render_head(query.reshape(B, N * render_rays, 6), dit_features)
            out.render_uv, out.render_rgb = uv, rgb.reshape(B, N, render_rays, 3)
        return out

    # ------------------------------------------------------------------------------------------ poses

    def solve_geometry(self, images: torch.Tensor, K: torch.Tensor, features: torch.Tensor | None = None,
                       finer: Callable[[int], tuple[torch.Tensor, torch.Tensor]] | None = None,
                       frame_keys: Sequence[Sequence[Hashable]] | None = None, memo: FrameMemo | None = None,
                       octaves: int = FINER_OCTAVES, turns: bool = True, sparse: bool = True) -> MatchGeometry:
        """The robust match geometry of B windows of frames at any aspect: ``images`` (B, N, 3, H, W) in [0, 1]
        with H and W multiples of 8, ``K`` (B, N, 3, 3) in their pixels; ``features`` = :meth:`encode` of them.

        ``finer(level)`` gives the same frames ``level`` octaves finer (``FINER_PIXELS ** level`` times the pixels,
        ``models.match_geometry``), ``(images (B, N, 3, H', W'), K (B, N, 3, 3))``; it is called only while a
        window has frames that are not strong (:attr:`MatchGeometry.trusted`: unsolved, or solved on few
        inliers, as a wide baseline has few matches between 8×8 cells), for up to ``octaves`` levels (0: never).
        Such a window is solved again on them, its weak frames kept only where a second solve agrees
        (``confirm_weak``; the same pair's solve at the octave before counts as one), and that solve is taken
        when it determines more frames (or all), more of them strong (:meth:`MatchGeometry.take_finer`): more
        cells give a chance solution more inliers. ``frame_keys`` and ``memo`` (:class:`FrameMemo`) keep the
        finer frames' descriptors and every pair's matches and solve for the next windows of a sequence.
        ``turns``: a pair the upright descriptors barely match is matched again with one frame turned in its
        plane (``models.match_geometry.TURNS``). ``sparse``: frames still unsolved after the last octave are
        joined through LighterGlue's matches on the first finer octave's frames (:func:`join_unsolved`), and
        solved frames still without a centre placed where the lines they lie on meet (:func:`place_unscaled`);
        not without ``finer``."""
        B, N = images.shape[:2]
        feats = self.encode(images.flatten(0, 1)) if features is None else features  # (B·N, 64, H/8, W/8)
        encode = (lambda x: self.encode(x.to(images.device))) if turns else None  # turned frames (models.match_geometry)
        geometry = match_geometry(feats.reshape(B, N, *feats.shape[1:]), images, K, frame_keys=frame_keys, memo=memo,
                                  encode=encode)
        coarse_R_pair = geometry.R_pair.clone()  # each window's pair solves at the last octave it was solved at
        for level in range(1, octaves + 1 if finer is not None else 1):
            retry = torch.nonzero(geometry.trusted.sum(dim=1) < N).flatten().tolist()
            if not retry:
                break
            fine_images, fine_K = finer(level)
            for b in retry:
                frames = fine_images[b:b + 1]
                keys = None if frame_keys is None else frame_keys[b:b + 1]
                feats = self._encode_once(frames[0], None if keys is None else keys[0], memo)  # (N, 64, H'/8, W'/8)
                fine = match_geometry(feats[None], frames, fine_K[b:b + 1], confirm_weak=True, frame_keys=keys,
                                      memo=memo, encode=encode, coarse_R_pair=coarse_R_pair[b:b + 1])
                coarse_R_pair[b] = fine.R_pair[0]
                geometry.take_finer(b, fine)
        # The sparse matches need the pixels: only where the finer frames are given.
        pending = (torch.nonzero(~geometry.determined.all(dim=1)).flatten().tolist()
                   if sparse and finer is not None and octaves >= 1 else [])
        if pending:
            frames, frames_K = finer(1)
            if self._sparse_matcher is None:
                from vo.frontend.xfeat import LighterGlueMatcher

                self._sparse_matcher = LighterGlueMatcher()
            for b in pending:
                if geometry.solved[b].all():
                    place_unscaled(geometry, b, frames[b], frames_K[b], self._sparse_matcher)
                else:
                    join_unsolved(geometry, b, frames[b], frames_K[b], self._sparse_matcher)
        return geometry

    def _encode_once(self, images: torch.Tensor, keys: Sequence[Hashable] | None, memo: FrameMemo | None
                     ) -> torch.Tensor:
        """:meth:`encode` of frames ``(M, 3, H, W)``; with a memo, only of those it does not hold at this size."""
        if memo is None:
            return self.encode(images)
        size = tuple(images.shape[-2:])
        missing = [j for j, k in enumerate(keys) if ("features", size, k) not in memo]
        if missing:
            feats = self.encode(images[missing])
            for f, j in zip(feats, missing, strict=True):
                memo(("features", size, keys[j]), lambda f=f: f)
        return torch.stack([memo[("features", size, k)] for k in keys])

    def classical_poses(self, out: RayTokenOutput, K: torch.Tensor) -> torch.Tensor:
        """``T_world_from_cam`` ``(B, N, 4, 4)`` float64 from the predicted rays by the classical conversion
        (Procrustes rotation against the known K's patch rays + least-squares centre)."""
        rays = out.rays.detach().double()
        return cameras_from_rays(rays, K.to(rays), self.patch_uv.to(rays))

    @torch.no_grad()
    def predict(self, images: torch.Tensor, K: torch.Tensor) -> PosePrediction:
        """Both pose estimates of B windows (no gradients; the caller chooses train/eval mode)."""
        out = self(images, K, render_rays=0)
        T_head = out.T_world_from_cam.double() if out.T_world_from_cam is not None else None
        return PosePrediction(T_head, self.classical_poses(out, K), out.rays)

    # ------------------------------------------------------------------------------------------ render

    @torch.no_grad()
    def render(self, outputs: RayTokenOutput, K_query: torch.Tensor, T_world_from_cam: torch.Tensor, height: int,
               width: int, chunk: int = 4096, batch_index: int = 0) -> torch.Tensor:
        """Render an ``(height, width, 3)`` image in [0, 1] for a query camera from a window's DiT features.

        ``K_query`` (3, 3) in pixels of the height×width target; ``T_world_from_cam`` (4, 4) in the window's
        normalised frame. Queries run in chunks of ``chunk`` pixels, so large images fit in memory.
        """
        if self.render_head is None:
            raise ValueError("render needs a model with render_head")
        if tuple(K_query.shape) != (3, 3) or tuple(T_world_from_cam.shape) != (4, 4):
            raise ValueError(f"K_query must be (3, 3) and T_world_from_cam (4, 4), got {tuple(K_query.shape)}, "
                             f"{tuple(T_world_from_cam.shape)}")
        if height <= 0 or width <= 0 or chunk <= 0:
            raise ValueError(f"height, width and chunk must be positive, got {height}, {width}, {chunk}")
        feats = outputs.dit_features[batch_index : batch_index + 1]  # (1, N, P, C)
        kv = self.render_head.prepare(feats)
        v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                              indexing="ij")
        uv = torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)  # (H·W, 2) pixel centres, row-major
        # Rays in float64 (exact geometry), the network in its own dtype.
        rays = rays_from_cameras(K_query.double().cpu(), T_world_from_cam.double().cpu(), uv)  # (H·W, 6)
        rays = rays.to(device=feats.device, dtype=feats.dtype)
        rgb = torch.cat([self.render_head.decode(rays[None, i : i + chunk], kv)[0] for i in range(0, len(rays), chunk)])
        return rgb.reshape(height, width, 3)

    # ------------------------------------------------------------------------------------------ info

    def parameter_counts(self) -> dict[str, dict[str, int]]:
        """``{part: {"total": n, "trainable": n}}`` for encoder, dit, ray_branches, pose_head, render_head, all."""
        parts: dict[str, nn.Module | None] = {
            "encoder": self.encoder,
            "dit": self.dit,
            "ray_branches": self.ray_branches,
            "pose_head": self.pose_head,
            "render_head": self.render_head,
        }
        counts = {}
        for name, mod in parts.items():
            params = list(mod.parameters()) if mod is not None else []
            counts[name] = {
                "total": sum(p.numel() for p in params),
                "trainable": sum(p.numel() for p in params if p.requires_grad),
            }
        counts["all"] = {k: sum(c[k] for c in counts.values()) for k in ("total", "trainable")}
        return counts


def window_flops(model: CameraRayTokenNet, n_images: int, batch: int = 1) -> int:
    """FLOPs of one forward pass over ``batch`` windows of ``n_images`` (``torch.utils.flop_counter``).

    Runs on the model's device; build the model on the ``meta`` device to count without computing.
    Attention is counted on every backend (the CPU flash kernel has no formula in torch's table).
    """
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    def _sdpa(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
        return sdpa_flop_count(query_shape, key_shape, value_shape)

    custom = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _sdpa}
    S = model.cfg.image_size
    ref = next(model.parameters())
    images = torch.full((batch, n_images, 3, S, S), 0.5, device=ref.device, dtype=ref.dtype)
    f = 0.8 * S
    K = torch.tensor([[f, 0.0, (S - 1) / 2], [0.0, f, (S - 1) / 2], [0.0, 0.0, 1.0]], device=ref.device, dtype=ref.dtype)
    K = K.expand(batch, n_images, 3, 3).clone()
    counter = FlopCounterMode(display=False, custom_mapping=custom)
    with torch.no_grad(), counter:
        model(images, K, render_rays=0)
    return int(counter.get_total_flops())
