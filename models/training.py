"""Training of the Camera Ray Token network: one process, or many with torchrun (DistributedDataParallel).

:func:`train` is the library call behind ``vo train``. Adam at a constant learning rate (paper §4.1: 1e-4, no
weight decay), automatic mixed precision on CUDA only (bfloat16 where supported, else float16 with a gradient
scaler; losses and geometry in float32), optional gradient-norm clipping, a checkpoint every ``ckpt_every``
steps, at the end, and on SIGINT / SIGTERM (then the run stops cleanly).

Resuming (``resume=True``) rebuilds the architecture from the checkpoint and restores the optimiser, the
random states of torch (CPU and CUDA), numpy and Python of every rank, and the data stream (which is a pure
function of the batch index, see :mod:`models.data.stream`), so a resumed run continues bit-identically: the
same losses as a run that was never interrupted, on the same hardware, thread count and world size.

Distributed: under torchrun (``WORLD_SIZE`` > 1 in the environment) each process trains on its own
rank-seeded stream with ``batch_size`` windows; gradients are averaged by DDP (backend nccl on GPU, gloo on
CPU). Only rank 0 writes checkpoints, ``metrics.csv`` and the Rerun recording; the logged losses are averaged
over the ranks. At every checkpoint the replicas' parameter digests are compared. Resuming reads the checkpoint
on every rank: multi-node runs need ``out_dir`` on a shared filesystem.

Outputs in ``out_dir``: ``checkpoint.pt`` (:mod:`models.checkpoint`), ``metrics.csv`` (one row per logged
step: losses, learning rate, samples/s, rotation error of the pose head and of the classical conversion in
degrees, PSNR when the render loss is on), and the recording at ``record`` if given.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import logging
import math
import os
import random
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from models.config import XFEAT_STRIDE, ModelConfig, PoseBlock, get_preset
from models.data import DataOptions, DataSpec, SampleSpec, WindowBatches, build_sources, make_loader
from models.data.windows import CropMode
from vo.errors import CheckpointError, ConfigError
from vo.geometry import geodesic_angle_deg

log = logging.getLogger(__name__)

__all__ = [
    "CHECKPOINT_NAME",
    "METRICS_NAME",
    "METRIC_COLUMNS",
    "DistInfo",
    "StepInfo",
    "TrainOptions",
    "TrainResult",
    "build_model_config",
    "init_distributed",
    "parameter_digest",
    "train",
]

CHECKPOINT_NAME = "checkpoint.pt"
METRICS_NAME = "metrics.csv"
METRIC_COLUMNS = ("step", "total", "ray", "flow", "geo", "geo_rot", "geo_trans", "render", "psnr", "lr", "samples_per_s",
                  "rot_err_head_deg", "rot_err_classical_deg", "num_frames", "time_s")
# Options that define the stream of losses: taken from the checkpoint on resume unless given again.
RUN_DEFINING = ("data", "object_ratio", "crop", "lr", "batch_size", "seed", "clip_grad")
DEFAULTS: dict[str, Any] = {"data": ("synthetic",), "object_ratio": 0.5, "crop": CropMode.PAD.value, "lr": 1e-4,
                            "batch_size": 4, "seed": 0, "clip_grad": None}


@dataclass
class TrainOptions:
    """What :func:`train` does. ``None`` for a run-defining option means: the checkpoint's value when resuming,
    else the default (:data:`DEFAULTS`); an explicit value that differs from the checkpoint's is honoured with a
    warning (the continuation is then no longer identical to an uninterrupted run).

    Architecture (fresh runs only): ``preset`` plus ``model_overrides`` (a nested dict deep-merged into the
    preset's :meth:`ModelConfig.to_dict`), then the switches ``pose_head``, ``pose_block`` (1 | 2), ``tanh``,
    ``render_weight`` where not ``None``.
    """

    out_dir: Path
    steps: int = 1000
    resume: bool = False
    preset: str = "small"
    model_overrides: dict[str, Any] = field(default_factory=dict)
    pose_head: bool | None = None
    pose_block: int | None = None
    tanh: bool | None = None
    render_weight: float | None = None
    data: Sequence[str] | None = None
    object_ratio: float | None = None
    crop: str | None = None
    lr: float | None = None
    batch_size: int | None = None
    seed: int | None = None
    clip_grad: float | None = None
    data_options: DataOptions | None = None  # CO3D categories/filters etc.; crop and object_ratio come from above
    ckpt_every: int = 1000
    log_every: int = 1
    workers: int = 0
    record: Path | None = None
    device: str | None = None
    amp: bool = True
    progress: bool = False


@dataclass
class StepInfo:
    """What a step callback sees after each optimiser step (on every rank)."""

    step: int
    losses: dict[str, float]
    num_frames: int
    rank: int


@dataclass
class TrainResult:
    step: int  # the last completed step
    losses: list[float]  # "total" of every step run by this call, rank 0's own (not averaged)
    checkpoint: Path | None
    metrics: Path
    interrupted: int | None  # the signal number that stopped the run, or None
    model: torch.nn.Module  # the trained network (unwrapped from DDP)
    digest: str  # parameter_digest of the final weights
    resumed_from: int  # the step the run started from (0 for a fresh run)


# --------------------------------------------------------------------------------------------- helpers


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def build_model_config(preset: str, overrides: dict[str, Any] | None = None, *, pose_head: bool | None = None,
                       pose_block: int | None = None, tanh: bool | None = None,
                       render_weight: float | None = None) -> ModelConfig:
    """The preset's config with ``overrides`` merged in and the command-line switches applied."""
    d = _deep_merge(get_preset(preset).to_dict(), overrides or {})
    if pose_head is not None:
        d["pose_head"] = bool(pose_head)
        if not pose_head:  # the render head's queries come from the predicted poses
            d["render_head"] = False
            d["loss"]["render_weight"] = 0.0
    if pose_block is not None:
        if pose_block not in (1, 2):
            raise ConfigError(f"--pose-block must be 1 or 2, got {pose_block}")
        d["pose"]["block"] = (PoseBlock.BLOCK1 if pose_block == 1 else PoseBlock.BLOCK2).value
    if tanh is not None:
        d["pose"]["tanh"] = bool(tanh)
    if render_weight is not None:
        if render_weight < 0:
            raise ConfigError(f"--render-weight must be >= 0, got {render_weight}")
        d["loss"]["render_weight"] = float(render_weight)
        if render_weight > 0:
            d["render_head"] = True
    return ModelConfig.from_dict(d)


def parameter_digest(model: torch.nn.Module) -> str:
    """SHA-256 of every parameter and buffer (names, shapes, dtypes and bytes), in state-dict order."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")  # 0-d too
    return h.hexdigest()


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str | None = None) -> tuple[DistInfo, bool]:
    """Read torchrun's environment; join the process group when ``WORLD_SIZE`` > 1.

    Returns ``(info, created)``; ``created`` says this call initialised the group (and should destroy it).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device is None:
        device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {device} requested but CUDA is not available")
        if dev.index is None:
            dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    created = False
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend, timeout=timedelta(minutes=30))
        created = True
    if world > 1:
        rank, world = dist.get_rank(), dist.get_world_size()
    return DistInfo(rank, world, local, dev), created


