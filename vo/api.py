"""The main job as a Python API: open a sequence, run VO with a chosen front-end, get the trajectory, the summary
and the recording. ``vo run`` is a thin command-line caller of :func:`run_vo`.

Example::

    from vo.api import FrontendOptions, open_sequence, run_vo

    seq = open_sequence("data/new_tsukuba")                    # any format `vo run` reads
    run = run_vo(seq, FrontendOptions("opencv"), out_dir="runs/tsukuba", record=False)
    run.trajectory.T_world_from_cam                            # (M, 4, 4) camera-to-world, OpenCV axes
    run.summary["metrics"]["ate"]["rmse"]                      # with ground truth
    run.recording                                              # the .rrd path (None with record=False)

``run_vo`` writes what ``vo run`` writes into ``out_dir`` (trajectory files, ``summary.json``, ``frames.json``,
``graph.g2o``, ``comparison.png`` with ground truth) and the recording; the recording, the MCAP file and the
comparison are written beside their final names and moved into place when the run succeeds.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

from vo.errors import ConfigError, OutputError
from vo.metrics import Alignment, TrajectoryComparison
from vo.odometry import KeyframePolicy, OdometryConfig, Trajectory, WindowEstimator
from vo.readers import SequenceReader, open_sequence

__all__ = ["Frontend", "FrontendOptions", "VORun", "build_estimator", "open_sequence", "run_vo"]

log = logging.getLogger(__name__)

RECORDINGS = Path("recordings")


class Frontend(StrEnum):
    NETWORK = "network"  # the Camera Ray Token network (shipped checkpoint by default)
    OPENCV = "opencv"  # the classical feature-track front-end
    ORACLE = "oracle"  # ground-truth window poses (needs ground truth)


@dataclass(frozen=True)
class FrontendOptions:
    """Which window estimator, and its settings. ``window``: frames per window (default the model's maximum,
    8). Network: ``checkpoint`` (default the shipped one), ``pose_source`` (``head`` | ``classical``),
    ``device``, ``render`` (render-head views for the recording), ``network_input`` (``crop``: the centred square
    of each frame, as the square views it was trained on | ``pad``: the whole frame padded to a square). Classical: ``features`` (``klt`` | ``orb`` |
    ``sift`` | ``xfeat``), ``geometry`` (``poselib`` | ``opencv``), ``max_features``; ``finer_octaves``
    (network: how many octaves finer a window with weak frames is solved again; None:
    :attr:`default_finer_octaves`); ``turns`` (network: a pair the upright descriptors barely match is matched
    again with one frame turned in its plane; None: :attr:`default_turns`). Any: ``refine``
    (``none`` | ``ba``: local bundle adjustment of each window; None: the front-end's default,
    :attr:`default_refine`); ``sequence_ba`` (one bundle adjustment of the whole trajectory at the end; None:
    :attr:`default_sequence_ba`)."""

    kind: Frontend | str = Frontend.NETWORK
    window: int | None = None
    checkpoint: Path | str | None = None
    pose_source: str = "head"
    device: str = "cpu"
    render: bool = True
    network_input: str = "pad"
    features: str = "klt"
    geometry: str = "poselib"
    max_features: int = 2000
    refine: str | None = None
    sequence_ba: bool | None = None
    finer_octaves: int | None = None
    turns: bool | None = None

    def __post_init__(self):
        try:
            object.__setattr__(self, "kind", Frontend(self.kind))
        except ValueError:
            raise ConfigError(f"unknown front-end {self.kind!r} (choose from "
                              f"{', '.join(f.value for f in Frontend)})") from None
        if self.finer_octaves is not None and self.finer_octaves < 0:
            raise ConfigError(f"finer_octaves must be ≥ 0, got {self.finer_octaves}")

    @property
    def default_keyframes(self) -> KeyframePolicy:
        """The classical front-end picks keyframes by its own tracks; the others take every frame. Skipping a still
        frame (``keyframes=PARALLAX, max_frame_gap=2``: the sequence adjustment places it by PnP) runs the
        network 1.83× the frames per second on new_tsukuba for the same ATE, but the median flow misses fast
        forward motion: kitti_seq1 at every third frame went 0.121 → 23.1 % of the path (README)."""
        return KeyframePolicy.TRACKS if self.kind is Frontend.OPENCV else KeyframePolicy.ALL

    def odometry(self, **settings) -> OdometryConfig:
        """:class:`~vo.odometry.OdometryConfig` with this front-end's :attr:`default_keyframes` under
        ``settings``."""
        return OdometryConfig(**{"keyframes": self.default_keyframes, **settings})

    @property
    def default_refine(self) -> str:
        """The network's window poses go through the local bundle adjustment: its scale passes from window to
        window through tracks instead of through the few short baselines of the overlap frames. The classical
        front-end already places its frames against its own tracks."""
        return "ba" if self.kind is Frontend.NETWORK else "none"

    @property
    def refinement(self) -> str:
        """``refine``, or the front-end's default when it is None."""
        return self.default_refine if self.refine is None else self.refine

    @property
    def default_finer_octaves(self) -> int:
        """Under the window adjustment the network's windows are solved at one octave: the adjustment places a
        weak far frame on its tracks, and the finer solves cost kitti_seq1 3× and ngp_fox 5× in time for no gain
        in ATE (0.044 → 0.044 %, 7.82 → 7.79 %). Without it, weak windows are solved again up to the model's
        finer octaves (with ``refine`` none: kitti_seq1 0.069 → 0.062 %, ngp_fox 7.62 → 7.65 %)."""
        from models.match_geometry import FINER_OCTAVES

        return 0 if self.refinement == "ba" else FINER_OCTAVES

    @property
    def octaves(self) -> int:
        """``finer_octaves``, or the front-end's default when it is None."""
        return self.default_finer_octaves if self.finer_octaves is None else int(self.finer_octaves)

    @property
    def default_turns(self) -> bool:
        """Under the window adjustment the network's weak pairs are not matched again turned in their plane, for
        the same reason as :attr:`default_finer_octaves`: the adjustment places a weak frame on its tracks, and a
        sequence's frames seldom roll a turn's 45° against each other within a window. The search cost the
        network stage 1.1× (new_tsukuba) to 2.2× (a synthetic orbit) for the same ATE to the digit on all eight
        development sequences (README). Without the adjustment the turns stay on."""
        return self.refinement != "ba"

    @property
    def turned(self) -> bool:
        """``turns``, or the front-end's default when it is None."""
        return self.default_turns if self.turns is None else bool(self.turns)

    @property
    def default_sequence_ba(self) -> bool:
        """The network's trajectory gets one adjustment over the whole sequence at the end: its window
        adjustments see 16 frames, the sequence's long tracks tie frames far apart (new_tsukuba 0.32 → 0.14 %,
        kitti_seq1 0.089 → 0.044 % of the path). The classical front-end keeps its speed; the oracle its exact
        windows. Either can ask for it."""
        return self.kind is Frontend.NETWORK

    @property
    def sequence_adjustment(self) -> bool:
        """``sequence_ba``, or the front-end's default when it is None."""
        return self.default_sequence_ba if self.sequence_ba is None else bool(self.sequence_ba)


