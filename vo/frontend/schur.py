"""The cost of a bundle adjustment and its two solvers: a dense Schur-complement Levenberg–Marquardt for the
windows, GTSAM's for the whole trajectory.

The cost is the GTSAM graph's (:func:`gtsam_graph`): one ``GenericProjectionFactorCal3_S2`` per observation
(pixel residual whitened by ``pixel_sigma``, Huber kernel on its norm; a point behind its camera costs a constant
2·fx, as GTSAM's factor does), plus the :class:`Gauge`'s terms. Poses are ``T_ref_from_cam`` ``(V, 4, 4)``,
perturbed on the right, ``T·Exp(ξ)`` with ``ξ = [ω, v]`` as GTSAM's ``Pose3``.

Why two: a window's problem (8–16 cameras, ~300 landmarks, ~4000 observations) spends ~20 ms an iteration in
GTSAM's elimination, most of it the bookkeeping of 300 small cliques, while eliminating the landmarks' 3×3 blocks
in one batch leaves one dense (6V)² Cholesky of the cameras (≈ 1 ms). Over a whole sequence (150+ cameras, tracks
of up to 150 views) the dense coupling grows as V·L and GTSAM's sparse elimination is the faster (new_tsukuba's
sequence adjustment: 1.7 against 4.5 s a pass). ``tests/test_bundle_solvers.py`` checks that both reach the
same minimum.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from vo.geometry import se3_inverse, se3_log

_TIGHT_SIGMA = 1e-6  # how GTSAM holds a fixed pose: a prior this tight (a hard constraint forces slow QR)


@dataclass(frozen=True)
class Gauge:
    """What holds an adjustment's gauge and scale: poses held where they start, soft pose priors, and the scale
    as the distance of one view's centre from the first fixed view's."""

    fixed: tuple[int, ...] = ()
    priors: tuple[tuple[int, np.ndarray, np.ndarray], ...] = ()  # (view, T_ref_from_cam, sigmas (6,) [ω, v])
    scale: tuple[int, float] | None = None  # (view, distance)

    def __post_init__(self):
        if self.scale is not None and (not self.fixed or self.priors):
            raise ValueError("a scale needs a fixed view and no pose priors (it is then a pure gauge)")


@dataclass(frozen=True)
class Problem:
    """Observations ``views (M,)``, ``landmarks (M,)`` (indices into the points) and ``pixels (M, 2)``."""

    K: np.ndarray  # (3, 3)
    views: np.ndarray
    landmarks: np.ndarray
    pixels: np.ndarray
    gauge: Gauge
    pixel_sigma: float
    huber_k: float


@dataclass(frozen=True)
class Solve:
    T_ref_from_cam: np.ndarray  # (V, 4, 4)
    points: np.ndarray  # (L, 3)
    iterations: int


def camera_points(T_ref_from_cam: np.ndarray, points: np.ndarray, views: np.ndarray, landmarks: np.ndarray):
    """Each observation's point in its camera ``(M, 3)``, and the cameras' ``R_cam_from_ref`` ``(V, 3, 3)``."""
    R_cw = T_ref_from_cam[:, :3, :3].transpose(0, 2, 1)
    t_cw = -np.einsum("vij,vj->vi", R_cw, T_ref_from_cam[:, :3, 3])
    return np.einsum("mij,mj->mi", R_cw[views], points[landmarks]) + t_cw[views], R_cw


def _whitened(p: Problem, pc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitened pixel residuals ``(M, 2)`` of the camera points, and which are in front of their camera."""
    front = pc[:, 2] > 0
    z = np.where(front, pc[:, 2], 1.0)
    uv = pc[:, :2] / z[:, None] * p.K[[0, 1], [0, 1]] + p.K[:2, 2]
    r = np.where(front[:, None], uv - p.pixels, 2.0 * p.K[0, 0]) / p.pixel_sigma
    return r, front