class _StopRequest:
    """SIGINT / SIGTERM set a flag the loop checks after each step; a second SIGINT interrupts at once."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum
        log.warning("received %s: stopping after this step and saving a checkpoint", signal.Signals(signum).name)

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _rng_state() -> dict[str, Any]:
    """This process's random states as plain values (checkpoints hold no tensors outside the weights)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state().tolist(),
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        "python": [version, list(internal), gauss],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["cuda"]])


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _rank_seed(seed: int, rank: int) -> int:
    return int(np.random.SeedSequence([seed, rank, 0x7A11]).generate_state(1, dtype=np.uint64)[0] % 2**63)


def _float32(out):
    """The network output with every floating tensor in float32 (losses outside autocast)."""
    changes = {f.name: getattr(out, f.name).float() for f in dataclasses.fields(out)
               if isinstance(getattr(out, f.name), torch.Tensor) and getattr(out, f.name).is_floating_point()}
    return dataclasses.replace(out, **changes)


@torch.no_grad()
def _rotation_errors(model, out, batch) -> tuple[float, float]:
    """Mean rotation error (degrees) of the pose head and of the classical conversion against the GT."""
    R_gt = batch["T_world_from_cam"][..., :3, :3].double()
    head = math.nan
    if out.T_world_from_cam is not None:
        head = float(geodesic_angle_deg(out.T_world_from_cam[..., :3, :3].double(), R_gt).mean())
    try:
        T_cl = model.classical_poses(out, batch["K"])
        classical = float(geodesic_angle_deg(T_cl[..., :3, :3], R_gt).mean())
    except (ValueError, RuntimeError):  # degenerate rays early in training (e.g. zero directions)
        classical = math.nan
    return head, classical


