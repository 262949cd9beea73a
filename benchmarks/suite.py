"""The benchmark suite behind ``vo bench``: every measured figure of the project in one Markdown file.

    vo bench [--quick] [--out BENCHMARKS.md] [--data $VO_DATA] [--repeats 3]

Sections, each timing a median of ``--repeats`` (≥ 3) runs, the compared methods run one after the other inside
each repeat so machine load hits them alike:

* machine, date, commit, load average;
* pose accuracy of the network (``vo eval`` protocol rows, held-out synthetic object scenes);
* VO accuracy per sequence (synthetic, and each sequence under ``$VO_DATA``) for every ``vo run`` front-end
  beside two peers: the plain frame-to-frame OpenCV VO (``vo.frontend.baseline``) and COLMAP's incremental
  structure-from-motion through ``pycolmap`` (SIFT, sequential matching, known pinhole intrinsics fixed);
  frames/s end to end and per stage;
* network ms per window and GFLOP/s against this CPU's measured float32 matmul peak (one thread);
* pose-graph ms per ISAM2 update against the graph size;
* Rerun logging overhead (the same run recorded and not);
* peak RSS of ``vo run`` against the sequence length (640×480; it must stay flat).

``--quick`` shrinks every size so the whole file is written in well under a minute (the test suite checks it).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
sys.path.insert(0, str(BENCH_DIR))

from bench_posegraph import isam2_update_times  # noqa: E402

from pipelines.cli import main as vo_main  # noqa: E402
from vo.frontend.baseline import frame_to_frame_vo  # noqa: E402
from vo.metrics import Alignment, compare_trajectories  # noqa: E402
from vo.readers import open_sequence  # noqa: E402
from vo.synth import SceneKind, SynthConfig, generate_sequence, write_tum_layout  # noqa: E402


@dataclass
class Settings:
    quick: bool = False
    repeats: int = 3
    data: Path | None = None
    synth_frames: int = 120
    synth_size: tuple[int, int] = (320, 240)
    # vo run front-ends: name → extra arguments (generic: any front-end `vo run` offers can be listed here)
    frontends: dict[str, list[str]] = field(default_factory=lambda: {
        "network": ["--frontend", "network"],
        "opencv-klt": ["--frontend", "opencv", "--features", "klt"],
        "opencv-sift": ["--frontend", "opencv", "--features", "sift"],
    })
    peers: tuple[str, ...] = ("f2f-orb", "f2f-sift", "colmap")
    eval_scenes: str = "synthetic:10000-10019"
    eval_orderings: int = 3
    matmul_n: int = 1024
    graph_sizes: tuple[int, ...] = (100, 1000, 10_000)
    rss_lengths: tuple[int, ...] = (250, 500, 1000)
    rss_size: tuple[int, int] = (640, 480)
    rss_rendered: int = 200
    sequences: tuple[str, ...] | None = None  # names under data (default: all)
    colmap_runs: int = 1  # COLMAP takes minutes per real sequence; its accuracy is deterministic
    memory_runs: int | None = None  # fresh processes per length (default: repeats)

    @classmethod
    def quick_mode(cls, **kw) -> Settings:
        return cls(quick=True, synth_frames=24, synth_size=(160, 120), memory_runs=1,
                   frontends={"network": ["--frontend", "network"],
                              "opencv-klt": ["--frontend", "opencv", "--features", "klt"]},
                   peers=("f2f-orb", "colmap"), eval_scenes="synthetic:10000-10001", eval_orderings=1,
                   matmul_n=256, graph_sizes=(100, 200), rss_lengths=(30, 60), rss_size=(160, 120),
                   rss_rendered=16, **kw)


def med(xs) -> float:
    return float(statistics.median(xs))


def fmt(x: float | None, spec: str = ".2f", none: str = "—") -> str:
    return none if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


# ---------------------------------------------------------------------------------------------------- machine


def machine() -> dict:
    cpu = platform.processor() or "unknown CPU"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    commit = "unknown"
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10)
        if rev.returncode == 0:
            commit = rev.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "torch": torch.__version__, "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "commit": commit, "load": os.getloadavg()}


# ---------------------------------------------------------------------------------------------------- VO runs


def vo_run(sequence: Path, args: list[str], out: Path, record: bool = False) -> dict:
    """One in-process ``vo run``: its summary.json (with ``wall_s``, the whole command)."""
    argv = ["run", str(sequence), *args, "--out", str(out), "--no-progress"]
    argv += ["--save", str(out / "run.rrd")] if record else ["--no-record"]
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        rc = vo_main(argv)
    wall = time.perf_counter() - t0
    if rc != 0:
        return {"failed": f"exit code {rc}"}
    s = json.loads((out / "summary.json").read_text())
    s["wall_s"] = wall
    return s


def _score(reader, t: np.ndarray, T: np.ndarray) -> float | None:
    gt_ids = sorted(reader.ground_truth)
    if not gt_ids:
        return None
    ts_of = dict(zip(reader.indices.tolist(), reader.timestamps.tolist(), strict=True))
    c = compare_trajectories(t, T, np.array([ts_of[i] for i in gt_ids]),
                             np.stack([reader.ground_truth[i] for i in gt_ids]), Alignment.SIM3, max_diff=1e-6)
    return c.ate.percent_of_path


def frame_to_frame_peer(sequence: Path, features: str) -> dict:
    reader = open_sequence(sequence)
    t0 = time.perf_counter()
    t, T = frame_to_frame_vo(iter(reader), features)
    seconds = time.perf_counter() - t0
    return {"ate": _score(reader, t, T), "fps": len(t) / seconds, "registered": len(t), "frames": len(t)}


def colmap_peer(sequence: Path, workdir: Path) -> dict:
    """COLMAP incremental SfM (SIFT, sequential matching, the sequence's pinhole intrinsics fixed), 1 thread."""
    import cv2
    import pycolmap

    reader = open_sequence(sequence)  # undistorted frames: a pinhole camera
    images = workdir / "images"
    images.mkdir(parents=True)
    t0 = time.perf_counter()
    names: dict[str, float] = {}
    for frame in reader:
        name = f"{frame.index:06d}.png"
        cv2.imwrite(str(images / name), cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
        names[name] = frame.timestamp
    K = reader.intrinsics
    db = workdir / "database.db"
    reader_opts = pycolmap.ImageReaderOptions()
    reader_opts.camera_model = "PINHOLE"
    reader_opts.camera_params = f"{K.fx},{K.fy},{K.cx},{K.cy}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 1
    t_start = time.perf_counter()
    with _quiet_fds():
        pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader_opts,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = 1
        pycolmap.match_sequential(db, matching_options=matching, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = 1
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        maps = pycolmap.incremental_mapping(db, images, workdir / "sparse", options=opts)
    seconds = time.perf_counter() - t_start
    del t0
    if not maps:
        return {"ate": None, "fps": len(names) / seconds, "registered": 0, "frames": len(names),
                "failed": "no initial pair"}
    rec = max(maps.values(), key=lambda r: r.num_reg_images())
    stamps, poses = [], []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam_from_world = image.cam_from_world()
        T_cam_from_world = np.eye(4)
        T_cam_from_world[:3, :4] = cam_from_world.matrix()
        stamps.append(names[image.name])
        poses.append(np.linalg.inv(T_cam_from_world))
    order = np.argsort(stamps)
    t, T = np.array(stamps)[order], np.stack(poses)[order]
    ate = _score(reader, t, T) if len(t) >= 3 else None
    return {"ate": ate, "fps": len(names) / seconds, "registered": len(t), "frames": len(names)}


@contextlib.contextmanager
def _quiet_fds():
    """COLMAP logs through glog to fd 2: silence it for the table's sake."""
    saved = os.dup(2)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def sequences(settings: Settings, tmp: Path) -> dict[str, Path]:
    w, h = settings.synth_size
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=settings.synth_frames, width=w, height=h, seed=7)
    seqs = {f"synthetic walk ({settings.synth_frames} frames, {w}×{h})":
            write_tum_layout(generate_sequence(cfg), tmp / "synthetic")}
    if settings.data is not None and settings.data.is_dir():
        for d in sorted(settings.data.iterdir()):
            if d.is_dir() and (settings.sequences is None or d.name in settings.sequences):
                seqs[d.name] = d
    return seqs


def bench_vo(settings: Settings, tmp: Path) -> dict:
    """Per sequence: {method: {"ate", "fps", "stages_ms", ...}} medians over the repeats."""
    out: dict[str, dict] = {}
    for name, seq in sequences(settings, tmp).items():
        runs: dict[str, list[dict]] = {}
        for k in range(settings.repeats):
            for fe, args in settings.frontends.items():
                s = _guarded(vo_run, seq, args, tmp / "runs" / f"{fe}-{k}")
                runs.setdefault(fe, []).append(s)
            for peer in settings.peers:
                if peer == "colmap" and k > 0 and (k >= settings.colmap_runs or runs["colmap"][0].get("failed")):
                    continue  # a failed initialisation fails again
                if peer.startswith("f2f-"):
                    r = _guarded(frame_to_frame_peer, seq, peer[4:])
                else:
                    work = tmp / "colmap" / f"{name}-{k}".replace(" ", "_").replace("×", "x")
                    r = _guarded(colmap_peer, seq, work)
                    shutil.rmtree(work, ignore_errors=True)
                runs.setdefault(peer, []).append(r)
        out[name] = {m: _median_run(rs) for m, rs in runs.items()}
    return out


STAGES = ("decode", "network", "keyframes", "graph", "sequence_ba", "output")


def _guarded(fn, *args) -> dict:
    """A method that crashes on a sequence is a table row saying so, not the end of the suite."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - reported in the table
        reason = (str(e).strip().splitlines() or [""])[-1][:120]
        return {"failed": f"{e.__class__.__name__}: {reason}".replace("|", "/")}


def _median_run(rs: list[dict]) -> dict:
    ok = [r for r in rs if not r.get("failed")]
    if not ok:
        return {"failed": rs[0]["failed"], "runs": len(rs)}
    if "metrics" in ok[0] or "time_s" in ok[0]:  # a vo run summary
        frames = ok[0]["frames"]
        ates = [r.get("metrics", {}).get("ate", {}).get("percent_of_path") for r in ok]
        return {"ate": med(ates) if None not in ates else None, "fps": med(r["frames_per_s"] for r in ok),
                "fps_wall": med(frames / r["wall_s"] for r in ok), "runs": len(ok),
                "stages_ms": {s: 1000 * med(r["time_s"].get(s, 0.0) for r in ok) / frames for s in STAGES},
                "rejected": med(r.get("windows_rejected", 0) for r in ok)}
    ates = [r["ate"] for r in ok]
    return {"ate": med(ates) if None not in ates else None, "fps": med(r["fps"] for r in ok), "runs": len(ok),
            "registered": f"{min(r['registered'] for r in ok)}/{ok[0]['frames']}"}


# ---------------------------------------------------------------------------------------------------- network


def matmul_peak_gflops(n: int, repeats: int) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b  # warm-up
    times = []
    for _ in range(max(repeats, 5)):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / min(times) / 1e9  # the best run: a peak


def bench_network(settings: Settings) -> dict:
    from models.checkpoint import load_model
    from models.estimator import DEFAULT_CHECKPOINT
    from models.network import window_flops

    model, _ = load_model(DEFAULT_CHECKPOINT)
    cfg = model.cfg
    rows = {}
    peak = matmul_peak_gflops(settings.matmul_n, settings.repeats)
    for n in (2, 8) if settings.quick else (2, 4, 8):
        S = cfg.image_size
        images = torch.rand(1, n, 3, S, S)
        K = torch.tensor([[S, 0, S / 2], [0, S, S / 2], [0, 0, 1]], dtype=torch.float32).expand(1, n, 3, 3)
        flops = window_flops(model, n)
        with torch.no_grad():
            model(images, K, render_rays=0)  # warm-up
            times = []
            for _ in range(settings.repeats):
                t0 = time.perf_counter()
                model(images, K, render_rays=0)
                times.append(time.perf_counter() - t0)
        ms = 1000 * med(times)
        rows[n] = {"ms": ms, "gflop": flops / 1e9, "gflops": flops / 1e9 / (ms / 1000), "peak": peak}
    return {"preset": cfg.preset, "image_size": cfg.image_size, "rows": rows, "peak": peak,
            "matmul_n": settings.matmul_n}


# ---------------------------------------------------------------------------------------------------- graph


def bench_graph(settings: Settings) -> dict:
    """Median ISAM2 update (ms) over the updates that bring the graph to each size, median of the repeats."""
    top = max(settings.graph_sizes)
    per_run = []
    for _ in range(1 if top > 2000 else settings.repeats):  # 10 000 poses: one build, 25 updates per size
        times = isam2_update_times(top, 4)
        per_run.append({size: med([s for n, s, _ in times if size - 100 < n <= size]) for size in settings.graph_sizes})
    return {size: 1000 * med(r[size] for r in per_run) for size in settings.graph_sizes} | {
        "builds": len(per_run)}


# ---------------------------------------------------------------------------------------------------- recording


def bench_recording(settings: Settings, tmp: Path) -> dict:
    w, h = settings.synth_size
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=settings.synth_frames, width=w, height=h, seed=8)
    seq = write_tum_layout(generate_sequence(cfg), tmp / "rec-seq")
    rec, norec = [], []
    for k in range(settings.repeats):
        for record in (True, False) if k % 2 == 0 else (False, True):
            s = vo_run(seq, ["--frontend", "network"], tmp / "rec" / f"{record}-{k}", record=record)
            (rec if record else norec).append(s)
    return {"frames": settings.synth_frames, "with_s": med(r["time_s"]["total"] for r in rec),
            "without_s": med(r["time_s"]["total"] for r in norec),
            "record_ms_per_frame": 1000 * med(r["time_s"]["record"] / r["frames"] for r in rec),
            "wall_with_s": med(r["wall_s"] for r in rec), "wall_without_s": med(r["wall_s"] for r in norec)}


# ---------------------------------------------------------------------------------------------------- memory


def pingpong_sequence(src: Path, dst: Path, length: int) -> Path:
    """A TUM folder of ``length`` frames that plays ``src``'s frames forward and back (the camera turns round
    at each end), with increasing timestamps: a long sequence from a short render."""
    dst.mkdir(parents=True)
    rows = [ln.split() for ln in (src / "rgb.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    gt = [ln.split() for ln in (src / "groundtruth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    shutil.copy(src / "intrinsics.yaml", dst / "intrinsics.yaml")
    (dst / "rgb").symlink_to((src / "rgb").resolve())
    order = list(range(len(rows))) + list(range(len(rows) - 2, 0, -1))
    rgb, poses = ["# timestamp filename"], ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(length):
        j = order[k % len(order)]
        t = f"{k / 30.0:.6f}"
        rgb.append(f"{t} {rows[j][1]}")
        poses.append(" ".join([t, *gt[j][1:]]))
    (dst / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (dst / "groundtruth.txt").write_text("\n".join(poses) + "\n")
    return dst


def peak_rss_mib(sequence: Path, out: Path) -> tuple[float, float]:
    """(peak RSS MiB, seconds) of a ``vo run`` (network front-end, no recording) in a fresh process."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "pipelines.cli", "run", str(sequence), "--out", str(out),
                             "--no-record", "--no-progress"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"vo run {sequence} failed: {proc.stderr.read().decode()[-500:]}")
    return usage.ru_maxrss / 1024, seconds  # ru_maxrss is in KiB on Linux


