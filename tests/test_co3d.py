"""CO3Dv2 reader on a tiny dataset written in the real file format (gzip JSON annotations, set lists, images,
masks): PyTorch3D → OpenCV cameras, the RayDiffusion and paper filters with their report, bbox crops, and clear
errors for missing or corrupt files."""

from __future__ import annotations

import gzip
import json
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from models.data import (
    CropMode,
    DataOptions,
    FilterReason,
    SampleSpec,
    WindowBatches,
    build_source,
    load_co3d,
    load_eval_scenes,
)
from models.data.co3d import mask_bbox
from vo.conventions import pytorch3d_from_opencv
from vo.errors import InputError
from vo.geometry import se3_from_Rt
from vo.normalize import Normalization

torch.set_num_threads(1)

W, H = 32, 24
BOX = (8, 5, 20, 17)  # mask rectangle x0, y0, x1, y1 (inclusive pixels)


def _look_at_origin(angle: float, radius: float = 4.0, height: float = 0.6) -> np.ndarray:
    c = np.array([radius * np.cos(angle), radius * np.sin(angle), height])
    z = -c / np.linalg.norm(c)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return se3_from_Rt(np.stack([x, np.cross(z, x), z], axis=1), c)


def _K(width: int, height: int, f: float = 30.0) -> np.ndarray:
    return np.array([[f, 0.0, width / 2 - 0.5 + 1.5], [0.0, f, height / 2 - 0.5 - 1.0], [0.0, 0.0, 1.0]])


