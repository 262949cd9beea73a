"""``vo export``: an inference checkpoint keeps the model and drops the optimiser state."""

from __future__ import annotations

import torch

from models.checkpoint import load_checkpoint, load_model, save_checkpoint
from models.config import get_preset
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