def build_estimator(options: FrontendOptions) -> tuple[WindowEstimator, str]:
    """The window estimator ``options`` ask for, and a short name of the model for output names."""
    est, name = _window_estimator(options)
    if options.refinement == "ba":
        from vo.frontend.bundle import BundleAdjustedEstimator

        return BundleAdjustedEstimator(est), f"{name}-ba"
    if options.refinement != "none":
        raise ConfigError(f"refine must be 'none' or 'ba', got {options.refine!r}")
    return est, name


def _window_estimator(options: FrontendOptions) -> tuple[WindowEstimator, str]:
    from vo.frontend.opencv import FeatureKind, GeometrySolver, TrackWindowEstimator, WindowConfig
    from vo.odometry import GroundTruthEstimator

    if options.kind is Frontend.ORACLE:
        return GroundTruthEstimator(options.window or 8), "oracle"
    if options.kind is Frontend.OPENCV:
        est = TrackWindowEstimator(options.window or 8, FeatureKind(options.features),
                                   WindowConfig(solver=GeometrySolver(options.geometry)),
                                   max_features=options.max_features)
        return est, f"opencv-{options.features}"
    from models.checkpoint import load_model
    from models.estimator import DEFAULT_CHECKPOINT, NetworkWindowEstimator, PoseSource

    path = Path(options.checkpoint) if options.checkpoint is not None else DEFAULT_CHECKPOINT
    model, _ = load_model(path, device=options.device)
    if options.window is not None and options.window > model.cfg.max_images:
        raise ConfigError(f"--window must be in 2…{model.cfg.max_images} for the model {path} "
                          f"(its maximum window), got {options.window}")
    from vo.preprocess import PreprocessMode

    try:
        mode = PreprocessMode(options.network_input)
    except ValueError:
        raise ConfigError(f"network_input must be 'crop' or 'pad', got {options.network_input!r}") from None
    est = NetworkWindowEstimator(model, options.window, PoseSource(options.pose_source), mode=mode,
                                 device=options.device, render_every=8 if options.render else 0,
                                 finer_octaves=options.octaves, turns=options.turned)
    return est, f"{path.stem}-{options.pose_source}"


@dataclass
class VORun:
    """What a run gives back. ``trajectory``: one pose per input frame (``T_world_from_cam`` (M, 4, 4),
    ``frame_indices``, ``timestamps``); ``summary``: as ``summary.json``; ``comparison``: ATE / RPE against the
    ground truth (None without); ``recording``: the .rrd file (None when not recorded to a file); ``outputs``:
    {what: path} of every file written besides the trajectory."""

    sequence: SequenceReader
    model_name: str
    trajectory: Trajectory
    summary: dict[str, Any]
    comparison: TrajectoryComparison | None
    out_dir: Path
    recording: Path | None
    outputs: dict[str, Path] = field(default_factory=dict)
    result: Any = None  # the vo.runner.RunResult (pose graph included)


