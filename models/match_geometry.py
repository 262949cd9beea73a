"""The window's geometry from the encoder's own matches: where the pose head starts (``pose.geometry = matches``).

A learned ray regressor trained on synthetic scenes does not carry its rotations over to real images, but the
pretrained matching descriptors do (XFeat was trained on real photographs). So the pose head's residual is
composed with a robust two-view solve of each frame against the reference, on the descriptors the network
already computed:

1. cells whose 8×8 pixels are flat (blank walls, the padding of a non-square frame) are dropped: their matches
   are arbitrary, and padding would match padding at zero flow, pulling every rotation towards the identity;
2. the reference's cells found in each frame: mutual nearest neighbours of the pretrained (not the learned)
   descriptors, the frame's side refined to sub-cell precision by a soft-argmax over the 3×3 cells around the
   best one, then to sub-pixel precision by Lucas–Kanade seeded with that match (forward-backward checked), so
   every frame observes the same reference points (the cell centres); a frame whose matches do not move is a
   copy of the reference (identity). The descriptors are not rotation invariant (upright, a frame rolled by 60°
   about its axis has no solve), so a pair the upright cells leave weak is matched again with one frame turned
   in its plane by each eighth of a turn (the encoder run on the turned frame, the matches and Lucas–Kanade in
   it, mapped back), and the turn with the most confirmed matches is kept;
3. a relative pose by PoseLib's LO-RANSAC on the bearings (each frame's own intrinsics);
4. the scale of each frame's translation from the triangulated depths of the reference cells it shares with the
   frame of best depths (most inliers × parallax; the median ratio), or, through a chain, with the scaled frame
   it shares the most of, then the sequence normalisation: the farthest centre at 1.

A frame the reference barely sees (under 80 inliers: a far view) is located from the window frame that sees it best:
PnP on the reference points that frame sees in 3-D, tracked into it (or, with no points, its rotation composed); so
is a well-seen frame when that path is 1.5× stronger at both links and disagrees with its direct solve by more than
3° (a solve can be ill-conditioned on a hundred inliers); where it agrees, the frame keeps its direct solve, but
other frames are registered through its located pose, which fits the 3-D reference points. Frames still without a
pose (an orbit's far side, out of the reference's sight) are registered one by one through the frames that have one:
a registered frame's cells triangulated against its best registered partner, tracked into the frame, PnP (with no
well-seen frame, a direct solve of at least 40 inliers seeds this, except at a finer octave, where it must be
confirmed as below); a location on under 40 PnP inliers is kept only where a two-view solve against a registered
frame agrees with it. A weak solve (under 80 inliers) nothing registered is kept only when a second, independent
solve (composed through a registered frame) agrees within 3°, or with at least 40 inliers (not at a finer octave,
whose more cells give a chance solution more inliers): on wide baselines a few dozen inliers are often a wrong
solution (kitti_seq1's evaluation windows had 16–110° errors from 12–38 inliers). At a finer octave the same pair's
solve at the coarser one is a second solve too: their cells differ, and mostly so do their chance solutions
(new_tsukuba's (5, 61): 23 inliers 2.9° off at 512², 41 inliers 0.4° off at 1024²; kitti_seq1's lone weak solves
6–101° off were 14–101° apart across octaves, though ngp_fox's (52, 7) was 51.8° and 51.5° off at both). A weak
frame whose rotation is kept through a located frame j takes its centre from that solve, scaled by j's cells in
3-D tracked into it (a weak direct solve is no anchor of scale); where too few track (the cells j shares with the
reference out of the frame's view), the solve still gives the half-line from j that its centre lies on, and the
rays' centre is projected onto it (:meth:`MatchGeometry.centres_given`). Frames the
reference's side of the window cannot reach but that see each other (an orbit's far side, across a gap wider than
the cells match) form a component of their own: seeded by its best pair (at least TRUST_INLIERS inliers) and grown
by the same registration, it keeps its frames' mutual rotations; it joins the reference's side where two of its
frames' solves against that side agree within CONFIRM_DEG (:func:`_component_link`), else the pose head places it
against the reference by the predicted rays (:meth:`MatchGeometry.rotations`). Frames still unsolved after the
finer octaves may join
through LighterGlue's sparse matches, where two solves agree or one of 80 inliers has no rival rotation as well
supported (:func:`join_unsolved`). A solved frame still without a centre (joined, or an orbit's far side solved
through a frame it shares no depths with) takes the point where the lines it lies on meet, its rotation known
(:func:`place_on_lines`): its sparse solves against scaled frames, its half-line from the cells' solve, and, where
the scaled frames' optical axes all point within 10° of one point (an object), the line back along its own axis
from that point (two lines at least 10° apart, the point ahead on each within 5°: ngp_fox's sets the reference
barely sees, the synthetic orbits' far sides). Frames whose solve
fails (or whose centre has no scale), components included, keep the classical conversion of the predicted rays
for their centre (and, outside a component, for their rotation), and the estimator marks them unreliable.
Everything runs in float64 on the CPU without gradient: the head learns what this geometry gets wrong, not the
geometry. (A bundle adjustment of the whole window on these points was tried and dropped: new_tsukuba's Sim(3) ATE
went from 1.24 % to 7.5 % of the path, kitti_seq1's from 0.18 % to 0.50 %.)
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from models.config import XFEAT_STRIDE
from models.matching import cell_centres_px
from vo.geometry import geodesic_angle_deg, se3_from_Rt, se3_inverse

# Grey-level standard deviation (images in [0, 1]) below which a cell counts as flat.
FLAT_CELL_STD = 0.02
# Epipolar inlier threshold, in pixels of the network input, and the fewest inliers a solve may rest on.
INLIER_PX = 1.5
MIN_INLIERS = 12
# Soft-argmax temperature of the sub-cell refinement (cosine similarities).
REFINE_TEMPERATURE = 0.02
# Median rotation-compensated flow (px of the input) under which a frame's translation counts as unobservable.
MIN_PARALLAX_PX = 0.5
# Median match displacement (px) under which a frame is taken as a copy of the reference (identity pose).
STILL_PX = 0.05
MIN_SHARED_DEPTHS = 5
# Inliers against the reference under which a frame is solved through a better-seen frame of the window.
CHAIN_BELOW = 80
# A well-seen frame is located through a strong frame j that has this many times its direct inliers and shares
# as many times as many matches with it (the wider path), where the two disagree: on ngp_fox the true pose
# explains as many matches as direct solves of 81–95 inliers that are 15–25° off.
CHAIN_GAIN = 1.5
# Frames whose parallax is at least this share of the scale anchor's (_scale_anchor) give the reference points' depths.
WIDE_BASELINE = 0.5
# Least ray angle of a point triangulated between two registered frames (the far-side registration).
MIN_TRIANGULATION_DEG = 1.0
# Inliers with which a weak solve is trusted without a second one agreeing (and may seed the registration when no
# frame is well seen), at the first octave.
TRUST_INLIERS = 40
# Angle within which a weak rotation and one composed through a registered frame agree.
CONFIRM_DEG = 3.0
# A sparse solve stands alone (no second one agreeing) on CHAIN_BELOW inliers when no rotation RIVAL_DEG from it
# is supported by RIVAL_SHARE of its support (vo.frontend.geometry.rival_share).
RIVAL_DEG = 15.0
RIVAL_SHARE = 0.8
# A solved frame left without a centre takes the point where the lines it lies on meet (the rotations known): two
# lines at least LINES_MIN_DEG apart, the point ahead on each within LINES_AGREE_DEG.
# Nearer-parallel lines (a straight road) leave the distance along them to noise.
LINES_MIN_DEG = 10.0
LINES_AGREE_DEG = 5.0
# Where the optical axes of at least LOOK_AT_FRAMES scaled frames all point within LOOK_AT_DEG of one point (an
# object-centric window: the synthetic orbits' cameras look 1.5–7° off their object's centre), a frame's centre also
# lies back along its own axis from it: one more line.
LOOK_AT_FRAMES = 3
LOOK_AT_DEG = 10.0
RANSAC_ITERATIONS = (100, 2000)
# A window that leaves a frame unsolved, or solved on under CHAIN_BELOW inliers, is solved again on its frames an
# octave finer (this many times the pixels), and again up to FINER_OCTAVES octaves: a 35–45° turn that 8-px cells
# of a 256² frame cannot match, 2-px cells can; ngp_fox's weak 256² solves, 6–8° off, come within 1.2° at 1024².
FINER_PIXELS = 4
FINER_OCTAVES = 2
# Rows of the similarity matrix taken at once by the matching (bounds its memory at an octave-finer frame).
MATCH_BLOCK_ROWS = 2048
# In-plane turns (of 360° / TURNS) tried for a pair the upright descriptors leave under TRUST_INLIERS inliers:
# XFeat's descriptors are not rotation invariant, and an orbit's views see the ground under the object turned by the
# orbit's angle (a held-out orbit pair 119° apart, at 512²: 12 inliers upright, 68.8° off; 225 turned by 135°, 1.3°
# off). The turn kept is the one with the most matches Lucas–Kanade confirms, when it has TURN_GAIN× the upright's;
# turns are searched at octaves of at most TURN_MAX_CELLS cells (a 1024² frame's 16k cells would take seconds a turn).
TURNS = 8
TURN_GAIN = 1.5
TURN_MAX_CELLS = 64 * 64
# Lucas–Kanade refinement of the matches: window (px of the input) and forward-backward tolerance.
LK_WINDOW = (15, 15)
LK_FB_PX = 0.5


@dataclass
class MatchGeometry:
    """Poses of B windows of N frames in the reference frame (frame 0 = identity), sequence-normalised."""

    R_world_from_cam: torch.Tensor  # (B, N, 3, 3) float64; a component's frames: R_anchor_from_cam
    centres: torch.Tensor  # (B, N, 3) float64, the farthest at distance 1 (all zero when nothing moved)
    solved: torch.Tensor  # (B, N) bool: the rotation was solved (frame 0 always); False → the rays' conversion
    scaled: torch.Tensor  # (B, N) bool: the centre was solved too (zero where no translation is observable)
    inliers: torch.Tensor  # (B, N) int64 inlier matches per frame
    component: torch.Tensor  # (B, N) int64: 0 the reference's side, k ≥ 1 the k-th component out of its sight, -1 none
    # (B, N, N, 3, 3) float64: R_j_from_i of every pair (i, j) the solve fitted, kept or not (NaN elsewhere), for
    # the next finer octave to confirm its weak solves by (``match_geometry(coarse_R_pair=…)``)
    R_pair: torch.Tensor
    # (B, N, 2, 3) float64: the half-line ``(origin, unit direction)`` a frame's centre lies on where its solve
    # gives the direction but not the distance (NaN elsewhere; :meth:`centres_given`)
    centre_line: torch.Tensor | None = None

    FIELDS = ("R_world_from_cam", "centres", "solved", "scaled", "inliers", "component", "R_pair", "centre_line")

    def __post_init__(self) -> None:
        if self.centre_line is None:
            self.centre_line = torch.full((*self.centres.shape[:2], 2, 3), float("nan"), dtype=torch.float64)

    @property
    def determined(self) -> torch.Tensor:
        """``(B, N)`` bool: frames whose rotation and centre were both solved."""
        return self.solved & self.scaled

    @property
    def trusted(self) -> torch.Tensor:
        """``(B, N)`` bool: the reference, and frames solved and scaled on at least :data:`CHAIN_BELOW` inliers."""
        strong = self.determined & (self.inliers >= CHAIN_BELOW)
        strong[:, 0] = True
        return strong

    def take_finer(self, b: int, fine: MatchGeometry) -> bool:
        """Window ``b``'s solve replaced by ``fine``, a one-window solve of the same frames at a finer octave, when
        that determines more frames, or all of them, and no fewer of them strong (:attr:`trusted`). Returns
        whether it was taken. (As many frames, not all, is not enough: on new_tsukuba's set (5, 61, 88, 43) a
        512² solve of two frames, one more strong, would have kept the 1024² solve of all four from being taken.
        More strong frames was required until the finer octaves' weak frames had to be confirmed
        (``confirm_weak``); it left a walk's 47.5° set (1, 8, 15), whole at 1024² on a registered frame of 26
        inliers 0.3° off, to the rays, 46° off.)"""
        determined = int(fine.determined.sum())
        if not ((determined > int(self.determined[b].sum()) or determined == fine.determined.shape[1])
                and int(fine.trusted.sum()) >= int(self.trusted[b].sum())):
            return False
        for name in MatchGeometry.FIELDS:
            getattr(self, name)[b] = getattr(fine, name)[0]
        return True

    def centres_given(self, c_rays: torch.Tensor) -> torch.Tensor:
        """Every frame's centre (B, N, 3) given the rays' conversion ``c_rays`` (same shape): the solve's where it
        is scaled; where only its direction is solved, the rays' centre projected onto that half-line
        (:attr:`centre_line`: never farther from a true centre on it than the rays' own); the rays' elsewhere."""
        scaled = self.scaled.to(c_rays.device)[..., None]
        line = self.centre_line.to(c_rays)
        origin, direction = line[..., 0, :], line[..., 1, :]
        on_line = torch.isfinite(line).flatten(-2).all(dim=-1)[..., None] & ~scaled
        along = ((c_rays - origin) * direction).sum(dim=-1, keepdim=True).clamp_min(0)
        out = torch.where(on_line, origin + along * direction, c_rays)
        return torch.where(scaled, self.centres.to(c_rays), out)

    def rotations(self, R_rays: torch.Tensor) -> torch.Tensor:
        """``R_world_from_cam`` (B, N, 3, 3) of every frame given the rays' conversion ``R_rays`` (same shape): the
        solve where there is one; a component's rotations turned as one to fit the rays' rotations of its frames
        best (the projection of Σ R_rays·R_compᵀ onto SO(3)); the rays' conversion elsewhere."""
        R_geo = self.R_world_from_cam.to(R_rays)
        solved = self.solved.to(R_rays.device)
        out = torch.where(solved[..., None, None], R_geo, R_rays)
        comp = self.component.to(R_rays.device)
        for b in range(comp.shape[0]):
            for k in sorted(set(comp[b].tolist()) - {-1, 0}):
                mask = comp[b] == k
                M = (R_rays[b, mask] @ R_geo[b, mask].transpose(-1, -2)).sum(dim=0)  # (3, 3)
                U, _, Vh = torch.linalg.svd(M)
                flip = torch.ones(3, dtype=M.dtype, device=M.device)
                flip[2] = torch.det(U @ Vh).sign()
                out[b, mask] = (U * flip) @ Vh @ R_geo[b, mask]
        return out


class FrameMemo:
    """What is computed of a sequence's frames alone or in pairs (descriptors at an octave, matches, pair solves),
    kept across its windows: a sliding window meets most of its frames and pairs again. Entries are keyed by
    ``(kind, octave, frame key, …)``; the frames' keys are the caller's, and must change with the pixels."""

    def __init__(self) -> None:
        self._store: dict[tuple, object] = {}

    def __call__(self, key: tuple, compute: Callable[[], object]):
        """The entry ``key``, computed once."""
        if key not in self._store:
            self._store[key] = compute()
        return self._store[key]

    def __contains__(self, key: tuple) -> bool:
        return key in self._store

    def __getitem__(self, key: tuple):
        return self._store[key]

    def keep(self, frame_keys: Sequence[Hashable]) -> None:
        """Drops the entries of frames not in ``frame_keys`` (those that left the window)."""
        live = set(frame_keys)
        self._store = {k: v for k, v in self._store.items() if all(f in live for f in k[2:])}


def textured_cells(images: torch.Tensor, stride: int = XFEAT_STRIDE) -> torch.Tensor:
    """``(B, N, 3, H, W)`` in [0, 1] → ``(B, N, C)`` bool: cells whose grey level varies (row-major cells)."""
    B, N, _, H, W = images.shape
    grey = images.mean(dim=2).reshape(B * N, 1, H, W).float()
    mean = F.avg_pool2d(grey, stride)
    var = F.avg_pool2d(grey * grey, stride) - mean * mean
    return (var.clamp_min(0).sqrt() > FLAT_CELL_STD).reshape(B, N, -1)


def _unit_cells(descriptors: torch.Tensor) -> torch.Tensor:
    """Descriptor maps ``(..., D, h, w)`` → unit descriptors ``(..., h·w, D)`` of the row-major cells (CPU float)."""
    return F.normalize(descriptors.detach().float().cpu().flatten(-2).transpose(-1, -2), dim=-1)


def _grey(images: torch.Tensor) -> np.ndarray:
    """Images ``(..., 3, H, W)`` in [0, 1] → grey levels ``(..., H, W)`` uint8 (what Lucas–Kanade reads)."""
    return (images.detach().float().cpu().mean(dim=-3) * 255 + 0.5).clamp(0, 255).to(torch.uint8).numpy()


def _bearings(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(M, 2)`` → normalised image coordinates ``(M, 2)`` of intrinsics ``K``."""
    return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=-1)


def mutual_matches(desc_a: torch.Tensor, desc_b: torch.Tensor, valid_a: torch.Tensor, valid_b: torch.Tensor,
                   cells: tuple[int, int], cell_uv: np.ndarray, cell_uv_b: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of unit descriptors ``(C_a, D)`` and ``(C_b, D)`` of frames a and b, among their
    valid cells; ``cells`` is b's grid (rows, columns), ``cell_uv`` a's cell centres ``(C_a, 2)`` and ``cell_uv_b``
    b's (default: the same grid).

    Returns ``(cell_a (M,), uv_a (M, 2), uv_b (M, 2))``: the matched cells of a, their centres, and their
    positions in b to sub-cell precision (a soft-argmax over the valid cells of b in the 3×3 around the best one).
    The similarities are taken in blocks of rows, so an octave-finer frame (16k cells) never holds C_a × C_b.
    """
    Hc, Wc = cells
    cell_uv_b = cell_uv if cell_uv_b is None else cell_uv_b
    ia, ib = torch.nonzero(valid_a).squeeze(1), torch.nonzero(valid_b).squeeze(1)
    if len(ia) == 0 or len(ib) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2))
    da, db = desc_a[ia], desc_b[ib]
    best_a = torch.empty(len(ib), dtype=torch.int64)  # per valid cell of b: its best valid cell of a
    col_max = torch.full((len(ia),), -torch.inf)
    col_arg = torch.zeros(len(ia), dtype=torch.int64)
    for r0 in range(0, len(ib), MATCH_BLOCK_ROWS):
        sim = db[r0:r0 + MATCH_BLOCK_ROWS] @ da.T  # (rows, C_a valid)
        best_a[r0:r0 + len(sim)] = sim.argmax(dim=1)
        v, arg = sim.max(dim=0)
        better = v > col_max  # the first maximum wins, as one argmax over all rows would
        col_max, col_arg = torch.where(better, v, col_max), torch.where(better, arg + r0, col_arg)
    a = torch.nonzero(best_a[col_arg] == torch.arange(len(ia))).squeeze(1)  # mutual, in valid-a indices
    q = ib[col_arg[a]]  # best cell of b (full grid index)
    r, c = q // Wc, q % Wc
    off = torch.arange(-1, 2)
    rows = (r[:, None, None] + off[:, None]).expand(-1, 3, 3)
    cols = (c[:, None, None] + off[None, :]).expand(-1, 3, 3)
    idx = (rows.clamp(0, Hc - 1) * Wc + cols.clamp(0, Wc - 1)).reshape(len(a), 9)
    inside = ((rows >= 0) & (rows < Hc) & (cols >= 0) & (cols < Wc)).reshape(len(a), 9) & valid_b[idx]
    s = (desc_b[idx] @ da[a][:, :, None]).squeeze(-1).masked_fill(~inside, -torch.inf)  # (M, 9)
    w = torch.softmax(s.double() / REFINE_TEMPERATURE, dim=1).numpy()
    cell_a = ia[a].numpy()
    uv_b = (w[..., None] * cell_uv_b[idx.numpy()]).sum(axis=1)
    return cell_a, cell_uv[cell_a], uv_b


