"""``vo compare EST GT``: score a trajectory file against ground truth (ATE, RPE), print a table, write JSON / PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

FORMATS = ("tum", "kitti")
ALIGNMENTS = ("sim3", "se3", "scale", "none")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "est", type=Path, help="estimated trajectory (TUM or KITTI; detected by column count)"
    )
    parser.add_argument("gt", type=Path, help="ground-truth trajectory (TUM or KITTI)")
    parser.add_argument(
        "--align", choices=ALIGNMENTS, default="sim3", help="alignment before scoring (default: sim3)"
    )
    parser.add_argument("--delta", type=float, default=1, help="RPE pair distance (default: 1)")
    parser.add_argument("--delta-unit", choices=("frames", "m"), default="frames", help="unit of --delta")
    parser.add_argument(
        "--max-diff",
        type=float,
        default=0.02,
        help="largest timestamp difference to associate, seconds (default: 0.02)",
    )
    parser.add_argument(
        "--json", type=Path, metavar="OUT", help="write the results (with per-pose errors) as JSON"
    )
    parser.add_argument(
        "--plot", type=Path, metavar="OUT.png", help="write a top view and the ATE over time as PNG"
    )
    parser.add_argument("--format-est", choices=FORMATS, help="format of EST (default: by column count)")
    parser.add_argument("--format-gt", choices=FORMATS, help="format of GT (default: by column count)")


def check_arguments(args: argparse.Namespace) -> None:
    from pipelines.options import check_float

    check_float(args, "--delta", lo=0.0, lo_open=True)
    check_float(args, "--max-diff", lo=0.0, lo_open=True)


def _read(path: Path, fmt: str | None):
    import numpy as np

    from vo.trajio import read_kitti, read_trajectory, read_tum

    if fmt == "tum":
        return read_tum(path)
    if fmt == "kitti":
        T = read_kitti(path)
        return np.arange(len(T), dtype=np.float64), T  # KITTI has no timestamps: frame indices
    return read_trajectory(path)


def format_table(result: dict) -> str:
    """The terminal summary of a :meth:`TrajectoryComparison.to_dict` result."""
    ate, rpe = result["ate"], result["rpe"]
    pct = ate["percent_of_path"]
    path_note = f"{pct:.3f} % of {ate['path_length_m']:.3f} m path" if pct is not None else "zero-length path"
    delta = f"{rpe['delta']:g} {rpe['delta_unit']}"
    rows = [
        f"{'':<12}{'rmse':>10}{'mean':>10}{'median':>10}{'max':>10}",
        _row("ATE (m)", ate) + f"   {path_note}",
        _row("RPE (m)", rpe["trans_m"]) + f"   delta {delta}, {rpe['trans_m']['count']} pairs",
        _row("RPE (deg)", rpe["rot_deg"]),
    ]
    header = (
        f"{result['n_matched']} of {result['n_est']} estimated poses matched (ground truth {result['n_gt']}), "
        f"alignment {ate['alignment']}, scale {ate['transform']['scale']:.6g}"
    )
    return "\n".join([header, *rows])


def _row(name: str, stats: dict) -> str:
    return f"{name:<12}" + "".join(f"{stats[k]:>10.5f}" for k in ("rmse", "mean", "median", "max"))


def main(args: argparse.Namespace) -> int:
    check_arguments(args)
    import json

    from vo.errors import InputError, OutputError
    from vo.metrics import Alignment, DeltaUnit, compare_trajectories

    t_est, T_est = _read(args.est, args.format_est)
    t_gt, T_gt = _read(args.gt, args.format_gt)
    try:
        comparison = compare_trajectories(
            t_est, T_est, t_gt, T_gt,
            alignment=Alignment(args.align), delta=args.delta, delta_unit=DeltaUnit(args.delta_unit),
            max_diff=args.max_diff,
        )  # fmt: skip
    except InputError as e:
        if e.path is None:
            raise InputError(f"{e.reason} (estimate {args.est}, ground truth {args.gt})") from None
        raise
    summary = comparison.to_dict()
    print(format_table(summary))

    if args.json:
        out = {"est": str(args.est), "gt": str(args.gt), **comparison.to_dict(with_errors=True)}
        try:
            args.json.write_text(json.dumps(out, indent=1) + "\n")
        except OSError as e:
            raise OutputError(f"{args.json}: cannot write ({e.strerror or e})") from None
        print(f"wrote {args.json}")
    if args.plot:
        from vo.plots import plot_trajectory_comparison

        plot_trajectory_comparison(comparison, args.plot, title=f"{args.est.name} vs {args.gt.name}")
        print(f"wrote {args.plot}")
    return 0
