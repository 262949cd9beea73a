"""Checkpoints: exact round trips, atomic writes, and clear errors for damaged or incompatible files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import models.checkpoint as ckpt
from models.checkpoint import FORMAT_VERSION, load_checkpoint, load_model, save_checkpoint
from models.config import (
    DiTConfig,
    EncoderConfig,
    ModelConfig,
    Normalization,
    PoseHeadConfig,
    RenderHeadConfig,
    get_preset,
)
from models.losses import compute_losses
from models.network import CameraRayTokenNet
from vo.errors import CheckpointError, OutputError
from vo.geometry import se3_from_Rt, so3_exp
from vo.normalize import normalize_sequence
from vo.rays import patch_centres_px, rays_from_cameras

torch.set_num_threads(1)


def _cfg() -> ModelConfig:
    return ModelConfig(
        encoder=EncoderConfig(cnn_widths=(8, 16), cnn_convs_per_stage=1),
        dit=DiTConfig(depth=1, hidden=32, heads=4, branch_layers=1),
        pose=PoseHeadConfig(hidden=32),
        render=RenderHeadConfig(hidden=32, heads=4, layers=1),
        image_size=16, grid_size=4, normalization=Normalization.SEQUENCE, preset="tiny",
    ).validate()


def _batch(seed: int = 0, B: int = 2, N: int = 3):
    rng = np.random.default_rng(seed)
    T = torch.tensor(np.stack([normalize_sequence(se3_from_Rt(so3_exp(rng.normal(size=(N, 3)) * 0.3),
                                                              rng.normal(size=(N, 3))))[0] for _ in range(B)]))
    K = torch.tensor([[14.0, 0.0, 7.5], [0.0, 14.0, 7.5], [0.0, 0.0, 1.0]]).expand(B, N, 3, 3).clone()
    rays = rays_from_cameras(K.double(), T, patch_centres_px(4, 16, 16)).float()
    images = torch.tensor(rng.random((B, N, 3, 16, 16)), dtype=torch.float32)
    return {"images": images, "K": K, "T_world_from_cam": T, "rays": rays}


@pytest.fixture
def trained(tmp_path):
    """A model and optimiser after two training steps, saved to a checkpoint."""
    torch.manual_seed(0)
    cfg = _cfg()
    net = CameraRayTokenNet(cfg).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    batch = _batch()
    for _ in range(2):
        opt.zero_grad()
        compute_losses(net(batch["images"], batch["K"]), batch, cfg)["total"].backward()
        opt.step()
    net.eval()
    path = tmp_path / "model.pt"
    save_checkpoint(path, net, opt, step=2, data_description={"windows": "synthetic", "seed": 0},
                    extra={"note": "test"})
    return net, opt, path, batch


def test_round_trip_gives_identical_outputs(trained):
    net, opt, path, batch = trained
    model, meta = load_model(path)
    assert not model.training
    assert model.cfg == net.cfg
    assert meta["step"] == 2 and meta["preset"] == "tiny" and meta["format_version"] == FORMAT_VERSION
    assert meta["data_description"] == {"windows": "synthetic", "seed": 0} and meta["extra"] == {"note": "test"}
    with torch.no_grad():
        a, b = net(batch["images"], batch["K"]), model(batch["images"], batch["K"])
    assert torch.equal(a.rays, b.rays) and torch.equal(a.T_world_from_cam, b.T_world_from_cam)
    # The optimiser resumes exactly.
    opt2 = torch.optim.Adam(model.parameters(), lr=1e-3)
    opt2.load_state_dict(meta["optimizer"])
    s1, s2 = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert s1.keys() == s2.keys() and all(torch.equal(s1[k]["exp_avg"], s2[k]["exp_avg"]) for k in s1)


def test_atomic_write_leaves_no_temporary_files(trained, tmp_path, monkeypatch):
    net, _, path, _ = trained
    before = path.read_bytes()
    save_checkpoint(path, net, step=3)  # overwrite in place
    assert load_checkpoint(path)["step"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]
    save_checkpoint(path, net, step=4)
    good = path.read_bytes()
    assert good != before
    # Values that would not load back with weights_only are refused before anything is written.
    with pytest.raises(ValueError, match=r"extra\['fn'\]"):
        save_checkpoint(path, net, step=5, extra={"fn": lambda: None})
    # An I/O failure half-way (the disk fills at fsync) keeps the previous file and removes the temporary one.
    def failing_fsync(fd):
        raise OSError(28, "No space left on device")

    import vo.atomic

    monkeypatch.setattr(vo.atomic.os, "fsync", failing_fsync)
    with pytest.raises(OutputError, match="No space left"):
        save_checkpoint(path, net, step=6)
    monkeypatch.undo()
    assert path.read_bytes() == good and load_checkpoint(path)["step"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]


def test_truncated_or_garbage_file_is_a_checkpoint_error(trained, tmp_path):
    _, _, path, _ = trained
    data = path.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"cut\.pt: corrupt or truncated"):
        load_model(cut)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match=r"junk\.pt"):
        load_checkpoint(junk)
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "nope.pt")
    torch.save({"weights": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a model checkpoint"):
        load_model(tmp_path / "other.pt")


def test_incompatible_version_is_a_checkpoint_error(trained, tmp_path):
    _, _, path, _ = trained
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = FORMAT_VERSION + 1
    newer = tmp_path / "newer.pt"
    torch.save(payload, newer)
    with pytest.raises(CheckpointError, match=f"format version {FORMAT_VERSION + 1} is newer"):
        load_model(newer)
    payload["format_version"] = "one"
    torch.save(payload, newer)
    with pytest.raises(CheckpointError, match="invalid format version"):
        load_model(newer)


def test_weights_that_do_not_match_the_config(trained, tmp_path):
    _, _, path, _ = trained
    payload = torch.load(path, weights_only=True)
    wider = dict(payload, config={**payload["config"], "dit": {**payload["config"]["dit"], "hidden": 48}})
    torch.save(wider, tmp_path / "wider.pt")
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_model(tmp_path / "wider.pt")
    fewer = dict(payload, model={k: v for k, v in payload["model"].items() if not k.startswith("pose_head.")})
    torch.save(fewer, tmp_path / "fewer.pt")
    with pytest.raises(CheckpointError, match=r"missing keys \(pose_head\."):
        load_model(tmp_path / "fewer.pt")
    bad_cfg = dict(payload, config={**payload["config"], "grid_size": 5})
    torch.save(bad_cfg, tmp_path / "badcfg.pt")
    with pytest.raises(CheckpointError, match="invalid stored config"):
        load_model(tmp_path / "badcfg.pt")


def test_old_keys_are_migrated_in_one_place(trained, tmp_path, monkeypatch):
    net, _, path, batch = trained
    payload = torch.load(path, weights_only=True)
    payload["model"] = {k.replace("ray_branches.", "branches.", 1): v for k, v in payload["model"].items()}
    old = tmp_path / "old.pt"
    torch.save(payload, old)
    with pytest.raises(CheckpointError, match="missing keys"):
        load_model(old)
    monkeypatch.setattr(ckpt, "KEY_RENAMES", [("branches.", "ray_branches.")])
    model, _ = load_model(old)
    with torch.no_grad():
        assert torch.equal(model(batch["images"], batch["K"]).rays, net(batch["images"], batch["K"]).rays)


def test_unwritable_destination_is_an_output_error(trained, tmp_path):
    net, _, _, _ = trained
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="cannot write checkpoint"):
        save_checkpoint(blocker / "model.pt", net)


def test_model_info_command_reads_a_checkpoint(trained, capsys):
    import json

    from pipelines.cli import main

    net, _, path, _ = trained
    assert main(["model-info", "--checkpoint", str(path), "--json", "--images", "2", "3"]) == 0
    info = json.loads(capsys.readouterr().out)
    counts = net.parameter_counts()
    assert info["parameters"]["all"] == counts["all"] and info["parameters"]["dit"] == counts["dit"]
    assert set(info["flops_per_window"]) == {"2", "3"} and 0 < info["flops_per_window"]["2"] < info["flops_per_window"]["3"]
    assert main(["model-info", "--preset", "small"]) == 0
    table = capsys.readouterr().out
    with torch.device("meta"):
        small = CameraRayTokenNet(get_preset("small")).parameter_counts()["all"]["total"]
    assert f"{small:,}" in table and "dit" in table
    assert main(["model-info", "--checkpoint", str(path.parent / "missing.pt")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
