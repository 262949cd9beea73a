"""``vo compare EST GT``: score a trajectory file against ground truth (ATE, RPE), print a table, write JSON / PNG.

With a pose graph (``graph.g2o``) as EST, every edge's relative-pose measurement is scored instead (rotation in
degrees, translation in % of the edge length; :mod:`vo.graph.edge_errors`), the worst edges are listed, and the same
edges between the solved poses are summarised (``solved`` in the JSON). GT is then a
sequence that ``vo run`` reads (its ground truth by frame index), a KITTI pose file (line k = frame k), or a TUM
file matched by the timestamps of the ``frames.json`` beside the graph.
"""

from __future__ import annotations

import argparse
from pathlib import Path

FORMATS = ("tum", "kitti")
ALIGNMENTS = ("sim3", "se3", "scale", "none")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "est", type=Path, help="estimated trajectory (TUM or KITTI; detected by column count), or graph.g2o"
    )
    parser.add_argument("gt", type=Path, help="ground-truth trajectory (TUM or KITTI), or, for a graph, also a "
                                              "sequence")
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
    parser.add_argument("--worst", type=int, default=10, help="graph: how many of the worst edges to list")
    parser.add_argument("--sort", choices=("rotation", "translation"), default="rotation",
                        help="graph: rank the worst edges by rotation or translation error")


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


def _ground_truth_by_frame(gt: Path, graph: Path, fmt: str | None, max_diff: float) -> dict:
    """{frame index: T_world_from_cam} from a sequence, a KITTI file, or a TUM file + frames.json."""
    from vo.errors import InputError
    from vo.export.runinfo import read_run_frames
    from vo.readers import VIDEO_SUFFIXES, open_sequence
    from vo.readers.base import associate_nearest
    from vo.trajio import read_rows

    if gt.is_dir() or gt.suffix.lower() in (".mcap", ".json", *VIDEO_SUFFIXES):
        return open_sequence(gt).ground_truth
    t_gt, T_gt = _read(gt, fmt)
    rows = read_rows(gt)
    if fmt == "kitti" or (fmt is None and len(" ".join(rows[0][1]).replace(",", " ").split()) == 12):
        return dict(enumerate(T_gt))
    try:
        frames = read_run_frames(graph.parent)
    except InputError:
        raise InputError(f"a TUM ground truth is matched by timestamps: it needs the frames.json that `vo run` "
                         f"writes beside {graph.name}, or pass the sequence itself as GT", gt) from None
    pairs = associate_nearest(frames.timestamps, t_gt, max_diff)
    return {int(frames.frame_indices[i]): T_gt[j] for i, j in pairs}


def compare_graph(args: argparse.Namespace) -> int:
    import json

    from vo.errors import ConfigError, OutputError
    from vo.export.g2o import read_g2o
    from vo.geometry import relative_pose
    from vo.graph.edge_errors import edge_errors, scale_to_estimate

    if args.worst < 0:
        raise ConfigError(f"--worst must be >= 0, got {args.worst}")
    measurements, estimate = read_g2o(args.est)
    gt = _ground_truth_by_frame(args.gt, args.est, args.format_gt, args.max_diff)
    scale = scale_to_estimate(estimate, gt)
    errors = edge_errors(measurements, gt, scale)
    # The same edges between the solved poses: what the optimisation made of each measurement.
    solved = edge_errors([(i, j, relative_pose(estimate[i], estimate[j])) for i, j, _ in measurements
                          if i in estimate and j in estimate], gt, scale)
    print(format_edge_table(errors, args.worst, args.sort))
    st = solved.stats()
    if st["rotation_deg"]["median"] is not None:
        print(f"solved poses over the same edges: rotation median {st['rotation_deg']['median']:.4f} deg "
              f"(max {st['rotation_deg']['max']:.4f}), translation median {st['translation_pct']['median']:.4f} % "
              f"(max {st['translation_pct']['max']:.4f})")
    if args.json:
        out = {"graph": str(args.est), "gt": str(args.gt), **errors.to_dict(), "solved": solved.to_dict()}
        try:
            args.json.write_text(json.dumps(out, indent=1) + "\n")
        except OSError as e:
            raise OutputError(f"{args.json}: cannot write ({e.strerror or e})") from None
        print(f"wrote {args.json}")
    return 0


def format_edge_table(errors, worst: int, by: str) -> str:
    """The terminal summary of :class:`vo.graph.edge_errors.EdgeErrors`: statistics and the worst edges."""
    s = errors.stats()
    lines = [f"{len(errors.edges)} edges with ground truth at both ends ({errors.skipped} without), graph scale "
             f"{errors.scale:.6g} per ground-truth unit",
             f"{'':<18}{'mean':>10}{'median':>10}{'max':>10}"]
    for name, key in (("rotation (deg)", "rotation_deg"), ("translation (%)", "translation_pct")):
        lines.append(f"{name:<18}" + "".join(f"{s[key][k]:>10.4f}" if s[key][k] is not None else f"{'-':>10}"
                                               for k in ("mean", "median", "max")))
    if worst and len(errors.edges):
        lines.append(f"worst {min(worst, len(errors.edges))} edges by {by}:")
        lines.append(f"{'i':>8}{'j':>8}{'rot (deg)':>12}{'trans (%)':>12}{'length':>12}")
        for k in errors.worst(worst, by):
            i, j = errors.edges[k]
            lines.append(f"{i:>8}{j:>8}{errors.rotation_deg[k]:>12.4f}{errors.translation_pct[k]:>12.3f}"
                         f"{errors.length[k]:>12.5g}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    check_arguments(args)
    import json

    from vo.errors import InputError, OutputError
    from vo.metrics import Alignment, DeltaUnit, compare_trajectories

    if args.est.suffix.lower() == ".g2o":
        return compare_graph(args)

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
        from vo.export.plots import plot_trajectory_comparison

        plot_trajectory_comparison(comparison, args.plot, title=f"{args.est.name} vs {args.gt.name}")
        print(f"wrote {args.plot}")
    return 0
