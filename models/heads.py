"""Heads on the DiT features: the direction / moment branches, the pose head and the render head.

* :class:`RayBranches` (paper Fig. 1b): separate direction and moment feature branches, each with its own
  3-channel-per-patch output. The branch features feed the pose head.
* :class:`PoseHead` (paper Fig. 2): block 1 regresses the rotation from [direction features | predicted
  directions | the known patch-centre rays K⁻¹[u, v, 1] in the camera frame] and the translation from [moment
  features | predicted moments | predicted directions]; block 2 drops the patch-centre rays. Per-patch MLP →
  pooling over the camera's patches → MLP → quaternion (tanh at the final stage, then normalised) / camera
  centre. With ``geometric`` the two regressors start at zero and give a residual on top of the classical
  conversion of the same rays (rotation ⊗ residual quaternion, centre + residual): the head begins where
  geometry is, and learns what geometry gets wrong.
* :class:`RenderHead` (paper Fig. 3): a query pixel's Plücker ray → Fourier embedding → cross-attention to the
  window's DiT features (N·G² keys/values) → MLP → RGB in [0, 1].
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from models.config import PoolingMode, PoseBlock, PoseHeadConfig, RenderHeadConfig
from models.dit import Mlp
from models.match_geometry import MatchGeometry
from vo.geometry import quat_multiply_wxyz, quat_wxyz_from_rotmat

# --------------------------------------------------------------------------------------------- ray branches


class RayBranch(nn.Module):
    """LayerNorm → MLP (features) → linear → 3 channels per patch."""

    def __init__(self, dim_in: int, hidden: int, layers: int):
        super().__init__()
        mods: list[nn.Module] = [nn.LayerNorm(dim_in)]
        d = dim_in
        for _ in range(max(1, layers)):
            mods += [nn.Linear(d, hidden), nn.GELU()]
            d = hidden
        self.features = nn.Sequential(*mods)
        self.out = nn.Linear(hidden, 3)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.features(x)  # (B, N, P, hidden)
        return f, self.out(f)  # (B, N, P, 3)


class RayBranches(nn.Module):
    """DiT features ``(B, N, P, C)`` → direction and moment branch features and predictions."""

    def __init__(self, dim_in: int, hidden: int, layers: int):
        super().__init__()
        self.direction = RayBranch(dim_in, hidden, layers)
        self.moment = RayBranch(dim_in, hidden, layers)
        self.hidden = hidden

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns ``(direction_features, directions, moment_features, moments)``; directions are not unit."""
        fd, d = self.direction(x)
        fm, m = self.moment(x)
        return fd, d, fm, m


# --------------------------------------------------------------------------------------------- pose head