def refine_subpixel(grey_a: np.ndarray, grey_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Lucas–Kanade refinement of the positions ``uv_b`` in b of the points ``uv_a`` of a (the match seeds it).

    ``grey_*`` (H, W) uint8; returns the refined ``uv_b`` and the mask of points that converged, came back to
    where they started (forward-backward error under :data:`LK_FB_PX`) and stayed within a cell of the seed."""
    if len(uv_a) == 0:
        return uv_b, np.zeros(0, bool)
    p_a = uv_a.astype(np.float32).reshape(-1, 1, 2)
    p_b = uv_b.astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
    fwd, st, _ = cv2.calcOpticalFlowPyrLK(grey_a, grey_b, p_a, p_b.copy(), winSize=LK_WINDOW, maxLevel=1,
                                          criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(grey_b, grey_a, fwd, p_a.copy(), winSize=LK_WINDOW, maxLevel=1,
                                            criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fb = np.linalg.norm((back - p_a).reshape(-1, 2), axis=1)
    drift = np.linalg.norm((fwd - p_b).reshape(-1, 2), axis=1)
    ok = (st.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < LK_FB_PX) & (drift < XFEAT_STRIDE)
    return fwd.reshape(-1, 2).astype(np.float64), ok


@dataclass
class _View:
    """A frame as the matching sees it, upright or turned in its plane: the unit descriptors ``desc`` (C, D) and
    ``valid`` (C,) cells of a ``cells`` (rows, columns) grid with centres ``cell_uv`` (C, 2), the ``grey`` (H, W)
    uint8 image, and ``A`` (2, 3), the affine map from the upright frame's pixels to this view's."""

    desc: torch.Tensor
    valid: torch.Tensor
    cells: tuple[int, int]
    cell_uv: np.ndarray
    grey: np.ndarray
    A: np.ndarray

    def to_view(self, uv: np.ndarray) -> np.ndarray:
        return uv @ self.A[:, :2].T + self.A[:, 2]

    def to_upright(self, uv: np.ndarray) -> np.ndarray:
        A = cv2.invertAffineTransform(self.A)
        return uv @ A[:, :2].T + A[:, 2]


def turned_view(image: torch.Tensor, degrees: float, encode: Callable[[torch.Tensor], torch.Tensor]) -> _View:
    """The frame ``image`` (3, H, W) in [0, 1] turned by ``degrees`` (counter-clockwise) about its centre, on a
    canvas that holds all of it (sides rounded up to the cell stride), encoded by ``encode`` ((1, 3, H', W') →
    (1, D, H'/8, W'/8)). Cells that reach past the frame's edge are not valid."""
    H, W = image.shape[-2:]
    A = cv2.getRotationMatrix2D(((W - 1) / 2, (H - 1) / 2), degrees, 1.0)
    c, s = abs(A[0, 0]), abs(A[0, 1])
    Wt = int(np.ceil((W * c + H * s) / XFEAT_STRIDE) * XFEAT_STRIDE)
    Ht = int(np.ceil((W * s + H * c) / XFEAT_STRIDE) * XFEAT_STRIDE)
    A[:, 2] += [(Wt - W) / 2, (Ht - H) / 2]
    rgb = cv2.warpAffine(image.detach().float().cpu().permute(1, 2, 0).numpy(), A, (Wt, Ht), flags=cv2.INTER_LINEAR)
    inside = cv2.warpAffine(np.ones((H, W), np.float32), A, (Wt, Ht), flags=cv2.INTER_NEAREST)
    turned = torch.from_numpy(rgb).permute(2, 0, 1)[None]  # (1, 3, H', W')
    desc = _unit_cells(encode(turned)[0])  # (C, D)
    Hc, Wc = Ht // XFEAT_STRIDE, Wt // XFEAT_STRIDE
    whole = F.avg_pool2d(torch.from_numpy(inside)[None, None], XFEAT_STRIDE).flatten() > 1 - 1e-6
    valid = textured_cells(turned[None])[0, 0] & whole
    return _View(desc, valid, (Hc, Wc), cell_centres_px(Hc, XFEAT_STRIDE, Wc).numpy(), _grey(turned[0]), A)


def _refine_in(view_a: _View, view_b: _View, uv_a: np.ndarray, uv_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_subpixel` of points ``uv_a`` of view a (its pixels) seeded at ``uv_b`` (view b's), the two
    grey images padded at the bottom right to one size (Lucas–Kanade's pyramids need it)."""
    ga, gb = view_a.grey, view_b.grey
    H, W = max(ga.shape[0], gb.shape[0]), max(ga.shape[1], gb.shape[1])
    pad = lambda g: g if g.shape == (H, W) else np.pad(g, ((0, H - g.shape[0]), (0, W - g.shape[1])))  # noqa: E731
    return refine_subpixel(pad(ga), pad(gb), uv_a, uv_b)


@dataclass
class _PairFit:
    """Frame i against frame j: ``x_j = R x_i + t`` with ``|t| = 1``; the points are frame j's cells."""

    R: np.ndarray  # (3, 3) R_j_from_i
    t: np.ndarray  # (3,) frame i's centre in frame j, unit (zero for a still frame)
    depths: dict[int, float]  # cell of j → its depth in frame j (unit baseline), triangulated inliers
    uv: dict[int, np.ndarray]  # cell of j → where frame i sees it (px), inliers
    parallax: float  # median rotation-compensated flow, px
    inliers: int


def _solve_pair(uv_i: np.ndarray, uv_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, cells_j: np.ndarray
                ) -> _PairFit | None:
    """Relative pose of frame i against frame j from the points ``uv_j`` of j seen at ``uv_i`` in i."""
    from vo.frontend.geometry import relative_pose, triangulate

    if len(uv_i) < MIN_INLIERS:
        return None
    if np.median(np.linalg.norm(uv_j - uv_i, axis=1)) < STILL_PX:  # nothing moved: the essential matrix is void
        return _PairFit(np.eye(3), np.zeros(3), {}, dict(zip(cells_j.tolist(), uv_i, strict=True)), 0.0, len(uv_i))
    x_i, x_j = _bearings(uv_i, K_i), _bearings(uv_j, K_j)
    f = float(K_j[0, 0])
    # Bearings in a unit-focal camera: the threshold is the pixel threshold over the focal length.
    fit = relative_pose(x_i, x_j, np.eye(3), (2, 2), threshold_px=INLIER_PX / f,
                        min_iterations=RANSAC_ITERATIONS[0], max_iterations=RANSAC_ITERATIONS[1])
    if fit is None or int(fit.inliers.sum()) < MIN_INLIERS:
        return None
    T = fit.T_b_from_a  # T_j_from_i
    R, t = T[:3, :3], T[:3, 3]
    inl = fit.inliers
    # Rotation-compensated flow: how much of the motion is translation (parallax), in pixels.
    h = np.concatenate([x_i[inl], np.ones((int(inl.sum()), 1))], axis=1) @ R.T
    parallax = float(np.median(np.linalg.norm(h[:, :2] / h[:, 2:] - x_j[inl], axis=1)) * f)
    X_i, ok = triangulate(np.eye(3), T, x_i[inl], x_j[inl], min_angle_deg=0.0)  # points in frame i
    X_j = X_i @ R.T + t
    ok &= X_j[:, 2] > 0
    cells = cells_j[inl]
    return _PairFit(R, t, dict(zip(cells[ok].tolist(), X_j[ok, 2].tolist(), strict=True)),
                    dict(zip(cells.tolist(), uv_i[inl], strict=True)), parallax, int(inl.sum()))


@torch.no_grad()
def match_geometry(descriptors: torch.Tensor, images: torch.Tensor, K: torch.Tensor, confirm_weak: bool = False,
                   frame_keys: Sequence[Sequence[Hashable]] | None = None, memo: FrameMemo | None = None,
                   encode: Callable[[torch.Tensor], torch.Tensor] | None = None,
                   coarse_R_pair: torch.Tensor | None = None) -> MatchGeometry:
    """The robust geometry of B windows (see the module docstring).

    ``descriptors`` (B, N, D, H/8, W/8) pretrained descriptor maps, ``images`` (B, N, 3, H, W) in [0, 1] (any
    aspect: the estimator gives the frames their own), ``K`` (B, N, 3, 3) in pixels of those images.
    ``confirm_weak``: a weak frame (under CHAIN_BELOW inliers, located by no registration) keeps its rotation
    only when a second solve agrees, never on its own inliers, nor seeds the registration: for a finer octave,
    whose more cells give a chance solution more inliers (kitti_seq1 at 1024²: lone solves of 36 and 48
    inliers, 31–36° off).
    ``frame_keys`` (B lists of N keys) name the frames in ``memo``, which keeps what is computed of two frames
    alone for the next windows (the defaults: the window's own positions, in a memo of this call).
    ``encode`` ((1, 3, H', W') in [0, 1] → (1, D, H'/8, W'/8), the encoder that gave ``descriptors``) lets a pair
    that the upright descriptors barely match be matched with one frame turned in its plane (:data:`TURNS`);
    None: upright only.
    ``coarse_R_pair`` (B, N, N, 3, 3): the same frames' pair solves at the next coarser octave
    (:attr:`MatchGeometry.R_pair`). A weak solve that the coarser octave's solve of the same pair agrees with
    (:data:`CONFIRM_DEG`) is confirmed: a frame's direct one is kept and may seed the registration, and a frame
    still without a pose takes its rotation composed through a registered frame of a confirmed pair. The two
    octaves' cells differ, and so, mostly, do their chance solutions.
    """
    if (frame_keys is None) != (memo is None):
        raise ValueError("frame_keys and memo go together")
    B, N, D, Hc, Wc = descriptors.shape
    H, W = images.shape[-2:]
    if (Hc, Wc) != (H // XFEAT_STRIDE, W // XFEAT_STRIDE):
        raise ValueError(f"descriptor maps {Hc}×{Wc} do not match {H}×{W} images at 1/{XFEAT_STRIDE}")
    desc = _unit_cells(descriptors)  # (B, N, C, D)
    valid = textured_cells(images.detach().cpu()).to(torch.bool)
    grey = _grey(images)
    cell_uv = cell_centres_px(Hc, XFEAT_STRIDE, Wc).numpy()
    Ks = K.detach().double().cpu().numpy()
    R_out = np.tile(np.eye(3), (B, N, 1, 1))
    c_out = np.zeros((B, N, 3))
    solved = np.zeros((B, N), bool)
    solved[:, 0] = True
    scaled = solved.copy()
    inliers = np.zeros((B, N), np.int64)
    component = np.full((B, N), -1, np.int64)
    R_pair = np.full((B, N, N, 3, 3), np.nan)
    line = np.full((B, N, 2, 3), np.nan)
    coarse = None if coarse_R_pair is None else coarse_R_pair.detach().double().cpu().numpy()
    for b in range(B):

        keys = list(range(N)) if frame_keys is None else list(frame_keys[b])
        window_memo = FrameMemo() if memo is None else memo  # the far-frame steps ask for the same pairs again

        def view(i: int, t: int, b: int = b, keys: list = keys, memo: FrameMemo = window_memo) -> _View:
            """Frame i as the matching sees it, turned by ``t`` of :data:`TURNS` turns (:func:`turned_view`)."""
            if t == 0:
                return _View(desc[b, i], valid[b, i], (Hc, Wc), cell_uv, grey[b, i], np.eye(2, 3))
            return memo(("view", ((Hc, Wc), t), keys[i]),
                        lambda: turned_view(images[b, i], 360.0 * t / TURNS, encode))

        def matches_at(j: int, i: int, t: int, keys: list = keys, memo: FrameMemo = window_memo):
            """Frame j's cells found in frame i turned by ``t`` (:func:`mutual_matches`), in i's upright pixels."""
            def find():
                vj, vi = view(j, 0), view(i, t)
                cells_j, uv_j, uv_i = mutual_matches(vj.desc, vi.desc, vj.valid, vi.valid, vi.cells, vj.cell_uv,
                                                     vi.cell_uv)
                return cells_j, uv_j, uv_i if t == 0 else vi.to_upright(uv_i)
            return memo(("matches", ((Hc, Wc), t), keys[j], keys[i]), find)

        def refine_at(j: int, i: int, t: int, uv_j: np.ndarray, seed_i: np.ndarray, b: int = b):
            """Points ``uv_j`` of frame j found in frame i by Lucas–Kanade from ``seed_i`` (i's upright pixels),
            in i turned by ``t`` (:func:`refine_subpixel`)."""
            if t == 0:
                return refine_subpixel(grey[b, j], grey[b, i], uv_j, seed_i)
            vi = view(i, t)
            uv_i, ok = _refine_in(view(j, 0), vi, uv_j, vi.to_view(seed_i))
            return vi.to_upright(uv_i), ok

        def tracked_at(j: int, i: int, t: int, keys: list = keys, memo: FrameMemo = window_memo):
            """Frame j's cells found in i turned by ``t``, refined: ``(cells_j, uv_j, uv_i, ok)``."""
            def refine():
                cells_j, uv_j, uv_i = matches_at(j, i, t)
                return (cells_j, uv_j, *refine_at(j, i, t, uv_j, uv_i))
            return memo(("tracked", ((Hc, Wc), t), keys[j], keys[i]), refine)

        def pair_at(i: int, j: int, t: int, b: int = b, keys: list = keys, memo: FrameMemo = window_memo
                    ) -> _PairFit | None:
            """Frame i against frame j: frame j's cells found in frame i turned by ``t``, refined, then the pose."""
            def solve():
                cells_j, uv_j, uv_i, ok = tracked_at(j, i, t)
                return _solve_pair(uv_i[ok], uv_j[ok], Ks[b, i], Ks[b, j], cells_j[ok])
            return memo(("pair", ((Hc, Wc), t), keys[i], keys[j]), solve)

        def turn(j: int, i: int, keys: list = keys, memo: FrameMemo = window_memo) -> int:
            """The turn of frame i under which frame j's cells are found in it: upright unless the upright solve
            has under :data:`TRUST_INLIERS` inliers and another turn TURN_GAIN× as many matches that Lucas–Kanade
            confirms (the chance matches of a wrong turn survive it too, so the solve gates the search)."""
            def choose():
                if encode is None or TURNS < 2 or Hc * Wc > TURN_MAX_CELLS:
                    return 0
                upright = pair_at(i, j, 0)
                if upright is not None and upright.inliers >= TRUST_INLIERS:
                    return 0
                counts = {t: int(tracked_at(j, i, t)[3].sum()) for t in range(TURNS)}
                best = max(counts, key=lambda t: counts[t])
                return best if counts[best] >= TURN_GAIN * max(counts[0], MIN_INLIERS) else 0
            return memo(("turn", (Hc, Wc), keys[j], keys[i]), choose)

        def matches(j: int, i: int):
            """Frame j's cells found in frame i, under the pair's :func:`turn`."""
            return matches_at(j, i, turn(j, i))

        def tracked(j: int, i: int):
            """Frame j's cells found in i, refined: ``(cells_j, uv_j, uv_i, ok)`` (:func:`refine_subpixel`)."""
            return tracked_at(j, i, turn(j, i))

        def refine(j: int, i: int, uv_j: np.ndarray, seed_i: np.ndarray):
            """Points of frame j found in frame i from seeds, under the pair's :func:`turn`."""
            return refine_at(j, i, turn(j, i), uv_j, seed_i)

        def pair(i: int, j: int, record: bool = True, b: int = b) -> _PairFit | None:
            """Frame i against frame j under the pair's :func:`turn`; ``record``: kept in ``R_pair`` for the next
            octave (not a solve asked only to check another)."""
            fit = pair_at(i, j, turn(j, i))
            if fit is not None and record:
                R_pair[b, i, j] = fit.R
            return fit

        def confirmed(i: int, j: int, fit: _PairFit, b: int = b) -> bool:
            """Whether the coarser octave's solve of the pair (i, j), either way round, agrees with ``fit``'s."""
            if coarse is None:
                return False
            R = coarse[b, i, j] if np.isfinite(coarse[b, i, j]).all() else coarse[b, j, i].T
            return bool(np.isfinite(R).all()) and _agree(fit.R, R)

        fits = {i: fit for i in range(1, N) if (fit := pair(i, 0)) is not None}
        # Scales: each moving frame's depths of the reference cells against those of the scale anchor, directly
        # or through the frames that share the most of them (_chained_scales).
        # Weak direct fits (a far view, few inliers) are no anchor: they are located through a better-seen frame.
        moving = {i: ft for i, ft in fits.items() if ft.parallax >= MIN_PARALLAX_PX and ft.inliers >= CHAIN_BELOW}
        anchor = _scale_anchor(moving)
        scale = _chained_scales(moving, anchor)
        for i, ft in fits.items():
            R_out[b, i], solved[b, i], inliers[b, i] = ft.R, True, ft.inliers
            scaled[b, i] = i in scale or ft.parallax < MIN_PARALLAX_PX  # no parallax: it stays at the reference
            c_out[b, i] = ft.t * scale.get(i, 0.0)
        # The reference cells in 3-D (window units): the median depth over the frames of wide enough baseline.
        z_all: dict[int, list[float]] = {}
        for i, sc in scale.items():
            if fits[i].parallax >= WIDE_BASELINE * fits[anchor].parallax:
                for p, z in fits[i].depths.items():
                    z_all.setdefault(p, []).append(z * sc)
        cells_3d = np.array(sorted(z_all), dtype=np.int64)
        X_ref = np.zeros((0, 3))
        if len(cells_3d):
            x0 = _bearings(cell_uv[cells_3d], Ks[b, 0])
            X_ref = np.concatenate([x0, np.ones((len(x0), 1))], axis=1) * np.array(
                [np.median(z_all[p]) for p in cells_3d])[:, None]
        # A frame the reference barely sees (a far view) is located from the frame that sees it best: the 3-D
        # reference points that frame sees, tracked into it (PnP), or, with no points, its composed rotation.
        # A well-seen frame is, too, where that path is CHAIN_GAIN× stronger at both links and contradicts it.
        strong = [j for j, ft in fits.items() if ft.inliers >= CHAIN_BELOW]
        located_ids = set()
        # Where the wider path confirms a direct solve, the frame keeps that solve (and its scale), but other frames
        # are registered through the located pose: triangulating through ngp_fox's direct solves (1.2° off) left
        # its far frames 37° and 67° off, through the located ones 1.6° and 2.2°.
        reg_pose: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        composed: dict[int, int] = {}  # frame → the frame its rotation is composed through (no 3-D points to locate)
        for i in range(1, N):
            direct = fits[i].inliers if i in fits else 0
            need = CHAIN_GAIN * direct if direct >= CHAIN_BELOW else 0
            candidates = {j: matches(j, i) for j in strong if j != i and fits[j].inliers >= need}
            candidates = {j: m for j, m in candidates.items() if len(m[0]) >= need}
            if not candidates:
                continue
            j = max(candidates, key=lambda j: len(candidates[j][0]))
            located = _locate_through(i, j, fits[j], cells_3d, X_ref, candidates[j], refine, Ks[b], Wc, grey.shape[-2:])
            # At a finer octave few PnP inliers need a two-view solve to agree, as in _register_rest: a far frame of a
            # held-out orbit, located at 512² on 19 of them 105.5° off, took the two frames registered through it
            # along. (At the first octave kitti_seq1's forward motion locates frames right on as few, where no weak
            # solve agrees: 6 of 28 of its road test's frames would be lost.)
            if located is not None and confirm_weak and not _location_holds(
                    i, located[0], len(located[2]), [0, *strong, *located_ids], R_out[b], pair):
                located = None
            if located is not None:
                if need and _agree(located[0], R_out[b, i]):
                    reg_pose[i] = located[:2]  # the direct solve keeps its own pose and scale
                    continue
                R_out[b, i], c_out[b, i], seen_px = located
                inliers[b, i] = len(seen_px)
                solved[b, i] = scaled[b, i] = True
                located_ids.add(i)
                continue
            fit = pair(i, j)
            if fit is not None and fit.inliers > direct and not (need and _agree(R_out[b, j] @ fit.R, R_out[b, i])):
                R_out[b, i] = R_out[b, j] @ fit.R  # R_ref_from_i = R_ref_from_j · R_j_from_i
                solved[b, i], scaled[b, i], inliers[b, i] = True, False, fit.inliers
                composed[i] = j
        # Frames still without a scaled pose (an orbit's far side) are registered one by one through the frames
        # that have one: each registered frame's cells triangulated against its best partner, then PnP.
        registered = [0] + [i for i in range(1, N) if i in located_ids or i in scale]  # scale: well-seen only
        # No frame is well seen: the best-seen moving one fixes the window's scale, except at a finer octave, where
        # it is a lone weak solve too (kitti_seq1's (30, 11, 10) at 1024²: a seed of 48 inliers 31° off) unless the
        # coarser octave confirms it.
        if len(registered) == 1:
            seeds = [i for i, ft in fits.items() if ft.parallax >= MIN_PARALLAX_PX
                     and (confirmed(i, 0, ft) or (not confirm_weak and ft.inliers >= TRUST_INLIERS))]
            if seeds:
                k = max(seeds, key=lambda i: fits[i].inliers)
                c_out[b, k], scaled[b, k] = fits[k].t, True
                registered.append(k)
        R_reg, c_reg = R_out[b].copy(), c_out[b].copy()
        for i, (R_i, c_i) in reg_pose.items():
            R_reg[i], c_reg[i] = R_i, c_i
        for i, (R_i, c_i, n) in _register_rest(N, registered, R_reg, c_reg, tracked, pair, grey[b], Ks[b]).items():
            if n > inliers[b, i] or not scaled[b, i]:
                R_out[b, i], c_out[b, i], inliers[b, i] = R_i, c_i, n
                R_reg[i], c_reg[i] = R_i, c_i
                solved[b, i] = scaled[b, i] = True
                registered.append(i)
        # A weak rotation (no registration located the frame) is kept only when two independent solves agree:
        # few inliers on a wide baseline are often a wrong solution. The candidates are the direct solve and those
        # composed through each registered frame; the best-seen one the coarser octave confirms, else the best-seen
        # of an agreeing pair; with none, the best-seen one if it has at least TRUST_INLIERS (and ``confirm_weak``
        # is off), else the rays' conversion. A frame with no solve takes a confirmed candidate only.
        points: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # registered frame → its triangulated cells
        for i in range(1, N):
            if i in registered or inliers[b, i] >= CHAIN_BELOW or (not solved[b, i] and coarse is None):
                continue
            candidates, sure = [], []
            for j in [0] + registered[1:]:
                fit = fits.get(i) if j == 0 else pair(i, j)
                if fit is not None:
                    cand = (fit.inliers, R_reg[j] @ fit.R, j == 0, j)  # R_ref_from_i, direct or via j
                    candidates.append(cand)
                    if confirmed(i, j, fit):
                        sure.append(cand)
            if not solved[b, i] and not sure:
                continue
            agreed = max(sure, key=lambda cand: cand[0]) if sure else agreed_rotation(
                candidates, alone=None if confirm_weak else TRUST_INLIERS)
            if agreed is None:
                R_out[b, i], c_out[b, i] = np.eye(3), 0.0
                solved[b, i] = scaled[b, i] = False
                continue
            R_out[b, i], inliers[b, i], solved[b, i] = agreed[1], agreed[0], True
            if not agreed[2]:  # composed: the direct solve's centre is not this rotation's
                c_out[b, i], scaled[b, i] = 0.0, False
            if not scaled[b, i]:
                # Scaled through a located frame j; a weak direct solve (j = 0) is no anchor of scale, as above
                # (kitti_seq1's (31, 49, 46): a 29-inlier direct solve scaled took centres 0.01–0.04 → 0.06–0.13 off).
                j = agreed[3]
                fit = pair(i, j) if j else fits[i]
                path = None
                if j:
                    if j not in points:
                        points[j] = _triangulated_cells(j, registered, R_reg, c_reg, tracked, Ks[b])
                    path = _centre_through(i, j, fit, points[j], matches(j, i), refine, R_reg[j], c_reg[j], Ks[b],
                                           cell_uv, Wc)
                if path is not None:
                    c_out[b, i], scaled[b, i] = path, True
                elif fit.parallax >= MIN_PARALLAX_PX:  # the direction from j is solved, not the distance
                    line[b, i] = c_reg[j], R_reg[j] @ fit.t
        # A well-seen frame whose rotation is composed through j, and that nothing scaled since, still lies on the
        # half-line from j that their solve gives, as a weak one does (a held-out orbit's frame of 727 inliers had
        # only the rays' centre, 1.0 of the scene's size off, and dragged the window's alignment with it).
        for i, j in composed.items():
            fit = pair(i, j)
            if (solved[b, i] and not scaled[b, i] and scaled[b, j] and not np.isfinite(line[b, i]).all()
                    and fit.parallax >= MIN_PARALLAX_PX and np.allclose(R_out[b, i], R_out[b, j] @ fit.R)):
                line[b, i] = c_out[b, j], R_out[b, j] @ fit.t
        component[b, solved[b]] = 0
        sides = np.flatnonzero(solved[b]).tolist()  # the reference's side, before any component joins it
        k = 0
        for members in _components(N, [i for i in range(N) if not solved[b, i]], pair, matches, tracked, grey[b],
                                   Ks[b]):
            R_link = _component_link(members, sides, R_out[b], pair)
            k += R_link is None
            for i, (R_i, n) in members.items():
                R_out[b, i] = R_i if R_link is None else R_link @ R_i
                inliers[b, i], component[b, i], solved[b, i] = n, k if R_link is None else 0, R_link is not None
        extent = np.linalg.norm(c_out[b], axis=-1).max()
        if extent > 0:
            c_out[b] /= extent
            line[b, :, 0] /= extent
    return MatchGeometry(torch.from_numpy(R_out), torch.from_numpy(c_out), torch.from_numpy(solved),
                         torch.from_numpy(scaled), torch.from_numpy(inliers), torch.from_numpy(component),
                         torch.from_numpy(R_pair), torch.from_numpy(line))


def _components(N: int, pending: list[int], pair, matches, tracked, grey: np.ndarray, Ks: np.ndarray
                ) -> list[dict[int, tuple[np.ndarray, int]]]:
    """Components of the ``pending`` frames (those the reference's side did not reach) that see each other:
    each seeded by the pending pair of most mutual matches whose solve has at least :data:`TRUST_INLIERS` inliers
    and parallax, then grown by :func:`_register_rest` among the pending frames. Returns, per component,
    ``{frame: (R_anchor_from_cam, inliers)}`` (the anchor is the seed pair's second frame)."""
    out = []
    pending = list(pending)
    failed: set[tuple[int, int]] = set()
    while len(pending) >= 2:
        ranked = sorted((len(matches(j, i)[0]), i, j) for i in pending for j in pending if i > j)
        seed = None
        for count, i, j in reversed(ranked):
            if count < TRUST_INLIERS:
                break
            if (i, j) in failed:
                continue
            fit = pair(i, j)
            if fit is not None and fit.inliers >= TRUST_INLIERS and fit.parallax >= MIN_PARALLAX_PX:
                seed = i, j, fit
                break
            failed.add((i, j))
        if seed is None:
            break
        i, j, fit = seed
        R, c = np.tile(np.eye(3), (N, 1, 1)), np.zeros((N, 3))
        R[i], c[i] = fit.R, fit.t  # frame i in the anchor j's frame, unit baseline
        members = {j: (np.eye(3), fit.inliers), i: (fit.R, fit.inliers)}
        grown = _register_rest(N, [j, i], R, c, tracked, pair, grey, Ks,
                               candidates=[k for k in pending if k not in members])
        members.update({k: (R_k, n) for k, (R_k, _, n) in grown.items()})
        out.append(members)
        pending = [k for k in pending if k not in members]
    return out


def _component_link(members: dict[int, tuple[np.ndarray, int]], sides: list[int], R: np.ndarray, pair
                    ) -> np.ndarray | None:
    """``R_ref_from_anchor`` (3, 3) of a component (``{frame: (R_anchor_from_cam, inliers)}``, :func:`_components`)
    through the cells' solves of its frames against the reference side's ``sides`` (rotations ``R`` (N, 3, 3)
    ``R_ref_from_cam``): the best-seen of two that agree (:func:`agreed_rotation`, never one alone), or None.
    Turned onto the predicted rays instead, a held-out orbit's far side of three frames ended 173° off, though
    its frames' solves against two frames of the near side (59 and 107 inliers) were 2° and 5° off."""
    candidates = [(fit.inliers, R[j] @ fit.R @ R_i.T, False) for i, (R_i, _) in members.items() for j in sides
                  if (fit := pair(i, j, record=False)) is not None]
    agreed = agreed_rotation(candidates, alone=None)
    return None if agreed is None else agreed[1]


def _register_rest(N: int, registered: list[int], R: np.ndarray, c: np.ndarray, tracked, pair, grey: np.ndarray,
                   Ks: np.ndarray, candidates: list[int] | None = None) -> dict[int, tuple[np.ndarray, np.ndarray, int]]:
    """Incremental registration of the ``candidates`` (default: the frames not in ``registered``, whose poses
    ``R`` (N, 3, 3) ``R_ref_from_cam`` and centres ``c`` (N, 3) are known, in window units): the pending frame
    with the most refined matches to a registered one is located by PnP on that frame's triangulated cells, then
    joins it; until none is left or none can be located. ``tracked(j, i)`` gives frame j's cells found in i,
    refined: ``(cells_j, uv_j, uv_i, ok)``; ``pair(i, k, record=False)`` frame i's two-view solve against frame
    k (:class:`_PairFit`, ``R = R_k_from_i``) or None. A location must hold (:func:`_location_holds`). Returns
    ``{frame: (R_ref_from_cam, centre, PnP inliers)}``."""
    R, c = R.copy(), c.copy()
    registered = list(registered)
    pending = [i for i in range(N) if i not in registered] if candidates is None else list(candidates)
    if not pending or len(registered) < 2:  # one frame alone gives no 3-D points
        return {}
    H, W = grey.shape[1:]
    points: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    out: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
    tried: set[tuple[int, int]] = set()
    while pending:
        options = [(int(tracked(j, i)[3].sum()), i, j) for i in pending for j in registered if (i, j) not in tried]
        options = [o for o in options if o[0] >= MIN_INLIERS]
        if not options:
            break
        _, i, j = max(options)
        tried.add((i, j))
        if j not in points:
            points[j] = _triangulated_cells(j, registered, R, c, tracked, Ks)
        cells_3d, X = points[j]
        cells_j, _, uv_i, ok = tracked(j, i)
        lookup = dict(zip(cells_3d.tolist(), X, strict=True))
        keep = ok & np.isin(cells_j, cells_3d)
        if keep.sum() < MIN_INLIERS:
            continue
        located = _pnp(uv_i[keep], np.array([lookup[p] for p in cells_j[keep].tolist()]), Ks[i], (W, H))
        if located is None or not _location_holds(i, located[0], located[2], registered, R, pair):
            continue
        R[i], c[i] = located[0], located[1]
        out[i] = (located[0], located[1], located[2])
        registered.append(i)
        pending.remove(i)
    return out


def _location_holds(i: int, R_loc: np.ndarray, inliers: int, known: list[int], R: np.ndarray, pair) -> bool:
    """Whether frame i's PnP location ``R_loc`` (``R_ref_from_cam``) on ``inliers`` PnP inliers is kept: on at least
    :data:`TRUST_INLIERS`, or where a two-view solve against a frame of known pose (``known``, rotations ``R``
    (N, 3, 3)), composed, agrees with it (:data:`CONFIRM_DEG`). An orbit's far frames are located on 12–19
    inliers, right or 92–143° off, and the wrong ones disagree with every solve (a held-out orbit's: 90.5–93.6°
    from all five, one of 176 inliers)."""
    return inliers >= TRUST_INLIERS or any(
        (fit := pair(i, k, record=False)) is not None and _agree(R[k] @ fit.R, R_loc) for k in dict.fromkeys(known)
        if k != i)


def _centres_from_lines(R: np.ndarray, c: np.ndarray, scaled: np.ndarray, frames: list[int], fit_of,
                        given: dict[int, list[tuple[np.ndarray, np.ndarray]]] | None = None,
                        look_at: np.ndarray | None = None) -> list[int]:
    """Centres of the solved, unscaled ``frames`` where the lines of their solves meet: frame i's solve against a
    scaled frame j (``fit_of(i, j)``, :class:`_PairFit` or None) whose rotation agrees with the frames' own
    (``R_jᵀ R_i`` within :data:`LINES_AGREE_DEG`) puts its centre on the half-line ``c_j + s R_j t``, s > 0;
    ``given`` adds a frame's half-lines ``(origin, unit direction)`` known otherwise (the cells' solve,
    :attr:`MatchGeometry.centre_line`), and ``look_at`` (3,), the point the scaled frames look at
    (:func:`_look_at`), the half-line back along each frame's optical axis from it.
    The frame whose lines span the widest angle (at least :data:`LINES_MIN_DEG`) takes their least-squares point,
    ahead on every line it keeps within :data:`LINES_AGREE_DEG` (:func:`_meet`); it is then scaled and gives
    lines to the rest. Only while no frame's lines meet does a frame take a point on one line at the distance
    its shared depths give (:func:`_along_line`, the most shared first), and only while none has that, the
    look-at line. ``R`` (N, 3, 3) ``R_ref_from_cam``, ``c`` (N, 3) and ``scaled`` (N,) are one window's,
    updated in place. Returns the frames so placed, in order."""
    pending, placed = list(frames), []
    while pending:
        best, measured = None, {}
        for i in pending:
            fits = {j: fit_of(i, j) for j in np.flatnonzero(scaled).tolist()}  # fit_of memoises its solves
            measured[i] = [(c[j], R[j] @ fit.t) for j, fit in fits.items() if _gives_line(fit, R[j].T @ R[i])]
            measured[i] += (given or {}).get(i, [])
        for i in pending:
            point = _meet(measured[i])
            if point is not None and (best is None or point[1] > best[2]):
                best = i, point[0], point[1]
        # One line alone: the distance along it from the depths the line's frame shares with a scaled pair.
        for i in pending if best is None else []:
            for j in np.flatnonzero(scaled).tolist():
                point = _along_line(i, j, R, c, scaled, fit_of)
                if point is not None and (best is None or point[1] > best[2]):
                    best = i, point[0], point[1]
        # The look-at line is a prior (the axes point only near the object): a frame takes it only when no frame
        # can be placed on measurements.
        for i in pending if best is None and look_at is not None else []:
            point = _meet(measured[i] + [(look_at, -R[i][:, 2])])
            if point is not None and (best is None or point[1] > best[2]):
                best = i, point[0], point[1]
        if best is None:
            break
        i, c[i], _ = best
        scaled[i] = True
        pending.remove(i)
        placed.append(i)
    return placed


def _along_line(i: int, j: int, R: np.ndarray, c: np.ndarray, scaled: np.ndarray, fit_of
                ) -> tuple[np.ndarray, int] | None:
    """Frame i's centre on the line of its solve against scaled frame j (``fit_of(i, j)``, its rotation agreeing
    within :data:`LINES_AGREE_DEG`), at the distance that the depths of j's points in it share with those in j's
    solve against another scaled frame k, whose baseline ``|c_k − c_j|`` is known (that solve's rotation and
    direction within :data:`LINES_AGREE_DEG` of the centres'): the median ratio over at least
    :data:`MIN_SHARED_DEPTHS` points, the k of most shared points. Returns (centre (3,), shared points) or None."""
    fit = fit_of(i, j)
    if not _gives_line(fit, R[j].T @ R[i]):
        return None
    best = None
    for k in np.flatnonzero(scaled).tolist():
        baseline = float(np.linalg.norm(c[k] - c[j]))
        ref = fit_of(k, j) if k != j and baseline > 0 else None
        # The pair's solve must agree with the centres it scales by, in rotation and in direction.
        if not _gives_line(ref, R[j].T @ R[k]) \
                or _cos_ahead(c[k], [(c[j], R[j] @ ref.t)])[0] < np.cos(np.radians(LINES_AGREE_DEG)):
            continue
        ratios = _depth_ratios(ref.depths, fit.depths)
        if len(ratios) >= MIN_SHARED_DEPTHS and (best is None or len(ratios) > best[1]):
            best = c[j] + baseline * float(np.median(ratios)) * (R[j] @ fit.t), len(ratios)
    return best


def _gives_line(fit: _PairFit | None, R_ji: np.ndarray) -> bool:
    """Whether a solve puts its frame on a line: it moved (parallax) and its rotation agrees with the frames' own
    ``R_ji`` within :data:`LINES_AGREE_DEG`."""
    return fit is not None and fit.parallax >= MIN_PARALLAX_PX and _agree(fit.R, R_ji, LINES_AGREE_DEG)


def _scale_anchor(moving: dict[int, _PairFit]) -> int | None:
    """The frame whose depths set the window's scale: the most inliers × parallax (as many depths as inliers, each
    as precise as its baseline is wide). The widest baseline alone was often a far view of few inliers: a held-out
    orbit's 1024² window took one of 89 inliers (523 px) over frames of 1128 and 1028 (210 and 254 px), and its
    centres came out 0.15–0.58 of the scene's size off, all rotations right; with this anchor, 0.010–0.061."""
    return max(moving, key=lambda i: moving[i].parallax * moving[i].inliers) if moving else None


def _chained_scales(moving: dict[int, _PairFit], anchor: int | None) -> dict[int, float]:
    """Each moving frame's scale (its solve's unit baseline in the ``anchor``'s units): the median ratio of the
    reference cells' depths against the scaled frame it shares the most of (at least :data:`MIN_SHARED_DEPTHS`),
    grown from the anchor in that order. Against the anchor alone, a frame that shares few cells with it stays
    unscaled or is scaled on a handful (a held-out orbit's 1024² window: a frame of 1532 inliers scaled 5× off)."""
    if anchor is None:
        return {}
    ratios = {(i, k): r for i in moving for k in moving if i != k
              and len(r := _depth_ratios(moving[k].depths, moving[i].depths)) >= MIN_SHARED_DEPTHS}
    scale = {anchor: 1.0}
    while links := [(len(r), i, k) for (i, k), r in ratios.items() if k in scale and i not in scale]:
        _, i, k = max(links)
        scale[i] = scale[k] * float(np.median(ratios[i, k]))
    return scale


def _depth_ratios(ref: dict[int, float], depths: dict[int, float]) -> list[float]:
    """``ref[p] / depths[p]`` over the points both solves triangulated (positive depths): one solve's scale in the
    other's units."""
    return [ref[p] / z for p, z in depths.items() if p in ref and z > 0]


def _look_at(R: np.ndarray, c: np.ndarray, scaled: np.ndarray) -> np.ndarray | None:
    """The point (3,) that the optical axes of the scaled frames all point at, within :data:`LOOK_AT_DEG`
    (an object's centre; at least :data:`LOOK_AT_FRAMES` frames, spread as :func:`_meet` asks), or None: a walk's
    axes are near parallel, and frames looking elsewhere leave no such point. ``R`` (N, 3, 3) ``R_ref_from_cam``,
    ``c`` (N, 3), ``scaled`` (N,)."""
    lines = [(c[j], R[j][:, 2]) for j in np.flatnonzero(scaled).tolist()]
    if len(lines) < LOOK_AT_FRAMES or (met := _meet(lines, LOOK_AT_DEG)) is None \
            or (_cos_ahead(met[0], lines) < np.cos(np.radians(LOOK_AT_DEG))).any():  # _meet dropped a line
        return None
    return met[0]


def _cos_ahead(point: np.ndarray, lines: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(L,) cosine of the angle between each half-line ``(origin, unit direction)`` and the way to ``point``."""
    o, d = np.array([ln[0] for ln in lines]), np.array([ln[1] for ln in lines])
    ahead = point - o
    return np.einsum("li,li->l", ahead, d) / np.maximum(np.linalg.norm(ahead, axis=1), 1e-12)


def _meet(lines: list[tuple[np.ndarray, np.ndarray]], ahead_deg: float = LINES_AGREE_DEG
          ) -> tuple[np.ndarray, float] | None:
    """The least-squares point of half-lines ``(origin (3,), unit direction (3,))`` and the widest angle between
    two of them (degrees), or None where they span under :data:`LINES_MIN_DEG`; a line the point is not ahead on
    within ``ahead_deg`` is dropped (the worst first) and the point found again without it."""
    while len(lines) >= 2:
        d = np.array([ln[1] for ln in lines])
        spread = float(np.degrees(np.arccos(np.clip(np.abs(d @ d.T), 0.0, 1.0))).max())
        if spread < LINES_MIN_DEG:
            return None
        P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (L, 3, 3): away from each line
        o = np.array([ln[0] for ln in lines])
        point = np.linalg.solve(P.sum(axis=0), np.einsum("lij,lj->i", P, o))
        cos = _cos_ahead(point, lines)
        if (cos >= np.cos(np.radians(ahead_deg))).all():
            return point, spread
        lines = [ln for k, ln in enumerate(lines) if k != int(np.argmin(cos))]
    return None


def _agree(R_a: np.ndarray, R_b: np.ndarray, within_deg: float = CONFIRM_DEG) -> bool:
    """Two rotations within ``within_deg`` (:data:`CONFIRM_DEG`)."""
    return float(geodesic_angle_deg(R_a, R_b)) < within_deg


def agreed_rotation(candidates: list[tuple], alone: int | None = TRUST_INLIERS) -> tuple | None:
    """The solve to keep among a weak frame's ``(inliers, R_ref_from_cam, direct, …)`` candidates: the best-seen of
    the best-seen pair that agrees within :data:`CONFIRM_DEG`, else the best-seen one if it has at least
    ``alone`` inliers (None: never on its own), else None."""
    ranked = sorted(candidates, key=lambda cand: -cand[0])
    for k, a in enumerate(ranked):
        if any(_agree(a[1], c[1]) for c in ranked[k + 1:]):
            return a
    return ranked[0] if ranked and alone is not None and ranked[0][0] >= alone else None


def _centre_through(i: int, j: int, fit: _PairFit, points_j: tuple[np.ndarray, np.ndarray], m_ji, refine,
                    R_j: np.ndarray, c_j: np.ndarray, Ks: np.ndarray, cell_uv: np.ndarray, Wc: int
                    ) -> np.ndarray | None:
    """Frame i's centre (reference frame, window units) through its solve ``fit`` against the registered frame j
    (pose ``R_j``, ``c_j``): j's cells in 3-D, ``points_j`` (:func:`_triangulated_cells`), tracked into i
    (:func:`_track_seeded`), triangulated again on the solve's unit baseline; the median ratio of their known depths
    in j to these (over at least :data:`MIN_SHARED_DEPTHS`) scales the solve's translation. Or None.
    Tracked, not matched: the cells j matches with the reference and with i need not be the same ones (new_tsukuba's
    (5, 61, 88) at 1024²: 55 and 77 of 61's cells, 2 in common). On its (25, 58, 89) it takes the centres from
    0.47 to 0.016 of the sequence's scale off; on (5, 61, 88) only 1 of 28 tracks (they are out of 88's view), and
    the half-line remains."""
    cells, X = points_j
    if fit.parallax < MIN_PARALLAX_PX or len(cells) < MIN_SHARED_DEPTHS:
        return None
    uv_j = cell_uv[cells]
    uv_i, ok = _track_seeded(j, i, uv_j, m_ji, refine, Wc)
    X_unit, good = _triangulated_inliers(se3_inverse(se3_from_Rt(fit.R, fit.t)), uv_j[ok], uv_i[ok], Ks[j], Ks[i])
    z_known = ((X[ok] - c_j) @ R_j)[:, 2]  # depths in frame j: R_j_from_ref (X − c_j)
    good &= z_known > 0
    if good.sum() < MIN_SHARED_DEPTHS:
        return None
    return c_j + R_j @ (float(np.median(z_known[good] / X_unit[good, 2])) * fit.t)  # t: i's centre in j


def _track_seeded(j: int, i: int, uv_j: np.ndarray, m_ji, refine, Wc: int) -> tuple[np.ndarray, np.ndarray]:
    """Points ``uv_j`` (M, 2) of frame j found in frame i, ``(uv_i, ok)``: ``refine(j, i, uv_j, seeds)``
    (Lucas–Kanade) seeded by the displacement of the j → i descriptor match ``m_ji`` = ``(cells_j, centres_j,
    uv_i)`` of the cell each lies in (elsewhere the median one)."""
    cells_j, centres_j, uv_i_cells = m_ji
    flow = dict(zip(cells_j.tolist(), uv_i_cells - centres_j, strict=True))  # j-cell → displacement into i
    cell_of = (np.floor(uv_j[:, 1] / XFEAT_STRIDE) * Wc + np.floor(uv_j[:, 0] / XFEAT_STRIDE)).astype(int)
    median_flow = np.median(uv_i_cells - centres_j, axis=0) if len(cells_j) else np.zeros(2)
    seed = uv_j + np.array([flow.get(int(c), median_flow) for c in cell_of]).reshape(-1, 2)
    return refine(j, i, uv_j, seed)


def _triangulated_inliers(T_b_from_a: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K_a: np.ndarray,
                          K_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points seen at ``uv_a`` (M, 2) px in frame a and ``uv_b`` in frame b, triangulated in frame a: ``(X (M, 3),
    good (M,))``, good where seen at an angle of at least :data:`MIN_TRIANGULATION_DEG`, in front of both and
    reprojecting within :data:`INLIER_PX` in both frames."""
    from vo.frontend.geometry import triangulate

    x_a, x_b = _bearings(uv_a, K_a), _bearings(uv_b, K_b)
    X_a, good = triangulate(np.eye(3), T_b_from_a, x_a, x_b, min_angle_deg=MIN_TRIANGULATION_DEG)
    X_b = X_a @ T_b_from_a[:3, :3].T + T_b_from_a[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        err_a = np.linalg.norm(X_a[:, :2] / X_a[:, 2:] - x_a, axis=1) * K_a[0, 0]
        err_b = np.linalg.norm(X_b[:, :2] / X_b[:, 2:] - x_b, axis=1) * K_b[0, 0]
    return X_a, good & (err_a < INLIER_PX) & (err_b < INLIER_PX)


def _triangulated_cells(j: int, registered: list[int], R: np.ndarray, c: np.ndarray, tracked, Ks: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Frame j's cells in 3-D (reference frame, window units) ``(cells (M,), X (M, 3))``, triangulated with the
    registered partner that gives the most points (:func:`_triangulated_inliers`)."""
    best = (np.zeros(0, np.int64), np.zeros((0, 3)))
    T_ref = {k: se3_from_Rt(R[k], c[k]) for k in registered}
    for k in registered:
        if k == j:
            continue
        cells, uv_j, uv_k, ok = tracked(j, k)
        if ok.sum() < MIN_INLIERS:
            continue
        X_j, good = _triangulated_inliers(se3_inverse(T_ref[k]) @ T_ref[j], uv_j[ok], uv_k[ok], Ks[j], Ks[k])
        cells = cells[ok]
        if good.sum() > len(best[0]):
            best = (cells[good], X_j[good] @ R[j].T + c[j])
    return best


def _locate_through(i: int, j: int, fit_j: _PairFit, cells_3d: np.ndarray, X_ref: np.ndarray, m_ji, refine, Ks,
                    Wc: int, size: tuple[int, int]):
    """Frame i's ``(R_ref_from_i, centre, {reference cell: pixel})`` by PnP on the 3-D reference cells that frame
    j sees, tracked from j into i (``refine(j, i, uv_j, seeds)``: Lucas–Kanade seeded by the j → i descriptor
    matches), or None; ``size`` (H, W) of the frames."""
    seen = [k for k, p in enumerate(cells_3d.tolist()) if p in fit_j.uv]
    if len(seen) < MIN_INLIERS:
        return None
    uv_j = np.array([fit_j.uv[int(cells_3d[k])] for k in seen])
    uv_i, ok = _track_seeded(j, i, uv_j, m_ji, refine, Wc)
    H, W = size
    located = _pnp(uv_i[ok], X_ref[seen][ok], Ks[i], (W, H))
    if located is None:
        return None
    cells = cells_3d[seen][ok][located[3]]
    return located[0], located[1], dict(zip(cells.tolist(), uv_i[ok][located[3]], strict=True))


def _pnp(uv: np.ndarray, X_ref: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """``(R_ref_from_cam, centre, inlier count, inlier mask)`` of a camera seeing reference points ``X_ref``
    (M, 3) at ``uv`` (M, 2) px (PoseLib LO-RANSAC + refinement), or None."""
    from vo.frontend.geometry import absolute_pose

    if len(uv) < MIN_INLIERS:
        return None
    fit = absolute_pose(uv, X_ref, K, size, threshold_px=2 * INLIER_PX,
                        min_iterations=RANSAC_ITERATIONS[0], max_iterations=RANSAC_ITERATIONS[1])
    if fit is None or int(fit.inliers.sum()) < MIN_INLIERS:
        return None
    T = fit.T_b_from_a  # T_cam_from_ref
    R = T[:3, :3].T
    return R, -R @ T[:3, 3], int(fit.inliers.sum()), fit.inliers



def join_unsolved(geometry: MatchGeometry, b: int, images: torch.Tensor, K: torch.Tensor, matcher) -> list[int]:
    """Window ``b``'s frames the cells left unsolved joined to its solved side through sparse matches:
    ``matcher`` (:class:`vo.frontend.xfeat.LighterGlueMatcher`) on ``images`` (N, 3, H, W) in [0, 1] with ``K``
    (N, 3, 3) in their pixels. An unsolved frame's candidates are its solves against the solved frames and the
    paths through another unsolved frame (its solve against that frame, and that frame's against a solved one),
    composed to the reference; one is kept where two independent ones agree within :data:`CONFIRM_DEG`
    (:func:`agreed_rotation`), and the frame with the best-seen kept candidate joins first, so later ones may be
    solved through it. Only when no frame has two that agree does a candidate stand alone: one of at least
    :data:`CHAIN_BELOW` inliers whose every link has no rival rotation :data:`RIVAL_DEG` away supported by
    :data:`RIVAL_SHARE` of its support (:func:`vo.frontend.geometry.rival_share`). A frame of a component brings
    its component's mutual rotations along. A joined frame whose own solve against the reference agrees with its
    rotation also takes that solve's centre, scaled as the cells' are (:func:`_sparse_centres`); a component's
    frames take them only when all of them have one; the window's solved frames still without one are then placed
    on their lines (:func:`place_on_lines`). Updates ``geometry`` in place; returns the joined frames in the order
    joined.

    Why: the cells match by mutual nearest neighbours, which fail on wide baselines that a learned matcher reading
    both frames at once still bridges: on the pairs of new_tsukuba's first ten N = 3 evaluation sets at 512²,
    LighterGlue's solves come within 15° on 17 of 30 pairs, the cells' on 11, SIFT's on 9. But the inlier count
    does not tell a wrong one: kitti_seq1's forward motion along a road gives solves of 120–229 inliers 10–85° off
    (a narrow field of view confuses turning with moving), and ngp_fox's of 38–84, 43–107° off. A rival does: of
    the LighterGlue solves of at least 80 inliers on the pairs of the three real sets' 40 N = 3 evaluation sets,
    the 42 that are 15° or more off all have a rival holding 0.91 or more of their support, and 133 of the 225
    right ones none holding 0.8. Paths through unsolved frames let a window that only the reference holds join
    by its triangles."""
    from vo.frontend.geometry import rival_share

    solved = geometry.solved[b].numpy().copy()
    if solved.all():
        return []
    link = _SparseLinks(images, K, matcher)
    matched, Ks = link.matched, link.Ks
    alone: dict[tuple[int, int], bool] = {}

    def stands_alone(i: int, j: int) -> bool:
        """Link i → j may be trusted without a second solve: CHAIN_BELOW inliers and no rival rotation."""
        if (i, j) not in alone:
            fit = link(i, j)
            alone[i, j] = fit is not None and fit.inliers >= CHAIN_BELOW and rival_share(
                _bearings(matched[i, j][0], Ks[i]), _bearings(matched[i, j][1], Ks[j]), fit.R,
                INLIER_PX / float(Ks[j][0, 0]), away_deg=RIVAL_DEG) < RIVAL_SHARE
        return alone[i, j]

    R = geometry.R_world_from_cam[b].numpy().copy()
    component = geometry.component[b].numpy().copy()
    R_component = R.copy()  # a component's frames: R_anchor_from_cam
    joined: list[int] = []
    groups: list[list[int]] = []  # the frames joined together, as one component
    while not solved.all():
        kept, unagreed = {}, {}
        for i in np.flatnonzero(~solved).tolist():
            candidates = []  # (inliers of the weaker link, R_ref_from_i, direct, links)
            for j in np.flatnonzero(solved).tolist():
                if (fit := link(i, j)) is not None:
                    candidates.append((fit.inliers, R[j] @ fit.R, j == 0, [(i, j)]))  # R_ref_from_j · R_j_from_i
                for k in np.flatnonzero(~solved).tolist():
                    if k != i and (ik := link(i, k)) is not None and (kj := link(k, j)) is not None:
                        candidates.append((min(ik.inliers, kj.inliers), R[j] @ kj.R @ ik.R, False, [(i, k), (k, j)]))
            if (agreed := agreed_rotation(candidates, alone=None)) is not None:
                kept[i] = agreed
            else:
                unagreed[i] = candidates
        # Agreed solves join first (a frame they join may give a lone frame its second solve); only without one is
        # a frame's best-seen candidate that stands alone tried.
        if not kept:
            for i, candidates in unagreed.items():
                lone = (c for c in sorted(candidates, key=lambda c: -c[0])
                        if c[0] >= CHAIN_BELOW and all(stands_alone(*ln) for ln in c[3]))
                if (c := next(lone, None)) is not None:
                    kept[i] = c
        if not kept:
            break
        i = max(kept, key=lambda k: kept[k][0])
        n, R_i = kept[i][:2]
        mates = [i] if component[i] < 1 else np.flatnonzero((component == component[i]) & ~solved).tolist()
        for m in mates:
            R[m] = R_i @ R_component[i].T @ R_component[m]
            geometry.R_world_from_cam[b, m] = torch.from_numpy(R[m])
            geometry.centres[b, m], geometry.centre_line[b, m] = 0.0, float("nan")
            geometry.solved[b, m], geometry.scaled[b, m], geometry.component[b, m] = True, False, 0
            solved[m] = True
            joined.append(m)
        groups.append(mates)
        geometry.inliers[b, i] = n
    direct = {i: fit for i in joined if (fit := link(i, 0)) is not None and _agree(fit.R, R[i])}
    # A component takes the matches' centres together or not at all: a member left to the rays' centre beside one
    # in the matches' scale is off by the ratio of the two scales.
    direct = {i: fit for i, fit in direct.items() if all(m in direct for g in groups if i in g for m in g)}
    _sparse_centres(geometry, b, direct, link)
    place_on_lines(geometry, b, link)
    return joined


class _SparseLinks:
    """One window's frames against each other on sparse matches: ``matcher``
    (:class:`vo.frontend.xfeat.LighterGlueMatcher`) on ``images`` (N, 3, H, W) in [0, 1] with ``K`` (N, 3, 3) in
    their pixels. ``link(i, j)``: frame i against frame j (:class:`_PairFit`, R = R_j_from_i, depths keyed by j's
    keypoints; None where unsolved), memoised; :attr:`matched` keeps each link's matches (uv in i, uv in j) px."""

    def __init__(self, images: torch.Tensor, K: torch.Tensor, matcher) -> None:
        self.grey, self.Ks, self.matcher = _grey(images), K.detach().double().cpu().numpy(), matcher
        self.feats: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.fits: dict[tuple[int, int], _PairFit | None] = {}
        self.matched: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, i: int, j: int) -> _PairFit | None:
        if (i, j) not in self.fits:
            for k in (i, j):
                if k not in self.feats:
                    self.feats[k] = self.matcher.features(self.grey[k])
            size = tuple(self.grey.shape[-2:])
            pairs = self.matcher.match(self.feats[j], self.feats[i], size, size)  # [keypoint of j, keypoint of i]
            self.matched[i, j] = (self.feats[i][0][pairs[:, 1]], self.feats[j][0][pairs[:, 0]])
            self.fits[i, j] = _solve_pair(*self.matched[i, j], self.Ks[i], self.Ks[j], pairs[:, 0])
        return self.fits[i, j]


def place_on_lines(geometry: MatchGeometry, b: int, link) -> list[int]:
    """Window ``b``'s solved frames left without a centre placed where the lines of their solves against its scaled
    frames meet (:func:`_centres_from_lines`, ``link(i, j)`` the solves, as :class:`_SparseLinks`), the centres
    then renormalised (the farthest at 1). Updates ``geometry`` in place; returns the frames placed, in order."""
    scaled, centres = geometry.scaled[b].numpy(), geometry.centres[b].numpy()  # views: updated in place
    line, R = geometry.centre_line[b].numpy(), geometry.R_world_from_cam[b].numpy()
    pending = np.flatnonzero(geometry.solved[b].numpy() & ~scaled).tolist()
    if not pending:
        return []
    given = {i: [(line[i, 0].copy(), line[i, 1].copy())] for i in pending if np.isfinite(line[i]).all()}
    placed = _centres_from_lines(R, centres, scaled, pending, link, given, _look_at(R, centres, scaled))
    if placed:
        extent = np.linalg.norm(centres, axis=-1).max()
        centres /= extent
        line[:, 0] /= extent
        line[placed] = np.nan
    return placed


def place_unscaled(geometry: MatchGeometry, b: int, images: torch.Tensor, K: torch.Tensor, matcher) -> list[int]:
    """:func:`place_on_lines` on sparse matches (:class:`_SparseLinks` of ``images`` (N, 3, H, W), ``K``,
    ``matcher``) for a window whose frames are all solved but some not scaled (an orbit's far side, solved through
    a frame whose cells it shares too few depths with); returns the frames placed."""
    return place_on_lines(geometry, b, _SparseLinks(images, K, matcher))


def _sparse_centres(geometry: MatchGeometry, b: int, direct: dict[int, _PairFit], link) -> None:
    """The centres of window ``b``'s joined frames from their sparse solves against the reference, ``direct``
    (frame → :class:`_PairFit`, depths keyed by the reference's keypoints), in the window's units: each frame's
    depths of the reference keypoints against those of a scaled frame's own sparse solve (``link(k, 0)``; the
    median ratio over at least :data:`MIN_SHARED_DEPTHS`), or, where no frame but the reference is scaled, against
    those of the joined frame of best depths (:func:`_scale_anchor`); then the window normalised again (the farthest centre at 1). A
    joined frame without parallax stays at the reference."""
    scaled = geometry.scaled[b].numpy().copy()
    centres = geometry.centres[b].numpy().copy()
    still = [i for i, fit in direct.items() if fit.parallax < MIN_PARALLAX_PX]
    moving = {i: fit for i, fit in direct.items() if fit.parallax >= MIN_PARALLAX_PX}
    # References of scale: (sparse depths, their scale into window units) of the scaled frames that moved and
    # whose sparse solve agrees with their rotation.
    refs = []
    for k in range(1, len(scaled)):
        unit = float(np.linalg.norm(centres[k]))
        if scaled[k] and k not in direct and unit > 0 and (fit := link(k, 0)) is not None \
                and fit.parallax >= MIN_PARALLAX_PX and _agree(fit.R, geometry.R_world_from_cam[b, k].numpy()):
            refs.append((fit.depths, unit))
    if not refs and moving:  # the window's scale is free: the joined frame of best depths sets it
        refs = [(moving[_scale_anchor(moving)].depths, 1.0)]
    for i, fit in moving.items():
        best = None
        for depths, unit in refs:
            ratios = _depth_ratios(depths, fit.depths)
            if len(ratios) >= MIN_SHARED_DEPTHS and (best is None or len(ratios) > best[0]):
                best = (len(ratios), unit * float(np.median(ratios)))
        if best is not None:
            centres[i], scaled[i] = fit.t * best[1], True
    for i in still:
        centres[i], scaled[i] = 0.0, True
    extent = np.linalg.norm(centres, axis=-1).max()
    geometry.centres[b] = torch.from_numpy(centres / extent if extent > 0 else centres)
    geometry.scaled[b] = torch.from_numpy(scaled)
