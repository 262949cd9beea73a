"""The window's geometry from the encoder's own matches: where the pose head starts (``pose.geometry = matches``).

A learned ray regressor trained on synthetic scenes does not carry its rotations over to real images, but the
pretrained matching descriptors do (XFeat was trained on real photographs). So the pose head's residual is
composed with a robust two-view solve of each frame against the reference, on the descriptors the network
already computed:

1. cells whose 8×8 pixels are flat (blank walls, the padding of a non-square frame) are dropped: their matches
   are arbitrary, and padding would match padding at zero flow, pulling every rotation towards the identity;
2. mutual nearest neighbours of the pretrained (not the learned) descriptors, the reference side refined to
   sub-cell precision by a soft-argmax over the 3×3 cells around the best one, then to sub-pixel precision by
   Lucas–Kanade seeded with that match (forward-backward checked); a frame whose matches do not move is a copy
   of the reference (identity);
3. a relative pose by PoseLib's LO-RANSAC on the bearings (each frame's own intrinsics);
4. the scale of each frame's translation from the triangulated depths of the reference cells it shares with the
   frame of widest baseline (the median ratio), then the sequence normalisation: the farthest centre at 1.

A frame the reference barely sees (few inliers) is solved against the frame that sees it best and its rotation
composed. Frames whose solve fails (or whose centre has no scale) keep the classical conversion of the predicted
rays for their rotation (or centre). Everything runs in float64 on the
CPU without gradient: the head learns what this geometry gets wrong, not the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from models.config import XFEAT_STRIDE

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
RANSAC_ITERATIONS = (100, 2000)
# Lucas–Kanade refinement of the matches: window (px of the input) and forward-backward tolerance.
LK_WINDOW = (15, 15)
LK_FB_PX = 0.5


@dataclass
class MatchGeometry:
    """Poses of B windows of N frames in the reference frame (frame 0 = identity), sequence-normalised."""

    R_world_from_cam: torch.Tensor  # (B, N, 3, 3) float64
    centres: torch.Tensor  # (B, N, 3) float64, the farthest at distance 1 (all zero when nothing moved)
    solved: torch.Tensor  # (B, N) bool: the rotation was solved (frame 0 always); False → the rays' conversion
    scaled: torch.Tensor  # (B, N) bool: the centre was solved too (zero where no translation is observable)
    inliers: torch.Tensor  # (B, N) int64 inlier matches per frame


def textured_cells(images: torch.Tensor, stride: int = XFEAT_STRIDE) -> torch.Tensor:
    """``(B, N, 3, S, S)`` in [0, 1] → ``(B, N, C)`` bool: cells whose grey level varies (row-major cells)."""
    B, N, _, S, _ = images.shape
    grey = images.mean(dim=2).reshape(B * N, 1, S, S).float()
    mean = F.avg_pool2d(grey, stride)
    var = F.avg_pool2d(grey * grey, stride) - mean * mean
    return (var.clamp_min(0).sqrt() > FLAT_CELL_STD).reshape(B, N, -1)


def _bearings(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(M, 2)`` → normalised image coordinates ``(M, 2)`` of intrinsics ``K``."""
    return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=-1)