class _PooledRegressor(nn.Module):
    """Per-patch MLP → pooling over the patches of one camera → MLP → ``out`` values per camera."""

    def __init__(self, dim_in: int, hidden: int, out: int, pooling: PoolingMode):
        super().__init__()
        self.patch_mlp = nn.Sequential(nn.Linear(dim_in, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU())
        self.pooling = pooling
        self.pool_logits = nn.Linear(hidden, 1, bias=False) if pooling is PoolingMode.ATTENTION else None
        self.camera_mlp = nn.Sequential(nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.patch_mlp(x)  # (B, N, P, hidden)
        if self.pool_logits is not None:
            w = torch.softmax(self.pool_logits(h), dim=-2)  # (B, N, P, 1); no bias: softmax ignores it
            pooled = (w * h).sum(dim=-2)
        else:
            pooled = h.mean(dim=-2)
        return self.camera_mlp(pooled)  # (B, N, out)


class PoseHead(nn.Module):
    """Branch features and predicted rays → ``(quat_wxyz (B, N, 4), t (B, N, 3))`` of ``T_world_from_cam``.

    ``t`` is the camera centre in the window's normalised frame (the translation of ``T_world_from_cam``).
    """

    def __init__(self, cfg: PoseHeadConfig, feature_dim: int):
        super().__init__()
        self.cfg = cfg
        rot_in = feature_dim + 3 + (3 if cfg.block is PoseBlock.BLOCK1 else 0)
        trans_in = feature_dim + 6
        self.rotation = _PooledRegressor(rot_in, cfg.hidden, 4, cfg.pooling)
        self.translation = _PooledRegressor(trans_in, cfg.hidden, 3, cfg.pooling)
        # Start near the identity rotation (camera 0 of a normalised window is the identity); a geometric head
        # starts exactly at the classical conversion (zero residual).
        with torch.no_grad():
            last = self.rotation.camera_mlp[-1]
            last.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))
            if cfg.geometric:
                last.weight.zero_()
                self.translation.camera_mlp[-1].weight.zero_()
                self.translation.camera_mlp[-1].bias.zero_()

    def zero_residual(self) -> None:
        """Make the regressors' outputs the identity residual (turning a trained head geometric)."""
        with torch.no_grad():
            self.rotation.camera_mlp[-1].weight.zero_()
            self.rotation.camera_mlp[-1].bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))
            self.translation.camera_mlp[-1].weight.zero_()
            self.translation.camera_mlp[-1].bias.zero_()

    def forward(self, direction_features: torch.Tensor, directions: torch.Tensor, moment_features: torch.Tensor,
                moments: torch.Tensor, patch_rays: torch.Tensor | None,
                geometry: MatchGeometry | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """All inputs ``(B, N, P, ·)``; ``patch_rays`` are unit camera-frame rays of the patch centres (block 1).

        ``geometry``: a geometric head's start where its solve held (else the rays' classical conversion)."""
        d_unit = F.normalize(directions, dim=-1, eps=1e-6)
        rot_in = [direction_features, d_unit]
        if self.cfg.block is PoseBlock.BLOCK1:
            if patch_rays is None:
                raise ValueError("pose head block 1 needs patch_rays (the known intrinsics' patch-centre rays)")
            rot_in.append(patch_rays.to(d_unit))
        raw = self.rotation(torch.cat(rot_in, dim=-1))  # (B, N, 4)
        if self.cfg.tanh:
            raw = torch.tanh(raw)
        quat_wxyz = F.normalize(raw, dim=-1, eps=1e-8)
        t = self.translation(torch.cat([moment_features, moments, d_unit], dim=-1))  # (B, N, 3)
        if self.cfg.geometric:
            quat_wxyz, t = self._on_geometry(quat_wxyz, t, directions, moments, patch_rays, geometry)
        return quat_wxyz, t

    @staticmethod
    def _on_geometry(quat_res: torch.Tensor, t_res: torch.Tensor, directions: torch.Tensor, moments: torch.Tensor,
                     patch_rays: torch.Tensor | None, geometry: MatchGeometry | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Residuals composed with the classical conversion of the rays, solved in float64 without gradient."""
        from vo.rays import camera_centre_from_rays, procrustes

        if patch_rays is None:
            raise ValueError("a geometric pose head needs patch_rays (the known intrinsics' patch-centre rays)")
        if directions.device.type == "meta":  # shapes only (FLOP counting): the 3×3 solves cost nothing
            return quat_res, t_res
        with torch.no_grad():
            rays = torch.cat([directions, moments], dim=-1).double()
            d = F.normalize(rays[..., :3], dim=-1, eps=1e-9)
            R0 = procrustes(d, patch_rays.double())  # (B, N, 3, 3) R_world_from_cam
            c0 = camera_centre_from_rays(rays)  # (B, N, 3)
            if geometry is not None:
                R0 = geometry.rotations(R0)
                c0 = geometry.centres_given(c0)
            q0 = quat_wxyz_from_rotmat(R0).to(quat_res)
        return F.normalize(quat_multiply_wxyz(q0, quat_res), dim=-1, eps=1e-8), c0.to(t_res) + t_res


# --------------------------------------------------------------------------------------------- render head


def fourier_embedding(x: torch.Tensor, octaves: int) -> torch.Tensor:
    """``(..., D)`` → ``(..., D·(1 + 2·octaves))``: ``[x, sin(2^k π x), cos(2^k π x)]`` for k < octaves."""
    if octaves == 0:
        return x
    freqs = (2.0 ** torch.arange(octaves, device=x.device, dtype=x.dtype)) * math.pi
    a = x[..., None] * freqs  # (..., D, octaves)
    return torch.cat([x, torch.sin(a).flatten(-2), torch.cos(a).flatten(-2)], dim=-1)


class CrossAttentionLayer(nn.Module):
    """Queries attend to a memory of keys/values; pre-norm, residual, then an MLP."""

    def __init__(self, dim: int, heads: int, memory_dim: int):
        super().__init__()
        self.heads = heads
        self.norm_q = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(memory_dim, dim)
        self.v = nn.Linear(memory_dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, 4 * dim)

    def keys_values(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``memory`` (B, M, C_mem) → keys, values (B, heads, M, dim / heads)."""
        B, M, _ = memory.shape
        k = self.k(memory).reshape(B, M, self.heads, -1).transpose(1, 2)
        v = self.v(memory).reshape(B, M, self.heads, -1).transpose(1, 2)
        return k, v

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        B, Q, C = x.shape
        q = self.q(self.norm_q(x)).reshape(B, Q, self.heads, -1).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, *kv)  # (B, heads, Q, C / heads)
        x = x + self.proj(y.transpose(1, 2).reshape(B, Q, C))
        return x + self.mlp(self.norm_mlp(x))


class RenderHead(nn.Module):
    """Query rays ``(B, Q, 6)`` + the window's DiT features ``(B, N, P, C)`` → RGB ``(B, Q, 3)`` in [0, 1]."""

    def __init__(self, cfg: RenderHeadConfig, feature_dim: int):
        super().__init__()
        self.cfg = cfg
        emb_dim = 6 * (1 + 2 * cfg.fourier_freqs)
        self.memory_norm = nn.LayerNorm(feature_dim)
        self.query_embed = nn.Sequential(nn.Linear(emb_dim, cfg.hidden), nn.GELU(), nn.Linear(cfg.hidden, cfg.hidden))
        self.layers = nn.ModuleList([CrossAttentionLayer(cfg.hidden, cfg.heads, feature_dim) for _ in range(cfg.layers)])
        self.out = nn.Sequential(nn.LayerNorm(cfg.hidden), nn.Linear(cfg.hidden, cfg.hidden), nn.GELU(),
                                 nn.Linear(cfg.hidden, 3))

    def prepare(self, dit_features: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Keys/values of every layer for a window, computed once and reused by every chunk of queries."""
        B, N, P, C = dit_features.shape
        memory = self.memory_norm(dit_features.reshape(B, N * P, C))  # (B, N·P, C)
        return [layer.keys_values(memory) for layer in self.layers]

    def decode(self, query_rays: torch.Tensor, kv: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        x = self.query_embed(fourier_embedding(query_rays, self.cfg.fourier_freqs))  # (B, Q, hidden)
        for layer, layer_kv in zip(self.layers, kv, strict=True):
            x = layer(x, layer_kv)
        return torch.sigmoid(self.out(x))  # (B, Q, 3)

    def forward(self, query_rays: torch.Tensor, dit_features: torch.Tensor) -> torch.Tensor:
        return self.decode(query_rays, self.prepare(dit_features))
