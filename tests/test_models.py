"""The Camera Ray Token network: configs, encoders (weight-file layouts), DiT, heads, losses, input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.config import (
    PRESETS,
    DiTConfig,
    EncoderConfig,
    EncoderFreeze,
    EncoderName,
    LossConfig,
    ModelConfig,
    Normalization,
    PoolingMode,
    PoseBlock,
    PoseGeometry,
    PoseHeadConfig,
    RenderHeadConfig,
    get_preset,
)
from models.dit import IMAGE_INDEX_BASE, RayDiT, sinusoid_encoding
from models.encoders import ConvNeXtTinyEncoder, Dinov2ViTS14Encoder, build_encoder
from models.heads import fourier_embedding
from models.losses import compute_losses, gather_pixels, geo_loss, psnr, ray_loss
from models.network import CameraRayTokenNet, RayTokenOutput, window_flops
from vo.errors import CheckpointError, ConfigError
from vo.geometry import (
    geodesic_angle_deg,
    quat_wxyz_from_rotmat,
    rotmat_from_unit_quat_wxyz,
    se3_from_Rt,
    so3_exp,
)
from vo.normalize import normalize_sequence
from vo.rays import cameras_from_rays, patch_centres_px, rays_from_cameras

torch.set_num_threads(1)


def tiny_cfg(**overrides) -> ModelConfig:
    """A few-thousand-parameter model with every part of the real one (16 px input, 4×4 patches)."""
    cfg = ModelConfig(
        encoder=EncoderConfig(cnn_widths=(8, 16), cnn_convs_per_stage=1),
        dit=DiTConfig(depth=1, hidden=32, heads=4, branch_layers=1),
        pose=PoseHeadConfig(hidden=32),
        render=RenderHeadConfig(hidden=32, heads=4, layers=1, fourier_freqs=3),
        image_size=16,
        grid_size=4,
        max_images=8,
        normalization=Normalization.SEQUENCE,
    )
    for k, v in overrides.items():
        setattr(cfg, k, v)
    return cfg.validate()


def random_window(rng: np.random.Generator, B: int, N: int, S: int, G: int):
    """Images, K, normalised GT poses and GT rays of B random windows (float32 except the poses)."""
    Ts = []
    for _ in range(B):
        R = so3_exp(rng.normal(size=(N, 3)) * 0.4)
        c = rng.normal(size=(N, 3))
        Ts.append(normalize_sequence(se3_from_Rt(R, c))[0])
    T = torch.tensor(np.stack(Ts))  # (B, N, 4, 4) float64
    K = torch.tensor([[0.9 * S, 0.0, S / 2 - 0.3], [0.0, 0.9 * S, S / 2 + 0.2], [0.0, 0.0, 1.0]])
    K = K.expand(B, N, 3, 3).clone()
    rays = rays_from_cameras(K.double(), T, patch_centres_px(G, S, S)).float()
    images = torch.tensor(rng.random((B, N, 3, S, S)), dtype=torch.float32)
    return {"images": images, "K": K, "T_world_from_cam": T, "rays": rays}


# --------------------------------------------------------------------------------------------- config


def test_presets_round_trip_through_dicts():
    for name, cfg in PRESETS.items():
        again = ModelConfig.from_dict(cfg.to_dict())
        assert again == cfg, name
        assert again.preset == name
    paper = get_preset("paper")
    assert (paper.dit.depth, paper.dit.heads, paper.dit.hidden, paper.dit.mlp_ratio) == (8, 16, 1152, 4.0)
    assert paper.encoder.name is EncoderName.DINOV2_VITS14 and paper.encoder.freeze is EncoderFreeze.ALL
    assert (paper.image_size, paper.grid_size, paper.normalization) == (224, 16, Normalization.OBJECT)
    assert paper.pose.block is PoseBlock.BLOCK1 and paper.pose.tanh and paper.render_head
    small = get_preset("small")
    assert (small.image_size, small.grid_size, small.normalization) == (256, 8, Normalization.SEQUENCE)
    assert small.render_head and small.loss.render_weight == 0.0 and small.pose.tanh
    # get_preset hands out copies
    small.dit.depth = 99
    assert get_preset("small").dit.depth == 4


def test_config_errors_name_the_option():
    d = get_preset("small").to_dict()
    d["dit"]["depthh"] = 3
    with pytest.raises(ConfigError, match="depthh"):
        ModelConfig.from_dict(d)
    d = get_preset("small").to_dict()
    d["pose"]["block"] = "block3"
    with pytest.raises(ConfigError, match="block3"):
        ModelConfig.from_dict(d)
    with pytest.raises(ConfigError, match="unknown model preset"):
        get_preset("huge")
    with pytest.raises(ConfigError, match="14 px patches"):
        ModelConfig(encoder=EncoderConfig(name=EncoderName.DINOV2_VITS14), image_size=128, grid_size=8).validate()
    with pytest.raises(ConfigError, match="needs 3 stages"):
        ModelConfig(encoder=EncoderConfig(cnn_widths=(8, 16)), image_size=64, grid_size=8).validate()
    with pytest.raises(ConfigError, match="no convnext_tiny stage"):
        ModelConfig(encoder=EncoderConfig(name=EncoderName.CONVNEXT_TINY), image_size=224, grid_size=16).validate()
    with pytest.raises(ConfigError, match="render_head needs pose_head"):
        tiny_cfg(pose_head=False)


# --------------------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("block", [PoseBlock.BLOCK1, PoseBlock.BLOCK2])
@pytest.mark.parametrize("render", [False, True])
@pytest.mark.parametrize("B", [1, 4])
def test_output_shapes_for_every_window_size(block, render, B):
    torch.manual_seed(0)
    cfg = tiny_cfg(render_head=render)
    cfg.pose.block = block
    net = CameraRayTokenNet(cfg).eval()
    rng = np.random.default_rng(1)
    P = cfg.num_patches
    for N in range(2, 9):
        batch = random_window(rng, B, N, cfg.image_size, cfg.grid_size)
        out = net(batch["images"], batch["K"], render_rays=5 if render else 0)
        assert out.rays.shape == (B, N, P, 6)
        assert out.dit_features.shape == (B, N, P, cfg.dit.hidden)
        assert out.direction_features.shape == out.moment_features.shape == (B, N, P, cfg.dit.hidden)
        assert out.quat_wxyz.shape == (B, N, 4) and out.t.shape == (B, N, 3)
        torch.testing.assert_close(out.quat_wxyz.norm(dim=-1), torch.ones(B, N), atol=1e-6, rtol=0)
        R = out.T_world_from_cam[..., :3, :3]
        torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3).expand(B, N, 3, 3), atol=1e-5, rtol=0)
        torch.testing.assert_close(out.T_world_from_cam[..., :3, 3], out.t)
        if render:
            assert out.render_uv.shape == (B, N, 5, 2) and out.render_rgb.shape == (B, N, 5, 3)
            assert float(out.render_rgb.detach().min()) >= 0 and float(out.render_rgb.detach().max()) <= 1
        else:
            assert out.render_rgb is None


@pytest.mark.parametrize("B, N", [(1, 2), (4, 8)])
def test_small_preset_shapes(B, N):
    torch.manual_seed(0)
    cfg = get_preset("small")
    net = CameraRayTokenNet(cfg).eval()
    batch = random_window(np.random.default_rng(2), B, N, cfg.image_size, cfg.grid_size)
    with torch.no_grad():
        pred = net.predict(batch["images"], batch["K"])
    assert pred.rays.shape == (B, N, 64, 6)
    assert pred.T_world_from_cam_head.shape == pred.T_world_from_cam_classical.shape == (B, N, 4, 4)
    assert pred.T_world_from_cam_head.dtype == pred.T_world_from_cam_classical.dtype == torch.float64
    # The classical poses are exactly the conversion of the same predicted rays.
    expect = cameras_from_rays(pred.rays.double(), batch["K"].double(), patch_centres_px(8, cfg.image_size, cfg.image_size))
    torch.testing.assert_close(pred.T_world_from_cam_classical, expect)
    total = net.parameter_counts()["all"]["total"]
    assert 1e6 <= total <= 5e6


def test_rays_only_model_has_no_pose_head():
    cfg = tiny_cfg(pose_head=False, render_head=False)
    net = CameraRayTokenNet(cfg).eval()
    batch = random_window(np.random.default_rng(3), 2, 3, cfg.image_size, cfg.grid_size)
    pred = net.predict(batch["images"], batch["K"])
    assert pred.T_world_from_cam_head is None and pred.T_world_from_cam_classical.shape == (2, 3, 4, 4)
    out = net(batch["images"], batch["K"])
    losses = compute_losses(out, batch, cfg)
    assert float(losses["geo"]) == 0.0 and float(losses["total"].detach()) == pytest.approx(float(losses["ray"].detach()))


def test_paper_preset_parameter_counts():
    with torch.device("meta"):
        net = CameraRayTokenNet(get_preset("paper"), load_pretrained=False)
    counts = net.parameter_counts()
    assert counts["dit"]["total"] == pytest.approx(196e6, rel=0.02)  # DiT depth 8, hidden 1152
    assert counts["encoder"]["total"] == pytest.approx(22e6, rel=0.03)  # ViT-S/14
    assert counts["encoder"]["trainable"] == 0  # frozen
    assert counts["all"]["trainable"] == counts["all"]["total"] - counts["encoder"]["total"]
    flops = [window_flops(net, n) for n in (2, 8)]
    # ≈ 2·params·tokens for the DiT alone: 2 · 192 M · 2048 tokens ≈ 0.79 TFLOP at N = 8.
    assert 0.6e12 < flops[1] < 1.2e12 and flops[1] > 3.5 * flops[0]


def test_window_flops_count_attention():
    cfg = tiny_cfg(render_head=False)
    net = CameraRayTokenNet(cfg).eval()
    f2, f4, f6 = (window_flops(net, n) for n in (2, 4, 6))
    with torch.device("meta"):
        meta_net = CameraRayTokenNet(cfg)
    assert window_flops(meta_net, 4) == f4  # meta-device counting agrees with a real run
    C = cfg.dit.hidden
    attn = lambda n: 4 * (16 * n) ** 2 * C  # QKᵀ and AV over 16·N tokens  # noqa: E731
    # Everything but attention is affine in N: the second difference is exactly the DiT attention's.
    assert f6 - 2 * f4 + f2 == attn(6) - 2 * attn(4) + attn(2) > 0


# --------------------------------------------------------------------------------------------- classical path


def test_ground_truth_rays_give_back_ground_truth_poses():
    cfg = get_preset("small")
    net = CameraRayTokenNet(cfg)
    rng = np.random.default_rng(4)
    B, N, S, G = 3, 8, cfg.image_size, cfg.grid_size
    batch = random_window(rng, B, N, S, G)
    rays = rays_from_cameras(batch["K"].double(), batch["T_world_from_cam"], patch_centres_px(G, S, S))
    empty = torch.empty(B, N, G * G, 0)
    out = RayTokenOutput(rays=rays, dit_features=empty, direction_features=empty, moment_features=empty)
    T = net.classical_poses(out, batch["K"])
    gt = batch["T_world_from_cam"]
    assert float(geodesic_angle_deg(T[..., :3, :3], gt[..., :3, :3]).max()) < 1e-3
    assert float((T[..., :3, 3] - gt[..., :3, 3]).norm(dim=-1).max()) < 1e-5


# --------------------------------------------------------------------------------------------- gradients


def test_every_trainable_parameter_gets_a_gradient():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    cfg.loss = LossConfig(render_weight=1.0, render_rays_per_image=16)
    net = CameraRayTokenNet(cfg).train()
    batch = random_window(np.random.default_rng(5), 2, 3, cfg.image_size, cfg.grid_size)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(2):  # one step first: adaLN-Zero gates start at 0, which blocks the gradient of their branch
        opt.zero_grad()
        out = net(batch["images"], batch["K"])
        losses = compute_losses(out, batch, cfg)
        assert float(losses["render"].detach()) > 0
        losses["total"].backward()
        opt.step()
    dead = [n for n, p in net.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)]
    assert not dead, f"parameters without gradient: {dead}"
    parts = {n.split(".")[0] for n, p in net.named_parameters() if p.requires_grad}
    assert parts == {"encoder", "dit", "ray_branches", "pose_head", "render_head"}


def test_frozen_encoder_gets_no_gradient_and_stays_in_eval():
    cfg = ModelConfig(encoder=EncoderConfig(name=EncoderName.CONVNEXT_TINY, freeze=EncoderFreeze.STAGES_0_1),
                      image_size=64, grid_size=4)
    with torch.device("meta"):
        enc = build_encoder(cfg.validate())
    assert isinstance(enc, ConvNeXtTinyEncoder) and enc.stage == 2
    frozen = {n for n, p in enc.named_parameters() if not p.requires_grad}
    assert frozen and all(n.startswith(("stem.", "stages.0.", "stages.1.")) for n in frozen)
    assert all(p.requires_grad for n, p in enc.named_parameters() if n.startswith("stages.2."))
    enc.train()
    assert not enc.stem.training and not enc.stages[1].training and enc.stages[2].training
    cfg.encoder.freeze, cfg.encoder.proj_dim = EncoderFreeze.ALL, 64
    with torch.device("meta"):
        enc = build_encoder(cfg)
    assert {n for n, p in enc.named_parameters() if p.requires_grad} == {"proj.weight", "proj.bias"}


# --------------------------------------------------------------------------------------------- input checks


@pytest.mark.parametrize(
    "case, match",
    [
        ("size", r"images must be \(B, N, 3, 16, 16\)"),
        ("n1", "N in \\[2, 8\\]"),
        ("n9", "N in \\[2, 8\\]"),
        ("nan", "images contain NaN"),
        ("no_k", "K .* required"),
        ("k_shape", "K must be"),
        ("uint8", "images must be a float tensor"),
        ("range", "images must be in \\[0, 1\\]"),
        ("k_nan", "K contains NaN"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(case, match):
    cfg = tiny_cfg()
    net = CameraRayTokenNet(cfg)
    batch = random_window(np.random.default_rng(6), 1, 3, 16, 4)
    images, K = batch["images"], batch["K"]
    if case == "size":
        images = torch.rand(1, 3, 3, 32, 32)
    elif case == "n1":
        images, K = images[:, :1], K[:, :1]
    elif case == "n9":
        images, K = torch.rand(1, 9, 3, 16, 16), K[:, :1].expand(1, 9, 3, 3)
    elif case == "nan":
        images = images.clone()
        images[0, 1, 2, 3, 4] = float("nan")
    elif case == "no_k":
        K = None
    elif case == "k_shape":
        K = K[0]
    elif case == "uint8":
        images = (images * 255).to(torch.uint8)
    elif case == "range":
        images = images * 255
    elif case == "k_nan":
        K = K.clone()
        K[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=match):
        net(images, K)


# --------------------------------------------------------------------------------------------- DiT and heads


def test_sinusoid_encoding_matches_the_raydiffusion_table():
    d = 12
    table = sinusoid_encoding(torch.arange(10), d, IMAGE_INDEX_BASE).numpy()
    pos, j = np.arange(10)[:, None], np.arange(d)[None]
    angle = pos / np.power(IMAGE_INDEX_BASE, 2 * (j // 2) / d)
    expect = np.where(j % 2 == 0, np.sin(angle), np.cos(angle))
    np.testing.assert_allclose(table, expect, atol=1e-6)


def test_dit_takes_windows_longer_than_max_images():
    torch.manual_seed(0)
    dit = RayDiT(DiTConfig(depth=1, hidden=16, heads=2), feature_dim=8, grid_size=2).eval()
    dit.requires_grad_(False)
    feats = torch.randn(1, 12, 4, 8)
    out = dit(feats)
    assert out.shape == (1, 12, 4, 16)
    # Tokens attend across the whole window: changing image 11 changes the features of image 0 …
    for block in dit.blocks:  # (adaLN-Zero starts as the identity; open the gates)
        torch.nn.init.normal_(block.adaLN_modulation[-1].bias, std=1.0)
    a = dit(feats)
    feats2 = feats.clone()
    feats2[0, 11] += 1.0
    b = dit(feats2)
    assert float((a[0, 0] - b[0, 0]).abs().max()) > 1e-4
    # … and the image index matters: swapping two identical-content images does not give identical tokens.
    same = feats[:, :1].expand(1, 12, 4, 8)
    c = dit(same)
    assert float((c[0, 0] - c[0, 1]).abs().max()) > 1e-3


def test_quaternion_head_conversion_and_fourier_embedding():
    q = torch.nn.functional.normalize(torch.randn(50, 4, dtype=torch.float64), dim=-1)
    R = rotmat_from_unit_quat_wxyz(q)
    torch.testing.assert_close(quat_wxyz_from_rotmat(R), torch.where(q[:, :1] < 0, -q, q))
    x = torch.tensor([[0.25, -0.5, 0.0, 1.0, 2.0, -1.0]])
    e = fourier_embedding(x, 3)
    assert e.shape == (1, 6 * 7)
    torch.testing.assert_close(e[0, 6 + 3 * 0 + 1], torch.sin(torch.tensor(2 * math.pi * 0.25)))  # x₀, octave 1
    torch.testing.assert_close(e[0, 6 + 18 + 3 * 1 + 2], torch.cos(torch.tensor(4 * math.pi * -0.5)))  # x₁, oct. 2


def test_pooling_modes_and_tanh_switch_build():
    for pooling in PoolingMode:
        for tanh in (False, True):
            cfg = tiny_cfg(render_head=False)
            cfg.pose.pooling, cfg.pose.tanh = pooling, tanh
            net = CameraRayTokenNet(cfg).eval()
            batch = random_window(np.random.default_rng(7), 1, 2, 16, 4)
            out = net(batch["images"], batch["K"])
            torch.testing.assert_close(out.quat_wxyz.norm(dim=-1), torch.ones(1, 2))
            assert (net.pose_head.rotation.pool_logits is None) == (pooling is PoolingMode.MEAN)


# --------------------------------------------------------------------------------------------- losses


def test_losses_follow_the_paper_definitions():
    rng = np.random.default_rng(8)
    batch = random_window(rng, 2, 3, 16, 4)
    pred = batch["rays"] + 0.1  # every component off by 0.1 → 6 · 0.01 per ray
    assert float(ray_loss(pred, batch["rays"])) == pytest.approx(0.06, rel=1e-5)
    T = batch["T_world_from_cam"]
    q = quat_wxyz_from_rotmat(T[..., :3, :3]).float()
    t = T[..., :3, 3].float()
    geo, rot, trans = geo_loss(-q, t + 0.5, T)  # −q is the same rotation; 0.5 off per component (SmoothL1 β=1)
    assert float(rot) == pytest.approx(0.0, abs=1e-7)
    assert float(trans) == pytest.approx(3 * 0.5 * 0.5**2, rel=1e-5) and float(geo) == pytest.approx(float(trans))
    _, _, trans_l1 = geo_loss(q, t + 3.0, T)  # beyond β: linear, |x| − β/2 per component
    assert float(trans_l1) == pytest.approx(3 * 2.5, rel=1e-5)
    uv = torch.tensor([[[[0.0, 0.0], [15.0, 2.0]]] * 3] * 2)  # (2, 3, 2, 2)
    gt = gather_pixels(batch["images"], uv)
    torch.testing.assert_close(gt[1, 2, 1], batch["images"][1, 2, :, 2, 15])
    assert float(psnr(gt + 0.1, gt)) == pytest.approx(20.0, rel=1e-4)


def test_compute_losses_weights_and_render_term():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    cfg.loss = LossConfig(ray_weight=2.0, geo_weight=0.5, render_weight=3.0, render_rays_per_image=8)
    net = CameraRayTokenNet(cfg).train()
    batch = random_window(np.random.default_rng(9), 1, 2, 16, 4)
    out = net(batch["images"], batch["K"])
    L = compute_losses(out, batch, cfg)
    assert out.render_rgb.shape == (1, 2, 8, 3)
    expect = 2.0 * L["ray"] + 0.5 * L["geo"] + 3.0 * L["render"]
    torch.testing.assert_close(L["total"], expect)
    gt = gather_pixels(batch["images"], out.render_uv)
    torch.testing.assert_close(L["render"], ((out.render_rgb - gt) ** 2).sum(-1).mean())
    assert math.isfinite(float(L["psnr"]))
    net.eval()  # no rendering at evaluation unless asked
    assert net(batch["images"], batch["K"]).render_rgb is None


# --------------------------------------------------------------------------------------------- render


def test_render_matches_the_training_queries_and_fits_a_vga_image():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    net = CameraRayTokenNet(cfg).eval()
    batch = random_window(np.random.default_rng(10), 1, 2, 16, 4)
    with torch.no_grad():
        out = net(batch["images"], batch["K"], render_rays=6)
    K1, T1 = batch["K"][0, 1], out.T_world_from_cam[0, 1]
    img = net.render(out, K1, T1, 16, 16, chunk=5)
    assert img.shape == (16, 16, 3)
    u, v = out.render_uv[0, 1].long().unbind(-1)
    torch.testing.assert_close(img[v, u], out.render_rgb[0, 1], atol=1e-5, rtol=0)
    torch.testing.assert_close(net.render(out, K1, T1, 16, 16, chunk=10_000), img, atol=1e-6, rtol=0)
    K_vga = torch.tensor([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    vga = net.render(out, K_vga, T1, 480, 640)
    assert vga.shape == (480, 640, 3) and float(vga.min()) >= 0 and float(vga.max()) <= 1
    assert float(vga.std()) > 0  # varies with the query ray
    with pytest.raises(ValueError, match="K_query"):
        net.render(out, K_vga[None], T1, 480, 640)


# --------------------------------------------------------------------------------------------- encoders


def _official_dinov2_keys() -> set[str]:
    keys = {"cls_token", "pos_embed", "mask_token", "patch_embed.proj.weight", "patch_embed.proj.bias",
            "norm.weight", "norm.bias"}
    per_block = ["norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight",
                 "attn.proj.bias", "ls1.gamma", "norm2.weight", "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias",
                 "mlp.fc2.weight", "mlp.fc2.bias", "ls2.gamma"]
    return keys | {f"blocks.{i}.{k}" for i in range(12) for k in per_block}


def test_dinov2_has_the_official_key_layout():
    with torch.device("meta"):
        enc = Dinov2ViTS14Encoder(grid_size=16)
    state = enc.state_dict()
    assert set(state) == _official_dinov2_keys()
    assert state["pos_embed"].shape == (1, 1 + 37 * 37, 384) and state["mask_token"].shape == (1, 384)
    assert state["patch_embed.proj.weight"].shape == (384, 3, 14, 14)
    assert state["blocks.0.attn.qkv.weight"].shape == (1152, 384) and state["blocks.0.ls1.gamma"].shape == (384,)
    assert sum(v.numel() for v in state.values()) == 22_056_576
    with torch.device("meta"):
        assert enc.interpolate_pos_encoding(16, 16).shape == (1, 257, 384)
        assert enc(torch.zeros(2, 3, 224, 224)).shape == (2, 384, 16, 16)


@pytest.fixture(scope="module")
def dinov2_source(tmp_path_factory):
    torch.manual_seed(11)
    src = Dinov2ViTS14Encoder(grid_size=2).eval()
    with torch.no_grad():  # random LayerScale values so that every block contributes
        for blk in src.blocks:
            blk.ls1.gamma.uniform_(0.5, 1.5)
            blk.ls2.gamma.uniform_(0.5, 1.5)
    folder = tmp_path_factory.mktemp("dinov2")
    path = folder / "dinov2_vits14_pretrain.pth"
    torch.save(src.state_dict(), path)
    images = torch.rand(2, 3, 28, 28, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = src(images)
    return src, path, images, ref


def _dinov2_cfg(path) -> ModelConfig:
    return ModelConfig(encoder=EncoderConfig(name=EncoderName.DINOV2_VITS14, weights=str(path),
                                             freeze=EncoderFreeze.ALL), image_size=28, grid_size=2).validate()


def test_dinov2_loads_a_hub_state_dict(dinov2_source):
    _, path, images, ref = dinov2_source
    enc = build_encoder(_dinov2_cfg(path)).eval()
    with torch.no_grad():
        out = enc(images)
    assert out.shape == (2, 384, 2, 2)
    assert torch.equal(out, ref)
    assert not any(p.requires_grad for p in enc.parameters())
    # The features are the normalised patch tokens: per-token LayerNorm output with the norm's affine terms.
    tokens = out.flatten(2).transpose(1, 2)
    w, b = enc.norm.weight, enc.norm.bias
    standard = (tokens - b) / w
    torch.testing.assert_close(standard.mean(-1), torch.zeros(2, 4), atol=1e-4, rtol=0)


def test_dinov2_loads_timm_and_wrapped_layouts(dinov2_source, tmp_path):
    src, _, images, ref = dinov2_source
    state = src.state_dict()
    timm_state = {k: v for k, v in state.items() if k != "mask_token"}  # timm omits the mask token
    path = tmp_path / "vit_small_patch14_dinov2.pth"
    torch.save({"state_dict": {f"module.{k}": v for k, v in timm_state.items()}}, path)
    with torch.no_grad():
        assert torch.equal(build_encoder(_dinov2_cfg(path)).eval()(images), ref)
    # Training checkpoints chunk the blocks: blocks.{chunk}.{i}.…
    chunked = {(f"blocks.0.{k[len('blocks.'):]}" if k.startswith("blocks.") else k): v for k, v in state.items()}
    path2 = tmp_path / "chunked.pth"
    torch.save(chunked, path2)
    with torch.no_grad():
        assert torch.equal(build_encoder(_dinov2_cfg(path2)).eval()(images), ref)


def test_dinov2_position_table_of_another_resolution(dinov2_source, tmp_path):
    src, _, images, _ = dinov2_source
    state = dict(src.state_dict())
    state["pos_embed"] = torch.randn(1, 1 + 16 * 16, 384)
    path = tmp_path / "pos16.pth"
    torch.save(state, path)
    enc = build_encoder(_dinov2_cfg(path)).eval()
    assert enc.pos_embed.shape == (1, 257, 384)
    with torch.no_grad():
        assert enc(images).shape == (2, 384, 2, 2)
        # A grid equal to the table's own size uses it as is.
        assert torch.equal(enc.interpolate_pos_encoding(16, 16), enc.pos_embed)


def test_dinov2_mismatched_file_is_a_checkpoint_error(dinov2_source, tmp_path):
    src, _, _, _ = dinov2_source
    state = dict(src.state_dict())
    del state["blocks.3.attn.qkv.weight"]
    state["blocks.12.attn.qkv.weight"] = torch.zeros(1)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=r"bad\.pth.*1 missing keys \(blocks\.3\.attn\.qkv\.weight\).*"
                                              r"1 unexpected keys \(blocks\.12\.attn\.qkv\.weight\)"):
        build_encoder(_dinov2_cfg(path))
    state = dict(src.state_dict())
    state["norm.weight"] = torch.ones(100)
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="shape mismatch norm.weight"):
        build_encoder(_dinov2_cfg(path))
    path.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="not a readable torch weights file"):
        build_encoder(_dinov2_cfg(path))
    with pytest.raises(CheckpointError, match="not found"):
        build_encoder(_dinov2_cfg(tmp_path / "missing.pth"))
    st = tmp_path / "w.safetensors"
    st.write_bytes(b"\0" * 16)
    try:
        import safetensors  # noqa: F401
    except ImportError:
        with pytest.raises(CheckpointError, match="safetensors"):
            build_encoder(_dinov2_cfg(st))


def _convnext_to_torchvision(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    part = {"conv_dw": "block.0", "norm": "block.2", "mlp.fc1": "block.3", "mlp.fc2": "block.5"}
    for k, v in state.items():
        if k.startswith("stem."):
            out["features.0." + k[len("stem."):]] = v
            continue
        s, rest = int(k.split(".")[1]), k.split(".", 2)[2]
        if rest.startswith("downsample."):
            out[f"features.{2 * s}.{rest[len('downsample.'):]}"] = v
            continue
        j, name = rest.split(".", 2)[1], rest.split(".", 2)[2]
        if name == "gamma":
            out[f"features.{2 * s + 1}.{j}.layer_scale"] = v.reshape(-1, 1, 1)
            continue
        mod, leaf = name.rsplit(".", 1)
        out[f"features.{2 * s + 1}.{j}.{part[mod]}.{leaf}"] = v
    out["classifier.2.weight"] = torch.zeros(1000, 768)  # the classifier and later stages are dropped
    out["features.7.0.block.0.weight"] = torch.zeros(768, 1, 7, 7)
    return out


def _convnext_to_facebook(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    part = {"conv_dw": "dwconv", "norm": "norm", "mlp.fc1": "pwconv1", "mlp.fc2": "pwconv2", "gamma": "gamma"}
    for k, v in state.items():
        if k.startswith("stem."):
            out["downsample_layers.0." + k[len("stem."):]] = v
            continue
        s, rest = int(k.split(".")[1]), k.split(".", 2)[2]
        if rest.startswith("downsample."):
            out[f"downsample_layers.{s}.{rest[len('downsample.'):]}"] = v
            continue
        j, name = rest.split(".", 2)[1], rest.split(".", 2)[2]
        mod, leaf = (name, "") if name == "gamma" else name.rsplit(".", 1)
        out[f"stages.{s}.{j}.{part[mod]}" + (f".{leaf}" if leaf else "")] = v
    out["head.weight"] = torch.zeros(1000, 768)
    out["norm.weight"] = torch.zeros(768)
    return out


@pytest.mark.parametrize("layout", ["timm", "torchvision", "facebook"])
def test_convnext_loads_each_public_layout(layout, tmp_path):
    torch.manual_seed(12)
    cfg = ModelConfig(encoder=EncoderConfig(name=EncoderName.CONVNEXT_TINY), image_size=64, grid_size=4).validate()
    src = build_encoder(cfg).eval()
    with torch.no_grad():
        for n, p in src.named_parameters():
            if n.endswith("gamma"):
                p.uniform_(0.5, 1.5)  # make every block count
    state = src.state_dict()
    if layout == "torchvision":
        state = _convnext_to_torchvision(state)
    elif layout == "facebook":
        state = _convnext_to_facebook(state)
    else:
        state = dict(state, **{"head.fc.weight": torch.zeros(1000, 768)})
    path = tmp_path / f"convnext_{layout}.pth"
    torch.save(state, path)
    cfg.encoder.weights = str(path)
    dst = build_encoder(cfg).eval()
    images = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref, out = src(images), dst(images)
    assert out.shape == (2, 384, 4, 4)
    assert torch.equal(out, ref)


def test_convnext_stage_selection():
    for size, grid, stage, dim in [(224, 14, 2, 384), (448, 14, 3, 768), (256, 16, 2, 384), (448, 28, 2, 384)]:
        cfg = ModelConfig(encoder=EncoderConfig(name=EncoderName.CONVNEXT_TINY), image_size=size, grid_size=grid)
        with torch.device("meta"):
            enc = build_encoder(cfg.validate())
            assert enc.stage == stage and len(enc.stages) == stage + 1
            assert enc(torch.zeros(1, 3, size, size)).shape == (1, dim, grid, grid)
    cfg = ModelConfig(encoder=EncoderConfig(name=EncoderName.CONVNEXT_TINY, convnext_stage=3, proj_dim=256),
                      image_size=448, grid_size=14)
    with torch.device("meta"):
        assert build_encoder(cfg.validate())(torch.zeros(1, 3, 448, 448)).shape == (1, 256, 14, 14)
    with pytest.raises(ConfigError, match="convnext_stage 2"):
        ModelConfig(encoder=EncoderConfig(name=EncoderName.CONVNEXT_TINY, convnext_stage=2),
                    image_size=448, grid_size=14).validate()


def test_encoders_normalise_their_inputs(dinov2_source):
    """DINOv2 (RayDiffusion) and the small CNN take mean/std 0.5; ConvNeXt the ImageNet statistics."""
    torch.manual_seed(13)
    conv_cfg = ModelConfig(encoder=EncoderConfig(name=EncoderName.CONVNEXT_TINY), image_size=64, grid_size=4)
    encoders = [
        (dinov2_source[0], [0.5] * 3, [0.5] * 3, 28),
        (build_encoder(conv_cfg.validate()), [0.485, 0.456, 0.406], [0.229, 0.224, 0.225], 64),
        (build_encoder(get_preset("small_cnn")), [0.5] * 3, [0.5] * 3, 128),
    ]
    for enc, mean, std, size in encoders:
        enc.eval()
        x = torch.rand(1, 3, size, size, generator=torch.Generator().manual_seed(2))
        m, s = torch.tensor(mean).view(1, 3, 1, 1), torch.tensor(std).view(1, 3, 1, 1)
        with torch.no_grad():
            torch.testing.assert_close(enc(x), enc.features((x - m) / s), atol=1e-5, rtol=1e-5)
        # Statistics are not weights: the state dicts keep the public layouts.
        assert not any(k.startswith("pixel_") for k in enc.state_dict())


def test_patch_embed_encoder_keeps_each_patch_content():
    cfg = get_preset("small_cnn")
    cfg.encoder = EncoderConfig(name=EncoderName.PATCH_EMBED, cnn_widths=(64,))
    cfg.validate()
    enc = build_encoder(cfg)
    torch.manual_seed(0)
    x = torch.rand(2, 3, cfg.image_size, cfg.image_size)
    with torch.no_grad():
        f = enc(x)
    assert f.shape == (2, 64, cfg.grid_size, cfg.grid_size)
    # Changing the pixels of one patch changes that patch's feature and no other.
    y = x.clone()
    p = cfg.image_size // cfg.grid_size
    y[:, :, :p, :p] = torch.rand(2, 3, p, p)
    with torch.no_grad():
        d = (enc(y) - f).abs().sum(1)  # (2, G, G)
    assert bool((d[:, 0, 0] > 1e-3).all()) and float(d.flatten(1)[:, 1:].max()) < 1e-5


def test_a_geometric_pose_head_starts_at_the_classical_conversion_and_trains():
    torch.manual_seed(0)
    cfg = get_preset("small")
    assert cfg.pose.geometric
    cfg.pose.geometry = PoseGeometry.RAYS  # the match geometry's start: tests/test_matching.py
    net = CameraRayTokenNet(cfg).eval()
    batch = random_window(np.random.default_rng(5), 2, 5, cfg.image_size, cfg.grid_size)
    pred = net.predict(batch["images"], batch["K"])
    R_head, R_cl = pred.T_world_from_cam_head[..., :3, :3], pred.T_world_from_cam_classical[..., :3, :3]
    assert float(geodesic_angle_deg(R_head, R_cl).max()) < 1e-3
    torch.testing.assert_close(pred.T_world_from_cam_head[..., :3, 3], pred.T_world_from_cam_classical[..., :3, 3],
                               atol=1e-5, rtol=0)
    # Its regressors still learn (the residual), from the first step.
    net.train()
    out = net(batch["images"], batch["K"])
    compute_losses(out, batch, cfg)["geo"].backward()
    last = net.pose_head.rotation.camera_mlp[-1].weight
    assert last.grad is not None and float(last.grad.abs().sum()) > 0
