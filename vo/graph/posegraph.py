"""The pose-graph back-end: GTSAM factors over camera poses, ISAM2 while streaming, Levenberg–Marquardt at the end.

Poses are keyed by frame index (``gtsam.symbol('x', i)``) and hold ``T_world_from_cam``. A relative measurement
``T_i_from_j`` becomes ``BetweenFactorPose3(x_i, x_j, T_i_from_j)``, whose error is
``Log(T_i_from_j⁻¹ · (T_world_from_i⁻¹ T_world_from_j))``. Sigmas follow GTSAM's tangent order:
``[rotation (rad) × 3, translation (m) × 3]`` (and ``log scale`` last for Sim(3)).

With ``GraphConfig.use_sim3`` every pose is a similarity ``x_world = s_i R_i x_cam + c_i`` (``gtsam.Similarity3``),
so a monocular scale drift can be spread along a loop; the poses come back as rigid ``T_world_from_cam`` with the
camera centre ``c_i`` and the scales separately (:meth:`PoseGraph.scales`).

ISAM2 factorises with QR by default: on a long odometry chain anchored by one prior, Cholesky forms the
information matrix and the marginal information of the newest poses falls below its round-off (with the
default sigmas a straight chain fails as "indeterminate" near pose 8000); QR works on the square root.

Every solve checks that each pose is tied to a prior through the graph (GTSAM's Levenberg–Marquardt damps a free
gauge silently instead of failing) and that the result is finite; any failure raises
:class:`vo.errors.SolverError`. After a failed incremental update the graph refuses further updates.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import Enum

import gtsam
import numpy as np

from vo.errors import SolverError

logger = logging.getLogger(__name__)

# Errors the gtsam wrapper raises for C++ exceptions (IndeterminantLinearSystem, missing keys, ...).
_GTSAM_ERRORS = (RuntimeError, ValueError, IndexError)


def pose_key(i: int) -> int:
    """The GTSAM key of the pose of frame ``i``."""
    return gtsam.symbol("x", int(i))


def frame_of_key(key: int) -> int:
    return int(gtsam.Symbol(key).index())


@dataclass(frozen=True)
class Huber:
    """Huber kernel on the whitened residual norm (GTSAM's block reweighting): weight 1 up to ``k``, ``k/‖r‖`` past it."""

    k: float = 3.5


class _Default(Enum):
    TOKEN = 0


FROM_CONFIG = _Default.TOKEN  # "use GraphConfig's value" for optional per-factor arguments


class Factorization(Enum):
    """ISAM2's linear solver. CHOLESKY is a little faster but fails on long chains (see the module docstring)."""

    QR = "QR"
    CHOLESKY = "CHOLESKY"


@dataclass(frozen=True)
class GraphConfig:
    """Noise, robust kernel and solver settings of a :class:`PoseGraph`. Sigmas: [rot (rad) × 3, trans (m) × 3]."""

    prior_sigmas: tuple[float, ...] = (1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3)
    between_sigmas: tuple[float, ...] = (0.02, 0.02, 0.02, 0.05, 0.05, 0.05)
    # √χ²₆(0.95) ≈ 3.55: a 6-D inlier residual passes unweighted 95 % of the time. None: plain Gaussian factors.
    huber_k: float | None = 3.5
    use_sim3: bool = False
    prior_log_scale_sigma: float = 1e-3  # Sim(3) only: appended to prior sigmas given with 6 entries
    between_log_scale_sigma: float = 0.05  # Sim(3) only: appended to between sigmas given with 6 entries
    isam2_factorization: Factorization = Factorization.QR
    relinearize_threshold: float = 0.01  # ISAM2: relinearise a variable whose delta exceeds this
    # ISAM2: look for variables to relinearise every this many updates. A look costs O(graph), so doing it at
    # every update makes the update time grow with the graph; update(extra_steps=k) forces it when needed.
    relinearize_skip: int = 10
    # ISAM2 reports the graph error before and after each update (costs O(graph) per update).
    evaluate_error: bool = False
    lm_max_iterations: int = 100
    lm_relative_error_tol: float = 1e-10
    lm_absolute_error_tol: float = 1e-10

    def __post_init__(self):
        dim = 6
        for name in ("prior_sigmas", "between_sigmas"):
            s = np.asarray(getattr(self, name), dtype=np.float64)
            if s.shape not in ((dim,), (dim + 1,)) or not (np.isfinite(s).all() and (s > 0).all()):
                raise ValueError(
                    f"GraphConfig.{name} must be 6 (or 7 for Sim(3)) positive sigmas, got {tuple(s)}"
                )
        if self.huber_k is not None and not self.huber_k > 0:
            raise ValueError(f"GraphConfig.huber_k must be > 0 or None, got {self.huber_k}")
        if self.relinearize_skip < 1 or self.lm_max_iterations < 1:
            raise ValueError("GraphConfig.relinearize_skip and lm_max_iterations must be >= 1")


@dataclass(frozen=True)
class SolveStats:
    """What one solve did. ``error_*`` is GTSAM's graph error (½ Σ whitened², robust-weighted); None if not computed."""

    method: str  # "isam2" or "lm"
    n_poses: int
    n_factors: int
    error_before: float | None
    error_after: float | None
    iterations: int  # LM iterations, or ISAM2 update steps
    relinearized: int  # ISAM2: variables relinearised (0 for LM)
    seconds: float


@dataclass
class _Components:
    """Union–find over pose keys; tracks which connected components hold a prior (fix the gauge)."""

    parent: dict[int, int] = field(default_factory=dict)
    anchored: dict[int, bool] = field(default_factory=dict)  # root → has a prior
    free_roots: set[int] = field(default_factory=set)

    def add(self, key: int) -> None:
        if key not in self.parent:
            self.parent[key] = key
            self.anchored[key] = False
            self.free_roots.add(key)

    def find(self, key: int) -> int:
        root = key
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[key] != root:  # path compression
            self.parent[key], key = root, self.parent[key]
        return root

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return
        self.parent[rb] = ra
        if self.anchored.pop(rb):
            self.anchor(ra)
        self.free_roots.discard(rb)

    def anchor(self, key: int) -> None:
        root = self.find(key)
        self.anchored[root] = True
        self.free_roots.discard(root)


def _sigmas(sigmas: Sequence[float] | np.ndarray, dim: int, log_scale_sigma: float, name: str) -> np.ndarray:
    s = np.asarray(sigmas, dtype=np.float64).reshape(-1)
    if dim == 7 and s.shape == (6,):
        s = np.append(s, log_scale_sigma)
    if s.shape != (dim,) or not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError(
            f"{name} must be {dim} positive finite sigmas [rot×3, trans×3{', log s' if dim == 7 else ''}], got {s}"
        )
    return s


def _check_transform(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{name} must be a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation is not a proper rotation")
    return T


class PoseGraph:
    """Camera poses (``T_world_from_cam``) and their factors, solved incrementally by ISAM2 and in batch by LM.

    Typical use per window: :meth:`add_initial` for new frames, :meth:`add_between` for the measured relative
    poses, :meth:`update`; at the end :meth:`optimize_batch`. :meth:`estimate` returns the latest solution.
    """

    def __init__(self, config: GraphConfig | None = None):
        self.config = config or GraphConfig()
        self._dim = 7 if self.config.use_sim3 else 6
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.evaluateNonlinearError = self.config.evaluate_error
        params.setFactorization(Factorization(self.config.isam2_factorization).value)
        self._isam = gtsam.ISAM2(params)
        self._graph = gtsam.NonlinearFactorGraph()  # every factor, for the batch solve
        self._initial = gtsam.Values()  # every initial guess
        self._new_factors = gtsam.NonlinearFactorGraph()  # not yet given to ISAM2
        self._new_values = gtsam.Values()
        self._new_keys: set[int] = set()  # keys of _new_values
        self._in_isam: set[int] = set()
        self._keys_with_factors: set[int] = set()
        self._components = _Components()
        self._edges: list[tuple[int, int]] = []
        self._measured: list[tuple[np.ndarray, np.ndarray]] = []  # per edge: T_i_from_j (4, 4), sigmas (6,)
        self._priors: list[int] = []
        self._latest: gtsam.Values | None = None  # result of the last batch solve (None: ask ISAM2)
        self._broken: str | None = None
        self.last_stats: SolveStats | None = None

    # ----------------------------------------------------------------------------------------- values

    def _to_gtsam(self, T: np.ndarray, scale: float):
        R, t = T[:3, :3], T[:3, 3]
        if self._dim == 7:
            if not (math.isfinite(scale) and scale > 0):
                raise ValueError(f"scale must be positive and finite, got {scale}")
            # gtsam.Similarity3(R, t', s) maps x ↦ s(R x + t'), so the translation of x ↦ s R x + t is t' = t / s.
            return gtsam.Similarity3(gtsam.Rot3(R), t / scale, float(scale))
        if scale != 1.0:
            raise ValueError("scale is only meaningful with GraphConfig.use_sim3")
        return gtsam.Pose3(gtsam.Rot3(R), t)

    def _from_values(self, values: gtsam.Values, key: int) -> tuple[np.ndarray, float]:
        T = np.eye(4)
        if self._dim == 7:
            S = values.atSimilarity3(key)
            s = float(S.scale())
            T[:3, :3] = S.rotation().matrix()
            T[:3, 3] = s * np.asarray(S.translation())
            return T, s
        P = values.atPose3(key)
        return P.matrix(), 1.0

    def add_initial(self, i: int, T_world_from_cam: np.ndarray, scale: float = 1.0) -> None:
        """Initial guess of the pose of frame ``i`` (``scale``: its local map scale, Sim(3) only)."""
        key = pose_key(i)
        if key in self._new_keys or key in self._in_isam:
            raise ValueError(f"pose {i} already has an initial value")
        value = self._to_gtsam(_check_transform(T_world_from_cam, "T_world_from_cam"), scale)
        self._new_values.insert(key, value)
        self._initial.insert(key, value)
        self._new_keys.add(key)
        self._components.add(key)

    # ----------------------------------------------------------------------------------------- factors

    def _noise(self, sigmas, log_scale_sigma: float, robust, name: str):
        base = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(sigmas, self._dim, log_scale_sigma, name))
        if robust is FROM_CONFIG:
            robust = Huber(self.config.huber_k) if self.config.huber_k is not None else None
        if robust is None:
            return base
        if not isinstance(robust, Huber) or not robust.k > 0:
            raise ValueError(f"robust must be a Huber(k > 0) or None, got {robust!r}")
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(robust.k), base)

    def _require_initial(self, i: int) -> int:
        key = pose_key(i)
        if key not in self._new_keys and key not in self._in_isam:
            raise ValueError(
                f"pose {i} is used by a factor but has no initial value (call add_initial first)"
            )
        return key

    def add_prior(self, i: int, T_world_from_cam: np.ndarray, sigmas=None, scale: float = 1.0) -> None:
        """Anchor frame ``i`` at ``T_world_from_cam`` (and ``scale``, Sim(3)); ``sigmas`` default to the config's."""
        key = self._require_initial(i)
        value = self._to_gtsam(_check_transform(T_world_from_cam, "T_world_from_cam"), scale)
        noise = self._noise(
            self.config.prior_sigmas if sigmas is None else sigmas,
            self.config.prior_log_scale_sigma,
            None,
            "sigmas",
        )
        factor = (gtsam.PriorFactorSimilarity3 if self._dim == 7 else gtsam.PriorFactorPose3)(
            key, value, noise
        )
        self._push(factor)
        self._components.anchor(key)
        self._priors.append(int(i))

    def add_between(
        self,
        i: int,
        j: int,
        T_i_from_j: np.ndarray,
        sigmas=None,
        robust: Huber | None | _Default = FROM_CONFIG,
        scale: float = 1.0,
    ) -> None:
        """A measured relative pose ``T_i_from_j`` (= T_world_from_i⁻¹ T_world_from_j) between frames i and j.

        ``sigmas``: (6,) [rot (rad) × 3, trans (m) × 3] (Sim(3): (7,) with log scale last, or (6,) plus the
        config's log-scale sigma); default: the config's. ``robust``: ``Huber(k)``, ``None`` for a Gaussian, or
        the config's kernel. ``scale`` (Sim(3) only): the scale of frame j's map in frame i's units.
        """
        if i == j:
            raise ValueError(f"a between factor needs two different poses, got {i} twice")
        ki, kj = self._require_initial(i), self._require_initial(j)
        T = _check_transform(T_i_from_j, "T_i_from_j")
        noise = self._noise(
            self.config.between_sigmas if sigmas is None else sigmas,
            self.config.between_log_scale_sigma,
            robust,
            "sigmas",
        )
        measured = self._to_gtsam(T, scale)
        cls = gtsam.BetweenFactorSimilarity3 if self._dim == 7 else gtsam.BetweenFactorPose3
        self._push(cls(ki, kj, measured, noise))
        self._components.union(ki, kj)
        self._edges.append((int(i), int(j)))
        sig = _sigmas(self.config.between_sigmas if sigmas is None else sigmas, self._dim,
                      self.config.between_log_scale_sigma, "sigmas")
        self._measured.append((T.copy(), sig[:6].copy()))

    def _push(self, factor) -> None:
        self._new_factors.add(factor)
        self._graph.add(factor)
        self._keys_with_factors.update(factor.keys())

    # ----------------------------------------------------------------------------------------- queries

    def edges(self) -> list[tuple[int, int]]:
        """Frame pairs (i, j) of every between factor, in the order they were added."""
        return list(self._edges)

    def measurements(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """Every between factor as ``(i, j, T_i_from_j (4, 4), sigmas (6,) [rot (rad), trans (m)])``, in the order
        of :meth:`edges`; the rigid part of a Sim(3) measurement, the Gaussian sigmas under any robust kernel."""
        return [(i, j, T.copy(), s.copy()) for (i, j), (T, s) in zip(self._edges, self._measured, strict=True)]

    def priors(self) -> list[int]:
        return list(self._priors)

    @property
    def num_poses(self) -> int:
        return self._initial.size()

    @property
    def num_factors(self) -> int:
        return self._graph.size()

    def _current_values(self) -> gtsam.Values:
        if self._latest is not None:
            return self._latest
        if not self._in_isam:
            raise SolverError("no solution yet: call update() or optimize_batch() first")
        try:
            return self._isam.calculateEstimate()
        except _GTSAM_ERRORS as e:
            raise SolverError(f"ISAM2 could not compute its estimate: {_reason(e)}") from e

    def estimate(self) -> dict[int, np.ndarray]:
        """The latest solution: frame index → ``T_world_from_cam`` (4, 4) float64 (rigid; see :meth:`scales`)."""
        values = self._current_values()
        out = {}
        for key in values.keys():
            T, _ = self._from_values(values, key)
            if not np.isfinite(T).all():
                raise SolverError(f"the solution of pose {frame_of_key(key)} is not finite")
            out[frame_of_key(key)] = T
        return out

    def scales(self) -> dict[int, float]:
        """Sim(3) only: frame index → the solved scale s_i of its local map."""
        if self._dim != 7:
            raise ValueError("scales() needs GraphConfig.use_sim3")
        values = self._current_values()
        return {frame_of_key(k): self._from_values(values, k)[1] for k in values.keys()}

    def pose(self, i: int) -> np.ndarray:
        """``T_world_from_cam`` of frame ``i`` in the latest solution (cheap: one variable)."""
        key = pose_key(i)
        if self._latest is not None and self._latest.exists(key):
            return self._from_values(self._latest, key)[0]
        if key not in self._in_isam:
            raise KeyError(f"pose {i} has not been solved yet")
        try:
            v = (
                self._isam.calculateEstimateSimilarity3(key)
                if self._dim == 7
                else self._isam.calculateEstimatePose3(key)
            )
        except _GTSAM_ERRORS as e:
            raise SolverError(f"ISAM2 could not compute pose {i}: {_reason(e)}") from e
        tmp = gtsam.Values()
        tmp.insert(key, v)
        return self._from_values(tmp, key)[0]

    # ----------------------------------------------------------------------------------------- solving

    def _check_constrained(self, new_keys: Iterable[int]) -> None:
        unused = [frame_of_key(k) for k in new_keys if k not in self._keys_with_factors]
        if unused:
            raise SolverError(f"pose {min(unused)} has an initial value but no factor: it is unconstrained")
        free = self._components.free_roots
        if free:
            example = min(frame_of_key(k) for k in free)
            raise SolverError(
                f"pose {example} is not tied to any prior ({len(free)} unanchored group(s) of poses): "
                "the graph has a free gauge; add a prior"
            )

    def update(self, extra_steps: int = 0) -> SolveStats:
        """Give ISAM2 the factors and values added since the last update, then ``extra_steps`` more ISAM2 steps.

        The extra steps add nothing and relinearise every variable whose delta exceeds the threshold, whatever
        ``relinearize_skip`` says: call ``update(extra_steps=k)`` to converge (e.g. after a loop closure).

        Raises :class:`SolverError` on an unconstrained pose, a GTSAM failure or a non-finite result.
        """
        if self._broken:
            raise SolverError(f"the pose graph is unusable after an earlier failure: {self._broken}")
        start = time.perf_counter()
        self._check_constrained(self._new_keys)
        new_keys = list(self._new_keys)
        try:
            result = self._isam.update(self._new_factors, self._new_values)
            relinearized = result.getVariablesRelinearized()
            err_before = result.getErrorBefore() if self.config.evaluate_error else None
            err_after = result.getErrorAfter() if self.config.evaluate_error else None
            for _ in range(extra_steps):
                result = self._isam.update(force_relinearize=True)
                relinearized += result.getVariablesRelinearized()
                err_after = result.getErrorAfter() if self.config.evaluate_error else None
        except _GTSAM_ERRORS as e:
            self._broken = _reason(e)
            raise SolverError(f"ISAM2 update failed: {self._broken}") from e
        self._in_isam |= self._new_keys
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._new_keys = set()
        self._latest = None
        for key in new_keys:  # the poses this update is about; a full check would cost O(graph) per update
            T = self.pose(frame_of_key(key))
            if not np.isfinite(T).all():
                self._broken = f"non-finite pose {frame_of_key(key)}"
                raise SolverError(f"ISAM2 update gave a non-finite pose {frame_of_key(key)}")
        self.last_stats = SolveStats(
            "isam2", self.num_poses, self.num_factors, err_before, err_after, 1 + extra_steps, relinearized,
            time.perf_counter() - start,
        )  # fmt: skip
        logger.debug("ISAM2 update: %d new poses, %s", len(new_keys), self.last_stats)
        return self.last_stats

    def optimize_batch(self) -> SolveStats:
        """Levenberg–Marquardt over the whole graph, from the ISAM2 estimate (initial guesses for poses it lacks).

        The result becomes :meth:`estimate` (until the next :meth:`update`, which returns to ISAM2's own
        estimate). Raises :class:`SolverError` as :meth:`update` does.
        """
        start = time.perf_counter()
        self._check_constrained(self._new_keys)
        if self._graph.size() == 0:
            raise SolverError("the pose graph has no factors")
        initial = gtsam.Values()
        if self._in_isam and not self._broken:
            try:
                start_values = self._latest if self._latest is not None else self._isam.calculateEstimate()
            except _GTSAM_ERRORS as e:
                raise SolverError(f"ISAM2 could not compute its estimate: {_reason(e)}") from e
        else:
            start_values = self._latest if self._latest is not None else self._initial
        for key in self._initial.keys():
            src = start_values if start_values.exists(key) else self._initial
            if self._dim == 7:
                initial.insert(key, src.atSimilarity3(key))
            else:
                initial.insert(key, src.atPose3(key))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.lm_max_iterations)
        params.setRelativeErrorTol(self.config.lm_relative_error_tol)
        params.setAbsoluteErrorTol(self.config.lm_absolute_error_tol)
        try:
            error_before = self._graph.error(initial)
            optimizer = gtsam.LevenbergMarquardtOptimizer(self._graph, initial, params)
            result = optimizer.optimize()
            error_after = self._graph.error(result)
            iterations = optimizer.iterations()
        except _GTSAM_ERRORS as e:
            raise SolverError(f"Levenberg–Marquardt failed: {_reason(e)}") from e
        if not math.isfinite(error_after):
            raise SolverError(
                f"Levenberg–Marquardt ended with a non-finite error (start error {error_before})"
            )
        for key in result.keys():
            if not np.isfinite(self._from_values(result, key)[0]).all():
                raise SolverError(f"Levenberg–Marquardt gave a non-finite pose {frame_of_key(key)}")
        self._latest = result
        self.last_stats = SolveStats(
            "lm",
            self.num_poses,
            self.num_factors,
            error_before,
            error_after,
            iterations,
            0,
            time.perf_counter() - start,
        )
        logger.debug("batch LM: %s", self.last_stats)
        return self.last_stats

    def error(self) -> float:
        """GTSAM's graph error at the latest solution (O(graph))."""
        return float(self._graph.error(self._current_values()))


def _reason(e: BaseException) -> str:
    text = " ".join(str(e).split())
    # GTSAM's indeterminant-system message is long; its first sentence says what and where.
    return (text.split(". ")[0] if len(text) > 200 else text) or e.__class__.__name__
