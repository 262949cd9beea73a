"""Shared fixtures. Tests run on the CPU, seeded; data tests read ``VO_DATA`` and skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]

torch.set_num_threads(min(2, torch.get_num_threads()))


def _data_root() -> Path | None:
    env = os.environ.get("VO_DATA")
    if env:
        return Path(env)
    default = REPO.parent / "shared" / "data"
    return default if default.is_dir() else None


@pytest.fixture(scope="session")
def vo_data() -> Path:
    """The folder of real sequences (``VO_DATA``, default ``../shared/data``); skips the test when absent."""
    root = _data_root()
    if root is None or not root.is_dir():
        pytest.skip("real sequences not available: set VO_DATA to the shared data folder")
    return root


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
