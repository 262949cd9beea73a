"""Local bundle adjustment over each window, usable with every window estimator (``--refine ba``).

:class:`BundleAdjustedEstimator` wraps an estimator: its window poses are the initial values; landmarks are the
feature tracks seen in at least ``min_views`` frames of the window (the estimator's own tracks when it has them,
KLT tracks otherwise), triangulated from the initial poses. The problem is GTSAM's graph of camera poses
(``Pose3``, camera to reference) and landmarks (``Point3``) with one ``GenericProjectionFactorCal3_S2`` (Huber
kernel) per observation, solved by the dense Schur-complement LM of :mod:`vo.frontend.schur` (the windows) or
by GTSAM (the sequence).

Gauge and scale: the adjuster keeps its own chain of refined poses. A window's frames that an earlier window
already refined (the overlap, ≥ 2 frames with the default stride) enter the graph as constants, and the window's
initial poses are brought onto them by a similarity first, so the new frames and landmarks take their scale from
the frames already adjusted, through the shared tracks, instead of from a per-window fit. The first window fixes
its first pose and softly holds the last, which sets its scale.

Context: a window on the chain is adjusted twice. The second pass starts from the first's poses and adds, as
constants, the ``context_frames`` refined frames before the window, whose tracks give the landmarks a longer
baseline than the window's own 8 frames (every frame is a keyframe for the network, and an 8-frame baseline
left the adjustment's own floor at 0.49 % of new_tsukuba's path from ground-truth window poses). It starts from
the first pass because the longer tracks gate a rough estimator's poses badly (the network's poses straight
into the second pass: new_tsukuba 0.46 → 0.81 %, through the first pass: 0.32 %).

PnP start: a window frame whose estimator pose the held frames' tracks contradict (median reprojection over
``max_init_error_px``) starts the adjustment from PnP on those tracks (:func:`place_by_pnp`); so does a frame
between keyframes in the sequence adjustment, which would otherwise start at the pose interpolated between
them. Landmarks are gated on the initial poses, so a frame that starts pixels off keeps only the few tracks
that fit it and stays near its wrong pose: on a walk with a keyframe every second frame, one window's 2° bend
was carried through the windows after it (3.10 % of the path; with the PnP start 0.62 %, and 2.88 → 0.19 %
after the sequence adjustment).

Windows the estimator could not determine (``quality`` not OK) pass through untouched.

:class:`SequenceAdjuster` is the same adjustment once over the whole run at its end (``--sequence-ba``): every
frame of the pose graph's trajectory, every track seen in ≥ ``min_views`` frames, the first pose fixed and the
scale by its distance to the farthest frame. The windows' adjustments see 16 frames; over the whole sequence the
long tracks tie frames 100 apart, which no window holds (new_tsukuba 0.32 → 0.14 % of the path).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np

from vo.frames import Frame
from vo.frontend.geometry import absolute_pose
from vo.frontend.schur import Gauge, Problem, camera_points, solve
from vo.frontend.tracks import KLTTracker, TrackerConfig, Tracks
from vo.geometry import Sim3, orthonormalised_pose, se3_inverse, umeyama_alignment
from vo.odometry import WindowEstimate, WindowQuality

log = logging.getLogger(__name__)


@dataclass
class BundleConfig:
    pixel_sigma: float = 1.0
    huber_k: float = 1.345  # in sigmas
    min_views: int = 3
    max_landmarks: int = 300  # the longest tracks
    max_init_error_px: float = 3.0
    min_landmarks: int = 50  # triangulated landmarks reprojecting worse than this are left out
    min_frame_landmarks: int = 20  # a frame the gate leaves fewer takes its best-fitting tracks up to this many
    max_iterations: int = 8  # per pass
    relative_tolerance: float = 1e-4
    outlier_px: float = 2.0  # observations further off after the first pass are dropped for the second
    context_frames: int = 8  # refined frames before a window held as constants in its second pass (0: none)
    solver: str = "dense"  # "dense" (Schur-complement LM) or "gtsam"; the sequence adjustment's is GTSAM's (schur.py)
    pnp_start: bool = True  # a pose the held frames' tracks contradict starts from PnP on them (place_by_pnp)


def triangulate_tracks(K: np.ndarray, T_cam_from_ref: np.ndarray, obs: list[tuple[np.ndarray, np.ndarray]]):
    """Linear multi-view triangulation. ``T_cam_from_ref`` ``(V, 4, 4)``; ``obs`` per landmark ``(views (m,),
    pixels (m, 2))``. Returns points ``(L, 3)`` in the reference frame and their worst reprojection error (px)
    (inf for a point behind a camera or at infinity)."""
    L = len(obs)
    X = np.zeros((L, 3))
    if L == 0:
        return X, np.zeros(0)
    P = K @ T_cam_from_ref[:, :3]  # (V, 3, 4)
    m = np.array([len(views) for views, _ in obs])
    track = np.repeat(np.arange(L), m)  # (M,) the landmark of each observation
    slot = np.arange(len(track)) - np.repeat(np.cumsum(m) - m, m)  # its place among the landmark's views
    views = np.concatenate([views for views, _ in obs])
    px = np.concatenate([pixels for _, pixels in obs])
    Pv = P[views]  # (M, 3, 4)
    # Each landmark's DLT rows, zero-padded to the most views (zero rows leave the null vector as it is).
    A = np.zeros((L, 2 * int(m.max()), 4))
    A[track, 2 * slot] = px[:, :1] * Pv[:, 2] - Pv[:, 0]
    A[track, 2 * slot + 1] = px[:, 1:] * Pv[:, 2] - Pv[:, 1]
    # Thin SVD: the full one also builds each landmark's (2m)² U, 14 of new_tsukuba's 19 s sequence adjustment.
    h = np.linalg.svd(A, full_matrices=False)[2][:, -1]  # (L, 4)
    finite = np.abs(h[:, 3]) >= 1e-12
    X[finite] = h[finite, :3] / h[finite, 3:]
    x = np.einsum("mij,mj->mi", Pv, np.concatenate([X[track], np.ones((len(track), 1))], axis=1))  # (M, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.where(x[:, 2] > 0, np.linalg.norm(x[:, :2] / x[:, 2:] - px, axis=1), np.inf)
    worst = np.full(L, -np.inf)
    np.maximum.at(worst, track, err)
    worst[~finite] = np.inf
    return X, worst


def tracks_of(tracks: Tracks, frame_ids: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every track seen in ``frame_ids``, as ``(views (m,) — places in frame_ids, pixels (m, 2))``, in the order of
    their first observation."""
    return identified_tracks_of(tracks, frame_ids)[1]


