"""The bundle adjustment's two solvers (vo/frontend/schur.py): the dense Schur-complement LM against GTSAM's."""

import numpy as np
import pytest

from vo.frontend.bundle import triangulate_tracks
from vo.frontend.schur import Gauge, Problem, cost, gtsam_graph, solve_dense, solve_gtsam
from vo.geometry import geodesic_angle_deg, se3_from_Rt, se3_inverse, so3_exp


def _problem(gauge_of, V: int = 10, rough: float = 1.0, seed: int = 0):
    """A walk of ``V`` cameras 0.15 apart turning 1° each; 40 points per run of 4 frames at 4–7 m, 0.3 px of
    noise, and every 50th observation 25 px off (the Huber kernel's linear part). The start: the true poses of
    frames 0–1, the others ``rough``° and ``2·rough`` cm off; landmarks triangulated from it."""
    rng = np.random.default_rng(seed)
    K = np.array([[320.0, 0, 160], [0, 320, 120], [0, 0, 1]])
    T_true = np.stack([se3_from_Rt(so3_exp(np.radians([0, 1.0 * k, 0])), np.array([0.15 * k, 0.01 * k, 0]))
                       for k in range(V)])
    tracks = []
    for s in range(V - 3):
        for x in rng.uniform([-2, -1.5, 4], [3, 1.5, 7], (40, 3)):
            views = np.arange(s, s + 4)
            p = np.stack([K @ (se3_inverse(T_true[k])[:3] @ np.append(x, 1.0)) for k in views])
            tracks.append((views, p[:, :2] / p[:, 2:] + rng.normal(0, 0.3, (4, 2))))
    T0 = T_true.copy()
    for k in range(2, V):
        T0[k, :3, :3] = T0[k, :3, :3] @ so3_exp(np.radians(rng.normal(0, rough, 3)))
        T0[k, :3, 3] += rng.normal(0, 0.02 * rough, 3)
    X0, _ = triangulate_tracks(K, np.stack([se3_inverse(T) for T in T0]), tracks)
    views = np.concatenate([v for v, _ in tracks])
    pixels = np.concatenate([p for _, p in tracks])
    pixels[::50] += 25.0
    landmarks = np.repeat(np.arange(len(tracks)), [len(v) for v, _ in tracks])
    return Problem(K, views, landmarks, pixels, gauge_of(T0), 1.0, 1.345), T0, X0, T_true


def _new_chain(T0):
    return Gauge(fixed=(0,), priors=((len(T0) - 1, T0[-1], np.r_[[0.1] * 3, [0.05] * 3]),))


def _scale(T0):
    return Gauge(fixed=(0,), scale=(len(T0) - 1, float(np.linalg.norm(T0[-1, :3, 3] - T0[0, :3, 3]))))


def test_the_cost_is_the_gtsam_graphs_error():
    """With the Huber kernel in its linear part, a soft pose prior off its value and a point behind a camera
    (GTSAM's factor then costs a constant 2·fx)."""
    p, T0, X0, _ = _problem(_new_chain)
    X = X0.copy()
    X[0] = T0[0, :3, 3] - np.array([0, 0, 1.0])  # behind camera 0
    T = T0.copy()
    T[-1, :3, 3] += 0.03  # the prior now costs something
    graph, values = gtsam_graph(p, T, X)
    assert cost(p, T, X) == pytest.approx(graph.error(values), rel=1e-9)


@pytest.mark.parametrize("gauge_of", [lambda T0: Gauge(fixed=(0, 1)), _new_chain], ids=["two fixed", "new chain"])
def test_the_dense_solver_reaches_gtsams_minimum(gauge_of):
    """Both from the same start (0.5° and 1 cm off), iterated to convergence: the same cost to 1e-7 (measured
    2e-8; 4.7× under the start's) and the same poses to 0.005° and 0.2 mm (measured 0.0013° and 0.08 mm: the
    chain's flattest directions); fixed poses exactly where they started."""
    p, T0, X0, _ = _problem(gauge_of, rough=0.5)
    dense = solve_dense(p, T0, X0, 60, 1e-12)
    ref = solve_gtsam(p, T0, X0, 60, 1e-12)
    c_dense, c_ref = cost(p, dense.T_ref_from_cam, dense.points), cost(p, ref.T_ref_from_cam, ref.points)
    assert c_dense == pytest.approx(c_ref, rel=1e-7) and c_dense < 0.25 * cost(p, T0, X0)
    for k in range(len(T0)):
        assert geodesic_angle_deg(dense.T_ref_from_cam[k, :3, :3], ref.T_ref_from_cam[k, :3, :3]) < 0.005
        assert np.linalg.norm(dense.T_ref_from_cam[k, :3, 3] - ref.T_ref_from_cam[k, :3, 3]) < 2e-4
    for k in p.gauge.fixed:
        np.testing.assert_array_equal(dense.T_ref_from_cam[k], T0[k])


def test_from_a_rough_start_the_dense_solver_follows_gtsams_schedule():
    """A start 1° and 2 cm off, whose first Gauss–Newton steps raise the cost (landmarks triangulated from it
    move 100 m): on GTSAM's schedule the dense solver reaches GTSAM's basin (Marquardt's damping with Nielsen's
    update, as Ceres, stopped at 5.3× its cost)."""
    p, T0, X0, _ = _problem(lambda T0: Gauge(fixed=(0, 1)))
    dense = solve_dense(p, T0, X0, 20, 1e-6)
    ref = solve_gtsam(p, T0, X0, 20, 1e-6)
    assert cost(p, dense.T_ref_from_cam, dense.points) < 1.01 * cost(p, ref.T_ref_from_cam, ref.points)
    assert cost(p, dense.T_ref_from_cam, dense.points) < 0.12 * cost(p, T0, X0)


def test_gtsam_holds_the_scale_gauge_and_the_dense_solver_refuses_it():
    p, T0, X0, _ = _problem(_scale, rough=0.5)
    view, d = p.gauge.scale
    T = solve_gtsam(p, T0, X0, 20, 1e-6).T_ref_from_cam
    assert np.linalg.norm(T[view, :3, 3] - T[0, :3, 3]) == pytest.approx(d, rel=1e-6)
    with pytest.raises(ValueError, match="scale"):
        solve_dense(p, T0, X0, 20, 1e-6)


def test_a_scale_gauge_needs_a_fixed_view_and_no_priors():
    with pytest.raises(ValueError, match="fixed view"):
        Gauge(scale=(3, 1.0))
    with pytest.raises(ValueError, match="priors"):
        Gauge(fixed=(0,), priors=((3, np.eye(4), np.ones(6)),), scale=(3, 1.0))
