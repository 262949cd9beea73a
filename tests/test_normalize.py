"""Camera-set normalisation: canonical frame, invariance to similarities, degenerate sets."""

from __future__ import annotations

import numpy as np
import pytest

from vo.errors import DegenerateGeometryError
from vo.geometry import Sim3, se3_from_Rt, so3_exp
from vo.normalize import normalize_object, normalize_sequence, optical_axes_focus


def look_at(centres, target):
    z = target - centres
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return se3_from_Rt(np.stack([x, y, z], axis=-1), centres)


def orbit(rng, n=8):
    a = rng.uniform(0, 2 * np.pi, n)
    centres = np.stack([3 * np.cos(a), 3 * np.sin(a), rng.uniform(0.5, 1.5, n)], axis=-1)
    return look_at(centres, np.array([0.2, -0.1, 0.3]))


def forward_window(rng, n=8):
    c = np.stack([np.zeros(n), np.zeros(n), np.linspace(0, 2, n)], axis=-1) + rng.normal(scale=0.01, size=(n, 3))
    return se3_from_Rt(so3_exp(rng.normal(scale=0.01, size=(n, 3))), c)


def random_similarity(rng):
    return Sim3(float(rng.uniform(0.1, 10)), so3_exp(rng.normal(size=3)), rng.normal(size=3) * 5)


def test_object_normalisation_canonical_frame(rng):
    T = orbit(rng)
    Tn, sim = normalize_object(T)
    assert np.allclose(Tn[0, :3, :3], np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.norm(Tn[0, :3, 3]), 1.0)
    # The optical axes now meet (in the least-squares sense) at the origin; all cameras look at the target.
    assert np.linalg.norm(optical_axes_focus(Tn)) < 1e-9
    assert np.abs(sim.inverse().apply_to_poses(Tn) - T).max() < 1e-9


def test_sequence_normalisation_canonical_frame(rng):
    T = forward_window(rng)
    Tn, _ = normalize_sequence(T)
    assert np.allclose(Tn[0], np.eye(4), atol=1e-12)
    assert np.isclose(np.linalg.norm(Tn[:, :3, 3], axis=-1).max(), 1.0)


@pytest.mark.parametrize("normalize, make", [(normalize_object, orbit), (normalize_sequence, forward_window)])
def test_invariant_to_similarity_of_the_input(rng, normalize, make):
    T = make(rng)
    Tn, _ = normalize(T)
    for _ in range(5):
        Tn2, _ = normalize(random_similarity(rng).apply_to_poses(T))
        assert np.abs(Tn2 - Tn).max() < 1e-9


def test_degenerate_sets(rng):
    with pytest.raises(DegenerateGeometryError, match="parallel"):
        normalize_object(forward_window(rng))
    # Pure rotation: the sequence scale is undefined; documented fallback keeps scale 1, never NaN.
    T = se3_from_Rt(so3_exp(rng.normal(scale=0.1, size=(4, 3))), np.tile([1.0, 2.0, 3.0], (4, 1)))
    Tn, sim = normalize_sequence(T)
    assert np.isfinite(Tn).all() and sim.scale == 1.0 and np.abs(Tn[:, :3, 3]).max() < 1e-12
    with pytest.raises(ValueError, match="orthonormal"):
        normalize_sequence(T * 2)