def retract(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Poses ``(V, 4, 4)`` moved by ``xi (V, 6)`` = [ω, v] on the right, ``T·Exp(ξ)``: GTSAM's ``Pose3`` chart.
    :func:`vo.geometry.se3_exp` in numpy: it runs at every step, and the torch round trip costs 1.4 ms."""
    w, v = xi[:, :3], xi[:, 3:]
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    Kx = np.zeros((len(xi), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    Kx -= Kx.transpose(0, 2, 1)
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1 - theta**2 / 6, np.sin(t) / t)
    b = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(t)) / t**2)
    c = np.where(small, 1.0 / 6 - theta**2 / 120, (t - np.sin(t)) / t**3)
    K2 = Kx @ Kx
    step = np.zeros_like(T)
    step[:, :3, :3] = np.eye(3) + a * Kx + b * K2
    step[:, :3, 3] = ((np.eye(3) + b * Kx + c * K2) @ v[:, :, None])[:, :, 0]
    step[:, 3, 3] = 1.0
    return T @ step


def cost(p: Problem, T: np.ndarray, X: np.ndarray) -> float:
    """The graph's error without its gauge terms: Σ Huber(|r|) over the observations, ½|r|² over the soft pose
    priors (fixed poses and the scale are held, not weighed)."""
    r, _ = _whitened(p, camera_points(T, X, p.views, p.landmarks)[0])
    e = np.linalg.norm(r, axis=1)
    k = p.huber_k
    total = float(np.where(e <= k, 0.5 * e**2, k * e - 0.5 * k**2).sum())
    for v, T_prior, sigmas in p.gauge.priors:
        total += 0.5 * float(np.sum((se3_log(se3_inverse(T_prior) @ T[v]) / sigmas) ** 2))
    return total


def _normal_equations(p: Problem, T: np.ndarray, X: np.ndarray):
    """The IRLS-weighted normal equations at ``(T, X)``: cameras ``A (6V, 6V)``, ``g_c (6V,)``; landmarks
    ``H_ll (L, 3, 3)``, ``g_l (L, 3)``; their coupling ``B (6V, 3L)``."""
    V, L = len(T), len(X)
    pc, R_cw = camera_points(T, X, p.views, p.landmarks)
    r, front = _whitened(p, pc)
    e = np.linalg.norm(r, axis=1)
    w = np.where(e <= p.huber_k, 1.0, p.huber_k / np.maximum(e, 1e-300))  # the Huber kernel's IRLS weight
    fx, fy = p.K[0, 0], p.K[1, 1]
    x, y, z = pc[:, 0], pc[:, 1], np.where(front, pc[:, 2], 1.0)
    J_pi = np.zeros((len(pc), 2, 3))  # d(pixel)/d(camera point), whitened; zero behind the camera (GTSAM too)
    J_pi[:, 0, 0], J_pi[:, 0, 2] = fx / z, -fx * x / z**2
    J_pi[:, 1, 1], J_pi[:, 1, 2] = fy / z, -fy * y / z**2
    J_pi *= (front / p.pixel_sigma)[:, None, None]
    # d(camera point)/dξ for T·Exp(ξ): [skew(pc), −I]; d(camera point)/dX = R_cam_from_ref.
    d_xi = np.zeros((len(pc), 3, 6))
    d_xi[:, 0, 1], d_xi[:, 0, 2] = -pc[:, 2], pc[:, 1]
    d_xi[:, 1, 0], d_xi[:, 1, 2] = pc[:, 2], -pc[:, 0]
    d_xi[:, 2, 0], d_xi[:, 2, 1] = -pc[:, 1], pc[:, 0]
    d_xi[:, :, 3:] = -np.eye(3)
    J = np.concatenate([J_pi @ d_xi, J_pi @ R_cw[p.views]], axis=2)  # (M, 2, 9): whitened [d/dξ | d/dX]
    wJt = (w[:, None, None] * J).transpose(0, 2, 1)
    H = wJt @ J  # (M, 9, 9)
    g = (wJt @ r[:, :, None])[:, :, 0]  # (M, 9)
    M = len(pc)
    one_hot = np.zeros((V, M))  # few cameras: their sums as one product
    one_hot[p.views, np.arange(M)] = 1.0
    H_cc = (one_hot @ H[:, :6, :6].reshape(M, 36)).reshape(V, 6, 6)
    g_c = one_hot @ g[:, :6]
    A = np.zeros((6 * V, 6 * V))
    for v in range(V):
        A[6 * v:6 * v + 6, 6 * v:6 * v + 6] = H_cc[v]
    H_ll = _scatter(p.landmarks, H[:, 6:, 6:].reshape(M, 9), L).reshape(L, 3, 3)
    g_l = _scatter(p.landmarks, g[:, 6:], L)
    # B[v, :, l, :] = the 6×3 block of the observation of l in v.
    B = _scatter(p.views * L + p.landmarks, H[:, :6, 6:].reshape(M, 18), V * L).reshape(V, L, 6, 3)
    g_c, B = g_c.reshape(6 * V), B.transpose(0, 2, 1, 3).reshape(6 * V, 3 * L)
    for v, T_prior, sigmas in p.gauge.priors:  # d Log(T_prior⁻¹·T·Exp(ξ))/dξ ≈ I near the prior
        rv = se3_log(se3_inverse(T_prior) @ T[v]) / sigmas
        s = slice(6 * v, 6 * v + 6)
        A[s, s] += np.diag(1.0 / sigmas**2)
        g_c[s] += rv / sigmas
    return A, g_c, H_ll, g_l, B


def _scatter(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Row sums ``(n, C)`` of ``values (M, C)`` by ``index (M,)`` (``np.add.at``, by one bincount: ~10× faster)."""
    C = values.shape[1]
    flat = (index[:, None] * C + np.arange(C)).reshape(-1)
    return np.bincount(flat, values.reshape(-1), n * C).reshape(n, C)


def solve_dense(p: Problem, T_init: np.ndarray, X_init: np.ndarray, max_iterations: int,
                relative_tolerance: float) -> Solve:
    """Levenberg–Marquardt with the landmarks eliminated, on GTSAM's schedule: damping λ·I from 1e-5, ×10 after a
    rejected step and ÷10 after an accepted one, a step accepted when it achieves more than 1e-3 of the decrease
    its quadratic model predicts. (Marquardt's diagonal damping with Nielsen's update, as Ceres, converged to
    another basin from rough starts: 5.3× GTSAM's cost on the test's chain.) Fixed poses stay where they
    start; a gauge's scale is GTSAM's to hold (:func:`solve_gtsam`). Stops when an accepted step lowers the cost
    by less than ``relative_tolerance`` of it, after ``max_iterations`` accepted steps, or when λ passes 1e5.
    Raises ``RuntimeError`` when the cameras' reduced system is singular at every damping."""
    if p.gauge.scale is not None:
        raise ValueError("the dense solver holds no scale gauge: solve it with solve_gtsam")
    T, X = np.array(T_init, np.float64), np.array(X_init, np.float64)
    V, L = len(T), len(X)
    free = np.ones((V, 6), bool)
    free[list(p.gauge.fixed)] = False
    free = free.reshape(-1)
    current = cost(p, T, X)
    lam, iterations, solved_once = 1e-5, 0, False
    while iterations < max_iterations:
        A, g_c, H_ll, g_l, B = _normal_equations(p, T, X)
        improved = False
        while lam <= 1e5:
            try:  # a landmark just in front of a camera can make its block singular, as the cameras' can be
                H_ll_inv = np.linalg.inv(H_ll + lam * np.eye(3))  # (L, 3, 3)
                BD = (B.reshape(-1, L, 3).transpose(1, 0, 2) @ H_ll_inv).transpose(1, 0, 2).reshape(-1, 3 * L)
                S = (A + lam * np.eye(len(A)) - BD @ B.T)[np.ix_(free, free)]  # the cameras' reduced system
                rhs = (-g_c + BD @ g_l.reshape(-1))[free]
                chol = np.linalg.cholesky(S)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            solved_once = True
            d_c = np.zeros(6 * V)
            d_c[free] = np.linalg.solve(chol.T, np.linalg.solve(chol, rhs))
            d_l = (H_ll_inv @ (-g_l - (B.T @ d_c).reshape(L, 3))[:, :, None])[:, :, 0]
            T_new, X_new = retract(T, d_c.reshape(V, 6)), X + d_l
            new = cost(p, T_new, X_new)
            # The model's decrease for the damped step h: ½ (λ|h|² − hᵀg).
            predicted = 0.5 * (lam * (d_c @ d_c + (d_l * d_l).sum()) - d_c @ g_c - (d_l * g_l).sum())
            if new < current and current - new > 1e-3 * predicted:
                decrease = (current - new) / max(current, 1e-300)
                T, X, current = T_new, X_new, new
                lam = max(lam / 10.0, 1e-10)
                improved = True
                break
            lam *= 10.0
        if not solved_once:
            raise RuntimeError("the cameras' reduced system is singular at every damping")
        if not improved:
            break
        iterations += 1
        if decrease < relative_tolerance:
            break
    return Solve(T, X, iterations)


def gtsam_graph(p: Problem, T: np.ndarray, X: np.ndarray) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The problem as a GTSAM factor graph and its values at ``(T, X)``: keys ``x<view>``, ``l<landmark>``; fixed
    poses are priors of sigma 1e-6, the scale a range factor as tight."""
    x_key = [gtsam.symbol("x", k) for k in range(len(T))]
    l_key = [gtsam.symbol("l", j) for j in range(len(X))]
    cal = gtsam.Cal3_S2(p.K[0, 0], p.K[1, 1], 0.0, p.K[0, 2], p.K[1, 2])
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(p.huber_k),
                                           gtsam.noiseModel.Isotropic.Sigma(2, p.pixel_sigma))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k, j, px in zip(p.views.tolist(), p.landmarks.tolist(), p.pixels, strict=True):
        graph.add(gtsam.GenericProjectionFactorCal3_S2(px, noise, x_key[k], l_key[j], cal))
    tight = gtsam.noiseModel.Isotropic.Sigma(6, _TIGHT_SIGMA)
    for k in p.gauge.fixed:
        graph.add(gtsam.PriorFactorPose3(x_key[k], gtsam.Pose3(T[k]), tight))
    for k, T_prior, sigmas in p.gauge.priors:
        graph.add(gtsam.PriorFactorPose3(x_key[k], gtsam.Pose3(T_prior), gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
    if p.gauge.scale is not None:
        view, d = p.gauge.scale
        graph.add(gtsam.RangeFactorPose3(x_key[p.gauge.fixed[0]], x_key[view], float(d),
                                         gtsam.noiseModel.Isotropic.Sigma(1, _TIGHT_SIGMA * d)))
    for k in range(len(T)):
        values.insert(x_key[k], gtsam.Pose3(T[k]))
    for j in range(len(X)):
        values.insert(l_key[j], gtsam.Point3(*X[j]))
    return graph, values


def solve_gtsam(p: Problem, T_init: np.ndarray, X_init: np.ndarray, max_iterations: int,
                relative_tolerance: float) -> Solve:
    """The problem (:func:`gtsam_graph`) under GTSAM's Levenberg–Marquardt (sparse elimination). Raises
    ``RuntimeError`` (GTSAM's) for an indeterminate system."""
    graph, values = gtsam_graph(p, T_init, X_init)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tolerance)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    V, L = len(T_init), len(X_init)
    return Solve(np.stack([result.atPose3(gtsam.symbol("x", k)).matrix() for k in range(V)]),
                 np.stack([result.atPoint3(gtsam.symbol("l", j)) for j in range(L)]).reshape(L, 3),
                 optimizer.iterations())


def solve(p: Problem, T_init: np.ndarray, X_init: np.ndarray, max_iterations: int, relative_tolerance: float,
          solver: str = "dense") -> Solve:
    """``solver``: "dense" (:func:`solve_dense`) or "gtsam" (:func:`solve_gtsam`)."""
    solvers = {"dense": solve_dense, "gtsam": solve_gtsam}
    if solver not in solvers:
        raise ValueError(f"solver must be dense or gtsam, got {solver!r}")
    return solvers[solver](p, T_init, X_init, max_iterations, relative_tolerance)