def identified_tracks_of(tracks: Tracks, frame_ids: list[int]) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """:func:`tracks_of` with the tracks' ids ``(L,)``."""
    obs = [tracks.observations(i) for i in frame_ids]
    tid = np.concatenate([t for t, _ in obs]) if obs else np.zeros(0, np.int64)
    if not len(tid):
        return tid, []
    pts = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for _, p in obs])
    view = np.repeat(np.arange(len(frame_ids)), [len(t) for t, _ in obs])
    order = np.argsort(tid, kind="stable")  # by track, each track's views in frame order
    starts = np.flatnonzero(np.r_[True, tid[order][1:] != tid[order][:-1]])
    groups = np.split(order, starts[1:])
    groups.sort(key=lambda g: g[0])  # the order of the first observation (a stable sort keeps the ties' order)
    return tid[[g[0] for g in groups]], [(view[g], pts[g]) for g in groups]


def bundle_adjust(K: np.ndarray, T_init: np.ndarray, tracks: list[tuple[np.ndarray, np.ndarray]], gauge: Gauge,
                  cfg: BundleConfig) -> tuple[np.ndarray | None, dict]:
    """Poses ``T_ref_from_cam`` ``(V, 4, 4)`` and landmarks adjusted from ``T_init`` over ``tracks`` (as
    :func:`tracks_of`), with ``gauge`` holding gauge and scale. Landmarks are triangulated from the initial poses and
    kept when they reproject within ``max_init_error_px`` (the better-fitting half when fewer than ``min_landmarks``
    do), and a frame left with fewer than ``min_frame_landmarks`` takes its best-fitting other tracks
    (:func:`_covering`); a second pass drops the observations the first left ``outlier_px`` off. Returns None for the
    poses with fewer than 20 landmarks; raises ``RuntimeError`` (its ``stats`` attribute set) for an indeterminate
    system."""
    c = cfg
    V = len(T_init)
    X, worst = triangulate_tracks(K, np.stack([se3_inverse(T) for T in T_init]), tracks)
    good = np.flatnonzero(worst < c.max_init_error_px)
    if len(good) < c.min_landmarks:  # rough initial poses (a network's): the better-fitting half instead
        finite = np.flatnonzero(np.isfinite(worst))
        good = finite[np.argsort(worst[finite])[: max(len(finite) // 2, min(len(finite), c.min_landmarks))]]
    good = _covering(tracks, worst, good, V, c.min_frame_landmarks)
    stats = {"landmarks": float(len(good))}
    if len(good) < 20:
        return None, {**stats, "reproj_before_px": float("nan"), "reproj_after_px": float("nan")}
    m = np.array([len(tracks[j][0]) for j in good])
    problem = Problem(np.asarray(K, np.float64), np.concatenate([tracks[j][0] for j in good]),
                      np.repeat(np.arange(len(good)), m), np.concatenate([tracks[j][1] for j in good]),
                      gauge, c.pixel_sigma, c.huber_k)
    n_obs = len(problem.views)
    T, X = np.asarray(T_init, np.float64), X[good]
    before = _reprojection_rms(_reprojection_errors(problem, T, X))
    stats["reproj_before_px"] = before

    def run(p: Problem, T: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = solve(p, T, X, c.max_iterations, c.relative_tolerance, c.solver)
        stats["iterations"] = stats.get("iterations", 0.0) + out.iterations  # both passes
        return out.T_ref_from_cam, out.points

    try:
        T, X = run(problem, T, X)
        # Second pass without the observations the first left far off (tracks that slid along an edge).
        keep = _reprojection_errors(problem, T, X) < c.outlier_px
        if (~keep).any() and keep.sum() >= 40:
            seen = np.unique(problem.landmarks[keep])
            renumber = np.full(len(X), -1)
            renumber[seen] = np.arange(len(seen))
            problem = replace(problem, views=problem.views[keep], landmarks=renumber[problem.landmarks[keep]],
                              pixels=problem.pixels[keep])
            T, X = run(problem, T, X[seen])
    except RuntimeError as err:
        err.stats = {**stats, "reproj_after_px": before}
        raise
    after = _reprojection_rms(_reprojection_errors(problem, T, X))
    stats.update(reproj_after_px=after, outliers=float(n_obs - len(problem.views)),
                 observations=float(len(problem.views)))
    return T, stats


class BundleAdjustedEstimator:
    """``inner``'s window poses refined by a local bundle adjustment (see the module docstring)."""

    def __init__(self, inner, config: BundleConfig | None = None):
        self.inner = inner
        self.window_size = inner.window_size
        self.cfg = config or BundleConfig()
        self._own_tracker = getattr(inner, "tracks", None) is None
        self._keep_tracks = False  # a SequenceAdjuster shares the own tracker's tracks (share_tracks)
        self.tracker = KLTTracker(TrackerConfig()) if self._own_tracker else None
        self.tracks = inner.tracks if not self._own_tracker else self.tracker.tracks
        self._last_index: int | None = None
        self._T_ref_from_cam: dict[int, np.ndarray] = {}  # refined poses so far, in the adjuster's chain frame
        self.windows: list[dict[str, float]] = []  # per window: before/after reprojection error, sizes, time
        self.warnings: list[str] = getattr(inner, "warnings", [])

    def observe(self, frame: Frame) -> None:
        if not self._own_tracker:
            self.inner.observe(frame)
        elif self._last_index is None or frame.index > self._last_index:
            self.tracker.process(frame.index, frame.image)
            self._last_index = frame.index

    def __getattr__(self, name):  # is_keyframe and the like come from the wrapped estimator
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def estimate(self, frames: list[Frame]) -> WindowEstimate:
        for f in frames:
            self.observe(f)
        est = self.inner.estimate(frames)
        if self._own_tracker and not self._keep_tracks:  # the context frames keep their tracks
            self.tracks.forget_before(min([frames[0].index, *self._T_ref_from_cam]))
        if est.quality is not WindowQuality.OK:
            return est
        t0 = time.perf_counter()
        ids = [f.index for f in frames]
        refined, stats = self._adjust(frames, np.asarray(est.T_win_from_cam, np.float64))
        context = self._context(ids)
        if refined is not None and context:
            again, stats_ctx = self._adjust(frames, orthonormalised_pose(refined), context)
            if again is not None:
                # Before and after stay the first pass's (one problem, the estimator's poses against the adjusted
                # ones); the second pass's error is over more observations, the context's too.
                refined = again
                stats.update(context_frames=stats_ctx["context_frames"], reproj_context_px=stats_ctx["reproj_after_px"],
                             context_landmarks=stats_ctx["landmarks"])
        if refined is not None:
            refined = orthonormalised_pose(refined)
            self._remember(ids, refined)
        stats["time_ms"] = 1000.0 * (time.perf_counter() - t0)
        if refined is not None:
            if est.landmarks is not None and len(est.landmarks.ids):
                # The estimator's points follow its poses into the adjusted frame (a similarity on the centres).
                try:
                    sim = umeyama_alignment(est.T_win_from_cam[:, :3, 3], refined[:, :3, 3])
                    est.landmarks.points_win = sim.scale * est.landmarks.points_win @ sim.R.T + sim.t
                except ValueError:
                    est.landmarks = None
            est.T_win_from_cam = refined
        self.windows.append(stats)
        est.refine = {k: float(v) for k, v in stats.items()}
        est.timings = {**est.timings, "bundle": stats["time_ms"] / 1000.0}
        return est

    def share_tracks(self) -> Tracks | None:
        """The own KLT tracker's tracks, from now on kept for the whole run; None when the tracks are the wrapped
        estimator's (it forgets them)."""
        if not self._own_tracker:
            return None
        self._keep_tracks = True
        return self.tracks

    def _initial(self, ids: list[int], T_win: np.ndarray) -> tuple[np.ndarray, list[int]]:
        """Window poses mapped into the chain frame, and the indices of the frames held fixed.

        With ≥ 2 frames already refined: the rotation and position of the first of them, and the least-squares
        scale of the window's relative translations on them (centres along a road are nearly collinear, so a
        similarity from centres alone would leave the roll free). Otherwise the window starts the chain (or
        re-anchors it on its one known frame) with its span scaled to 1.
        """
        fixed = [k for k, i in enumerate(ids) if i in self._T_ref_from_cam]
        a = fixed[0] if fixed else 0
        T_a = self._T_ref_from_cam[ids[a]] if fixed else np.eye(4)
        if len(fixed) >= 2:
            R, s = _rotation_and_scale(T_win[fixed], np.stack([self._T_ref_from_cam[ids[k]] for k in fixed]), 0)
            if not s > 0:
                s, fixed = 1.0, fixed[:1]
        else:
            fixed = fixed[:1]
            R = T_a[:3, :3] @ T_win[a, :3, :3].T
            s = 1.0 / max(np.linalg.norm(T_win[:, :3, 3] - T_win[a, :3, 3], axis=1).max(), 1e-12)
        out = np.empty_like(T_win)
        for k in range(len(ids)):
            out[k] = np.eye(4)
            out[k, :3, :3] = R @ T_win[k, :3, :3]
            out[k, :3, 3] = T_a[:3, 3] + s * R @ (T_win[k, :3, 3] - T_win[a, :3, 3])
        for k in fixed:
            out[k] = self._T_ref_from_cam[ids[k]] if ids[k] in self._T_ref_from_cam else out[k]
        return out, fixed

    def _context(self, ids: list[int]) -> list[int]:
        """The refined frames before a window on the chain (≥ 2 of its frames refined) whose tracks are kept."""
        if sum(i in self._T_ref_from_cam for i in ids) < 2:
            return []
        before = [i for i in sorted(self._T_ref_from_cam) if i < ids[0] and i in self.tracks]
        return before[-self.cfg.context_frames:] if self.cfg.context_frames > 0 else []

    def _adjust(self, frames: list[Frame], T_win: np.ndarray, context: list[int] = ()):
        """The window's poses ``(N, 4, 4)`` in the chain frame (None with too few landmarks) and its stats; the
        ``context`` frames join it as constants (only while ≥ 2 of its own frames are held)."""
        c = self.cfg
        ids = [f.index for f in frames]
        K = frames[0].intrinsics.K
        T_win_init, fixed = self._initial(ids, T_win)
        context = list(context) if len(fixed) >= 2 else []
        n_ctx = len(context)
        all_ids = context + ids  # graph index k: the context first, then the window
        T_init = np.concatenate([np.array([self._T_ref_from_cam[i] for i in context]).reshape(-1, 4, 4), T_win_init])
        fixed = list(range(n_ctx)) + [n_ctx + k for k in fixed]
        held = np.isin(np.arange(len(all_ids)), fixed)
        size = (int(frames[0].image.shape[1]), int(frames[0].image.shape[0]))
        # The estimator's poses that the held frames' tracks contradict start from PnP on those tracks instead.
        placed = place_by_pnp(K, size, self.tracks, all_ids, T_init, held, c, keep_within_px=c.max_init_error_px) \
            if c.pnp_start and held.sum() >= 2 else np.zeros(len(all_ids), bool)
        # Landmarks: tracks with ≥ min_views observations, at least one in the window.
        tracks = [(v, p) for v, p in tracks_of(self.tracks, all_ids) if len(v) >= c.min_views and v[-1] >= n_ctx]
        # The longest in the window first: with the context, the longest overall would be the context's own, which
        # hold the window less and pass on the context's errors (a walk: 0.33 → 0.63 %; window first: 0.28 %).
        tracks.sort(key=lambda vp: (-int((vp[0] >= n_ctx).sum()), -len(vp[0])))
        tracks = tracks[: c.max_landmarks]
        stats = {"fixed_frames": float(len(fixed) - n_ctx), "context_frames": float(n_ctx),
                 "placed_frames": float(placed.sum())}
        if len(fixed) >= 2:
            gauge = Gauge(fixed=tuple(fixed))
        else:  # a new chain: its first pose fixed, the last softly held (sets the scale)
            gauge = Gauge(fixed=tuple(fixed) or (0,),
                          priors=((len(all_ids) - 1, T_init[-1], np.r_[[0.1] * 3, [0.05] * 3]),))
        try:
            T_out, solved = bundle_adjust(K, T_init, tracks, gauge, c)
        except RuntimeError as err:  # an indeterminate system: keep the estimator's poses
            log.warning("window at frame %d: bundle adjustment failed (%s); initial poses kept", ids[0], err)
            return T_init[n_ctx:], {**stats, **getattr(err, "stats", {})}
        stats.update(solved)
        return (None if T_out is None else T_out[n_ctx:]), stats

    def _remember(self, ids: list[int], T_ref_from_cam: np.ndarray) -> None:
        for i, T in zip(ids, T_ref_from_cam, strict=True):
            self._T_ref_from_cam.setdefault(i, T)  # frames already adjusted stay as they were (they were fixed)
        before = sorted(i for i in self._T_ref_from_cam if i < ids[0])
        for i in before[: max(len(before) - self.cfg.context_frames, 0)]:  # all but the next window's context
            del self._T_ref_from_cam[i]

    def summary(self) -> dict:
        """Medians over the refined windows: reprojection error before and after (px), landmarks, time (ms)."""
        if not self.windows or all(np.isnan(w["reproj_before_px"]) for w in self.windows):
            return {"windows": 0}
        keys = ("reproj_before_px", "reproj_after_px", "landmarks", "time_ms")
        med = {k: float(np.nanmedian([w[k] for w in self.windows])) for k in keys}
        return {"windows": len(self.windows), **{f"median_{k}": v for k, v in med.items()}}


class SequenceAdjuster:
    """One bundle adjustment of a whole run's trajectory at its end (see the module docstring).

    The tracks are ``estimator``'s own KLT tracks when it is a :class:`BundleAdjustedEstimator` that tracks for
    itself (they are then kept for the whole run instead of forgotten); otherwise the adjuster tracks every frame
    it :meth:`observe` s with a KLT tracker of its own.

    A run longer than ``max_frames`` is adjusted in pieces of ``max_frames`` that share ``overlap`` frames, each
    piece holding the shared frames the previous one adjusted: eliminating a landmark seen in m frames costs a
    dense (6m)² block, and 600 frames in one piece peaked at 4.4 GB."""

    def __init__(self, estimator=None, config: BundleConfig | None = None, max_iterations: int = 100,
                 max_frames: int = 300, overlap: int = 50):
        if not 2 <= overlap < max_frames:
            raise ValueError(f"overlap must be in [2, max_frames), got {overlap} with max_frames {max_frames}")
        self.cfg = config or BundleConfig()
        # A pass converges in 3–5 from the network's windows (new_tsukuba, kitti_seq1, the walks and orbits). From a
        # rough start GTSAM's LM crawls along the scale's tight range factor: 20 iterations left a walk from
        # perturbed windows at 1.92 % of its path, 100 reach 0.57 % (tests/test_frontend.py).
        self.max_iterations = max_iterations
        self.max_frames, self.overlap = max_frames, overlap
        shared = estimator.share_tracks() if isinstance(estimator, BundleAdjustedEstimator) else None
        self.tracker = KLTTracker(TrackerConfig()) if shared is None else None
        self.tracks = shared if shared is not None else self.tracker.tracks
        self._last_index: int | None = None
        self.K: np.ndarray | None = None
        self.size: tuple[int, int] = (0, 0)  # (width, height) px
        self.stats: dict[str, float] = {}

    def observe(self, frame: Frame) -> None:
        """Every frame of the run, in order (the intrinsics are the first frame's: one camera per run)."""
        if self.K is None:
            self.K = np.asarray(frame.intrinsics.K, np.float64)
            self.size = (int(frame.image.shape[1]), int(frame.image.shape[0]))
        if self.tracker is not None and (self._last_index is None or frame.index > self._last_index):
            self.tracker.process(frame.index, frame.image)
            self._last_index = frame.index

    def pieces(self, n: int) -> list[tuple[int, int]]:
        """``[start, end)`` of the pieces a run of ``n`` frames is adjusted in."""
        step = self.max_frames - self.overlap
        starts = [0] + list(range(step, max(n - self.overlap, step), step)) if n > self.max_frames else [0]
        return [(a, min(a + self.max_frames, n)) for a in starts]

    def adjust(self, frame_indices: np.ndarray, T_world_from_cam: np.ndarray,
               keyframes: np.ndarray | None = None) -> np.ndarray:
        """The trajectory ``(M, 4, 4)`` of ``frame_indices`` adjusted over their tracks, in its own frame: the
        first pose fixed, the distance to the farthest frame of the first piece kept (the scale). Frames without
        tracks, too few landmarks or an indeterminate system give the trajectory (or that piece) back unchanged
        (``stats["adjusted"]``: the pieces adjusted). ``keyframes``: the frame indices the pose graph posed; the
        others (interpolated) are first placed by PnP on the keyframes' tracks where those contradict them
        (:func:`place_by_pnp`; ``stats["registered"]``: how many were)."""
        t0 = time.perf_counter()
        ids = [int(i) for i in frame_indices]
        T = np.array(T_world_from_cam, np.float64)
        self.stats = {"frames": float(len(ids)), "adjusted": 0.0}
        missing = [i for i in ids if i not in self.tracks]
        if missing or len(ids) < 3 or self.K is None:
            log.warning("sequence bundle adjustment skipped: %s", f"no tracks for frame {missing[0]}" if missing
                        else "fewer than 3 frames" if len(ids) < 3 else "no frame observed")
            return T
        if keyframes is not None and self.cfg.pnp_start:
            posed = np.isin(np.asarray(ids), np.asarray(keyframes))
            self.stats["registered"] = float(place_by_pnp(self.K, self.size, self.tracks, ids, T, posed, self.cfg,
                                                          near=2, keep_within_px=self.cfg.max_init_error_px).sum())
        # GTSAM's sparse elimination: the dense solver's coupling grows as frames × landmarks, and it holds no scale.
        cfg = replace(self.cfg, max_iterations=self.max_iterations, solver="gtsam")
        totals = dict.fromkeys(("landmarks", "observations", "outliers", "tracks", "iterations"), 0.0)
        sq = {"reproj_before_px": 0.0, "reproj_after_px": 0.0}
        pieces = self.pieces(len(ids))
        for a, b in pieces:
            tracks = [(v, p) for v, p in tracks_of(self.tracks, ids[a:b]) if len(v) >= cfg.min_views]
            if a == 0:
                d = np.linalg.norm(T[a:b, :3, 3] - T[a, :3, 3], axis=1)
                far = int(np.argmax(d))
                # The scale alone, by one distance: a pose prior would also pull on the shape.
                gauge = Gauge(fixed=(0,), scale=(far, float(d[far])) if d[far] > 0 else None)
            else:  # the frames the previous piece adjusted hold gauge and scale
                gauge = Gauge(fixed=tuple(range(self.overlap)))
            try:
                T_out, stats = bundle_adjust(self.K, T[a:b], tracks, gauge, cfg)
            except RuntimeError as err:
                log.warning("sequence bundle adjustment of frames %d…%d failed (%s); the pose graph's poses kept",
                            ids[a], ids[b - 1], err)
                continue
            if T_out is None:
                continue
            T_out = orthonormalised_pose(T_out)
            if b < len(ids):  # the frames after the piece follow its last frames (they start the next piece)
                T[b:] = _follow(T[b - self.overlap:b], T_out[-self.overlap:]).apply_to_poses(T[b:])
            T[a:b] = T_out
            self.stats["adjusted"] += 1.0
            totals["tracks"] += len(tracks)
            for k in ("landmarks", "observations", "outliers", "iterations"):
                totals[k] += stats[k]
            sq["reproj_before_px"] += (stats["observations"] + stats["outliers"]) * stats["reproj_before_px"] ** 2
            sq["reproj_after_px"] += stats["observations"] * stats["reproj_after_px"] ** 2
        self.stats.update(pieces=float(len(pieces)), **totals, time_s=time.perf_counter() - t0)
        if totals["observations"]:  # RMS over every piece's observations (before: the outliers' too)
            n = {"reproj_before_px": totals["observations"] + totals["outliers"],
                 "reproj_after_px": totals["observations"]}
            self.stats.update({k: float(np.sqrt(v / n[k])) for k, v in sq.items()})
        return T


def _rotation_and_scale(T_old: np.ndarray, T_new: np.ndarray, anchor: int) -> tuple[np.ndarray, float]:
    """Rotation ``R`` and scale ``s`` of the similarity taking poses ``T_old`` ``(n, 4, 4)`` onto ``T_new`` about
    frame ``anchor``: the anchor's rotation, and the least-squares scale of the other centres relative to it
    (centres along a road are nearly collinear, so a similarity fitted to centres alone would leave the roll
    free). ``s`` is not positive when the centres disagree in direction."""
    R = T_new[anchor, :3, :3] @ T_old[anchor, :3, :3].T
    rest = [k for k in range(len(T_old)) if k != anchor % len(T_old)]
    tw = (T_old[rest, :3, 3] - T_old[anchor, :3, 3]) @ R.T
    tr = T_new[rest, :3, 3] - T_new[anchor, :3, 3]
    return R, float((tw * tr).sum() / max((tw * tw).sum(), 1e-18))


def _follow(T_old: np.ndarray, T_new: np.ndarray) -> Sim3:
    """The similarity taking poses ``T_old`` ``(n, 4, 4)`` onto ``T_new`` about the last of them (scale 1 when
    the centres disagree)."""
    R, s = _rotation_and_scale(T_old, T_new, -1)
    s = s if s > 0 else 1.0
    return Sim3(s, R, T_new[-1, :3, 3] - s * R @ T_old[-1, :3, 3])


def place_by_pnp(K: np.ndarray, size: tuple[int, int], tracks: Tracks, ids: list[int], T: np.ndarray,
                 known: np.ndarray, cfg: BundleConfig, near: int | None = None,
                 keep_within_px: float | None = None) -> np.ndarray:
    """The frames of ``ids`` that are not ``known`` (M,) bool placed by PnP on the known frames' tracks; their
    poses ``T`` (M, 4, 4) ``T_ref_from_cam`` are updated in place. The tracks are those that ``near`` known frames
    on either side of a frame (None: all of them) triangulate from their poses within ``cfg.max_init_error_px``;
    a frame takes the PnP pose (PoseLib, ``cfg.outlier_px``) when it has at least ``cfg.min_frame_landmarks``
    inliers, unless its own pose reprojects them within ``keep_within_px`` (median; None: no pose is kept).
    Returns the mask of the frames placed.

    Why: the adjustment triangulates its landmarks from the initial poses and keeps those within the gate, so a
    frame that starts pixels off keeps only the few tracks that fit its wrong pose, and stays near it. A frame
    between keyframes starts at the pose interpolated between them (a keyframe every second frame on a walk:
    0.062 % of the path from the pose graph, 0.974 % after the sequence adjustment); a window frame at the
    network's, 2° off on a walk's bend where the frames before it are right."""
    placed = np.zeros(len(ids), bool)
    kf = np.flatnonzero(known)
    if len(kf) < 2:
        return placed
    points: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}  # known frames → (track ids, X_ref)
    for k in np.flatnonzero(~known):
        j = int(np.searchsorted(kf, k))
        around = tuple(kf.tolist() if near is None else kf[max(j - near, 0):j + near].tolist())
        if around not in points:
            points[around] = _triangulated_ids(K, tracks, [ids[n] for n in around], T[list(around)], cfg)
        point_ids, X = points[around]
        tid, px = tracks.observations(ids[k])
        _, kp, kt = np.intersect1d(point_ids, tid, assume_unique=True, return_indices=True)
        if len(kp) < cfg.min_frame_landmarks or (
                keep_within_px is not None and _median_reprojection(K, T[k], X[kp], px[kt]) <= keep_within_px):
            continue
        fit = absolute_pose(px[kt], X[kp], K, size, threshold_px=cfg.outlier_px)
        if fit is not None and int(fit.inliers.sum()) >= cfg.min_frame_landmarks:
            T[k] = se3_inverse(fit.T_b_from_a)
            placed[k] = True
    return placed


def _median_reprojection(K: np.ndarray, T_ref_from_cam: np.ndarray, X: np.ndarray, px: np.ndarray) -> float:
    """Median reprojection error (px) of points ``X`` (L, 3) seen at ``px`` (L, 2); inf behind the camera."""
    x = camera_points(T_ref_from_cam[None], X, np.zeros(len(X), np.int64), np.arange(len(X)))[0] @ np.asarray(K).T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.where(x[:, 2] > 0, np.linalg.norm(x[:, :2] / x[:, 2:] - px, axis=1), np.inf)
    return float(np.median(err))


def _triangulated_ids(K: np.ndarray, tracks: Tracks, frames: list[int], T_ref_from_cam: np.ndarray,
                      cfg: BundleConfig) -> tuple[np.ndarray, np.ndarray]:
    """The tracks seen in at least two of ``frames`` triangulated from their poses ``(V, 4, 4)``: ``(track ids
    (L,), points (L, 3) in the poses' frame)``, those reprojecting within ``cfg.max_init_error_px``."""
    ids, seen = identified_tracks_of(tracks, frames)
    two = [k for k, (views, _) in enumerate(seen) if len(views) >= 2]
    if not two:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    X, worst = triangulate_tracks(K, np.stack([se3_inverse(T_) for T_ in T_ref_from_cam]), [seen[k] for k in two])
    keep = ids[two]
    good = worst < cfg.max_init_error_px
    order = np.argsort(keep[good])  # sorted ids, for np.intersect1d
    return keep[good][order], X[good][order]


def _covering(tracks: list[tuple[np.ndarray, np.ndarray]], worst: np.ndarray, good: np.ndarray, n_views: int,
              per_view: int) -> np.ndarray:
    """``good`` (landmark indices) with, for every view it leaves fewer than ``per_view`` landmarks, the view's
    best-fitting other tracks (by ``worst`` error, finite ones only) until it has them. A trajectory that is right
    over the whole run but a few pixels off along its long tracks (the classical front-end's frames between
    keyframes: 5–10 px) would otherwise leave frames without a landmark, free to go anywhere in the adjustment."""
    count = np.zeros(n_views, np.int64)
    for j in good:
        count[tracks[j][0]] += 1
    if count.min() >= per_view:
        return good
    taken = set(good.tolist())
    extra = []
    for j in np.argsort(worst, kind="stable"):
        if not np.isfinite(worst[j]):
            break
        views = tracks[j][0]
        if int(j) not in taken and (count[views] < per_view).any():
            extra.append(int(j))
            count[views] += 1
    return np.concatenate([good, np.array(extra, np.int64)]) if extra else good


def _reprojection_errors(p: Problem, T_ref_from_cam: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Reprojection errors (px) ``(M,)`` of the problem's observations; points behind a camera count as 10 px."""
    pc = camera_points(T_ref_from_cam, points, p.views, p.landmarks)[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(pc[:, :2] / pc[:, 2:] * p.K[[0, 1], [0, 1]] + p.K[:2, 2] - p.pixels, axis=1)
    return np.where(np.isfinite(e) & (pc[:, 2] > 0), e, 10.0)


def _reprojection_rms(errors: np.ndarray) -> float:
    """RMS of the errors clipped at 10 px, so a few outliers do not hide the fit."""
    return float(np.sqrt(np.mean(np.minimum(errors, 10.0) ** 2)))
