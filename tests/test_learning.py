"""The network learns: a reduced small preset overfits 16 fixed synthetic windows on the CPU.

Windows are rendered by :mod:`vo.synth` (object orbits: wide baselines, large rotations), normalised with
:func:`vo.normalize.normalize_sequence`, and their ground-truth rays computed with
:func:`vo.rays.rays_from_cameras`. After a bounded number of steps both the pose head and the classical
conversion of the predicted rays must be within 2° of the ground truth, and L_ray below 1e-3.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.config import DiTConfig, EncoderConfig, PoseHeadConfig, get_preset
from models.losses import compute_losses
from models.network import CameraRayTokenNet
from vo.geometry import geodesic_angle_deg
from vo.normalize import normalize_sequence
from vo.rays import patch_centres_px, rays_from_cameras

torch.set_num_threads(1)

WINDOWS = 16
N_IMAGES = 3
SIZE = 32
GRID = 4
STEPS = 600
LR = 3e-3


def reduced_small_preset():
    """The from-scratch CNN preset shrunk to train in seconds: 32 px input, 4×4 patches, DiT depth 2 / hidden 64."""
    cfg = get_preset("small_cnn")
    cfg.encoder = EncoderConfig(cnn_widths=(16, 32, 64), cnn_convs_per_stage=1)
    cfg.dit = DiTConfig(depth=2, hidden=64, heads=4, branch_layers=1)
    cfg.pose = PoseHeadConfig(hidden=64)
    cfg.image_size, cfg.grid_size = SIZE, GRID
    cfg.render_head = False
    cfg.preset = None
    return cfg.validate()


def synthetic_windows(seed: int = 0) -> dict[str, torch.Tensor]:
    from vo.synth import sample_window

    rng = np.random.default_rng(seed)
    images, Ks, Ts = [], [], []
    for _ in range(WINDOWS):
        w = sample_window(rng, "object", n_frames=N_IMAGES, size=SIZE)
        T, _ = normalize_sequence(w.T_world_from_cam)
        images.append(w.images)
        Ks.append(np.broadcast_to(w.K, (N_IMAGES, 3, 3)))
        Ts.append(T)
    T = torch.tensor(np.stack(Ts))  # (W, N, 4, 4) float64
    K = torch.tensor(np.stack(Ks), dtype=torch.float32)
    return {
        "images": torch.tensor(np.stack(images)).permute(0, 1, 4, 2, 3).float() / 255,  # (W, N, 3, S, S)
        "K": K,
        "T_world_from_cam": T,
        "rays": rays_from_cameras(K.double(), T, patch_centres_px(GRID, SIZE, SIZE)).float(),
    }


@pytest.mark.slow
def test_reduced_small_preset_overfits_sixteen_windows():
    torch.manual_seed(0)
    batch = synthetic_windows()
    R_gt = batch["T_world_from_cam"][..., :3, :3]
    # The task is not trivial: the cameras of a window are far from sharing one orientation.
    assert float(geodesic_angle_deg(R_gt[:, 1:], R_gt[:, :1].expand(-1, N_IMAGES - 1, 3, 3)).mean()) > 30

    cfg = reduced_small_preset()
    net = CameraRayTokenNet(cfg).train()
    opt = torch.optim.Adam(net.parameters(), lr=LR)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=LR, total_steps=STEPS, pct_start=0.1)
    with torch.no_grad():
        start = net(batch["images"], batch["K"])
    start_err = float(geodesic_angle_deg(start.T_world_from_cam[..., :3, :3].double(), R_gt).mean())
    for _ in range(STEPS):
        out = net(batch["images"], batch["K"])
        loss = compute_losses(out, batch, cfg)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()

    net.eval()
    with torch.no_grad():
        out = net(batch["images"], batch["K"])
        losses = compute_losses(out, batch, cfg)
    head_err = float(geodesic_angle_deg(out.T_world_from_cam[..., :3, :3].double(), R_gt).mean())
    T_classical = net.classical_poses(out, batch["K"])
    classical_err = float(geodesic_angle_deg(T_classical[..., :3, :3], R_gt).mean())
    centre_err = float((out.t.double() - batch["T_world_from_cam"][..., :3, 3]).norm(dim=-1).mean())
    assert start_err > 20
    assert float(losses["ray"]) < 1e-3
    assert head_err < 2.0, f"pose head: mean rotation error {head_err:.2f}°"
    assert classical_err < 2.0, f"classical conversion: mean rotation error {classical_err:.2f}°"
    assert centre_err < 0.05  # window extent is 1