def _write_sequence(root: Path, cat: str, name: str, n: int, *, width=W, height=H, fmt="ndc_isotropic",
                    centres=None, scale_R=1.0, big_T_frame=None, focal=30.0) -> list[dict]:
    rng = np.random.default_rng(zlib.crc32(f"{cat}/{name}".encode()))
    (root / cat / name / "images").mkdir(parents=True)
    (root / cat / name / "masks").mkdir(parents=True)
    entries = []
    for k in range(n):
        T_wc = _look_at_origin(2 * np.pi * k / n + 0.1 * rng.standard_normal())
        if centres is not None:
            T_wc[:3, 3] = centres[k]
        R, T, f, p = pytorch3d_from_opencv(T_wc, _K(width, height, focal), width, height)
        R = R * scale_R
        if big_T_frame == k:
            T = T + np.array([0.0, 0.0, 2e5])
        if fmt == "ndc_norm_image_bounds":
            s = min(width, height) / 2.0
            f = f * s / np.array([width / 2, height / 2])
            p = p * s / np.array([width / 2, height / 2])
        image_rel = f"{cat}/{name}/images/frame{k:06d}.jpg"
        mask_rel = f"{cat}/{name}/masks/frame{k:06d}.png"
        cv2.imwrite(str(root / image_rel), rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
        mask = np.zeros((height, width), np.uint8)
        mask[BOX[1] : BOX[3] + 1, BOX[0] : BOX[2] + 1] = 255
        mask[0, 0] = 90  # below the 0.4 threshold: not part of the box
        cv2.imwrite(str(root / mask_rel), mask)
        entries.append({
            "sequence_name": name, "frame_number": k, "frame_timestamp": k / 30.0,
            "image": {"path": image_rel, "size": [height, width]},
            "mask": {"path": mask_rel, "mass": 169.0},
            "viewpoint": {"R": R.tolist(), "T": T.tolist(), "focal_length": f.tolist(),
                          "principal_point": p.tolist(), "intrinsics_format": fmt},
            "meta": {"frame_type": "train_known"},
        })
    return entries


def _write_category(root: Path, cat: str, seqs: dict[str, dict], test_seqs: dict[str, dict]) -> None:
    frames, seq_ann, train, test = [], [], [], []
    for split, group in (("train", seqs), ("test", test_seqs)):
        for name, spec in group.items():
            spec = dict(spec)
            quality = spec.pop("quality", 0.9)
            n = spec.pop("n", 10)
            entries = _write_sequence(root, cat, name, n, **spec)
            frames += entries
            seq_ann.append({"sequence_name": name, "category": cat, "viewpoint_quality_score": quality})
            (train if split == "train" else test).extend([[name, e["frame_number"], e["image"]["path"]]
                                                          for e in entries])
    (root / cat / "set_lists").mkdir(parents=True, exist_ok=True)
    with gzip.open(root / cat / "frame_annotations.jgz", "wt") as f:
        json.dump(frames, f)
    with gzip.open(root / cat / "sequence_annotations.jgz", "wt") as f:
        json.dump(seq_ann, f)
    (root / cat / "set_lists" / "set_lists_fewview_dev.json").write_text(json.dumps({"train": train, "val": [],
                                                                                        "test": test}))


@pytest.fixture(scope="module")
def co3d_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("co3d")
    spread = np.stack([[x, 0.0, 1.0] for x in np.linspace(-60, 60, 10)])  # std along x ≈ 38 > 20
    _write_category(root, "apple", {
        "good_a": {},
        "good_b": {"fmt": "ndc_norm_image_bounds", "width": 24, "height": 32, "n": 9},
        "few": {"n": 5},
        "lowq": {"quality": 0.3},
        "bigT": {"big_T_frame": 3},
        "badR": {"scale_R": 1.02},
        "zoom": {"focal": 12 * 12.0},  # NDC focal 12 at a 24 px short side
        "spread": {"centres": spread},
    }, {"test_a": {"n": 9}})
    _write_category(root, "ball", {"good_c": {"n": 8}}, {"test_c": {"n": 8}, "test_few": {"n": 4}})
    return root


def test_filters_drop_and_report_each_reason(co3d_root):
    ds = load_co3d(co3d_root, "all", split="train")
    assert [f"{s.category}/{s.name}" for s in ds.sequences] == ["apple/good_a", "apple/good_b", "ball/good_c"]
    rep = ds.report
    assert (rep.total, rep.kept) == (9, 3)
    assert rep.counts == {"too_few_frames": 1, "viewpoint_quality": 1, "translation": 1, "rotation_det": 1,
                          "ndc_focal": 1, "pca_axis": 1}
    assert rep.dropped[FilterReason.PCA_AXIS] == ["apple/spread"]
    assert rep.dropped[FilterReason.NDC_FOCAL] == ["apple/zoom"]
    assert "kept 3 of 9 sequences" in rep.summary() and "pca_axis 1" in rep.summary()
    json.dumps(rep.to_dict())  # serialisable
    # Switching a filter off keeps its sequences.
    from models.data import Co3dFilters

    loose = load_co3d(co3d_root, "apple", filters=Co3dFilters(max_pca_axis=None, max_ndc_focal=None))
    assert {s.name for s in loose.sequences} == {"good_a", "good_b", "spread", "zoom"}


def test_seen_unseen_categories(co3d_root):
    assert load_co3d(co3d_root, "seen").categories == ["apple"]
    assert load_co3d(co3d_root, "unseen").categories == ["ball"]
    with pytest.raises(InputError, match="banana"):
        load_co3d(co3d_root, ["apple", "banana"])


def _project_pytorch3d(X: np.ndarray, vp: dict, width: int, height: int) -> np.ndarray:
    """Pixel coordinates (OpenCV, pixel centres at integers) of world points under a PyTorch3D NDC camera."""
    R, T = np.array(vp["R"]), np.array(vp["T"])
    f, p = np.array(vp["focal_length"]), np.array(vp["principal_point"])
    Xc = X @ R + T
    ndc = f * Xc[:, :2] / Xc[:, 2:] + p  # +x left, +y up
    if vp["intrinsics_format"] == "ndc_isotropic":
        half = np.array([min(width, height) / 2.0] * 2)
    else:
        half = np.array([width / 2.0, height / 2.0])
    return np.array([width / 2.0, height / 2.0]) - ndc * half - 0.5


def test_cameras_convert_to_opencv(co3d_root):
    ds = load_co3d(co3d_root, "apple")
    with gzip.open(co3d_root / "apple" / "frame_annotations.jgz", "rt") as f:
        raw = {(e["sequence_name"], e["frame_number"]): e for e in json.load(f)}
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (20, 3))
    for seq in ds.sequences:
        for fr in seq.frames[:3]:
            e = raw[(seq.name, fr.frame_number)]
            uv_ref = _project_pytorch3d(X, e["viewpoint"], fr.width, fr.height)
            T_cw = np.linalg.inv(fr.T_world_from_cam)
            Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
            uv = Xc @ fr.K.T
            np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], uv_ref, atol=1e-8)
            # And the fixture's own OpenCV camera comes back.
            np.testing.assert_allclose(fr.K, _K(fr.width, fr.height), atol=1e-9)
            assert fr.image_path == co3d_root / e["image"]["path"]


