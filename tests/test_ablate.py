"""``benchmarks/ablate.py``: a finished ablation only writes its table again, with each variant's own row."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ABLATE = Path(__file__).resolve().parents[1] / "benchmarks" / "ablate.py"


@pytest.fixture
def ablate(monkeypatch):
    spec = importlib.util.spec_from_file_location("ablate", ABLATE)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "ablate", mod)  # its dataclasses resolve their module
    spec.loader.exec_module(mod)
    return mod


def _row(rot3: float, cen3: float) -> dict:
    return {"rotation@15": {"2": 1.0, "3": rot3, "4": rot3 / 2}, "center@0.1": {"2": 1.0, "3": cen3, "4": 0.0}}


def test_a_finished_ablation_writes_the_table_from_each_variants_rows_without_running_anything(
        tmp_path, ablate, monkeypatch, capsys):
    for v in ablate.VARIANTS:
        if v.zeroed_from is None:
            (tmp_path / v.name).mkdir()
            (tmp_path / v.name / "metrics.csv").write_text("step,total\n295,1.0\n300,0.5\n")
        else:
            (tmp_path / f"{v.name}.pt").write_bytes(b"")
    own = {"head": 0.8, "head0": 0.6, "block2": 0.7, "notanh": 0.5, "render": 0.4}
    for name, r in own.items():
        res = {"ours": _row(r, r / 2), "classical": _row(0.1, 0.0)}
        if name == "head":
            res["ray_regression*"] = _row(0.2, 0.4)
        (tmp_path / f"eval_{name}.json").write_text(json.dumps(res))

    def refuse(*a, **k):
        raise AssertionError("a finished step ran again")

    monkeypatch.setattr(subprocess, "run", refuse)
    monkeypatch.setattr(sys, "argv", ["ablate.py", "--out", str(tmp_path), "--steps", "300", "--jobs", "2"])
    assert ablate.main() == 0
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip().strip("|").split("|")[1:]]
            for line in (tmp_path / "ablations.md").read_text().splitlines() if line.startswith("| ") and "N =" not in line}
    assert rows["head (block 1, tanh)"] == ["100.0 / 100.0", "80.0 / 40.0", "40.0 / 0.0", "60.0 / 20.0"]
    assert rows["ray regression* (no pose head)"][1] == "20.0 / 40.0"  # the baseline's rows of the head's run
    assert rows["head model's rays, classical conversion"][1] == "10.0 / 0.0"
    assert rows["head, residual zeroed (the geometric start)"][1] == "60.0 / 30.0"
    assert rows["head, render loss on"][3] == "30.0 / 10.0"
    assert capsys.readouterr().out == (tmp_path / "ablations.md").read_text()


def test_an_unfinished_training_resumes_from_its_checkpoint(tmp_path, ablate, monkeypatch):
    run = tmp_path / "head"
    run.mkdir()
    (run / "metrics.csv").write_text("step,total\n100,1.0\n")
    (run / "checkpoint.pt").write_bytes(b"")
    calls = []

    class Done:
        returncode = 0

    monkeypatch.setattr(subprocess, "run", lambda cmd, **k: calls.append(cmd) or Done())
    args = type("A", (), {"out": tmp_path, "steps": 300, "batch_size": 4, "lr": 3e-4, "seed": 0, "device": "cpu",
                          "threads": 1})()
    ablate.train(ablate.VARIANTS[0], args)
    assert len(calls) == 1 and "--resume" in calls[0] and calls[0][calls[0].index("--steps") + 1] == "300"
    (run / "metrics.csv").write_text("step,total\n300,1.0\n")
    ablate.train(ablate.VARIANTS[0], args)
    assert len(calls) == 1
