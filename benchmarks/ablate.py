"""The paper's ablations at one budget: train each variant on the same data stream, evaluate all on the same sets.

Variants (each ``vo train --preset small`` with the same seed, steps, batch and learning rate):

* ``head``: the default model (block-1 pose head with tanh on the match geometry);
* ``head, residual zeroed``: the same checkpoint through ``vo export --zero-residual`` (the geometric start alone);
* ``ray regression*``: ``--no-pose-head`` (poses by the classical conversion of its rays);
* ``block 2``, ``no tanh``, ``render loss``: ``--pose-block 2``, ``--no-tanh``, ``--render-weight 1``.

Every step is skipped when its output exists, so an interrupted run resumes (a training resumes from its last
checkpoint) and a finished one only writes the table again. ``--jobs 2`` runs two trainings or evaluations at once,
one thread each. On a GPU add ``--device cuda`` and raise ``--steps`` / ``--batch-size``.

    .venv/bin/python benchmarks/ablate.py --out runs/ablate --steps 300 [--data synthetic-walk:10000-10005] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Variant:
    name: str  # folder under --out
    label: str  # row of the table
    train_args: tuple[str, ...] = ()
    zeroed_from: str | None = None  # an export of this variant's checkpoint with the residual zeroed


VARIANTS = (
    Variant("head", "head (block 1, tanh)"),
    Variant("head0", "head, residual zeroed (the geometric start)", zeroed_from="head"),
    Variant("rr", "ray regression* (no pose head)", ("--no-pose-head",)),
    Variant("block2", "head, block 2", ("--pose-block", "2")),
    Variant("notanh", "head, no tanh", ("--no-tanh",)),
    Variant("render", "head, render loss on", ("--render-weight", "1")),
)
HEAD, RR = VARIANTS[0], VARIANTS[2]  # the default model; ray regression*, evaluated in its run


def _vo(*args: str, log: Path, threads: int) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    with open(log, "a") as f:
        done = subprocess.run([sys.executable, "-m", "pipelines.cli", *args], cwd=ROOT, env=env, stdout=f,
                              stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise SystemExit(f"{log}: 'vo {' '.join(args[:3])} …' failed with exit {done.returncode}")


def _trained(run: Path, steps: int) -> bool:
    rows = (run / "metrics.csv").read_text().splitlines() if (run / "metrics.csv").is_file() else []
    return bool(rows) and rows[-1].split(",")[0] == str(steps)


def train(v: Variant, a: argparse.Namespace) -> None:
    if v.zeroed_from is not None:
        return
    run = a.out / v.name
    if _trained(run, a.steps):
        return
    resume = ("--resume",) if (run / "checkpoint.pt").is_file() else ()
    _vo("train", "--preset", "small", "--out", str(run), "--steps", str(a.steps), "--batch-size",
        str(a.batch_size), "--lr", str(a.lr), "--seed", str(a.seed), "--workers", "1", "--ckpt-every", "25",
        "--log-every", "5", "--no-progress", "--device", a.device, *resume, *v.train_args,
        log=a.out / f"{v.name}.train.log", threads=a.threads)


def checkpoint(v: Variant, a: argparse.Namespace) -> Path:
    if v.zeroed_from is None:
        return a.out / v.name / "checkpoint.pt"
    out = a.out / f"{v.name}.pt"
    if not out.is_file():
        _vo("export", str(a.out / v.zeroed_from / "checkpoint.pt"), str(out), "--zero-residual",
            log=a.out / f"{v.name}.export.log", threads=a.threads)
    return out


def evaluate(v: Variant, a: argparse.Namespace) -> None:
    """One ``vo eval`` per variant; ray regression*'s rows come with the default model's (``--baseline-checkpoint``)."""
    out = a.out / f"eval_{v.name}.json"
    if v is RR or out.is_file():
        return
    baseline = ("--baseline-checkpoint", str(checkpoint(RR, a))) if v is HEAD else ()
    _vo("eval", "--checkpoint", str(checkpoint(v, a)), *baseline, "--data", a.data, "--orderings", str(a.orderings),
        "--device", a.device, "--no-progress", "--json", str(out), log=a.out / f"{v.name}.eval.log",
        threads=a.threads)


def table(a: argparse.Namespace) -> str:
    """Markdown: rotation @ 15° / centre @ 0.1 (%) per N of each variant's pose row (the head's, or for ray
    regression* the classical conversion), and the classical conversion of the default model's rays."""
    rows: list[tuple[str, dict]] = []
    head = json.loads((a.out / "eval_head.json").read_text())
    for v in VARIANTS:
        if v is RR:
            rows.append((v.label, head["ray_regression*"]))
            continue
        rows.append((v.label, json.loads((a.out / f"eval_{v.name}.json").read_text())["ours"]))
        if v is HEAD:
            rows.append(("head model's rays, classical conversion", head["classical"]))
    ns = sorted(rows[0][1]["rotation@15"], key=int)
    lines = [f"`{a.data}`, {a.orderings} orderings; {a.steps} steps × {a.batch_size} windows, lr {a.lr}, "
             f"seed {a.seed}. Rotation @ 15° / centre @ 0.1, %:", "",
             "| variant | " + " | ".join(f"N = {n}" for n in ns) + " | mean N ≥ 3 |",
             "|---|" + "---:|" * (len(ns) + 1)]
    for label, r in rows:
        rot, cen = r["rotation@15"], r["center@0.1"]
        big = [n for n in ns if int(n) >= 3]
        mean = (sum(rot[n] for n in big) / len(big) * 100, sum(cen[n] for n in big) / len(big) * 100)
        lines.append(f"| {label} | " + " | ".join(f"{rot[n] * 100:.1f} / {cen[n] * 100:.1f}" for n in ns)
                     + f" | {mean[0]:.1f} / {mean[1]:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder of the variants' runs, evaluations and table")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default="synthetic-walk:10000-10005", help="vo eval --data of every variant")
    p.add_argument("--orderings", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--jobs", type=int, default=1, help="trainings / evaluations at once")
    p.add_argument("--threads", type=int, default=1, help="torch threads of each job")
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(a.jobs) as pool:
        list(pool.map(lambda v: train(v, a), VARIANTS))
        list(pool.map(lambda v: evaluate(v, a), VARIANTS))
    text = table(a)
    (a.out / "ablations.md").write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
