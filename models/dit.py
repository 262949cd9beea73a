"""The ray Diffusion Transformer (RayDiffusion's DiT, used for regression with a constant timestep).

Each patch token is ``[encoder feature | ray input (6, zeros for regression) | NDC patch centre (2)]`` →
linear → hidden, plus a sinusoidal encoding of its image index (base 10000) and of its patch index (base
70007, RayDiffusion's choice, so the two encodings don't coincide). Full self-attention over all N·G² tokens of
a window; DiT blocks with adaLN-Zero conditioned on a timestep embedding; a final adaLN-modulated LayerNorm.
The image-index encoding is computed, not tabled, so windows longer than ``max_images`` still get one.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from models.config import DiTConfig, ImageIndex
from vo.rays import patch_centres_ndc

IMAGE_INDEX_BASE = 10000.0
PATCH_INDEX_BASE = 70007.0
TIMESTEP_FREQ_DIM = 256


def sinusoid_encoding(positions: torch.Tensor, dim: int, base: float) -> torch.Tensor:
    """``(..., dim)`` table: channel j holds sin (j even) / cos (j odd) of ``pos / base^(2⌊j/2⌋/dim)``."""
    j = torch.arange(dim, device=positions.device, dtype=torch.float64)
    inv = base ** (-2 * torch.div(j, 2, rounding_mode="floor") / dim)
    angle = positions.to(torch.float64)[..., None] * inv
    out = torch.where(j.remainder(2) == 0, torch.sin(angle), torch.cos(angle))
    return out.to(torch.float32)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: ``x (B, T, C)`` scaled and shifted per batch element (``(B, C)``)."""
    return x * (1 + scale[:, None]) + shift[:, None]


class TimestepEmbedder(nn.Module):
    """Scalar timestep → ``(B, hidden)``: GLIDE's cos/sin frequency features, then a 2-layer MLP."""

    def __init__(self, hidden: int, freq_dim: int = TIMESTEP_FREQ_DIM):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    @staticmethod
    def frequencies(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
        args = t[:, None].float() * freqs[None]
        return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.frequencies(t, self.freq_dim).to(self.mlp[0].weight.dtype))


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C = x.shape
        q, k, v = self.qkv(x).reshape(B, T, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)  # (B, heads, T, C / heads)
        return self.proj(y.transpose(1, 2).reshape(B, T, C))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim if out is None else out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class DiTBlock(nn.Module):
    """Pre-norm transformer block with adaLN-Zero: the conditioning sets shift/scale/gate of both sub-layers."""

    def __init__(self, hidden: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.attn = SelfAttention(hidden, heads)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(hidden, int(hidden * mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden, 6 * hidden))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaLN_modulation(c).chunk(6, dim=-1)
        x = x + gate_msa[:, None] * self.attn(modulate(self.norm1(x), shift_msa, scale_msa))
        return x + gate_mlp[:, None] * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))


class RayDiT(nn.Module):
    """Tokens of a window ``(B, N, P, C_enc)`` → DiT features ``(B, N, P, hidden)``."""

    def __init__(self, cfg: DiTConfig, feature_dim: int, grid_size: int):
        super().__init__()
        self.cfg = cfg
        self.hidden = cfg.hidden
        self.ray_channels = cfg.ray_channels
        self.num_patches = grid_size * grid_size
        self.input_proj = nn.Linear(feature_dim + cfg.ray_channels + 2, cfg.hidden)
        self.t_embedder = TimestepEmbedder(cfg.hidden)
        self.blocks = nn.ModuleList([DiTBlock(cfg.hidden, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.norm_final = nn.LayerNorm(cfg.hidden, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(cfg.hidden, 2 * cfg.hidden))
        # Derived tables, not weights: kept out of the state dict.
        ndc = torch.as_tensor(patch_centres_ndc(grid_size), dtype=torch.float32)  # (P, 2), x right, y down
        self.register_buffer("patch_ndc", ndc, persistent=False)
        patch_pe = sinusoid_encoding(torch.arange(self.num_patches), cfg.hidden, PATCH_INDEX_BASE)
        self.register_buffer("patch_pos", patch_pe, persistent=False)  # (P, hidden)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        for block in self.blocks:  # adaLN-Zero: every block starts as the identity
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)

    def forward(self, features: torch.Tensor, rays_in: torch.Tensor | None = None,
                timestep: torch.Tensor | None = None) -> torch.Tensor:
        """``features`` (B, N, P, C_enc); ``rays_in`` (B, N, P, 6) or None (zeros: regression);
        ``timestep`` (B,) or None (the configured constant). Returns (B, N, P, hidden)."""
        B, N, P, _ = features.shape
        if P != self.num_patches:
            raise ValueError(f"features must have {self.num_patches} patches per image, got {P}")
        if rays_in is None:
            rays_in = features.new_zeros(B, N, P, self.ray_channels)
        ndc = self.patch_ndc.to(features).expand(B, N, P, 2)
        x = self.input_proj(torch.cat([features, rays_in, ndc], dim=-1))  # (B, N, P, hidden)
        x = x + self.patch_pos.to(x)[None, None]
        if self.cfg.image_index is ImageIndex.SINUSOID:
            image_pe = sinusoid_encoding(torch.arange(N, device=x.device), self.hidden, IMAGE_INDEX_BASE).to(x)
            x = x + image_pe[None, :, None]
        if timestep is None:
            timestep = x.new_full((B,), self.cfg.timestep)
        c = self.t_embedder(timestep)  # (B, hidden)
        x = x.reshape(B, N * P, self.hidden)  # all tokens of the window attend to each other
        for block in self.blocks:
            x = block(x, c)
        shift, scale = self.final_modulation(c).chunk(2, dim=-1)
        x = modulate(self.norm_final(x), shift, scale)
        return x.reshape(B, N, P, self.hidden)
