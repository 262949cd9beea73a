"""Fuzz every parser with ≥ 10 000 generated inputs each (hypothesis); exits non-zero on the first failure.

    .venv/bin/python benchmarks/fuzz.py [--examples 10000] [--seed 0] [--json fuzz.json] [TARGET ...]

A failure is any exception other than the project's ``VOError`` (hypothesis prints the shrunk input). Prints,
per target, the examples run, how many parsed and how many were rejected with a ``VOError``, and the time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.fuzz_targets import TARGET_NAMES, run_target  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("targets", nargs="*", default=list(TARGET_NAMES), help="targets (default: all)")
    p.add_argument("--examples", type=int, default=10_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="write {target: counts and seconds} as JSON")
    args = p.parse_args(argv)
    unknown = sorted(set(args.targets) - set(TARGET_NAMES))
    if unknown:
        p.error(f"unknown targets {unknown}; choose from {', '.join(TARGET_NAMES)}")
    results = {}
    print(f"{'target':<24}{'examples':>10}{'parsed':>9}{'rejected':>10}{'seconds':>9}")
    for name in args.targets:
        t0 = time.perf_counter()
        counts = run_target(name, args.examples, seed=args.seed)
        counts["seconds"] = time.perf_counter() - t0
        results[name] = counts
        print(f"{name:<24}{counts['examples']:>10}{counts['ok']:>9}{counts['errors']:>10}{counts['seconds']:>9.1f}",
              flush=True)
        if args.json is not None:
            args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
