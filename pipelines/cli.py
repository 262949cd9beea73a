"""The ``vo`` command: one subcommand per pipeline module.

Each module in :data:`SUBCOMMANDS` defines ``add_arguments(parser)`` and ``main(args) -> int`` and keeps its
heavy imports inside ``main``, so ``vo --help`` stays fast. A :class:`vo.errors.VOError` is printed as one line
(``vo: error: ...``) with a non-zero exit code; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from vo.errors import VOError

# name → (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("pipelines.demo", "render a synthetic sequence, run VO on it and print ATE/RPE (no download)"),
    "run": ("pipelines.run_vo", "run visual odometry on an image sequence"),
    "compare": ("pipelines.compare", "score a trajectory against ground truth (ATE, RPE), or a graph.g2o edge by edge"),
    "synth": ("pipelines.synth", "render a synthetic sequence with ground truth (TUM layout)"),
    "train": ("pipelines.train", "train the Camera Ray Token network"),
    "eval": ("pipelines.evaluate", "evaluate camera-pose accuracy (rotation@15°, centre@0.1) for N = 2…8, or two-view "
                         "pose AUC on a pairs file"),
    "model-info": ("pipelines.model_info", "parameters and FLOPs of a preset or checkpoint"),
    "export": ("pipelines.export", "write an inference checkpoint without the optimiser state"),
    "bench": ("pipelines.bench", "run the benchmark suite and write BENCHMARKS.md (--quick for a short run)"),
    "export-poses": ("pipelines.export_poses", "write a run's poses as a COLMAP model or a transforms.json"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vo", description="Visual odometry with the Camera Ray Token network.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            if e.name != module_name:
                raise
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_main=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args._main(args) or 0)
    except VOError as e:
        print(f"vo {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"vo {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
