"""``vo bench --quick``: BENCHMARKS.md is written in one command with every section and plausible figures."""

from __future__ import annotations

import re

import pytest

from pipelines.cli import main as vo_main


def table(text: str, heading: str) -> list[list[str]]:
    """Rows (cells) of the first Markdown table after ``heading``."""
    part = text.split(heading, 1)[1]
    rows = []
    for line in part.splitlines():
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
        elif rows:
            break
    return rows[2:]  # header and alignment rows dropped


@pytest.mark.slow
def test_quick_bench_writes_every_section(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("VO_DATA", raising=False)
    out = tmp_path / "BENCHMARKS.md"
    assert vo_main(["bench", "--quick", "--out", str(out)]) == 0
    text = out.read_text()
    for heading in ("## Machine", "## Pose accuracy", "## VO accuracy and speed per sequence", "## Network",
                    "## Pose graph", "## Rerun logging overhead", "## Peak memory"):
        assert heading in text
    assert re.search(r"- commit: [0-9a-f]{7,}", text) and re.search(r"- date: \d{4}-\d\d-\d\d \d\d:\d\d UTC", text)
    assert "Every timing is the median of 3 runs" in text

    vo = {r[0]: r for r in table(text, "### synthetic walk")}
    assert set(vo) == {"network", "opencv-klt", "f2f-orb", "colmap"}
    assert float(vo["opencv-klt"][1]) < 5.0  # ATE % of the path: the classical front-end tracks the walk
    assert all(float(r[2]) > 0 for m, r in vo.items() if m != "colmap")  # frames/s
    # COLMAP registers the frames or says that it failed (no initial pair on a short, small sequence).
    assert vo["colmap"][3].endswith("/24") or vo["colmap"][1].startswith("fails (")

    net = {int(r[0]): r for r in table(text, "## Network")}
    # GFLOP per window of 8: model-info's 8.3 plus the match geometry's descriptor similarities on real images.
    assert 8.0 < float(net[8][2]) < 10.0
    assert 0 < float(net[8][4]) <= 100  # % of the measured matmul peak

    graph = {int(r[0]): float(r[1]) for r in table(text, "## Pose graph")}
    assert set(graph) == {100, 200} and all(ms > 0 for ms in graph.values())

    rec = table(text, "## Rerun logging overhead")
    assert float(rec[0][3]) > 1.0  # recording costs something

    mem = {int(r[0]): float(r[1]) for r in table(text, "## Peak memory")}
    assert set(mem) == {30, 60} and all(m > 100 for m in mem.values())
    assert abs(mem[60] - mem[30]) < 50  # flat: a longer sequence holds no more frames


def test_bench_options_are_checked(tmp_path, capsys):
    assert vo_main(["bench", "--repeats", "2", "--out", str(tmp_path / "b.md")]) == 2
    assert "--repeats must be an integer ≥ 3, got 2" in capsys.readouterr().err
    assert not (tmp_path / "b.md").exists()