def _resolve(opts: TrainOptions, stored: dict[str, Any] | None) -> dict[str, Any]:
    resolved = {}
    for name in RUN_DEFINING:
        given = getattr(opts, name)
        if name == "data" and given is not None:
            given = tuple(str(DataSpec.parse(s)) for s in given)
        if stored is not None and name in stored:
            old = tuple(stored[name]) if name == "data" else stored[name]
            if given is not None and given != old:
                log.warning("resume: %s changed from %r to %r; the run will not match an uninterrupted one",
                            name, old, given)
            resolved[name] = old if given is None else given
        else:
            resolved[name] = DEFAULTS[name] if given is None else given
    if resolved["batch_size"] < 1:
        raise ConfigError(f"batch size must be >= 1, got {resolved['batch_size']}")
    if not resolved["lr"] > 0:
        raise ConfigError(f"learning rate must be > 0, got {resolved['lr']}")
    if resolved["clip_grad"] is not None and not resolved["clip_grad"] > 0:
        raise ConfigError(f"--clip-grad must be > 0, got {resolved['clip_grad']}")
    resolved["crop"] = CropMode(resolved["crop"]).value
    return resolved


class _MetricsFile:
    """``metrics.csv``: rewritten up to the resume step (rows of a run that went past its last checkpoint are
    dropped), then appended and flushed row by row."""

    def __init__(self, path: Path, resume_step: int):
        self.path = path
        rows: list[dict[str, str]] = []
        if resume_step > 0 and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f)
                        if r.get("step", "").isdigit() and int(r["step"]) <= resume_step]
        self._f = open(path, "w", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
        self._w.writeheader()
        self._w.writerows(rows)
        self._f.flush()

    def write(self, row: dict[str, Any]) -> None:
        self._w.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})
        self._f.flush()

    def close(self) -> None:
        self._f.close()


# --------------------------------------------------------------------------------------------- train


def train(opts: TrainOptions, on_step: Callable[[StepInfo], None] | None = None) -> TrainResult:
    """Train (or resume training) until ``opts.steps``; see the module docstring. ``on_step`` is called after
    every optimiser step on every rank."""
    info, created = init_distributed(opts.device)
    try:
        return _train(opts, info, on_step)
    finally:
        if created and dist.is_initialized():
            dist.destroy_process_group()