def bench_memory(settings: Settings, tmp: Path) -> dict:
    w, h = settings.rss_size
    cfg = SynthConfig(scene=SceneKind.TRAJECTORY, frames=settings.rss_rendered, width=w, height=h, seed=9)
    src = write_tum_layout(generate_sequence(cfg), tmp / "rss-src")
    rows = {}
    for n in settings.rss_lengths:
        seq = pingpong_sequence(src, tmp / f"rss-{n}", n)
        runs = [peak_rss_mib(seq, tmp / f"rss-out-{n}-{k}") for k in range(settings.memory_runs or settings.repeats)]
        rows[n] = {"rss_mib": med(r for r, _ in runs), "seconds": med(s for _, s in runs), "runs": len(runs)}
    return {"size": settings.rss_size, "rows": rows}


# ---------------------------------------------------------------------------------------------------- eval


def bench_eval(settings: Settings) -> dict:
    from models.data import DataOptions
    from models.evaluation import EvalOptions, evaluate_checkpoint

    t0 = time.perf_counter()
    result = evaluate_checkpoint(settings.eval_scenes, None, options=EvalOptions(orderings=settings.eval_orderings),
                                 data_options=DataOptions(), progress=False, no_motion=True)
    return {"markdown": result.to_markdown(), "windows": result.windows, "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------------------------------------------- report


def run_suite(settings: Settings, out: Path, log=print) -> Path:
    torch.set_num_threads(1)
    started = time.perf_counter()
    info = machine()
    with tempfile.TemporaryDirectory(prefix="vo-bench-") as d:
        tmp = Path(d)
        log("pose accuracy …")
        ev = bench_eval(settings)
        log("VO accuracy and speed per sequence …")
        vo = bench_vo(settings, tmp)
        log("network …")
        net = bench_network(settings)
        log("pose graph …")
        graph = bench_graph(settings)
        log("recording overhead …")
        rec = bench_recording(settings, tmp)
        log("peak memory …")
        mem = bench_memory(settings, tmp)
    text = report(settings, info, ev, vo, net, graph, rec, mem, time.perf_counter() - started)
    tmp_out = out.with_name(f".{out.name}.tmp")
    tmp_out.write_text(text)
    tmp_out.replace(out)
    return out


def report(settings, info, ev, vo, net, graph, rec, mem, seconds) -> str:
    r = settings.repeats
    L = ["# Benchmarks", "",
         f"Written by `vo bench{' --quick' if settings.quick else ''}"
         f"{' --sequences ' + ' '.join(settings.sequences) if settings.sequences else ''}` in {seconds:.0f} s. "
         f"Every timing is the median "
         f"of {r} runs (where a table has a runs column, of that many); methods compared in one table ran one after "
         "the other in each repeat. Accuracy figures are deterministic (seeded) and medians of the same runs.", "",
         "## Machine", "",
         f"- CPU: {info['cpu']} ({info['cores']} cores visible), one torch thread",
         f"- platform: {info['platform']}, Python {info['python']}, torch {info['torch']}",
         f"- date: {info['date']}",
         f"- commit: {info['commit']}",
         f"- load average at start: {' / '.join(f'{x:.2f}' for x in info['load'])} (1 / 5 / 15 min)", ""]
    L += ["## Pose accuracy (the paper's protocol)", "",
          f"`vo eval --data {settings.eval_scenes} --orderings {settings.eval_orderings} --no-motion` with the "
          f"shipped checkpoint ({ev['windows']} windows in {ev['seconds']:.1f} s):", "", ev["markdown"].strip(), ""]
    L += ["## VO accuracy and speed per sequence", "",
          "Sim(3)-aligned ATE in % of the path length; frames/s end to end (decoding, front-end, graph, output; "
          "`vo run --no-record`). Peers: `f2f-*` is the plain frame-to-frame OpenCV VO (unit steps), `colmap` "
          "COLMAP's incremental SfM through pycolmap (SIFT, sequential matching, pinhole intrinsics fixed, one "
          "thread; its frames/s include feature extraction and matching; ATE over the registered frames).", ""]
    for name, methods in vo.items():
        L += [f"### {name}", "", "| method | ATE % | frames/s | registered / windows rejected | runs |",
              "|---|---:|---:|---:|---:|"]
        for m, v in methods.items():
            if v.get("failed"):
                L.append(f"| {m} | fails ({v['failed']}) | — | — | {v['runs']} |")
                continue
            extra = v.get("registered", fmt(v.get("rejected"), ".0f"))
            L.append(f"| {m} | {fmt(v['ate'], '.3f')} | {fmt(v['fps'], '.1f')} | {extra} | {v['runs']} |")
        L += ["", "Per stage, ms per frame (`vo run` front-ends):", "",
              "| front-end | " + " | ".join(STAGES) + " |", "|---|" + "---:|" * len(STAGES)]
        for m, v in methods.items():
            if "stages_ms" in v:
                L.append(f"| {m} | " + " | ".join(fmt(v["stages_ms"][s]) for s in STAGES) + " |")
        L.append("")
    L += ["## Network", "",
          f"Preset `{net['preset']}` ({net['image_size']}×{net['image_size']}), forward pass to rays and poses "
          f"(no rendering), one thread. Peak: the best of {max(r, 5)} float32 {net['matmul_n']}×{net['matmul_n']} "
          f"matmuls, {net['peak']:.1f} GFLOP/s.", "",
          "| window N | ms per window | GFLOP per window | GFLOP/s | % of matmul peak |", "|---:|---:|---:|---:|---:|"]
    for n, v in net["rows"].items():
        L.append(f"| {n} | {v['ms']:.1f} | {v['gflop']:.2f} | {v['gflops']:.1f} | {100 * v['gflops'] / v['peak']:.0f} |")
    L += ["", "## Pose graph", "",
          f"ISAM2 update per window (8 poses, 4 new, 19 factors), median over the updates that bring the graph to "
          f"each size; {graph['builds']} build(s) of the graph (`benchmarks/bench_posegraph.py`).", "",
          "| poses | ms per update |", "|---:|---:|"]
    L += [f"| {n} | {graph[n]:.2f} |" for n in settings.graph_sizes]
    L += ["", "## Rerun logging overhead", "",
          f"`vo run --frontend network` on a synthetic walk of {rec['frames']} frames, recorded to an .rrd and "
          "with `--no-record`, alternating:", "",
          "| | recorded | not recorded | ratio |", "|---|---:|---:|---:|",
          f"| pipeline (summary.json total, s) | {rec['with_s']:.2f} | {rec['without_s']:.2f} | "
          f"{rec['with_s'] / rec['without_s']:.2f} |",
          f"| whole command (s) | {rec['wall_with_s']:.2f} | {rec['wall_without_s']:.2f} | "
          f"{rec['wall_with_s'] / rec['wall_without_s']:.2f} |", "",
          f"Record stage: {rec['record_ms_per_frame']:.2f} ms per frame.", ""]
    w, h = mem["size"]
    L += ["## Peak memory", "",
          f"Peak RSS of `vo run` (network front-end, no recording) in a fresh process, on {w}×{h} sequences of "
          "growing length (synthetic frames played forward and back):", "",
          "| frames | peak RSS (MiB) | seconds | runs |", "|---:|---:|---:|---:|"]
    L += [f"| {n} | {v['rss_mib']:.0f} | {v['seconds']:.1f} | {v['runs']} |" for n, v in mem["rows"].items()]
    rows = list(mem["rows"].values())
    growth = rows[-1]["rss_mib"] - rows[0]["rss_mib"]
    L += ["", f"Growth from {list(mem['rows'])[0]} to {list(mem['rows'])[-1]} frames: {growth:+.0f} MiB.", ""]
    return "\n".join(L) + "\n"
