"""``vo run SEQUENCE``: visual odometry on an image sequence → trajectory files, summary, Rerun recording."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", type=Path, help="sequence folder or file (TUM, KITTI, EuRoC, images, video, "
                                               "transforms.json, NeRF-synthetic, New Tsukuba, MCAP, 7-Scenes, "
                                               "COLMAP)")
    src = p.add_argument_group("input")
    src.add_argument("--format", default=None, help="override format detection (tum, kitti, euroc, folder, "
                                                    "video, nerf, tsukuba, mcap, 7scenes, colmap)")
    src.add_argument("--split", choices=["train", "val", "test", "all"], default=None,
                     help="split of a NeRF-synthetic folder (default train)")
    src.add_argument("--intrinsics", type=Path, default=None, help="intrinsics yaml/json (fx fy cx cy [distortion])")
    src.add_argument("--fov", type=float, default=None, metavar="DEG",
                     help="horizontal field of view for an image folder or video without intrinsics")
    src.add_argument("--topic", default=None, help="MCAP image topic")
    src.add_argument("--start", type=int, default=0, help="first frame")
    src.add_argument("--end", type=int, default=None, help="stop before this frame")
    src.add_argument("--stride", type=int, default=1, help="take every k-th frame")
    src.add_argument("--no-undistort", action="store_true", help="use the images as they are")
    fe = p.add_argument_group("front-end")
    fe.add_argument("--frontend", choices=["network", "opencv", "oracle"], default="network",
                    help="window estimator: the network (default), classical OpenCV features, or ground truth")
    fe.add_argument("--checkpoint", type=Path, default=None, help="model checkpoint (default: the shipped one)")
    fe.add_argument("--network-input", choices=["pad", "crop"], default="pad",
                    help="network front-end: each frame padded to a square (default) or its centred square")
    fe.add_argument("--pose-source", choices=["head", "classical"], default="head",
                    help="network poses from the pose head or from the classical conversion of its rays")
    fe.add_argument("--window", type=int, default=None, help="frames per window (default: the model's maximum, 8)")
    fe.add_argument("--window-stride", type=int, default=None, help="keyframes between window starts (default N/2)")
    fe.add_argument("--features", choices=["klt", "orb", "sift", "xfeat"], default="klt",
                    help="classical front-end tracks: KLT on corners (default), or ORB / SIFT / XFeat descriptors")
    fe.add_argument("--geometry", choices=["poselib", "opencv"], default="poselib",
                    help="classical front-end robust estimators: PoseLib LO-RANSAC (default) or OpenCV")
    fe.add_argument("--refine", choices=["none", "ba"], default=None,
                    help="ba: local bundle adjustment of each window (GTSAM), any front-end's poses as initial "
                         "values (default: ba for the network front-end, none otherwise)")
    fe.add_argument("--finer-octaves", type=int, choices=[0, 1, 2], default=None,
                    help="network front-end: how many octaves finer (4× the pixels each) a window with weak frames "
                         "is solved again (default: 0 under --refine ba, 2 otherwise)")
    fe.add_argument("--turns", action=argparse.BooleanOptionalAction, default=None,
                    help="network front-end: match a pair the upright descriptors barely match again with one frame "
                         "turned in its plane (default: off under --refine ba, on otherwise)")
    fe.add_argument("--max-features", type=int, default=2000, help="descriptor features per frame (orb/sift/xfeat)")
    fe.add_argument("--keyframes", choices=["all", "parallax", "tracks"], default=None,
                    help="keyframe selection (default: tracks for --frontend opencv — parallax and track "
                         "survival of its own tracks — all frames otherwise)")
    fe.add_argument("--min-parallax", type=float, default=12.0, help="parallax (px at 320 px width) for a keyframe")
    fe.add_argument("--max-frame-gap", type=int, default=None,
                    help="with --keyframes parallax: a keyframe at least every this many frames (default 10; 2 "
                         "skips a still frame, one in a row at most)")
    fe.add_argument("--device", default="cpu", help="torch device for the network")
    be = p.add_argument_group("back-end")
    be.add_argument("--sigma-mode", choices=["config", "agreement"], default="config",
                    help="edge noise from the config or from the agreement of overlapping windows")
    be.add_argument("--rotation-sigma-deg", type=float, default=1.0)
    be.add_argument("--translation-sigma-rel", type=float, default=0.05)
    be.add_argument("--huber", type=float, default=3.5, help="Huber threshold (0: no robust kernel)")
    be.add_argument("--sim3", action="store_true", help="Sim(3) pose graph: lets the optimiser absorb scale drift")
    be.add_argument("--sequence-ba", action=argparse.BooleanOptionalAction, default=None,
                    help="one bundle adjustment of the whole trajectory at the end, over every frame's KLT tracks "
                         "(GTSAM; default: on for the network front-end, off otherwise)")
    out = p.add_argument_group("output")
    out.add_argument("--out", type=Path, default=None, help="output folder (default runs/<sequence>-<frontend>)")
    out.add_argument("--align", choices=["sim3", "se3", "scale", "none"], default="sim3",
                     help="alignment for the comparison with ground truth")
    out.add_argument("--save", type=Path, default=None,
                     help="recording path (default recordings/<sequence>-<model>-<date-time>.rrd)")
    out.add_argument("--connect", nargs="?", const="", default=None, metavar="URL",
                     help="stream to a running Rerun viewer (default URL when none given)")
    out.add_argument("--spawn", action="store_true", help="start a Rerun viewer and stream to it")
    out.add_argument("--no-record", action="store_true", help="no Rerun recording")
    out.add_argument("--mcap", type=Path, default=None, help="also export the poses as foxglove MCAP")
    out.add_argument("--no-progress", action="store_true", help="no progress bar")
    out.add_argument("--export-colmap", type=Path, default=None, metavar="DIR",
                     help="also write the poses as a COLMAP text model (DIR/sparse/0, DIR/images)")
    out.add_argument("--export-nerfstudio", type=Path, default=None, metavar="FILE",
                     help="also write the poses as a nerfstudio / instant-ngp transforms.json")
    out.add_argument("--export-frames", action="store_true",
                     help="exports point at the frames as the run saw them (undistorted, written to OUT/images) "
                          "instead of the input files: pinhole cameras, as Gaussian-splatting trainers need")


def check_arguments(args: argparse.Namespace) -> None:
    """Every option's range, the device and the output paths, before anything is read or written."""
    from pipelines.options import check_device, check_float, check_int
    from vo.errors import ConfigError

    check_int(args, "--start", lo=0)
    check_int(args, "--stride", lo=1)
    if args.end is not None and args.end <= args.start:
        raise ConfigError(f"--end must be greater than --start ({args.start}), got {args.end}")
    check_int(args, "--window", lo=2)
    check_int(args, "--window-stride", lo=1)
    check_int(args, "--max-frame-gap", lo=1)
    if args.window is not None and args.window_stride is not None and args.window > 2 \
            and args.window_stride > args.window - 2:
        raise ConfigError(f"--window-stride {args.window_stride} leaves fewer than 2 frames shared by "
                          f"consecutive windows of {args.window} (use at most {args.window - 2})")
    check_int(args, "--max-features", lo=8)
    check_float(args, "--min-parallax", lo=0.0, lo_open=True)
    check_float(args, "--rotation-sigma-deg", lo=0.0, lo_open=True)
    check_float(args, "--translation-sigma-rel", lo=0.0, lo_open=True)
    check_float(args, "--huber", lo=0.0)
    check_device(args.device)
    for option, path in (("--save", args.save), ("--mcap", args.mcap)):
        if path is not None:
            check_output_file(path, option)
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out}: exists and is not a folder")


