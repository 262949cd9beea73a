"""The GTSAM pose graph: accuracy, robustness, ISAM2 ≡ LM, sigma order, Sim(3) scale drift, solver failures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vo.errors import SolverError
from vo.geometry import rotation_angle, se3_from_Rt, se3_inverse, so3_exp, umeyama_alignment
from vo.graph.posegraph import GraphConfig, Huber, PoseGraph


def random_chain(rng: np.random.Generator, n: int, rot=0.1, trans=0.3, step=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = [np.eye(4)]
    for _ in range(1, n):
        T.append(
            T[-1]
            @ se3_from_Rt(so3_exp(rng.normal(scale=rot, size=3)), rng.normal(scale=trans, size=3) + step)
        )
    return np.stack(T)


def circle(n: int, radius: float = 5.0) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack(
        [
            se3_from_Rt(
                so3_exp(np.array([0.0, 0.0, ai])), np.array([radius * np.cos(ai), radius * np.sin(ai), 0.0])
            )
            for ai in a
        ]
    )


def perturb(rng: np.random.Generator, T: np.ndarray, rot: float, trans: float) -> np.ndarray:
    return T @ se3_from_Rt(so3_exp(rng.normal(scale=rot, size=3)), rng.normal(scale=trans, size=3))


def rel(T: np.ndarray, i: int, j: int) -> np.ndarray:
    return se3_inverse(T[i]) @ T[j]


def max_position_error(est: dict[int, np.ndarray], T: np.ndarray) -> float:
    return max(float(np.linalg.norm(est[i][:3, 3] - T[i][:3, 3])) for i in range(len(T)))


def max_rotation_error_deg(est: dict[int, np.ndarray], T: np.ndarray) -> float:
    return max(math.degrees(float(rotation_angle(est[i][:3, :3].T @ T[i][:3, :3]))) for i in range(len(T)))


def test_noisy_loop_recovers_ground_truth():
    rng = np.random.default_rng(0)
    n = 30
    T = circle(n)
    sig_r, sig_t = 0.002, 0.005
    g = PoseGraph(GraphConfig(between_sigmas=(sig_r,) * 3 + (sig_t,) * 3))
    g.add_initial(0, T[0])
    g.add_prior(0, T[0])
    dead_reckoning = T[0]
    for i in range(1, n):
        m = perturb(rng, rel(T, i - 1, i), sig_r, sig_t)
        dead_reckoning = dead_reckoning @ m
        g.add_initial(i, dead_reckoning)
        g.add_between(i - 1, i, m)
        g.update()
    drift = float(np.linalg.norm(dead_reckoning[:3, 3] - T[-1][:3, 3]))
    g.add_between(n - 1, 0, perturb(rng, rel(T, n - 1, 0), sig_r, sig_t))  # loop closure
    g.update()
    stats = g.optimize_batch()
    est = g.estimate()
    assert sorted(est) == list(range(n))
    assert max_position_error(est, T) < 0.05 < drift
    assert max_rotation_error_deg(est, T) < 0.5
    assert stats.method == "lm" and stats.error_after <= stats.error_before and stats.iterations >= 1
    assert g.edges() == [(i - 1, i) for i in range(1, n)] + [(n - 1, 0)]
    assert (g.num_poses, g.num_factors) == (n, n + 1)


def test_huber_down_weights_a_huge_outlier():
    rng = np.random.default_rng(2)
    n = 20
    T = random_chain(rng, n, rot=0.05, trans=0.05, step=(0.5, 0.0, 0.0))
    sigmas = (0.01,) * 3 + (0.02,) * 3
    meas = [
        (j, i, perturb(rng, rel(T, j, i), 0.01, 0.02)) for i in range(1, n) for j in range(max(0, i - 2), i)
    ]
    outlier = rel(T, 3, 15) @ se3_from_Rt(so3_exp(np.array([0.0, 1.0, 0.0])), np.array([20.0, -10.0, 5.0]))

    def solve(robust, with_outlier=True):
        g = PoseGraph(GraphConfig(between_sigmas=sigmas))
        for i in range(n):
            g.add_initial(i, T[i])
        g.add_prior(0, T[0])
        for j, i, m in meas:
            g.add_between(j, i, m, robust=robust)
        if with_outlier:
            g.add_between(3, 15, outlier, robust=robust)
        g.optimize_batch()
        return g.estimate()

    clean = max_position_error(solve(None, with_outlier=False), T)
    huber = max_position_error(solve(Huber(3.5)), T)
    gaussian = max_position_error(solve(None), T)
    assert clean < 0.3
    assert huber < 0.5 and huber < 3 * clean
    assert gaussian > 5.0 > 10 * huber


@pytest.mark.parametrize("noisy", [False, True])
def test_isam2_incremental_equals_batch_lm(noisy):
    rng = np.random.default_rng(1)
    n = 30
    T = random_chain(rng, n)
    # ISAM2 leaves a variable at its linearisation point until its delta exceeds the threshold; a tight one
    # lets it reach the optimum itself (the default 0.01 stops ~1e-6 short of it).
    cfg = GraphConfig(huber_k=None, relinearize_threshold=1e-8)
    inc, batch = PoseGraph(cfg), PoseGraph(cfg)
    for g in (inc, batch):
        g.add_initial(0, T[0])
        g.add_prior(0, T[0])
    for i in range(1, n):
        guess = perturb(rng, T[i], 0.05, 0.1)
        for g in (inc, batch):
            g.add_initial(i, guess)
        for j in range(max(0, i - 3), i):
            m = perturb(rng, rel(T, j, i), 0.01, 0.02) if noisy else rel(T, j, i)
            for g in (inc, batch):
                g.add_between(j, i, m)
        inc.update()  # only the new pose and its 1–3 factors go to ISAM2
    inc.update(extra_steps=5)
    batch.optimize_batch()  # starts from the perturbed guesses: no ISAM2 estimate to start from
    a, b = inc.estimate(), batch.estimate()
    assert max(float(np.abs(a[i] - b[i]).max()) for i in range(n)) < 1e-6
    assert inc.error() == pytest.approx(batch.error(), rel=1e-9, abs=1e-12)
    if not noisy:
        assert max_position_error(a, T) < 1e-6
    np.testing.assert_allclose(inc.pose(n - 1), a[n - 1], atol=1e-12)


@pytest.mark.parametrize("tight", ["rotation", "translation"])
def test_sigma_order_is_rotation_then_translation(tight):
    # x1 has a moderate prior at the identity; the between factor says "rotate 0.2 rad about z and move 1 m in x".
    # Tight rotation sigmas must pull the rotation and leave the translation at the prior, and vice versa.
    measured = se3_from_Rt(so3_exp(np.array([0.0, 0.0, 0.2])), np.array([1.0, 0.0, 0.0]))
    sigmas = (1e-3,) * 3 + (10.0,) * 3 if tight == "rotation" else (10.0,) * 3 + (1e-3,) * 3
    g = PoseGraph()
    for i in (0, 1):
        g.add_initial(i, np.eye(4))
    g.add_prior(0, np.eye(4), sigmas=(1e-4,) * 6)
    g.add_prior(1, np.eye(4), sigmas=(0.1,) * 6)
    g.add_between(0, 1, measured, sigmas=sigmas, robust=None)
    g.optimize_batch()
    T1 = g.estimate()[1]
    angle = float(rotation_angle(T1[:3, :3]))
    shift = float(np.linalg.norm(T1[:3, 3]))
    if tight == "rotation":
        assert angle == pytest.approx(0.2, abs=2e-3) and shift < 0.01
    else:
        assert shift == pytest.approx(1.0, abs=2e-3) and angle < 0.01


def test_sim3_graph_corrects_scale_drift_on_a_loop():
    # Monocular VO whose map scale grows 2 % per frame: each step is measured in the drifting local scale
    # σ_i = 1.02^i; a loop closure (frame 39 → 0) measures the true relative similarity, scale 1/σ_39.
    n, drift = 40, 1.02
    T = circle(n)
    sigma = drift ** np.arange(n)
    steps = []
    for i in range(1, n):
        m = rel(T, i - 1, i)
        m[:3, 3] /= sigma[i - 1]
        steps.append(m)
    loop = rel(T, n - 1, 0)
    loop[:3, 3] /= sigma[n - 1]

    def solve(use_sim3: bool):
        g = PoseGraph(GraphConfig(use_sim3=use_sim3, huber_k=None))
        pose = T[0]
        g.add_initial(0, pose)
        g.add_prior(0, pose)
        for i, m in enumerate(steps, start=1):
            pose = pose @ m
            g.add_initial(i, pose)  # scale 1: the drift is unknown to the front-end
            g.add_between(i - 1, i, m)
        if use_sim3:
            g.add_between(n - 1, 0, loop, sigmas=(1e-3,) * 7, scale=1 / sigma[n - 1])
        else:
            g.add_between(n - 1, 0, loop, sigmas=(1e-3,) * 6)
        g.update()
        g.optimize_batch()
        est = g.estimate()
        P = np.array([est[i][:3, 3] for i in range(n)])
        S = umeyama_alignment(P, T[:, :3, 3])
        ate = float(np.sqrt(np.mean(np.sum((S.apply_to_points(P) - T[:, :3, 3]) ** 2, axis=1))))
        return g, ate

    g, ate_sim3 = solve(True)
    _, ate_se3 = solve(False)
    assert ate_sim3 < 1e-4 and ate_se3 > 0.3
    scales = g.scales()
    np.testing.assert_allclose([scales[i] for i in range(n)], sigma, rtol=1e-4)
    est = g.estimate()
    np.testing.assert_allclose(est[7][:3, :3], T[7][:3, :3], atol=1e-5)
    np.testing.assert_allclose(est[7][3], [0, 0, 0, 1])


def test_unconstrained_graph_raises_instead_of_solving_silently():
    rng = np.random.default_rng(3)
    T = random_chain(rng, 3)
    g = PoseGraph()
    for i in range(3):
        g.add_initial(i, T[i])
    g.add_between(0, 1, rel(T, 0, 1))
    g.add_between(1, 2, rel(T, 1, 2))
    with pytest.raises(SolverError, match="not tied to any prior"):
        g.update()
    with pytest.raises(SolverError, match="not tied to any prior"):
        g.optimize_batch()

    # Anchored chain plus a second, separate pair without a prior.
    g = PoseGraph()
    for i in range(4):
        g.add_initial(i, T[i % 3])
    g.add_prior(0, T[0])
    g.add_between(0, 1, rel(T, 0, 1))
    g.add_between(2, 3, np.eye(4))
    with pytest.raises(SolverError, match="pose 2 is not tied"):
        g.optimize_batch()

    g = PoseGraph()
    g.add_initial(0, T[0])
    g.add_prior(0, T[0])
    g.add_initial(1, T[1])  # no factor at all
    with pytest.raises(SolverError, match="pose 1 has an initial value but no factor"):
        g.update()


def test_argument_errors():
    g = PoseGraph()
    g.add_initial(0, np.eye(4))
    with pytest.raises(ValueError, match="already has an initial value"):
        g.add_initial(0, np.eye(4))
    with pytest.raises(ValueError, match="sigmas"):
        g.add_prior(0, np.eye(4), sigmas=(0.1,) * 5)
    bad = np.eye(4)
    bad[:3, :3] *= 2
    with pytest.raises(ValueError, match="rotation"):
        g.add_prior(0, bad)
    with pytest.raises(ValueError, match="use_sim3"):
        g.add_initial(1, np.eye(4), scale=2.0)
    with pytest.raises(ValueError, match="no initial value"):
        g.add_between(0, 5, np.eye(4))
    with pytest.raises(SolverError, match="no solution yet"):
        g.estimate()
