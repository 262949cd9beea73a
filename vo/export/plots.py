"""Figures for trajectory evaluation (matplotlib's Agg canvas; no pyplot state, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vo.errors import OutputError
from vo.metrics import TrajectoryComparison

AXIS_NAMES = "xyz"


def _top_view_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two world axes along which the ground truth spreads most, in x, y, z order (the 'top view')."""
    extent = np.ptp(positions, axis=0)
    a, b = sorted(np.argsort(extent)[-2:].tolist())
    return a, b


def plot_trajectory_comparison(
    comparison: TrajectoryComparison, path: str | Path, title: str | None = None
) -> Path:
    """Write a PNG: top view of the aligned estimate over the ground truth, and the ATE error over time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    p_gt = comparison.T_gt[:, :3, 3]
    p_est = comparison.T_est_aligned[:, :3, 3]
    a, b = _top_view_axes(p_gt)
    ate = comparison.ate

    fig = Figure(figsize=(11, 4.8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax_top, ax_err = fig.subplots(1, 2, width_ratios=(1, 1.3))

    ax_top.plot(p_gt[:, a], p_gt[:, b], color="0.55", lw=3.0, label="ground truth")
    ax_top.plot(
        p_est[:, a], p_est[:, b], color="tab:blue", lw=1.2, label=f"estimate ({ate.alignment.value}-aligned)"
    )
    ax_top.scatter(p_gt[:1, a], p_gt[:1, b], color="tab:green", s=30, zorder=3, label="start")
    ax_top.set_xlabel(f"{AXIS_NAMES[a]} (m)")
    ax_top.set_ylabel(f"{AXIS_NAMES[b]} (m)")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.grid(True, alpha=0.3)
    ax_top.legend(loc="best", fontsize=8)
    ax_top.set_title("top view")

    t = comparison.timestamps - comparison.timestamps[0]
    ax_err.plot(t, ate.errors, color="tab:red", lw=1.0, label="position error")
    ax_err.axhline(ate.rmse, color="0.3", ls="--", lw=1.0, label=f"rmse {ate.rmse:.4g} m")
    ax_err.set_xlabel("time since first pose (s)")
    ax_err.set_ylabel("ATE (m)")
    ax_err.set_ylim(bottom=0)
    ax_err.grid(True, alpha=0.3)
    ax_err.legend(loc="upper left", fontsize=8)
    pct = f", {ate.percent_of_path:.2f} % of the path" if np.isfinite(ate.percent_of_path) else ""
    ax_err.set_title(f"ATE over time{pct}")
    if title:
        fig.suptitle(title)
    try:
        fig.savefig(path, format="png")
    except OSError as e:
        raise OutputError(f"{path}: cannot write the plot ({e.strerror or e})") from None
    return path