def default_recording_path(sequence: str, model: str) -> Path:
    """``recordings/<sequence>-<model>-<date-time>.rrd``, never an existing file."""
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    path = RECORDINGS / f"{sequence}-{model}-{stamp}.rrd"
    k = 1
    while path.exists():
        path = RECORDINGS / f"{sequence}-{model}-{stamp}-{k}.rrd"
        k += 1
    return path


def check_writable_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot create the output folder ({e.strerror or e})") from None
    if not os.access(path, os.W_OK):
        raise OutputError(f"{path}: output folder is not writable")


def run_vo(
    sequence: SequenceReader | str | Path,
    frontend: FrontendOptions | Frontend | str = Frontend.NETWORK,
    *,
    odometry: OdometryConfig | None = None,
    out_dir: str | Path | None = None,
    record: bool = True,
    recording: str | Path | None = None,
    connect: str | None = None,
    spawn: bool = False,
    mcap: str | Path | None = None,
    export_colmap: str | Path | None = None,
    export_nerfstudio: str | Path | None = None,
    export_frames: bool = False,
    alignment: Alignment | str = Alignment.SIM3,
    progress=None,
) -> VORun:
    """Run VO over ``sequence`` (a reader from :func:`open_sequence`, or a path opened with its defaults).

    ``frontend``: :class:`FrontendOptions` or a front-end name. ``odometry``: window, keyframe and back-end
    settings (default: :class:`~vo.odometry.OdometryConfig` with the front-end's keyframe policy). ``out_dir``:
    default ``runs/<sequence>-<model>``. ``record``/``recording``: the Rerun recording and its path (default
    ``recordings/<sequence>-<model>-<date-time>.rrd``); ``connect`` (a viewer URL, ``""`` for the default) and
    ``spawn`` also stream it to a viewer. ``mcap``: also export the poses as foxglove MCAP. ``export_colmap`` (a folder)
    and ``export_nerfstudio`` (a transforms.json): exports of the trajectory; ``export_frames``: point them at
    the frames as the run saw them (undistorted, written to ``out_dir/images``) rather than the input files. ``alignment``: of the comparison
    with ground truth. ``progress``: anything with ``update(n)`` (a tqdm bar), called per frame.
    """
    from vo.export.mcap import McapPoseWriter
    from vo.export.poses import write_run_exports
    from vo.export.recording import Recorder
    from vo.runner import partial_path, publish, run_sequence

    reader = sequence if isinstance(sequence, SequenceReader) else open_sequence(sequence)
    options = frontend if isinstance(frontend, FrontendOptions) else FrontendOptions(frontend)
    if not record and options.render and options.kind is Frontend.NETWORK:
        options = replace(options, render=False)  # render-head views only feed the recording
    estimator, model_name = build_estimator(options)
    odometry = odometry or options.odometry()
    out_dir = Path(out_dir) if out_dir is not None else Path("runs") / f"{reader.name}-{model_name}"
    check_writable_dir(out_dir)  # fail before the run, not after it
    rrd = None if not record else Path(recording) if recording is not None else default_recording_path(
        reader.name, model_name)
    mcap = None if mcap is None else Path(mcap)
    # The recording and the MCAP file are written beside their final names and moved there on success.
    rrd_partial = None if rrd is None else partial_path(rrd)
    mcap_partial = None if mcap is None else partial_path(mcap)
    recorder = Recorder(rrd_partial, recording_name=f"{reader.name} · {model_name}", connect=connect,
                        spawn=spawn, enabled=record)
    mcap_writer = McapPoseWriter(mcap_partial) if mcap is not None else None
    ok = False
    sequence_ba = None
    if options.sequence_adjustment:
        from vo.frontend.bundle import SequenceAdjuster

        sequence_ba = SequenceAdjuster(estimator)
    try:
        result = run_sequence(reader, estimator, out_dir, odometry, recorder=recorder, mcap=mcap_writer,
                              alignment=Alignment(alignment), progress=progress, sequence_ba=sequence_ba)
        ok = True
    finally:
        recorder.close()
        if mcap_writer is not None:
            mcap_writer.close()
        for partial, final in ((rrd_partial, rrd), (mcap_partial, mcap)):
            if partial is None or not partial.exists():
                continue
            if ok:
                publish(partial, final)
            else:
                log.warning("this run's partial output: %s", partial)
    outputs = write_run_exports(result, reader, export_colmap, export_nerfstudio, export_frames)
    if mcap is not None:
        outputs["mcap"] = mcap
    if result.comparison is not None:
        from vo.export.plots import plot_trajectory_comparison

        png = out_dir / "comparison.png"
        plot_trajectory_comparison(result.comparison, partial_path(png), title=f"{reader.name} ({model_name})")
        publish(partial_path(png), png)
        outputs["comparison"] = png
    return VORun(reader, model_name, result.trajectory, result.summary, result.comparison, out_dir, rrd, outputs,
                 result)
