"""Cross-frame evidence for the ray tokens: each frame's descriptor cells matched against the reference frame's.

The DiT alone does not learn to compare frames from a pose loss at this project's budget: it learns the mean
pose of each window slot instead. This stage hands it the comparison. For every descriptor cell of every frame
(XFeat: 8×8 pixels):

* a **global match** in the reference frame (frame 0 of the window): the soft-argmax of the correlation with all
  reference cells, taken over a small window around the best one (sub-cell precision, differentiable). The
  reference's own self-match is subtracted as a bias, so a copy of the reference has *exactly* zero flow;
* a **local correlation volume** of radius r around the cell's own position in the reference (RAFT / PWC-Net),
  which resolves the few-pixel motions of a VO window that lie inside one token;
* its descriptor, linearly reduced.

Tokens gather their cells' evidence, and each gets an **initial ray direction**: the ray through the reference
pixel its cells matched, which is the true direction for a pure rotation (``R_i K_i⁻¹ u = K_0⁻¹ u_ref``) and a
first guess otherwise; the DiT and the direction branch add the parallax-dependent rest. The evidence is a
function of the images only — no slot index — so a window of identical frames gives identical tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models.config import XFEAT_STRIDE, MatchingConfig
from vo.rays import patch_centres_px


@dataclass
class MatchEvidence:
    """Evidence of one window batch: B windows, N frames, C = Hc·Wc descriptor cells, P tokens."""

    tokens: torch.Tensor  # (B, N, P, D) per-token features for the DiT
    initial_directions: torch.Tensor  # (B, N, P, 3) unit world (= reference camera) directions
    match_uv: torch.Tensor  # (B, N, C, 2) matched reference pixel of each cell (before the bias removal)
    flow_px: torch.Tensor  # (B, N, C, 2) bias-corrected displacement to the reference, pixels of the input
    confidence: torch.Tensor  # (B, N, C) softmax mass of the best reference cell


def cell_centres_px(cells: int, stride: int = XFEAT_STRIDE, cols: int | None = None) -> torch.Tensor:
    """``(cells·cols, 2)`` pixel centres (u, v) of a ``cells``×``cols`` grid (``cols`` default: square) of
    ``stride``-pixel cells, row-major.

    Pixel centres sit at integers, so the cell spanning edges [s·c, s·c + s] has its centre at s·c + (s − 1)/2.
    """
    r = torch.arange(cells, dtype=torch.float64) * stride + (stride - 1) / 2.0
    c = torch.arange(cells if cols is None else cols, dtype=torch.float64) * stride + (stride - 1) / 2.0
    v, u = torch.meshgrid(r, c, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


class CrossFrameMatcher(nn.Module):
    """Descriptor maps ``(B, N, 64, Hc, Wc)`` + intrinsics → :class:`MatchEvidence` (see the module docstring)."""

    def __init__(self, cfg: MatchingConfig, descriptor_dim: int, image_size: int, grid_size: int):
        super().__init__()
        self.cfg = cfg
        self.image_size = image_size
        self.grid_size = grid_size
        self.cells = image_size // XFEAT_STRIDE
        self.k = self.cells // grid_size  # cells per token side
        # Learned refinement of the pretrained descriptors for matching (starts as the identity).
        self.desc_proj = nn.Linear(descriptor_dim, descriptor_dim)
        with torch.no_grad():
            self.desc_proj.weight.copy_(torch.eye(descriptor_dim))
            self.desc_proj.bias.zero_()
        self.log_temperature = nn.Parameter(torch.tensor(float(cfg.temperature)).log())
        self.desc_reduce = nn.Linear(descriptor_dim, cfg.descriptor_dim)
        L = (2 * cfg.radius + 1) ** 2
        self.cell_dim = 2 + 1 + L + cfg.descriptor_dim
        self.out_dim = self.cell_dim * self.k * self.k
        self.register_buffer("cell_uv", cell_centres_px(self.cells).float(), persistent=False)  # (C, 2)
        uv = torch.as_tensor(patch_centres_px(grid_size, image_size, image_size), dtype=torch.float32)
        self.register_buffer("patch_uv", uv, persistent=False)  # (P, 2)

    def forward(self, descriptors: torch.Tensor, K: torch.Tensor) -> MatchEvidence:
        """``descriptors`` (B, N, D, Hc, Wc), ``K`` (B, N, 3, 3) pixels of the S×S input."""
        cfg = self.cfg
        B, N, D, Hc, Wc = descriptors.shape
        C = Hc * Wc
        f = descriptors.flatten(3).transpose(2, 3)  # (B, N, C, D)
        f = F.normalize(self.desc_proj(f), dim=-1)
        ref = f[:, 0]  # (B, C, D)

        # Global match: softmax over all reference cells, expectation around the best one.
        corr = torch.einsum("bncd,bkd->bnck", f, ref)  # (B, N, C, C) cosine similarities
        prob = torch.softmax(corr / self.log_temperature.exp(), dim=-1)
        best = prob.argmax(dim=-1)  # (B, N, C)
        rs = cfg.softargmax_radius
        off = torch.arange(-rs, rs + 1, device=f.device)
        rows = (best // Wc)[..., None, None] + off[:, None]  # (B, N, C, 2rs+1, 1)
        cols = (best % Wc)[..., None, None] + off[None, :]  # (B, N, C, 1, 2rs+1)
        inside = ((rows >= 0) & (rows < Hc) & (cols >= 0) & (cols < Wc)).flatten(-2)  # (B, N, C, W)
        idx = (rows.clamp(0, Hc - 1) * Wc + cols.clamp(0, Wc - 1)).flatten(-2)  # (B, N, C, W) window cells
        w = prob.gather(-1, idx) * inside.to(prob)
        confidence = w.sum(dim=-1)  # (B, N, C)
        uv = self.cell_uv.to(f)  # (C, 2)
        match_uv = ((w / confidence.clamp_min(1e-9)[..., None])[..., None] * uv[idx]).sum(dim=-2)  # (B, N, C, 2)
        flow = match_uv - match_uv[:, :1]  # the reference's self-match bias removed: zero for a copy

        # Local correlation volume around each cell's own position in the reference.
        r = cfg.radius
        ref_map = ref.transpose(1, 2).reshape(B, D, Hc, Wc)
        L = (2 * r + 1) ** 2
        ref_win = F.unfold(ref_map, kernel_size=2 * r + 1, padding=r).reshape(B, D, L, C)  # zeros outside
        local = torch.einsum("bncd,bdlc->bncl", f, ref_win)  # (B, N, C, L)

        desc = self.desc_reduce(f)  # (B, N, C, d)
        cell = torch.cat([flow / self.image_size, confidence[..., None], local, desc], dim=-1)  # (B, N, C, F)
        k, G = self.k, self.grid_size
        tokens = (cell.reshape(B, N, G, k, G, k, -1).permute(0, 1, 2, 4, 3, 5, 6)
                  .reshape(B, N, G * G, k * k * self.cell_dim))  # (B, N, P, k²·F), token-major cells

        # Initial directions: through the reference pixel the token's cells moved to (pure-rotation rays).
        token_flow = flow.reshape(B, N, G, k, G, k, 2).mean(dim=(3, 5)).reshape(B, N, G * G, 2)  # (B, N, P, 2)
        u_ref = self.patch_uv.to(f)[None, None] + token_flow
        K0 = K[:, :1].to(f)  # (B, 1, 3, 3) the reference's intrinsics
        x = (u_ref[..., 0] - K0[..., 0, 2, None]) / K0[..., 0, 0, None]
        y = (u_ref[..., 1] - K0[..., 1, 2, None]) / K0[..., 1, 1, None]
        d0 = F.normalize(torch.stack([x, y, torch.ones_like(x)], dim=-1), dim=-1)  # (B, N, P, 3)
        return MatchEvidence(tokens, d0, match_uv, flow, confidence)


def flow_loss(evidence: MatchEvidence, match_uv_gt: torch.Tensor, valid: torch.Tensor,
              beta_px: float = XFEAT_STRIDE) -> torch.Tensor:
    """Smooth-L1 between matched and ground-truth reference pixels over valid cells, in cells (8 px).

    ``match_uv_gt`` (B, N, C, 2) pixels of the input, ``valid`` (B, N, C) in {0, 1}.
    """
    err = F.smooth_l1_loss(evidence.match_uv, match_uv_gt.to(evidence.match_uv), beta=beta_px,
                           reduction="none").sum(dim=-1) / XFEAT_STRIDE
    v = valid.to(err)
    return (err * v).sum() / v.sum().clamp_min(1.0)
