"""Distributed training on the CPU (gloo): two processes keep identical replicas while drawing different data;
only rank 0 writes; ``vo train`` runs under torchrun."""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from vo.conventions import FLIP_YZ
from vo.geometry import se3_from_Rt

REPO = Path(__file__).resolve().parents[1]
TINY = {"image_size": 32, "grid_size": 4, "encoder": {"cnn_widths": [8, 16, 32]},
        "dit": {"depth": 1, "hidden": 32, "heads": 2}, "pose": {"hidden": 32},
        "render": {"hidden": 32, "heads": 2, "layers": 1}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_nerf_set(folder: Path, n: int = 12, W: int = 40, H: int = 30) -> Path:
    """An object-centric set in the instant-ngp layout (images in memory are cheap: no renderer needed)."""
    rng = np.random.default_rng(0)
    (folder / "images").mkdir(parents=True)
    frames = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([3 * np.cos(a), 3 * np.sin(a), 0.5])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        T_cv = se3_from_Rt(np.stack([x, np.cross(z, x), z], axis=1), c)
        name = f"images/{k:04d}.png"
        cv2.imwrite(str(folder / name), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        frames.append({"file_path": name, "transform_matrix": (T_cv @ FLIP_YZ).tolist()})
    (folder / "transforms.json").write_text(json.dumps({"fl_x": 35.0, "fl_y": 35.0, "w": W, "h": H,
                                                        "frames": frames}))
    return folder


def _worker(rank: int, world: int, port: int, out: str, data: str, results: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from models.training import TrainOptions, train

    first_batch: list[float] = []

    def on_step(info):
        first_batch.append(info.losses["total"])

    result = train(TrainOptions(out_dir=Path(out), steps=3, model_overrides=TINY, data=[f"nerf:{data}"],
                                batch_size=1, ckpt_every=2, device="cpu"), on_step=on_step)
    torch.save({k: v.clone() for k, v in result.model.state_dict().items()}, Path(results) / f"rank{rank}.pt")
    (Path(results) / f"rank{rank}.json").write_text(json.dumps({"digest": result.digest, "losses": first_batch,
                                                                "checkpoint": str(result.checkpoint)}))


def test_two_cpu_processes_keep_identical_replicas(tmp_path):
    data = _write_nerf_set(tmp_path / "set")
    results = tmp_path / "results"
    results.mkdir()
    out = tmp_path / "run"
    mp.spawn(_worker, args=(2, _free_port(), str(out), str(data), str(results)), nprocs=2, join=True)
    r0, r1 = (json.loads((results / f"rank{r}.json").read_text()) for r in (0, 1))
    s0, s1 = (torch.load(results / f"rank{r}.pt") for r in (0, 1))
    assert r0["digest"] == r1["digest"]
    assert s0.keys() == s1.keys() and all(torch.equal(s0[k], s1[k]) for k in s0)
    # Each rank trained on its own stream: its losses differ from the other rank's.
    assert len(r0["losses"]) == len(r1["losses"]) == 3 and r0["losses"] != r1["losses"]
    # Only rank 0 wrote; the checkpoint holds the common weights, which moved away from the initial ones.
    assert r0["checkpoint"].endswith("checkpoint.pt") and r1["checkpoint"] == "None"
    from models.checkpoint import load_checkpoint
    from models.network import CameraRayTokenNet
    from models.training import build_model_config

    ck = load_checkpoint(out / "checkpoint.pt")
    assert ck["step"] == 3 and ck["extra"]["world_size"] == 2 and len(ck["extra"]["rng"]) == 2
    assert all(torch.equal(ck["model"][k], s0[k]) for k in s0)
    torch.manual_seed(0)
    init = CameraRayTokenNet(build_model_config("small", TINY)).state_dict()
    trained = [k for k in init if not k.startswith("encoder.")]  # the pretrained encoder is frozen
    moved = [k for k in trained if init[k].is_floating_point() and not torch.equal(init[k], s0[k])]
    assert len(moved) > len(trained) // 2
    # metrics.csv (rank 0) logs the losses averaged over the ranks.
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [float(r["total"]) for r in rows] == pytest.approx(
        [(a + b) / 2 for a, b in zip(r0["losses"], r1["losses"], strict=True)], rel=1e-6)


def test_vo_train_runs_under_torchrun(tmp_path):
    data = _write_nerf_set(tmp_path / "set")
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "pipelines.cli", "train", "--out", str(out), "--steps", "2",
           "--model-config", str(cfg), "--data", f"nerf:{data}", "--batch-size", "1", "--no-progress",
           "--device", "cpu"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("trained to step 2") == 1  # rank 0 reports
    from models.checkpoint import load_checkpoint

    ck = load_checkpoint(out / "checkpoint.pt")
    assert ck["step"] == 2 and ck["data_description"]["world_size"] == 2
