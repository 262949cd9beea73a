"""Training and evaluation data: windows of posed frames from synthetic scenes, CO3Dv2, NeRF sets and sequences.

* :mod:`models.data.windows` — a window of frames → square model inputs, normalised cameras, GT rays; collate.
* :mod:`models.data.stream` — the deterministic, rank- and worker-aware batch stream and its DataLoader.
* :mod:`models.data.synthetic` — windows rendered on the fly (:mod:`vo.synth`), object and trajectory mixed.
* :mod:`models.data.co3d` — the CO3Dv2 reader with RayDiffusion's and the paper's filters.
* :mod:`models.data.scenes` — in-memory frame sets (NeRF ``transforms.json``, any sequence reader) and the
  window sampling over scenes.
* :mod:`models.data.sources` — the ``--data`` specifications.
"""

from models.data.co3d import (
    UNSEEN_CATEGORIES,
    Co3dDataset,
    Co3dFilters,
    Co3dSequence,
    FilterReason,
    FilterReport,
    category_group,
    load_co3d,
)
from models.data.scenes import FrameSampling, FrameSet, SceneSource, WindowSource, load_frame_set
from models.data.sources import (
    DataKind,
    DataOptions,
    DataSpec,
    EvalScenes,
    build_source,
    build_sources,
    load_eval_scenes,
)
from models.data.stream import WindowBatches, make_loader
from models.data.synthetic import SyntheticScene, SyntheticSource, synthetic_scenes
from models.data.windows import (
    BBOX_EVAL_JITTER,
    BBOX_TRAIN_JITTER,
    NO_JITTER,
    PAD_TRAIN_JITTER,
    CropMode,
    Jitter,
    SampleSpec,
    Window,
    collate,
    crop_square,
    prepare_window,
    square_window,
)

__all__ = [
    "BBOX_EVAL_JITTER",
    "BBOX_TRAIN_JITTER",
    "NO_JITTER",
    "PAD_TRAIN_JITTER",
    "UNSEEN_CATEGORIES",
    "Co3dDataset",
    "Co3dFilters",
    "Co3dSequence",
    "CropMode",
    "DataKind",
    "DataOptions",
    "DataSpec",
    "EvalScenes",
    "FilterReason",
    "FilterReport",
    "FrameSampling",
    "FrameSet",
    "Jitter",
    "SampleSpec",
    "SceneSource",
    "SyntheticScene",
    "SyntheticSource",
    "Window",
    "WindowBatches",
    "WindowSource",
    "build_source",
    "build_sources",
    "category_group",
    "collate",
    "crop_square",
    "load_co3d",
    "load_eval_scenes",
    "load_frame_set",
    "make_loader",
    "prepare_window",
    "square_window",
    "synthetic_scenes",
]
