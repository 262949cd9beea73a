"""``vo run`` with the default (network) front-end on real sequences (``VO_DATA``): the trajectory's Sim(3) ATE.

The bounds sit above the figures measured when the default was chosen (new_tsukuba 0.46 %, kitti_seq1 0.14 % of
the path, with the local bundle adjustment; 1.24 % and 0.19 % without it) and at or under the project's targets,
so a change that loses the window-to-window scale fails here.
"""

from __future__ import annotations

import pytest
import torch

from vo.api import FrontendOptions, open_sequence, run_vo

torch.set_num_threads(1)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "bound"), [("new_tsukuba", 0.75), ("kitti_seq1", 0.25)])
def test_default_front_end_on_a_real_sequence(vo_data, tmp_path, name, bound):
    path = vo_data / name
    if not path.is_dir():
        pytest.skip(f"{path} not present")
    run = run_vo(open_sequence(path), FrontendOptions(), out_dir=tmp_path / name, record=False)
    ate = run.summary["metrics"]["ate"]
    assert ate["alignment"] == "sim3" and ate["count"] == len(open_sequence(path))
    assert ate["percent_of_path"] < bound, ate["percent_of_path"]
    assert run.summary["refine"]["windows"] == run.summary["windows"]  # every window was adjusted
