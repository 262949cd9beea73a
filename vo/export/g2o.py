"""The pose graph as a g2o file, written by GTSAM's own writer and read back with ``gtsam.readG2o``.

Vertices are keyed by frame index (``VERTEX_SE3:QUAT i x y z qx qy qz qw``: the solved ``T_world_from_cam``),
edges are the between measurements ``T_i_from_j`` with the information matrix of their Gaussian sigmas (a
robust kernel is not part of the format; a Sim(3) graph is written with the rigid part of each measurement and
pose). GTSAM writes 6 significant digits.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import gtsam
import numpy as np

from vo.atomic import atomic_output
from vo.errors import InputError

_FIELDS = {"VERTEX_SE3:QUAT": 9, "EDGE_SE3:QUAT": 31}


def write_g2o(path: str | Path, measurements: Sequence[tuple[int, int, np.ndarray, np.ndarray]],
              estimate: Mapping[int, np.ndarray]) -> Path:
    """Write ``measurements`` ``[(i, j, T_i_from_j (4, 4), sigmas (6,) [rot, trans])]`` and the solved poses
    ``estimate`` {i: T_world_from_cam (4, 4)} to ``path`` (atomically)."""
    path = Path(path)
    graph = gtsam.NonlinearFactorGraph()
    for i, j, T, sigmas in measurements:
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))
        graph.add(gtsam.BetweenFactorPose3(int(i), int(j), gtsam.Pose3(T), noise))
    values = gtsam.Values()
    for i in sorted(estimate):
        values.insert(int(i), gtsam.Pose3(estimate[i]))
    with atomic_output(path) as tmp:
        gtsam.writeG2o(graph, values, str(tmp))
    return path


def _check_lines(path: Path) -> None:
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read ({e.__class__.__name__})", path) from None
    edges = 0
    for lineno, line in enumerate(lines, start=1):
        f = line.split()
        if not f or f[0].startswith("#"):
            continue
        if f[0] not in _FIELDS:
            raise InputError(f"line {lineno}: {f[0]} is not a 3-D g2o entry (VERTEX_SE3:QUAT, EDGE_SE3:QUAT)", path)
        if len(f) != _FIELDS[f[0]]:
            raise InputError(f"line {lineno}: {f[0]} needs {_FIELDS[f[0]] - 1} values, got {len(f) - 1}", path)
        try:
            values = [float(v) for v in f[1:]]
        except ValueError:
            raise InputError(f"line {lineno}: not a number", path) from None
        if not np.isfinite(values).all():
            raise InputError(f"line {lineno}: NaN or inf", path)
        edges += f[0] == "EDGE_SE3:QUAT"
    if edges == 0:
        raise InputError("no EDGE_SE3:QUAT lines: not a 3-D pose graph", path)


def read_g2o(path: str | Path) -> tuple[list[tuple[int, int, np.ndarray]], dict[int, np.ndarray]]:
    """``(measurements [(i, j, T_i_from_j (4, 4))], estimate {i: T_world_from_cam (4, 4)})`` of a 3-D g2o file,
    through ``gtsam.readG2o``."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    _check_lines(path)
    graph, values = gtsam.readG2o(str(path), True)
    measurements = []
    for k in range(graph.size()):
        f = graph.at(k)
        if isinstance(f, gtsam.BetweenFactorPose3):
            i, j = f.keys()
            measurements.append((int(i), int(j), f.measured().matrix()))
    estimate = {int(key): values.atPose3(key).matrix() for key in values.keys()}
    return measurements, estimate
