"""Checks of command-line values, run before any work starts: each failure is one :class:`ConfigError` line
that names the option (``--window must be an integer ≥ 2, got 1``)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterable

from vo.errors import ConfigError


def _fmt(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def check_int(args: argparse.Namespace, option: str, lo: int | None = None, hi: int | None = None) -> None:
    """``--option`` (attribute ``option[2:]`` with ``-`` → ``_``) is None or an integer in ``[lo, hi]``."""
    value = getattr(args, option.lstrip("-").replace("-", "_"))
    if value is None:
        return
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        if hi is None:
            bound = f"≥ {lo}"
        elif lo is None:
            bound = f"≤ {hi}"
        else:
            bound = f"in {lo}…{hi}"
        raise ConfigError(f"{option} must be an integer {bound}, got {value}")


def check_float(args: argparse.Namespace, option: str, lo: float | None = None, hi: float | None = None,
                *, lo_open: bool = False) -> None:
    """``--option`` is None or a finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    value = getattr(args, option.lstrip("-").replace("-", "_"))
    if value is None:
        return
    bad = not math.isfinite(value)
    if lo is not None:
        bad |= value <= lo if lo_open else value < lo
    if hi is not None:
        bad |= value > hi
    if bad:
        parts = []
        if lo is not None:
            parts.append(f"{'>' if lo_open else '≥'} {_fmt(lo)}")
        if hi is not None:
            parts.append(f"≤ {_fmt(hi)}")
        raise ConfigError(f"{option} must be a finite number{' ' + ' and '.join(parts) if parts else ''}, "
                          f"got {_fmt(value)}")


def check_device(value: str | None, option: str = "--device") -> None:
    """A torch device string that names a device this machine has (``cpu``, ``cuda``, ``cuda:1``, ``mps``)."""
    if value is None:
        return
    import torch

    try:
        device = torch.device(value)
    except (RuntimeError, ValueError, TypeError):
        raise ConfigError(f"{option}: unknown device {value!r} (use cpu, cuda, cuda:N or mps)") from None
    if device.type == "cpu":
        return
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{option} {value}: CUDA is not available on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"{option} {value}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        return
    if device.type == "mps":
        if not torch.backends.mps.is_available():
            raise ConfigError(f"{option} {value}: MPS is not available on this machine")
        return
    raise ConfigError(f"{option}: unsupported device {value!r} (use cpu, cuda, cuda:N or mps)")


def check_ints(values: Iterable[int] | None, option: str, lo: int) -> None:
    for v in values or ():
        if v < lo:
            raise ConfigError(f"{option} values must be integers ≥ {lo}, got {v}")
