"""Training losses (paper §3.3): L = w_ray·L_ray + w_geo·L_geo + w_render·L_render (+ w_flow·L_flow).

* ``L_ray = (1/N_r) Σᵢ ‖r̂ᵢ − rᵢ‖²`` — squared error summed over the 6 components of each ray, divided by the
  number of rays (eq. 3; RayDiffusion's code averaged over every element instead).
* ``L_geo = (1/N_C) Σ [SmoothL1(q̂, q) + SmoothL1(t̂, t)]`` — per camera, SmoothL1 summed over the quaternion
  and translation components (eq. 4). q and −q are the same rotation: the smaller of the two losses counts.
* ``L_render = (1/N_R) Σ ‖Ĉ − C‖²`` over the sampled pixels (eq. 5), with the PSNR of the same pixels.
* ``L_flow`` — ours, for models with cross-frame matching: SmoothL1 between each descriptor cell's matched
  reference pixel and the ground truth (from the renderer's depth and poses), over the cells visible in both.

Geometry of the targets (quaternions of the ground-truth poses) is computed in float64.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from models.config import LossConfig, ModelConfig
from models.matching import flow_loss
from models.network import RayTokenOutput
from vo.geometry import quat_wxyz_from_rotmat


def ray_loss(pred_rays: torch.Tensor, gt_rays: torch.Tensor) -> torch.Tensor:
    """Eq. (3): ``(…, P, 6)`` predictions and targets → Σ over components, mean over rays."""
    if pred_rays.shape != gt_rays.shape:
        raise ValueError(f"rays: prediction {tuple(pred_rays.shape)} vs target {tuple(gt_rays.shape)}")
    return ((pred_rays - gt_rays.to(pred_rays)) ** 2).sum(dim=-1).mean()


def quaternion_loss(pred_quat_wxyz: torch.Tensor, gt_quat_wxyz: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Per-camera SmoothL1 ``(...,)`` summed over components, the smaller of the losses against ±q."""
    gt = gt_quat_wxyz.to(pred_quat_wxyz)
    plus = F.smooth_l1_loss(pred_quat_wxyz, gt, beta=beta, reduction="none").sum(-1)
    minus = F.smooth_l1_loss(pred_quat_wxyz, -gt, beta=beta, reduction="none").sum(-1)
    return torch.minimum(plus, minus)


def geo_loss(pred_quat_wxyz: torch.Tensor, pred_t: torch.Tensor, T_world_from_cam: torch.Tensor,
             beta: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. (4): ``(L_geo, rotation part, translation part)``, each averaged over the cameras."""
    gt_q = quat_wxyz_from_rotmat(T_world_from_cam[..., :3, :3].detach().double())  # (B, N, 4)
    gt_t = T_world_from_cam[..., :3, 3].to(pred_t)
    rot = quaternion_loss(pred_quat_wxyz, gt_q, beta).mean()
    trans = F.smooth_l1_loss(pred_t, gt_t, beta=beta, reduction="none").sum(-1).mean()
    return rot + trans, rot, trans


def gather_pixels(images: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Colours ``(B, N, R, 3)`` of ``images`` ``(B, N, 3, H, W)`` at integer pixel coordinates ``uv`` ``(B, N, R, 2)``."""
    B, N, C, H, W = images.shape
    u = uv[..., 0].round().long().clamp(0, W - 1)
    v = uv[..., 1].round().long().clamp(0, H - 1)
    idx = (v * W + u)[:, :, None, :].expand(B, N, C, -1)  # (B, N, 3, R)
    return images.flatten(-2).gather(-1, idx).transpose(-1, -2)


def render_loss(pred_rgb: torch.Tensor, gt_rgb: torch.Tensor) -> torch.Tensor:
    """Eq. (5): squared colour error summed over RGB, averaged over the sampled pixels."""
    return ((pred_rgb - gt_rgb.to(pred_rgb)) ** 2).sum(dim=-1).mean()


def psnr(pred_rgb: torch.Tensor, gt_rgb: torch.Tensor) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB for colours in [0, 1] (MSE averaged over channels and pixels)."""
    mse = ((pred_rgb.detach() - gt_rgb.to(pred_rgb)) ** 2).mean().clamp_min(1e-12)
    return -10.0 * torch.log10(mse)


def compute_losses(out: RayTokenOutput, batch: dict[str, torch.Tensor], cfg: LossConfig | ModelConfig
                   ) -> dict[str, torch.Tensor]:
    """All loss terms of one batch.

    ``batch``: ``"images"`` (B, N, 3, S, S), ``"K"`` (B, N, 3, 3), ``"T_world_from_cam"`` (B, N, 4, 4) normalised
    ground truth, ``"rays"`` (B, N, P, 6) ground-truth rays, optionally ``"match_uv"`` (B, N, C, 2) /
    ``"match_valid"`` (B, N, C) ground-truth reference pixels of the descriptor cells. Returns ``"total"``,
    ``"ray"``, ``"flow"``, ``"geo"``
    (``"geo_rot"``, ``"geo_trans"``), ``"render"`` and ``"psnr"`` (NaN when no pixels were rendered); terms a
    model does not have are 0.
    """
    loss_cfg = cfg.loss if isinstance(cfg, ModelConfig) else cfg
    for key in ("rays", "T_world_from_cam"):
        if key not in batch:
            raise ValueError(f"batch is missing {key!r}")
    zero = out.rays.new_zeros(())
    terms: dict[str, torch.Tensor] = {"ray": ray_loss(out.rays, batch["rays"])}
    if out.quat_wxyz is not None and out.t is not None:
        terms["geo"], terms["geo_rot"], terms["geo_trans"] = geo_loss(
            out.quat_wxyz, out.t, batch["T_world_from_cam"], loss_cfg.smooth_l1_beta
        )
    else:
        terms["geo"] = terms["geo_rot"] = terms["geo_trans"] = zero
    if out.render_rgb is not None and out.render_uv is not None:
        if "images" not in batch:
            raise ValueError("batch is missing 'images' (the render targets)")
        gt = gather_pixels(batch["images"].to(out.render_rgb), out.render_uv)
        terms["render"] = render_loss(out.render_rgb, gt)
        terms["psnr"] = psnr(out.render_rgb, gt)
    else:
        terms["render"] = zero
        terms["psnr"] = out.rays.new_tensor(math.nan)
    if out.evidence is not None and "match_uv" in batch:
        terms["flow"] = flow_loss(out.evidence, batch["match_uv"], batch["match_valid"])
    else:
        terms["flow"] = zero
    total = loss_cfg.ray_weight * terms["ray"] + loss_cfg.geo_weight * terms["geo"]
    if loss_cfg.flow_weight > 0:
        total = total + loss_cfg.flow_weight * terms["flow"]
    if loss_cfg.render_weight > 0:
        total = total + loss_cfg.render_weight * terms["render"]
    terms["total"] = total
    return terms
