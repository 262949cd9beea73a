"""Checkpoints: weights + the config that rebuilds the model + training state, written atomically.

A checkpoint is one ``torch.save`` file holding a dict:

``format_version`` (int), ``config`` (``ModelConfig.to_dict()``), ``preset`` (str | None), ``step`` (int),
``model`` (state dict), ``optimizer`` (state dict | None), ``data_description`` (dict: what it was trained
on), ``extra`` (dict), ``torch_version`` (str).

It is read with ``weights_only=True`` (plain containers and tensors only). :func:`migrate` is the one place
that upgrades files of older format versions and renames old keys.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from models.config import ModelConfig
from models.network import CameraRayTokenNet
from vo.atomic import atomic_output
from vo.errors import CheckpointError, ConfigError, missing_reason

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
# State-dict key renames of older files: (old prefix, new prefix), applied in order by migrate().
KEY_RENAMES: list[tuple[str, str]] = []
REQUIRED_FIELDS = ("format_version", "config", "model")


def save_checkpoint(path: str | Path, model: CameraRayTokenNet, optimizer: torch.optim.Optimizer | None = None,
                    step: int = 0, data_description: dict[str, Any] | None = None,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write ``model`` (its config and weights), the optimiser state and the training step to ``path``.

    Atomic: written to a temporary file in the same folder, flushed and fsynced, then renamed over ``path``;
    an interrupted save leaves any previous checkpoint intact and no temporary file behind.
    ``data_description`` and ``extra`` hold plain values only (str, numbers, bools, None, tensors, lists,
    dicts), so the file loads with ``weights_only=True``; anything else is refused with ``ValueError``.
    """
    path = Path(path)
    _check_plain(data_description or {}, "data_description")
    _check_plain(extra or {}, "extra")
    payload = {
        "format_version": FORMAT_VERSION,
        "config": model.cfg.to_dict(),
        "preset": model.cfg.preset,
        "step": int(step),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "data_description": dict(data_description or {}),
        "extra": dict(extra or {}),
        "torch_version": str(torch.__version__),
    }
    with atomic_output(path, what="checkpoint") as tmp:
        torch.save(payload, tmp)
    log.info("saved checkpoint %s (step %d)", path, step)
    return path


def _check_plain(obj: Any, name: str) -> None:
    if obj is None or isinstance(obj, str | int | float | bool | torch.Tensor):
        return
    if isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _check_plain(v, f"{name}[{i}]")
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str | int):
                raise ValueError(f"{name} has a non-string key {k!r}")
            _check_plain(v, f"{name}[{k!r}]")
        return
    raise ValueError(f"{name} must hold plain values (str, numbers, tensors, lists, dicts), got {type(obj).__name__}")


def migrate(payload: dict[str, Any]) -> dict[str, Any]:
    """Bring a checkpoint dict of an older format version to :data:`FORMAT_VERSION` (renaming old keys)."""
    version = payload["format_version"]
    if KEY_RENAMES:
        renamed = {}
        for k, v in payload["model"].items():
            for old, new in KEY_RENAMES:
                if k.startswith(old):
                    k = new + k[len(old) :]
            renamed[k] = v
        payload["model"] = renamed
    payload["format_version"] = max(version, FORMAT_VERSION)
    return payload


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and check a checkpoint dict; raises :class:`CheckpointError` naming the file and the reason."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: {missing_reason(path, 'checkpoint not found')}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({_load_reason(e)})") from e
    if not isinstance(payload, dict) or any(k not in payload for k in REQUIRED_FIELDS):
        missing = [k for k in REQUIRED_FIELDS if not isinstance(payload, dict) or k not in payload]
        raise CheckpointError(f"{path}: not a model checkpoint (missing {', '.join(missing)})")
    version = payload["format_version"]
    if not isinstance(version, int) or version < 1:
        raise CheckpointError(f"{path}: invalid format version {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {version} is newer than this code supports ({FORMAT_VERSION})"
        )
    return migrate(payload)


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[CameraRayTokenNet, dict[str, Any]]:
    """Rebuild the model from the file alone: ``(model in eval mode on device, the checkpoint dict without
    "model")``. Raises :class:`CheckpointError` when the config is invalid or the weights don't match it."""
    path = Path(path)
    payload = load_checkpoint(path)
    try:
        cfg = ModelConfig.from_dict(payload["config"])
    except ConfigError as e:
        raise CheckpointError(f"{path}: invalid stored config ({e})") from e
    model = CameraRayTokenNet(cfg, load_pretrained=False)
    state = payload["model"]
    # An encoder loaded from a file with a differently sized position table stored that size.
    model.encoder.prepare_load({k[len("encoder.") :]: v for k, v in state.items() if k.startswith("encoder.")})
    _check_shapes(model, state, path)
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(
            f"{path}: weights do not match the stored config: "
            + _few("missing", result.missing_keys) + "; " + _few("unexpected", result.unexpected_keys)
        )
    model.to(device).eval()
    meta = {k: v for k, v in payload.items() if k != "model"}
    return model, meta


def _load_reason(e: Exception) -> str:
    """The informative line of a torch.load error (weights-only failures put it last)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    for ln in lines:
        if "Unpickler error" in ln:
            return ln[:200]
    return lines[0][:200] if lines else type(e).__name__


def _check_shapes(model: torch.nn.Module, state: dict[str, torch.Tensor], path: Path) -> None:
    own = model.state_dict()
    wrong = [f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}"
             for k, v in state.items() if k in own and own[k].shape != v.shape]
    if wrong:
        raise CheckpointError(f"{path}: weights do not match the stored config: shape mismatch " + "; ".join(wrong[:5]))


def _few(what: str, keys: list[str], n: int = 5) -> str:
    if not keys:
        return f"no {what} keys"
    more = f", … (+{len(keys) - n})" if len(keys) > n else ""
    return f"{len(keys)} {what} keys ({', '.join(keys[:n])}{more})"


def export_checkpoint(src: str | Path, dst: str | Path, note: str | None = None,
                      zero_residual: bool = False) -> Path:
    """Write an inference checkpoint: weights, config, step and data description of ``src`` without the
    optimiser state (a third of the size). ``note`` (e.g. the training command) goes to ``extra["export_note"]``.

    ``zero_residual``: a geometric pose head's learned residual set to the identity, so the head outputs its
    geometric start (``extra["residual_zeroed"]``); the shipped checkpoint is made so."""
    model, meta = load_model(src)  # validates before anything is written
    extra = {**meta.get("extra", {}), "exported_from": Path(src).name}
    if zero_residual:
        if model.pose_head is None or not model.cfg.pose.geometric:
            raise CheckpointError(f"{src}: --zero-residual needs a geometric pose head (pose.geometric = true)")
        model.pose_head.zero_residual()
        extra["residual_zeroed"] = True
    if note:
        extra["export_note"] = note
    return save_checkpoint(dst, model, None, meta.get("step", 0), meta.get("data_description"), extra)