def mutual_matches(desc_i: torch.Tensor, desc_0: torch.Tensor, valid_i: torch.Tensor, valid_0: torch.Tensor,
                   cells: tuple[int, int], cell_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of unit descriptors ``(C, D)`` of a frame and the reference.

    Returns ``(uv_i (M, 2), uv_0 (M, 2), ref_cell (M,))``: the frame's cell centres, their sub-cell reference
    positions and the index of the reference cell each one matched.
    """
    Hc, Wc = cells
    sim = desc_i @ desc_0.T  # (C, C)
    sim = sim.masked_fill(~valid_i[:, None] | ~valid_0[None, :], -2.0)
    best = sim.argmax(dim=1)
    back = sim.argmax(dim=0)
    q = torch.nonzero((back[best] == torch.arange(len(best))) & valid_i & valid_0[best]).squeeze(1)
    p = best[q]
    # Sub-cell reference position: soft-argmax over the 3×3 reference cells around the best one.
    r, c = p // Wc, p % Wc
    off = torch.arange(-1, 2)
    rows = (r[:, None, None] + off[:, None]).expand(-1, 3, 3)
    cols = (c[:, None, None] + off[None, :]).expand(-1, 3, 3)
    inside = ((rows >= 0) & (rows < Hc) & (cols >= 0) & (cols < Wc)).reshape(len(q), 9)
    idx = (rows.clamp(0, Hc - 1) * Wc + cols.clamp(0, Wc - 1)).reshape(len(q), 9)
    s = sim[q[:, None], idx].masked_fill(~inside, -torch.inf)
    w = torch.softmax(s.double() / REFINE_TEMPERATURE, dim=1).numpy()
    uv0 = (w[..., None] * cell_uv[idx.numpy()]).sum(axis=1)
    return cell_uv[q.numpy()], uv0, p.numpy()


def refine_subpixel(grey_i: np.ndarray, grey_0: np.ndarray, uv_i: np.ndarray, uv_0: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Lucas–Kanade refinement of the reference positions of matched cell centres (the match seeds the search).

    ``grey_*`` (S, S) uint8; returns the refined ``uv_0`` and the mask of matches that converged and came back
    to their cell (forward-backward error under :data:`LK_FB_PX`)."""
    if len(uv_i) == 0:
        return uv_0, np.zeros(0, bool)
    p_i = uv_i.astype(np.float32).reshape(-1, 1, 2)
    p_0 = uv_0.astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
    fwd, st, _ = cv2.calcOpticalFlowPyrLK(grey_i, grey_0, p_i, p_0.copy(), winSize=LK_WINDOW, maxLevel=1,
                                          criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(grey_0, grey_i, fwd, p_i.copy(), winSize=LK_WINDOW, maxLevel=1,
                                            criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fb = np.linalg.norm((back - p_i).reshape(-1, 2), axis=1)
    drift = np.linalg.norm((fwd - p_0).reshape(-1, 2), axis=1)  # LK may not wander off the descriptor's match
    ok = (st.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < LK_FB_PX) & (drift < XFEAT_STRIDE)
    return fwd.reshape(-1, 2).astype(np.float64), ok


def _solve_frame(uv_i: np.ndarray, uv_0: np.ndarray, K_i: np.ndarray, K_0: np.ndarray, ref_cells: np.ndarray):
    """One frame against the reference: ``(R_ref_from_i, unit centre, {ref cell: depth}, parallax px, inliers)``
    or None."""
    from vo.frontend.geometry import relative_pose, triangulate

    if len(uv_i) < MIN_INLIERS:
        return None
    if np.median(np.linalg.norm(uv_0 - uv_i, axis=1)) < STILL_PX:  # nothing moved: the essential matrix is void
        return np.eye(3), np.zeros(3), {}, 0.0, len(uv_i)
    x_i, x_0 = _bearings(uv_i, K_i), _bearings(uv_0, K_0)
    f = float(K_0[0, 0])
    # Bearings in a unit-focal camera: the threshold is the pixel threshold over the focal length.
    fit = relative_pose(x_i, x_0, np.eye(3), (2, 2), threshold_px=INLIER_PX / f,
                        min_iterations=RANSAC_ITERATIONS[0], max_iterations=RANSAC_ITERATIONS[1])
    if fit is None or int(fit.inliers.sum()) < MIN_INLIERS:
        return None
    T = fit.T_b_from_a  # T_ref_from_i: x_ref = R x_i + t, |t| = 1
    R, t = T[:3, :3], T[:3, 3]
    inl = fit.inliers
    # Rotation-compensated flow: how much of the motion is translation (parallax), in pixels.
    h = np.concatenate([x_i[inl], np.ones((int(inl.sum()), 1))], axis=1) @ R.T
    parallax = float(np.median(np.linalg.norm(h[:, :2] / h[:, 2:] - x_0[inl], axis=1)) * f)
    # Reference-frame depths of the inlier cells (triangulated with frame i as "a": points come in frame i).
    X_i, ok = triangulate(np.eye(3), T, x_i[inl], x_0[inl], min_angle_deg=0.0)
    X_0 = X_i @ R.T + t
    ok &= X_0[:, 2] > 0
    depths = dict(zip(ref_cells[inl][ok].tolist(), X_0[ok, 2].tolist(), strict=True))
    return R, t, depths, parallax, int(inl.sum())


@torch.no_grad()
def match_geometry(descriptors: torch.Tensor, images: torch.Tensor, K: torch.Tensor) -> MatchGeometry:
    """The robust geometry of B windows (see the module docstring).

    ``descriptors`` (B, N, D, Hc, Wc) pretrained descriptor maps, ``images`` (B, N, 3, S, S) in [0, 1],
    ``K`` (B, N, 3, 3) in pixels of the input.
    """
    from models.matching import cell_centres_px

    B, N, D, Hc, Wc = descriptors.shape
    if Hc != Wc:
        raise ValueError(f"descriptor maps must be square, got {Hc}×{Wc}")
    desc = F.normalize(descriptors.detach().float().cpu().flatten(3).transpose(2, 3), dim=-1)  # (B, N, C, D)
    valid = textured_cells(images.detach().cpu()).to(torch.bool)
    grey = (images.detach().float().cpu().mean(dim=2) * 255 + 0.5).clamp(0, 255).to(torch.uint8).numpy()
    cell_uv = cell_centres_px(Hc).numpy()
    Ks = K.detach().double().cpu().numpy()
    R_out = np.tile(np.eye(3), (B, N, 1, 1))
    c_out = np.zeros((B, N, 3))
    solved = np.zeros((B, N), bool)
    solved[:, 0] = True
    scaled = solved.copy()
    inliers = np.zeros((B, N), np.int64)
    for b in range(B):

        def pair(i: int, j: int, matches=None):
            """Frame i against frame j (the reference: j = 0)."""
            uv_i, uv_j, cells_j = matches or mutual_matches(desc[b, i], desc[b, j], valid[b, i], valid[b, j],
                                                            (Hc, Wc), cell_uv)
            uv_j, ok = refine_subpixel(grey[b, i], grey[b, j], uv_i, uv_j)
            return _solve_frame(uv_i[ok], uv_j[ok], Ks[b, i], Ks[b, j], cells_j[ok])

        fits = {i: fit for i in range(1, N) if (fit := pair(i, 0)) is not None}
        # A frame the reference barely sees (a far view) goes through the solved frame that sees it best; its
        # rotation is composed, its centre left to the rays (its scale would need a second depth chain).
        strong = [j for j, ft in fits.items() if ft[4] >= CHAIN_BELOW]
        chained = {}
        for i in range(1, N):
            direct = fits[i][4] if i in fits else 0
            if direct >= CHAIN_BELOW or not strong:
                continue
            candidates = {j: mutual_matches(desc[b, i], desc[b, j], valid[b, i], valid[b, j], (Hc, Wc), cell_uv)
                          for j in strong if j != i}
            if not candidates:
                continue
            j = max(candidates, key=lambda j: len(candidates[j][0]))
            fit = pair(i, j, candidates[j])
            if fit is not None and fit[4] > direct:
                chained[i] = (fits[j][0] @ fit[0], fit[4])  # R_ref_from_i = R_ref_from_j · R_j_from_i
        for i in chained:
            fits.pop(i, None)
        moving = {i: ft for i, ft in fits.items() if ft[3] >= MIN_PARALLAX_PX}
        anchor = max(moving, key=lambda i: moving[i][3]) if moving else None
        for i, (R, t, depths, parallax, n_inl) in fits.items():
            R_out[b, i], solved[b, i], scaled[b, i], inliers[b, i] = R, True, True, n_inl
            if anchor is None or i not in moving:
                continue  # no observable translation: the centre stays at the reference's
            if i == anchor:
                c_out[b, i] = t
                continue
            ref_depths = moving[anchor][2]
            ratios = [ref_depths[p] / z for p, z in depths.items() if p in ref_depths and z > 0]
            if len(ratios) >= MIN_SHARED_DEPTHS:
                c_out[b, i] = t * float(np.median(ratios))
            else:
                scaled[b, i] = False  # rotation known, scale not: the rays' conversion gives the centre
        for i, (R, n_inl) in chained.items():
            R_out[b, i], solved[b, i], scaled[b, i], inliers[b, i] = R, True, False, n_inl
        extent = np.linalg.norm(c_out[b], axis=-1).max()
        if extent > 0:
            c_out[b] /= extent
    return MatchGeometry(torch.from_numpy(R_out), torch.from_numpy(c_out), torch.from_numpy(solved),
                         torch.from_numpy(scaled), torch.from_numpy(inliers))
