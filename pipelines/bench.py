"""``vo bench``: run the benchmark suite (``benchmarks/suite.py``) and write ``BENCHMARKS.md``."""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("BENCHMARKS.md"), help="Markdown file to write")
    p.add_argument("--quick", action="store_true", help="small sizes: the whole file in well under a minute")
    p.add_argument("--repeats", type=int, default=3, help="runs per timing, the median is reported (≥ 3)")
    p.add_argument("--data", type=Path, default=Path(os.environ["VO_DATA"]) if os.environ.get("VO_DATA") else None,
                   help="folder of real sequences (default $VO_DATA; none: synthetic only)")
    p.add_argument("--sequences", nargs="+", default=None, metavar="NAME",
                   help="only these sequences under --data (default: all)")


def check_arguments(args: argparse.Namespace) -> None:
    from pipelines.options import check_int
    from pipelines.run_vo import check_output_file
    from vo.errors import ConfigError, InputError

    check_int(args, "--repeats", lo=3)
    check_output_file(args.out, "--out")
    if args.data is not None and not args.data.is_dir():
        raise InputError("--data: not a folder", args.data)
    if not (BENCHMARKS / "suite.py").is_file():
        raise ConfigError(f"no benchmark suite at {BENCHMARKS / 'suite.py'} (vo bench runs from a source checkout)")


def load_suite():
    spec = importlib.util.spec_from_file_location("benchmarks_suite", BENCHMARKS / "suite.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def main(args: argparse.Namespace) -> int:
    check_arguments(args)
    suite = load_suite()
    sequences = tuple(args.sequences) if args.sequences else None
    settings = (suite.Settings.quick_mode if args.quick else suite.Settings)(repeats=args.repeats, data=args.data,
                                                                            sequences=sequences)
    out = suite.run_suite(settings, args.out, log=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(out)
    return 0