def _train(opts: TrainOptions, info: DistInfo, on_step) -> TrainResult:
    from models.checkpoint import load_model, save_checkpoint
    from models.losses import compute_losses
    from models.network import CameraRayTokenNet

    out_dir = Path(opts.out_dir)
    ckpt_path = out_dir / CHECKPOINT_NAME
    device = info.device
    if opts.steps < 1 or opts.ckpt_every < 1 or opts.log_every < 1:
        raise ConfigError(f"steps, ckpt-every and log-every must be >= 1, got {opts.steps}, {opts.ckpt_every}, "
                          f"{opts.log_every}")

    meta: dict[str, Any] | None = None
    if opts.resume:
        model, meta = load_model(ckpt_path, device=device)
        stored = (meta.get("extra") or {}).get("train")
        if not isinstance(stored, dict):
            raise CheckpointError(f"{ckpt_path}: holds no training state (was it written by vo train?)")
        cfg = model.cfg
        if opts.preset != cfg.preset:
            log.info("resume: the architecture comes from the checkpoint (preset %s)", cfg.preset)
        step0 = int(meta["step"])
        run = _resolve(opts, stored)
    else:
        if ckpt_path.exists():
            raise ConfigError(f"{ckpt_path} exists: pass --resume to continue that run, or choose another --out")
        run = _resolve(opts, None)
        cfg = build_model_config(opts.preset, opts.model_overrides, pose_head=opts.pose_head,
                                 pose_block=opts.pose_block, tanh=opts.tanh, render_weight=opts.render_weight)
        _seed_everything(run["seed"])  # the same initial weights on every rank
        model = CameraRayTokenNet(cfg).to(device)
        step0 = 0
    if step0 >= opts.steps:
        log.warning("the checkpoint is at step %d, not before --steps %d: nothing to do", step0, opts.steps)
    model.train()

    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=run["lr"])
    use_amp = opts.amp and device.type == "cuda"
    amp_dtype = torch.float16 if use_amp and not torch.cuda.is_bf16_supported() else torch.bfloat16
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and amp_dtype == torch.float16)
    if meta is not None:
        if meta.get("optimizer") is None:
            raise CheckpointError(f"{ckpt_path}: holds no optimiser state to resume from")
        try:
            optimizer.load_state_dict(meta["optimizer"])
        except (ValueError, KeyError) as e:
            raise CheckpointError(f"{ckpt_path}: optimiser state does not match the model ({e})") from e
        if meta["extra"].get("scaler"):
            scaler.load_state_dict(meta["extra"]["scaler"])

    # Data: the stream restarts at the batch after the checkpoint's step.
    with_matches = cfg.matching.enabled and cfg.loss.flow_weight > 0
    data_options = dataclasses.replace(opts.data_options or DataOptions(), object_ratio=run["object_ratio"],
                                       crop=CropMode(run["crop"]), synthetic_depth=with_matches)
    sources = build_sources(list(run["data"]), cfg.image_size, data_options, frames_per_window=cfg.max_images)
    spec = SampleSpec(cfg.image_size, cfg.grid_size, cfg.normalization, CropMode(run["crop"]),
                      match_stride=XFEAT_STRIDE if with_matches else None)
    stream = WindowBatches(sources, spec, run["batch_size"], seed=run["seed"], rank=info.rank, start_batch=step0,
                           frames_per_window=cfg.max_images, num_frames=(2, cfg.max_images))
    loader = make_loader(stream, opts.workers, pin_memory=device.type == "cuda")
    data_description = {"data": list(run["data"]), "stream": stream.describe(), "options": data_options.to_dict(),
                        "world_size": info.world_size}

    # Random state: restored on resume (this rank's), else seeded per rank.
    if meta is not None:
        states = meta["extra"].get("rng") or []
        if meta["extra"].get("world_size", 1) == info.world_size and len(states) == info.world_size:
            _set_rng_state(states[info.rank])
        else:
            log.warning("resume: world size changed (%s → %d); random states are re-seeded",
                        meta["extra"].get("world_size"), info.world_size)
            _seed_everything(_rank_seed(run["seed"] + step0, info.rank))
    else:
        _seed_everything(_rank_seed(run["seed"], info.rank))

    net = model
    if info.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        unused = (cfg.render_head and cfg.loss.render_weight <= 0) or (cfg.pose_head and cfg.loss.geo_weight <= 0)
        net = DDP(model, device_ids=[device.index] if device.type == "cuda" else None,
                  find_unused_parameters=bool(unused))

    recorder = None
    metrics = None
    bar = None
    if info.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        metrics = _MetricsFile(out_dir / METRICS_NAME, step0)
        if opts.record is not None:
            from vo.export.recording import Recorder

            recorder = Recorder(opts.record, application_id="vo-train", recording_name=out_dir.name)
        if opts.progress:
            from tqdm import tqdm

            bar = tqdm(total=opts.steps, initial=step0, desc="train", unit="step", dynamic_ncols=True)
    log.info("training %s (%s) from step %d to %d on %s × %d, batch %d per process", cfg.preset or "custom",
             ", ".join(run["data"]), step0, opts.steps, device, info.world_size, run["batch_size"])

    def save(step: int) -> Path | None:
        rng = [_rng_state()]
        if info.enabled:
            gathered: list[Any] = [None] * info.world_size
            dist.all_gather_object(gathered, (rng[0], parameter_digest(model)))
            digests = {d for _, d in gathered}
            if len(digests) != 1:
                raise RuntimeError(f"DDP replicas diverged at step {step}: {len(digests)} different "
                                   "parameter digests")
            rng = [s for s, _ in gathered]
        path = None
        if info.is_main:
            extra = {"train": {**run, "data": list(run["data"])}, "rng": rng, "world_size": info.world_size,
                     "data_stream": {"next_batch": step, "seed": run["seed"]},
                     "scaler": scaler.state_dict() if scaler.is_enabled() else None}
            path = save_checkpoint(ckpt_path, model, optimizer, step, data_description, extra)
        if info.enabled:
            dist.barrier()
        return path

    losses: list[float] = []
    step = step0
    last_ckpt: Path | None = ckpt_path if step0 > 0 else None
    interrupted: int | None = None
    samples_per_step = run["batch_size"] * info.world_size
    t_start = t_log = time.perf_counter()
    steps_since_log = 0
    try:
        with _StopRequest() as stop:
            batches = iter(loader)
            while step < opts.steps:
                batch = {k: v.to(device, non_blocking=True) for k, v in next(batches).items()}
                n = int(batch["images"].shape[1])
                with torch.autocast(device_type=device.type, dtype=amp_dtype, enabled=use_amp):
                    out = net(batch["images"], batch["K"])
                out = _float32(out)
                terms = compute_losses(out, batch, cfg.loss)
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(terms["total"]).backward()
                if run["clip_grad"] is not None:
                    scaler.unscale_(optimizer)
                    torch.nn.utils.clip_grad_norm_(params, run["clip_grad"])
                scaler.step(optimizer)
                scaler.update()
                step += 1
                steps_since_log += 1
                local = {k: float(v.detach()) for k, v in terms.items()}
                losses.append(local["total"])
                if on_step is not None:
                    on_step(StepInfo(step, local, n, info.rank))

                stop_now = stop.signum is not None
                if info.enabled:
                    flag = torch.tensor([1.0 if stop_now else 0.0], device=device)
                    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                    stop_now = bool(flag.item() > 0)
                    if stop_now and stop.signum is None:
                        stop.signum = signal.SIGTERM  # another rank was signalled

                if step % opts.log_every == 0 or step == opts.steps or stop_now:
                    now = time.perf_counter()
                    sps = samples_per_step * steps_since_log / max(now - t_log, 1e-9)
                    t_log, steps_since_log = now, 0
                    head, classical = _rotation_errors(model, out, batch)
                    keys = ("total", "ray", "flow", "geo", "geo_rot", "geo_trans", "render", "psnr")
                    vec = torch.tensor([local[k] for k in keys] + [head, classical], dtype=torch.float64)
                    if info.enabled:
                        vec = vec.to(device)
                        dist.all_reduce(vec)
                        vec = (vec / info.world_size).cpu()
                    names = (*keys, "rot_err_head_deg", "rot_err_classical_deg")
                    row = dict(zip(names, vec.tolist(), strict=True))
                    if cfg.loss.render_weight <= 0:
                        row["psnr"] = math.nan
                    row.update(step=step, lr=optimizer.param_groups[0]["lr"], samples_per_s=sps, num_frames=n,
                               time_s=now - t_start)
                    if metrics is not None:
                        metrics.write(row)
                    if recorder is not None:
                        recorder.set_index("step", step)
                        recorder.log_scalars({f"loss/{k}": row[k] for k in keys[:-1]}
                                             | {"train/samples_per_s": sps, "train/lr": row["lr"]}
                                             | {f"train/{k}": row[k] for k in ("rot_err_head_deg",
                                                                               "rot_err_classical_deg", "psnr")
                                                if not math.isnan(row[k])})
                    if bar is not None:
                        bar.set_postfix(loss=f"{row['total']:.4f}", sps=f"{sps:.1f}", N=n, refresh=False)
                if bar is not None:
                    bar.update(1)

                if step % opts.ckpt_every == 0 or step == opts.steps or stop_now:
                    last_ckpt = save(step) or last_ckpt
                if stop_now:
                    interrupted = int(stop.signum)
                    log.warning("stopped at step %d by %s; checkpoint %s", step, signal.Signals(interrupted).name,
                                ckpt_path)
                    break
    finally:
        if bar is not None:
            bar.close()
        if metrics is not None:
            metrics.close()
        if recorder is not None:
            recorder.close()
    return TrainResult(step, losses, last_ckpt if info.is_main else None, out_dir / METRICS_NAME, interrupted,
                       model, parameter_digest(model), step0)
