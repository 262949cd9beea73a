"""Square network input: the prepared intrinsics K_sq must project 3D points where the prepared image shows them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vo.preprocess import PreprocessMode, images_to_tensor, prepare_image, square_transform

SHAPES = [(640, 480), (480, 640), (641, 480), (1226, 370), (100, 80), (224, 224)]


def make_K(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    return np.array([[rng.uniform(0.8, 1.2) * width, 0.0, rng.uniform(0.4, 0.6) * width],
                     [0.0, rng.uniform(0.8, 1.2) * width, rng.uniform(0.4, 0.6) * height],
                     [0.0, 0.0, 1.0]])


def project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = X @ K.T
    return x[:, :2] / x[:, 2:]


def square_of(width: int, height: int, mode: PreprocessMode) -> tuple[int, np.ndarray]:
    """The square's side and the shift of pixel coordinates by the centred pad or crop."""
    if mode == PreprocessMode.PAD:
        side = max(width, height)
        return side, np.array([(side - width) // 2, (side - height) // 2])
    side = min(width, height)
    return side, -np.array([(width - side) // 2, (height - side) // 2])


def map_pixels(uv: np.ndarray, width: int, height: int, size: int, mode: PreprocessMode) -> np.ndarray:
    """The pixel mapping written out step by step: shift by the pad/crop offset, then resize about pixel edges."""
    side, shift = square_of(width, height, mode)
    s = size / side
    return s * (uv + shift + 0.5) - 0.5


@pytest.mark.parametrize("mode", list(PreprocessMode))
@pytest.mark.parametrize("width,height", SHAPES)
@pytest.mark.parametrize("size", [224, 97])
def test_K_sq_reprojects_points_exactly(rng, mode, width, height, size):
    K = make_K(rng, width, height)
    X = np.column_stack([rng.uniform(-2, 2, 50), rng.uniform(-2, 2, 50), rng.uniform(1, 10, 50)])
    image = np.zeros((height, width, 3), np.uint8)
    image_sq, K_sq = prepare_image(image, K, size, mode)
    assert image_sq.shape == (size, size, 3) and image_sq.dtype == np.uint8
    expected = map_pixels(project(K, X), width, height, size, mode)
    np.testing.assert_allclose(project(K_sq, X), expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(K_sq, square_transform(width, height, size, mode) @ K, rtol=0, atol=1e-12)


def gaussian_dot(width: int, height: int, u: float, v: float, sigma: float) -> np.ndarray:
    x, y = np.meshgrid(np.arange(width), np.arange(height))
    dot = 255.0 * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))
    return np.repeat(np.round(dot).astype(np.uint8)[..., None], 3, axis=2)


def centroid(image: np.ndarray, near: np.ndarray, radius: float) -> np.ndarray:
    g = image[..., 1].astype(np.float64)
    x, y = np.meshgrid(np.arange(g.shape[1]), np.arange(g.shape[0]))
    w = g * (((x - near[0]) ** 2 + (y - near[1]) ** 2) < radius**2)
    return np.array([(w * x).sum(), (w * y).sum()]) / w.sum()


@pytest.mark.parametrize("mode", list(PreprocessMode))
@pytest.mark.parametrize("width,height", [(640, 480), (480, 640), (641, 480), (100, 80)])
def test_image_content_lands_where_K_sq_projects(rng, mode, width, height):
    size = 224
    K = make_K(rng, width, height)
    side, shift = square_of(width, height, mode)
    sigma_sq = 2.0  # px in the prepared image
    for _ in range(3):
        # A point whose image lies well inside the part of the image both modes keep.
        uv = np.array([width / 2 + rng.uniform(-0.25, 0.25) * min(width, height),
                       height / 2 + rng.uniform(-0.25, 0.25) * min(width, height)])
        X = np.linalg.solve(K, np.append(uv, 1.0)) * rng.uniform(1, 5)
        np.testing.assert_allclose(project(K, X[None])[0], uv, atol=1e-9)
        image = gaussian_dot(width, height, *uv, sigma=sigma_sq * side / size)
        image_sq, K_sq = prepare_image(image, K, size, mode)
        predicted = project(K_sq, X[None])[0]
        found = centroid(image_sq, predicted, radius=5 * sigma_sq)
        assert np.linalg.norm(found - predicted) < 0.1, (found, predicted)
        # Without the half-pixel convention (u -> s·u) the prediction would miss by |s - 1| / 2 per axis.
        naive = (uv + shift) * size / side
        assert np.linalg.norm(naive - predicted) > 0.2


def test_pad_fills_and_crop_keeps_the_centre(rng):
    image = rng.integers(1, 256, size=(60, 100, 3), dtype=np.uint8)
    K = np.array([[80.0, 0, 49.5], [0, 80.0, 29.5], [0, 0, 1]])
    padded, K_pad = prepare_image(image, K, 100, PreprocessMode.PAD, pad_value=0)
    assert (padded[:20] == 0).all() and (padded[80:] == 0).all()
    np.testing.assert_array_equal(padded[20:80], image)  # side 100 = size: no resize, exact pixels
    np.testing.assert_allclose(K_pad, [[80.0, 0, 49.5], [0, 80.0, 49.5], [0, 0, 1]])
    cropped, K_crop = prepare_image(image, K, 60, PreprocessMode.CROP)
    np.testing.assert_array_equal(cropped, image[:, 20:80])
    np.testing.assert_allclose(K_crop, [[80.0, 0, 29.5], [0, 80.0, 29.5], [0, 0, 1]])


def test_images_to_tensor(rng):
    images = [rng.integers(0, 256, size=(8, 8, 3), dtype=np.uint8) for _ in range(3)]
    batch = images_to_tensor(images)
    assert batch.shape == (3, 3, 8, 8) and batch.dtype == torch.float32
    assert float(batch.min()) >= 0.0 and float(batch.max()) <= 1.0
    for n, im in enumerate(images):
        for c in range(3):
            np.testing.assert_allclose(batch[n, c].numpy(), im[..., c] / 255.0, rtol=0, atol=1e-7)
    with pytest.raises(ValueError, match=r"images\[1\]"):
        images_to_tensor([images[0], images[1][:4]])
    with pytest.raises(ValueError, match="empty"):
        images_to_tensor([])


def test_prepare_image_rejects_bad_arguments():
    K = np.eye(3)
    with pytest.raises(ValueError, match="image"):
        prepare_image(np.zeros((4, 4), np.uint8), K)
    with pytest.raises(ValueError, match="K"):
        prepare_image(np.zeros((4, 4, 3), np.uint8), np.eye(4))
    with pytest.raises(ValueError, match="size"):
        prepare_image(np.zeros((4, 4, 3), np.uint8), K, size=0)
    with pytest.raises(ValueError):
        prepare_image(np.zeros((4, 4, 3), np.uint8), K, mode="stretch")