def test_windows_read_images_and_mask_boxes(co3d_root):
    ds = load_co3d(co3d_root, "apple", with_masks=True)
    w = ds.sequences[0].window([4, 1, 7])
    assert [im.shape for im in w.images] == [(H, W, 3)] * 3
    np.testing.assert_array_equal(w.bboxes, np.tile([8.0, 5.0, 21.0, 18.0], (3, 1)))
    assert w.name == "apple/good_a" and w.category == "apple"
    assert np.array_equal(mask_bbox(np.zeros((4, 6), np.uint8)), [0.0, 0.0, 6.0, 4.0])


@pytest.mark.parametrize("crop", [CropMode.PAD, CropMode.BBOX])
def test_training_batches_from_co3d(co3d_root, crop):
    opts = DataOptions(crop=crop, co3d_categories="all")
    src = build_source(f"co3d:{co3d_root}", 16, opts, frames_per_window=8)
    assert src.describe()["scenes"] == 3
    spec = SampleSpec(16, 4, Normalization.OBJECT, crop)
    batch = WindowBatches([src], spec, 3, seed=1).batch(0)
    assert batch["images"].shape[0] == 3 and batch["images"].shape[2:] == (3, 16, 16)
    assert torch.isfinite(batch["rays"]).all()
    # Normalised: camera 0 of every window is the identity rotation at distance 1 from the origin.
    T0 = batch["T_world_from_cam"][:, 0]
    np.testing.assert_allclose(T0[:, :3, :3].numpy(), np.tile(np.eye(3), (3, 1, 1)), atol=1e-5)
    np.testing.assert_allclose(T0[:, :3, 3].norm(dim=-1).numpy(), 1.0, atol=1e-5)
    # Training defaults to the seen categories only.
    assert build_source(f"co3d:{co3d_root}", 16, DataOptions()).describe()["scenes"] == 2


def test_eval_scenes_use_the_test_split_with_groups(co3d_root):
    ev = load_eval_scenes(f"co3d:{co3d_root}", 16, min_frames=8)
    assert [s.name for s in ev.scenes] == ["test_a", "test_c"]
    assert ev.groups == {"apple": "seen", "ball": "unseen"}
    assert ev.description["filter"]["dropped"]["too_few_frames"] == 1


def test_missing_and_corrupt_files_are_named(co3d_root, tmp_path):
    import shutil

    bad = tmp_path / "co3d"
    shutil.copytree(co3d_root / "ball", bad / "ball")
    (bad / "ball" / "sequence_annotations.jgz").unlink()
    with pytest.raises(InputError, match="sequence_annotations.jgz: missing CO3D annotation file"):
        load_co3d(bad)
    (bad / "ball" / "sequence_annotations.jgz").write_bytes(b"\x1f\x8b\x08\x00garbage")
    with pytest.raises(InputError, match="sequence_annotations.jgz: corrupt CO3D annotation file"):
        load_co3d(bad)
    shutil.copy(co3d_root / "ball" / "sequence_annotations.jgz", bad / "ball")
    (bad / "ball" / "set_lists" / "set_lists_fewview_dev.json").write_text("{not json")
    with pytest.raises(InputError, match="set_lists_fewview_dev.json: corrupt CO3D set list"):
        load_co3d(bad)
    with pytest.raises(InputError, match="set_lists_manyview.json: missing CO3D set list"):
        load_co3d(bad, subset="manyview")
    set_list = bad / "ball" / "set_lists" / "set_lists_fewview_dev.json"
    set_list.write_text(json.dumps({"train": [["ghost", 3, "x"]]}))
    with pytest.raises(InputError, match="frame 3 of sequence ghost"):
        load_co3d(bad)
    with gzip.open(bad / "ball" / "frame_annotations.jgz", "wt") as f:
        json.dump([{"sequence_name": "ghost", "frame_number": 3, "image": {"size": [4, 4]}}], f)
    with pytest.raises(InputError, match="frame_annotations.jgz: entry 0 is malformed"):
        load_co3d(bad)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no CO3D category folder"):
        load_co3d(empty)


def test_image_that_disagrees_with_its_annotation(co3d_root, tmp_path):
    import shutil

    root = tmp_path / "co3d"
    shutil.copytree(co3d_root / "ball", root / "ball")
    seq = load_co3d(root).sequences[0]
    cv2.imwrite(str(seq.frames[0].image_path), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="the annotation says 32x24"):
        seq.window([0, 1])