def check_output_file(path: Path, option: str) -> None:
    from vo.errors import ConfigError

    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a folder, not a file")
    parent = next((p for p in (path.parent, *path.parent.parents) if p.exists()), Path("."))
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise ConfigError(f"{option} {path}: {parent} is not a writable folder")


def frontend_options(args: argparse.Namespace):
    """The :class:`vo.api.FrontendOptions` of the command line."""
    from vo.api import FrontendOptions

    return FrontendOptions(args.frontend, window=args.window, checkpoint=args.checkpoint,
                           pose_source=args.pose_source, network_input=args.network_input, device=args.device,
                           render=not args.no_record,
                           features=args.features, geometry=args.geometry, max_features=args.max_features,
                           refine=getattr(args, "refine", None), sequence_ba=getattr(args, "sequence_ba", None),
                           finer_octaves=getattr(args, "finer_octaves", None), turns=getattr(args, "turns", None))


def build_estimator(args: argparse.Namespace):
    """The window estimator the options ask for, and a short name of the model for output names."""
    from vo.api import build_estimator as api_build_estimator

    return api_build_estimator(frontend_options(args))


def check_writable_dir(path: Path) -> None:
    from vo.api import check_writable_dir as api_check_writable_dir

    api_check_writable_dir(path)


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from pipelines.compare import format_table
    from vo.api import run_vo
    from vo.graph.posegraph import GraphConfig
    from vo.metrics import Alignment
    from vo.odometry import KeyframePolicy, SigmaMode
    from vo.readers import open_sequence

    check_arguments(args)
    reader = open_sequence(args.sequence, args.format, intrinsics=args.intrinsics, topic=args.topic,
                           start=args.start, end=args.end, stride=args.stride, undistort=not args.no_undistort,
                           split=args.split, fov_deg=args.fov)
    frontend = frontend_options(args)
    keyframes = {"keyframes": KeyframePolicy(args.keyframes)} if args.keyframes else {}
    if args.max_frame_gap is not None:
        keyframes["max_frame_gap"] = args.max_frame_gap
    config = frontend.odometry(
        **keyframes,
        window_stride=args.window_stride,
        min_parallax_px=args.min_parallax,
        sigma_mode=SigmaMode(args.sigma_mode),
        rotation_sigma_deg=args.rotation_sigma_deg,
        translation_sigma_rel=args.translation_sigma_rel,
        graph=GraphConfig(huber_k=args.huber if args.huber > 0 else None, use_sim3=args.sim3),
    )
    bar = None if args.no_progress else tqdm(total=len(reader), unit="frame", desc=f"vo run {reader.name}")
    try:
        run = run_vo(reader, frontend, odometry=config, out_dir=args.out, record=not args.no_record,
                     recording=args.save, connect=args.connect, spawn=args.spawn, mcap=args.mcap,
                     export_colmap=args.export_colmap, export_nerfstudio=args.export_nerfstudio,
                     export_frames=args.export_frames,
                     alignment=Alignment(args.align), progress=bar)
    finally:
        if bar is not None:
            bar.close()
    s, out_dir = run.summary, run.out_dir
    print(f"{reader.name}: {s['frames']} frames, {s['windows']} windows, {s['frames_per_s']:.1f} frames/s "
          f"({run.model_name})")
    print(f"trajectory: {out_dir / 'trajectory.tum'}  {out_dir / 'trajectory.kitti'}  summary: {out_dir / 'summary.json'}")
    if run.recording is not None:
        print(f"recording: {run.recording}  (open with: rerun {run.recording})")
    for what, path in run.outputs.items():
        print(f"{what}: {path}")
    if run.comparison is not None:
        print(format_table(run.comparison.to_dict()))
    return 0
