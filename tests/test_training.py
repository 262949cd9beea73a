"""`vo train`: a few steps, a resume in a fresh process that continues bit-identically, a stop by SIGTERM with a
checkpoint, the metrics file and recording, and clear errors."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from models.config import PoseBlock
from models.training import TrainOptions, build_model_config, train
from pipelines.cli import main as vo
from vo.errors import CheckpointError, ConfigError

REPO = Path(__file__).resolve().parents[1]
TINY = {"image_size": 32, "grid_size": 4, "encoder": {"cnn_widths": [8, 16, 32]},
        "dit": {"depth": 1, "hidden": 32, "heads": 2}, "pose": {"hidden": 32},
        "render": {"hidden": 32, "heads": 2, "layers": 1}}
LOSS_COLUMNS = ("total", "ray", "geo", "geo_rot", "geo_trans", "render", "psnr")

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.json"
    path.write_text(json.dumps(TINY))
    return path


def _args(out: Path, steps: int, cfg: Path, *extra: str) -> list[str]:
    return ["train", "--out", str(out), "--steps", str(steps), "--model-config", str(cfg), "--batch-size", "2",
            "--ckpt-every", "2", "--no-progress", *extra]


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory, tiny_config) -> Path:
    """Six uninterrupted steps, with the render loss on: its pixel samples draw from the torch generator."""
    out = tmp_path_factory.mktemp("ref")
    assert vo(_args(out, 6, tiny_config, "--render-weight", "0.5")) == 0
    return out


def test_resume_in_a_new_process_is_bit_identical(tmp_path, tiny_config, reference_run):
    ref = _rows(reference_run)
    assert [int(r["step"]) for r in ref] == list(range(1, 7))
    assert all(float(r["total"]) > 0 for r in ref) and len({r["total"] for r in ref}) == 6
    assert {int(r["num_frames"]) for r in ref} <= set(range(2, 9))
    assert all(float(r["psnr"]) > 0 for r in ref)
    out = tmp_path / "run"
    assert vo(_args(out, 3, tiny_config, "--render-weight", "0.5")) == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "pipelines.cli", *_args(out, 6, tiny_config, "--resume")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = _rows(out)
    assert [int(r["step"]) for r in got] == list(range(1, 7))
    for a, b in zip(ref, got, strict=True):
        assert [a[k] for k in LOSS_COLUMNS] == [b[k] for k in LOSS_COLUMNS], (a["step"], a, b)
    from models.checkpoint import load_checkpoint

    ck_ref, ck_got = load_checkpoint(reference_run / "checkpoint.pt"), load_checkpoint(out / "checkpoint.pt")
    assert ck_got["step"] == 6
    for k, v in ck_ref["model"].items():
        assert torch.equal(v, ck_got["model"][k]), k


def test_sigterm_saves_a_checkpoint_and_the_run_continues(tmp_path, tiny_config, reference_run):
    out = tmp_path / "run"
    opts = TrainOptions(out_dir=out, steps=6, model_overrides=TINY, batch_size=2, ckpt_every=100,
                        render_weight=0.5)

    def stop_at_2(info):
        if info.step == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    result = train(opts, on_step=stop_at_2)
    assert result.interrupted == signal.SIGTERM and result.step == 2
    from models.checkpoint import load_checkpoint

    assert load_checkpoint(out / "checkpoint.pt")["step"] == 2
    assert [r["step"] for r in _rows(out)] == ["1", "2"]
    # The handler is removed again afterwards.
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    # Continue to step 4: the rows match the uninterrupted run's.
    result = train(TrainOptions(out_dir=out, steps=4, resume=True, ckpt_every=100))
    assert result.step == 4 and result.resumed_from == 2 and result.interrupted is None
    ref = _rows(reference_run)[:4]
    assert [[r[k] for k in LOSS_COLUMNS] for r in _rows(out)] == [[r[k] for k in LOSS_COLUMNS] for r in ref]


def test_metrics_recording_and_options(tmp_path, tiny_config):
    out = tmp_path / "run"
    rec = tmp_path / "train.rrd"
    args = _args(out, 2, tiny_config, "--record", str(rec), "--clip-grad", "0.5", "--lr", "3e-4", "--no-tanh",
                 "--pose-block", "2", "--seed", "7", "--data", "synthetic", "--object-ratio", "1.0")
    assert vo(args) == 0
    rows = _rows(out)
    assert len(rows) == 2 and float(rows[0]["lr"]) == pytest.approx(3e-4)
    assert 0.0 <= float(rows[0]["rot_err_head_deg"]) <= 180.0 and float(rows[1]["samples_per_s"]) > 0
    assert rows[0]["psnr"] == "" and float(rows[0]["render"]) == 0.0  # the render loss is off here
    from models.checkpoint import load_checkpoint

    ck = load_checkpoint(out / "checkpoint.pt")
    assert ck["config"]["pose"]["block"] == "block2" and ck["config"]["pose"]["tanh"] is False
    assert ck["extra"]["train"]["seed"] == 7 and ck["extra"]["train"]["clip_grad"] == 0.5
    assert ck["data_description"]["data"] == ["synthetic"]
    from rerun.chunk import RrdReader

    assert any("loss/total" in str(c.entity_path) for c in RrdReader(rec).stream())


def test_model_switches():
    cfg = build_model_config("small", TINY, pose_head=False)
    assert cfg.pose_head is False and cfg.render_head is False and cfg.image_size == 32
    cfg = build_model_config("small", None, pose_block=2, tanh=False, render_weight=0.5)
    assert cfg.pose.block is PoseBlock.BLOCK2 and not cfg.pose.tanh and cfg.loss.render_weight == 0.5
    with pytest.raises(ConfigError):
        build_model_config("small", {"image_size": 30})
    with pytest.raises(ConfigError, match="unknown model preset"):
        build_model_config("huge")


def test_no_pose_head_trains_rays_only(tmp_path):
    result = train(TrainOptions(out_dir=tmp_path, steps=1, model_overrides=TINY, pose_head=False, batch_size=1))
    assert result.model.pose_head is None
    row = _rows(tmp_path)[0]
    assert float(row["geo"]) == 0.0 and row["rot_err_head_deg"] == "" and float(row["ray"]) > 0


def test_errors_name_the_problem(tmp_path, tiny_config, reference_run, capsys):
    assert vo(_args(tmp_path / "none", 2, tiny_config, "--resume")) == 2
    assert "checkpoint.pt: checkpoint not found" in capsys.readouterr().err
    assert vo(_args(reference_run, 8, tiny_config)) == 2  # a run folder with a checkpoint, without --resume
    assert "pass --resume" in capsys.readouterr().err
    assert vo(_args(tmp_path / "x", 2, tiny_config, "--data", "imagenet:/x")) == 2
    assert "unknown data source" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("[1, 2]")
    assert vo(_args(tmp_path / "y", 2, tmp_path / "bad.json")) == 2
    assert "bad.json: the model config must be a mapping" in capsys.readouterr().err
    # A checkpoint whose weights don't match its config.
    from models.checkpoint import load_checkpoint

    ck = load_checkpoint(reference_run / "checkpoint.pt")
    ck["config"]["dit"]["hidden"] = 64
    ck["config"]["dit"]["heads"] = 4
    bad = tmp_path / "mismatch"
    bad.mkdir()
    torch.save(ck, bad / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="do not match the stored config"):
        train(TrainOptions(out_dir=bad, steps=8, resume=True))
