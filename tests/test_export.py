"""``vo export``: an inference checkpoint keeps the model and drops the optimiser state."""

from __future__ import annotations

import torch

from models.checkpoint import load_checkpoint, load_model, save_checkpoint
from models.config import PoseGeometry, get_preset
from models.network import CameraRayTokenNet
from pipelines.cli import main as vo_main


def test_export_drops_optimiser_and_keeps_outputs(tmp_path):
    torch.manual_seed(0)
    cfg = get_preset("small")
    model = CameraRayTokenNet(cfg).eval()
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    images = torch.rand(1, 3, 3, cfg.image_size, cfg.image_size)
    K = torch.tensor([[100.0, 0, 63.5], [0, 100.0, 63.5], [0, 0, 1]]).expand(1, 3, 3, 3).contiguous()
    model(images, K).rays.sum().backward()
    opt.step()
    src = save_checkpoint(tmp_path / "train.pt", model, opt, step=7, data_description={"kind": "synthetic"})
    assert vo_main(["export", str(src), str(tmp_path / "small.pt"), "--note", "vo train ..."]) == 0
    meta = load_checkpoint(tmp_path / "small.pt")
    assert meta["optimizer"] is None and meta["step"] == 7 and meta["extra"]["export_note"] == "vo train ..."
    assert meta["data_description"] == {"kind": "synthetic"}
    assert (tmp_path / "small.pt").stat().st_size < 0.6 * src.stat().st_size
    exported, _ = load_model(tmp_path / "small.pt")
    with torch.no_grad():
        model.eval()
        assert torch.equal(exported(images, K).rays, model(images, K).rays)


def test_export_zero_residual_makes_the_head_output_its_geometric_start(tmp_path):
    torch.manual_seed(0)
    cfg = get_preset("small")
    cfg.pose.geometry = PoseGeometry.RAYS  # the start is then the classical conversion of the same rays
    model = CameraRayTokenNet(cfg.validate()).eval()
    with torch.no_grad():  # a trained residual: the head's last layers away from the identity
        for mlp in (model.pose_head.rotation.camera_mlp, model.pose_head.translation.camera_mlp):
            mlp[-1].weight.normal_(0.0, 0.5)
            mlp[-1].bias.normal_(0.0, 0.5)
    images = torch.rand(1, 3, 3, cfg.image_size, cfg.image_size)
    K = torch.tensor([[200.0, 0, 127.5], [0, 200.0, 127.5], [0, 0, 1]]).expand(1, 3, 3, 3).contiguous()
    src = save_checkpoint(tmp_path / "train.pt", model, None, step=3)

    def head_vs_classical(m) -> tuple[float, float]:
        pred = m.predict(images, K)
        R_head, R_cls = pred.T_world_from_cam_head[0, :, :3, :3], pred.T_world_from_cam_classical[0, :, :3, :3]
        cos = ((torch.einsum("nij,nij->n", R_head, R_cls) - 1) / 2).clamp(-1, 1)
        dt = (pred.T_world_from_cam_head[0, :, :3, 3] - pred.T_world_from_cam_classical[0, :, :3, 3]).norm(dim=-1)
        return float(torch.rad2deg(torch.acos(cos)).max()), float(dt.max())

    rot_before, t_before = head_vs_classical(model)
    assert rot_before > 5.0 and t_before > 0.1  # the residual moves the head off its start
    assert vo_main(["export", str(src), str(tmp_path / "geo.pt"), "--zero-residual"]) == 0
    exported, meta = load_model(tmp_path / "geo.pt")
    assert meta["extra"]["residual_zeroed"] is True
    rot_after, t_after = head_vs_classical(exported)
    assert rot_after < 0.05 and t_after < 1e-4  # float32 head against the float64 conversion
    assert torch.equal(exported.predict(images, K).rays, model.predict(images, K).rays)  # only the head changed


def test_export_zero_residual_refuses_a_head_without_a_geometric_start(tmp_path, capsys):
    cfg = get_preset("small")
    cfg.pose.geometric = False
    src = save_checkpoint(tmp_path / "plain.pt", CameraRayTokenNet(cfg.validate()), None)
    assert vo_main(["export", str(src), str(tmp_path / "geo.pt"), "--zero-residual"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "plain.pt" in err[0] and "geometric" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "geo.pt").exists()
