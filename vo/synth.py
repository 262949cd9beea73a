"""Synthetic image sequences with exact ground truth, rendered by CPU ray casting.

A scene is a closed, textured room (floor, walls, ceiling) holding oriented boxes and spheres. Every surface
carries a multi-scale procedural texture that is a function of the 3-D surface point (never of the pixel), so
images agree with poses exactly and feature matchers (ORB, SIFT) find many correspondences. Textures come
from a bank generated once per process (about 2 s: periodic value noise, rectangles, discs, checkers,
stripes, in colour); each texture-sized tile of a surface hashes to its own bank texture and shift, so large
surfaces do not repeat; lookups are trilinear (mip-mapped), so distant or grazing surfaces do not alias.

Two scene families (:class:`SceneKind`):

* ``OBJECT``: CO3D-like: a composite of boxes and spheres on the floor, cameras on a noisy orbit looking at it.
* ``TRAJECTORY``: VO-like: a hand-held camera walking through a furnished room with forward motion and turns.

Conventions: world z is up; poses are ``T_world_from_cam`` ``(..., 4, 4)`` float64 with OpenCV camera axes
(x right, y down, z forward); ``K`` is in pixels with pixel centres at integer coordinates; depth is the
z-depth in metres. Rendering is float32 numpy working on image-shaped planes (one array per coordinate).

Entry points: :func:`generate_sequence` (a whole sequence from a :class:`SynthConfig`), :func:`sample_window`
(a cheap random window for training), :func:`render_views` (any cameras of a built scene) and
:func:`write_tum_layout` (a TUM-style folder).
"""

from __future__ import annotations

import enum
import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from vo.errors import ConfigError, OutputError
from vo.frames import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

TEXTURE_SIZE = 512  # texels per side of a bank texture (a power of two: wrapping is a bit mask)
TEXTURE_COUNT = 16
TEXTURE_BANK_SEED = 20250611
TUM_DEPTH_FACTOR = 5000.0  # TUM RGB-D: depth png value / 5000 = metres
_LIGHT_DIR = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])  # world, z up
_UP = np.array([0.0, 0.0, 1.0])


class SceneKind(enum.Enum):
    """Scene family: an object on an orbit (CO3D-like) or a walk through a room (VO-like)."""

    OBJECT = "object"
    TRAJECTORY = "trajectory"


# ============================================================================================ textures


@dataclass(frozen=True)
class _TextureBank:
    """``count`` square periodic RGB textures with full mip chains, packed as RGBA uint32 in one flat array.

    Texture ``k`` level ``l`` (side ``size >> l``) starts at ``k * stride + level_offset[l]``, row-major.
    """

    texels: np.ndarray  # (count * stride,) uint32, bytes R, G, B, 255
    size: int
    count: int
    stride: int
    level_offset32: np.ndarray  # (levels,) int32
    level_size: np.ndarray  # (levels,) int32
    level_scale: np.ndarray  # (levels,) float32: level-l texels per level-0 texel, 2^-l

    @property
    def max_level(self) -> int:
        return len(self.level_size) - 1

    def texture(self, k: int, level: int = 0) -> np.ndarray:
        """Texture ``k`` at mip ``level`` as an ``(S, S, 3)`` uint8 image (for inspection)."""
        s = int(self.level_size[level])
        start = k * self.stride + int(self.level_offset32[level])
        return self.texels[start : start + s * s].view(np.uint8).reshape(s, s, 4)[..., :3].copy()


def _value_noise(rng: np.random.Generator, size: int, cells: int, channels: int) -> np.ndarray:
    """Periodic value noise ``(size, size, channels)`` in [0, 1]: a random ``cells``² lattice, smoothstep-blended.

    ``cells`` divides ``size``; upsampling is separable, by repeats (no BLAS, whose threads crawl on a busy
    machine).
    """
    lattice = rng.random((cells, cells, channels), dtype=np.float32)
    f = size // cells
    w = (np.arange(f) + 0.5) / f
    w = np.tile(w * w * (3 - 2 * w), cells).astype(np.float32)  # weight of the next lattice point
    rows = np.repeat(lattice, f, 0) + w[:, None, None] * np.repeat(np.roll(lattice, -1, 0) - lattice, f, 0)
    return np.repeat(rows, f, 1) + w[None, :, None] * np.repeat(np.roll(rows, -1, 1) - rows, f, 1)


def _fbm(rng: np.random.Generator, size: int, channels: int, lo: int = 4, hi: int = 256, gain: float = 0.6):
    """Fractal sum of periodic value noise octaves from ``lo`` to ``hi`` cells, normalised to [0, 1]."""
    out = np.zeros((size, size, channels))
    cells, amp = lo, 1.0
    while cells <= min(hi, size):
        out += amp * _value_noise(rng, size, cells, channels)
        cells *= 2
        amp *= gain
    out -= out.min(axis=(0, 1))
    return out / np.maximum(out.max(axis=(0, 1)), 1e-9)


def _random_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """``(n, 3)`` saturated-to-pastel colours in [0, 1], from random hues (HSV)."""
    h = rng.random(n) * 6
    s = rng.uniform(0.3, 1.0, n)
    v = rng.uniform(0.25, 1.0, n)
    k = (np.array([5.0, 3.0, 1.0])[None, :] + h[:, None]) % 6
    return v[:, None] - v[:, None] * s[:, None] * np.clip(np.minimum(k, 4 - k), 0, 1)


def _composite(img: np.ndarray, y0: int, x0: int, alpha: np.ndarray, colour: np.ndarray) -> None:
    """Blend ``colour`` into the periodic ``img`` with an ``(h, w)`` alpha patch at (y0, x0), wrapping at the edges."""
    size = img.shape[0]
    h, w = alpha.shape
    y0, x0 = y0 % size, x0 % size
    for ys in (y0, y0 - size):  # the patch and its copies shifted by one period
        for xs in (x0, x0 - size):
            r0, r1, c0, c1 = max(ys, 0), min(ys + h, size), max(xs, 0), min(xs + w, size)
            if r0 < r1 and c0 < c1:
                region = img[r0:r1, c0:c1]
                region += alpha[r0 - ys : r1 - ys, c0 - xs : c1 - xs, None] * (colour - region)


def _make_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """One periodic ``(size, size, 3)`` float texture in [0, 1] with detail at every scale."""
    palette = _random_colours(rng, 6)
    n = _fbm(rng, size, 1)
    img = palette[0] * (1 - n) + palette[1] * n
    img += 0.25 * (_fbm(rng, size, 3, lo=8) - 0.5)
    yy, xx = np.mgrid[0:size, 0:size]
    style = rng.integers(0, 3)
    if style == 0:  # checker overlay, period divides the texture so it tiles
        period = size // int(rng.choice([4, 8, 16, 32]))
        mask = ((xx // period + yy // period) % 2).astype(bool)
        img[mask] = 0.55 * img[mask] + 0.45 * palette[2]
    elif style == 1:  # stripes with an integer wave vector (periodic)
        kx, ky = rng.integers(-6, 7, 2)
        kx = kx if kx or ky else 3
        phase = (kx * xx + ky * yy) / size
        mask = (phase * 2 % 2) < 1
        img[mask] = 0.6 * img[mask] + 0.4 * palette[3]
    # rectangles and discs at many scales, largest first so small ones stay on top: sharp corners for
    # FAST / ORB, blobs for SIFT; wrapped indices keep the texture periodic
    n_rect, n_disc = int(rng.integers(250, 450)), int(rng.integers(200, 400))
    sizes = np.sort(np.exp(rng.uniform(np.log(2.0), np.log(size / 6), n_rect + n_disc)))[::-1]
    is_disc = rng.permutation(np.r_[np.zeros(n_rect, bool), np.ones(n_disc, bool)])
    for ext, disc in zip(sizes, is_disc, strict=True):
        col = palette[rng.integers(0, 6)] * rng.uniform(0.5, 1.4) if rng.random() < 0.5 else _random_colours(rng, 1)[0]
        if disc:
            rad = 0.5 * ext
            cx, cy = rng.uniform(0, size, 2)
            e = int(rad) + 2
            r = np.arange(int(cy) - e, int(cy) + e + 1)
            c = np.arange(int(cx) - e, int(cx) + e + 1)
            inside = (r[:, None] + 0.5 - cy) ** 2 + (c[None, :] + 0.5 - cx) ** 2 < rad * rad
            _composite(img, int(r[0]), int(c[0]), 0.8 * inside, col)
        else:
            w, h = np.maximum(ext * np.exp(rng.uniform(-0.7, 0.7, 2)), 2).astype(int)
            x0, y0 = rng.integers(0, size, 2)
            _composite(img, int(y0), int(x0), np.full((h, w), rng.uniform(0.6, 1.0)), col)
    img *= 0.75 + 0.5 * _fbm(rng, size, 1, lo=32, hi=size)  # fine grain: gradients everywhere
    return np.clip(img, 0.0, 1.0)


@lru_cache(maxsize=2)
def _texture_bank(seed: int = TEXTURE_BANK_SEED, count: int = TEXTURE_COUNT, size: int = TEXTURE_SIZE) -> _TextureBank:
    rng = np.random.default_rng(seed)
    levels = int(math.log2(size)) + 1
    level_size = np.array([size >> l for l in range(levels)], dtype=np.int32)
    level_offset = np.concatenate([[0], np.cumsum(level_size.astype(np.int64) ** 2)[:-1]])
    stride = int((level_size.astype(np.int64) ** 2).sum())
    texels = np.empty(count * stride, dtype=np.uint32)
    for k in range(count):
        img = _make_texture(rng, size)
        for l in range(levels):
            if l:
                img = 0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2])
            rgba = np.empty(img.shape[:2] + (4,), dtype=np.uint8)
            rgba[..., :3] = np.round(img * 255)
            rgba[..., 3] = 255
            start = k * stride + int(level_offset[l])
            texels[start : start + img.shape[0] * img.shape[1]] = rgba.reshape(-1, 4).view(np.uint32)[:, 0]
    log.debug("texture bank: %d textures of %d² texels", count, size)
    if count * stride >= 2**31:
        raise ValueError(f"texture bank of {count} × {size}² texels is too large for int32 indices")
    level_scale = (0.5 ** np.arange(levels)).astype(np.float32)
    return _TextureBank(texels, size, count, stride, level_offset.astype(np.int32), level_size, level_scale)


# ============================================================================================ scenes


@dataclass(frozen=True)
class Materials:
    """Texture mapping of ``n`` surfaces.

    ``texture_seed`` picks, per texture-sized tile of the surface, a bank texture and a shift (so large
    surfaces do not repeat); ``texels_per_metre`` sets the scale; ``angle`` (radians) and ``offset`` (texels,
    (n, 2)) place the texture in the surface's own 2-D coordinates; ``tint`` ``(n, 3)`` scales RGB.
    """

    texture_seed: np.ndarray  # (n,) int
    texels_per_metre: np.ndarray  # (n,)
    angle: np.ndarray  # (n,)
    offset: np.ndarray  # (n, 2)
    tint: np.ndarray  # (n, 3)

    @staticmethod
    def random(rng: np.random.Generator, n: int, density: tuple[float, float]) -> Materials:
        return Materials(
            texture_seed=rng.integers(0, 2**31, n),
            texels_per_metre=np.exp(rng.uniform(np.log(density[0]), np.log(density[1]), n)),
            angle=rng.uniform(0, 2 * np.pi, n),
            offset=rng.uniform(0, TEXTURE_SIZE, (n, 2)),
            tint=rng.uniform(0.75, 1.15, (n, 3)),
        )


@dataclass(frozen=True)
class Scene:
    """A closed room ``[room_lo, room_hi]`` (axis-aligned, world z up) holding oriented boxes and spheres.

    Boxes: centre ``(B, 3)``, rotation ``box_R`` ``(B, 3, 3)`` (world from box), half extents ``(B, 3)``.
    Spheres: centre ``(S, 3)``, radius ``(S,)``, ``sphere_R`` ``(S, 3, 3)`` orients their texture.
    Materials: 6 room faces, 6 faces per box, one per sphere; face ``2·axis + 1`` is the face on the + side.
    """

    room_lo: np.ndarray
    room_hi: np.ndarray
    room_materials: Materials
    box_centre: np.ndarray
    box_R: np.ndarray
    box_half: np.ndarray
    box_materials: Materials  # 6·B faces, box-major
    sphere_centre: np.ndarray
    sphere_radius: np.ndarray
    sphere_R: np.ndarray
    sphere_materials: Materials
    kind: SceneKind = SceneKind.OBJECT
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))  # what an orbit looks at

    def room_only(self) -> Scene:
        """The same room (walls, floor, ceiling, their textures) without boxes and spheres."""
        return replace(
            self, box_centre=self.box_centre[:0], box_R=self.box_R[:0], box_half=self.box_half[:0],
            box_materials=_take_materials(self.box_materials, slice(0, 0)), sphere_centre=self.sphere_centre[:0],
            sphere_radius=self.sphere_radius[:0], sphere_R=self.sphere_R[:0],
            sphere_materials=_take_materials(self.sphere_materials, slice(0, 0)))


def _take_materials(m: Materials, index) -> Materials:
    return Materials(m.texture_seed[index], m.texels_per_metre[index], m.angle[index], m.offset[index], m.tint[index])


def _yaw_R(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rodrigues(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from axis-angle ``(..., 3)`` (numpy float64)."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    k = omega / np.maximum(theta[..., 0], 1e-12)
    K = np.zeros(omega.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


class _SceneBuilder:
    """Accumulates primitives, then freezes them into a :class:`Scene` with random materials."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.boxes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.spheres: list[tuple[np.ndarray, float]] = []

    def box(self, centre, R, half) -> None:
        self.boxes.append((np.asarray(centre, float), np.asarray(R, float), np.asarray(half, float)))

    def sphere(self, centre, radius: float) -> None:
        self.spheres.append((np.asarray(centre, float), float(radius)))

    def build(self, room_lo, room_hi, kind: SceneKind, target=None, room_density=(120.0, 300.0),
              object_density=(250.0, 600.0)) -> Scene:
        rng = self.rng
        nb, ns = len(self.boxes), len(self.spheres)
        return Scene(
            room_lo=np.asarray(room_lo, float),
            room_hi=np.asarray(room_hi, float),
            room_materials=Materials.random(rng, 6, room_density),
            box_centre=np.array([b[0] for b in self.boxes]).reshape(nb, 3),
            box_R=np.array([b[1] for b in self.boxes]).reshape(nb, 3, 3),
            box_half=np.array([b[2] for b in self.boxes]).reshape(nb, 3),
            box_materials=Materials.random(rng, 6 * nb, object_density),
            sphere_centre=np.array([s[0] for s in self.spheres]).reshape(ns, 3),
            sphere_radius=np.array([s[1] for s in self.spheres]).reshape(ns),
            sphere_R=np.array([_random_rotation(rng) for _ in range(ns)]).reshape(ns, 3, 3),
            sphere_materials=Materials.random(rng, ns, object_density),
            kind=kind,
            target=np.zeros(3) if target is None else np.asarray(target, float),
        )


def _object_scene(rng: np.random.Generator, fov_narrow_deg: float) -> tuple[Scene, tuple[float, float]]:
    """A composite object (boxes, spheres) at the origin on the floor, distractors, a room; orbit radii.

    The orbit radii make the object's bounding sphere span 45–90 % of the narrower field of view, which keeps
    the cameras well outside it (at least ~1.7 bounding radii, orbit wobble included).
    """
    sb = _SceneBuilder(rng)
    half = rng.uniform(0.15, 0.45, 3)
    half[2] = rng.uniform(0.12, 0.4)
    sb.box([0.0, 0.0, half[2]], _yaw_R(rng.uniform(0, 2 * np.pi)), half)
    top = 2 * half[2]
    if rng.random() < 0.6:  # a smaller box stacked on top
        h2 = half * rng.uniform(0.35, 0.8, 3)
        off = rng.uniform(-0.3, 0.3, 2) * half[:2]
        sb.box([off[0], off[1], top + h2[2]], _yaw_R(rng.uniform(0, 2 * np.pi)), h2)
        top += 2 * h2[2]
    if rng.random() < 0.6:  # a sphere on top or beside
        r = rng.uniform(0.08, 0.3)
        if rng.random() < 0.5:
            sb.sphere([0.0, 0.0, top + 0.8 * r], r)
            top += 1.8 * r
        else:
            a = rng.uniform(0, 2 * np.pi)
            d = np.linalg.norm(half[:2]) + r * 0.8
            sb.sphere([d * math.cos(a), d * math.sin(a), r], r)
    if rng.random() < 0.4:  # a side box leaning into the main one
        a = rng.uniform(0, 2 * np.pi)
        h3 = rng.uniform(0.08, 0.25, 3)
        d = np.linalg.norm(half[:2]) + 0.5 * np.linalg.norm(h3[:2])
        tilt = _rodrigues(np.array([rng.normal(0, 0.2), rng.normal(0, 0.2), rng.uniform(0, 2 * np.pi)]))
        sb.box([d * math.cos(a), d * math.sin(a), h3[2]], tilt, h3)
    target = np.array([0.0, 0.0, 0.5 * top])
    bound = max([np.linalg.norm(c - target) + np.linalg.norm(h) for c, _, h in sb.boxes]
                + [np.linalg.norm(c - target) + r for c, r in sb.spheres])
    tan_half = math.tan(math.radians(fov_narrow_deg) / 2)
    radii = (bound / (0.9 * tan_half), bound / (0.45 * tan_half))
    r_max = _ORBIT_RADIUS_WOBBLE[1] * radii[1]
    # distractors beyond the orbit: background structure
    room_half = r_max + rng.uniform(1.5, 4.0, 2)
    for _ in range(int(rng.integers(2, 6))):
        a = rng.uniform(0, 2 * np.pi)
        h = rng.uniform([0.2, 0.2, 0.2], [0.8, 0.8, 1.5])
        d = rng.uniform(r_max + 0.6 + np.linalg.norm(h[:2]), r_max + 3.0)
        c = np.array([d * math.cos(a), d * math.sin(a), h[2]])
        if np.all(np.abs(c[:2]) + h[:2] < room_half):
            sb.box(c, _yaw_R(rng.uniform(0, 2 * np.pi)), h)
    shift = rng.uniform(-1.0, 1.0, 2)
    lo = np.array([-room_half[0] + shift[0], -room_half[1] + shift[1], 0.0])
    hi = np.array([room_half[0] + shift[0], room_half[1] + shift[1], target[2] + r_max + rng.uniform(1.0, 3.0)])
    lo[:2] = np.minimum(lo[:2], -r_max - 1.0)
    hi[:2] = np.maximum(hi[:2], r_max + 1.0)
    return sb.build(lo, hi, SceneKind.OBJECT, target=target), radii


def _room_around_path(rng: np.random.Generator, centres: np.ndarray, max_boxes: int = 40) -> Scene:
    """A furnished room enclosing the camera path ``centres`` (M, 3): a box per ~5 m², clear of the path."""
    sb = _SceneBuilder(rng)
    margin = rng.uniform(1.5, 4.0, 4)
    lo = np.array([centres[:, 0].min() - margin[0], centres[:, 1].min() - margin[1], 0.0])
    hi = np.array([centres[:, 0].max() + margin[2], centres[:, 1].max() + margin[3],
                   max(centres[:, 2].max() + rng.uniform(1.0, 2.5), 2.8)])
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    target = int(np.clip(area / 5.0, 6, max_boxes))
    path_xy = centres[:: max(1, len(centres) // 200), :2]
    placed = 0
    for _ in range(3 * target):
        if placed >= target:
            break
        h = rng.uniform([0.2, 0.2, 0.15], [1.2, 1.2, 1.6])
        if rng.random() < 0.2:  # a pillar to the ceiling
            h[2] = 0.5 * hi[2]
        xy = rng.uniform(lo[:2] + h[:2], hi[:2] - h[:2])
        clearance = np.linalg.norm(path_xy - xy, axis=1).min() - np.linalg.norm(h[:2])
        if clearance < 0.6:
            continue
        sb.box([xy[0], xy[1], h[2]], _yaw_R(rng.uniform(0, 2 * np.pi)), h)
        placed += 1
        if rng.random() < 0.3:  # something on the box
            r = rng.uniform(0.1, 0.3)
            if clearance > r + 0.6:
                sb.sphere([xy[0], xy[1], 2 * h[2] + 0.9 * r], r)
    return sb.build(lo, hi, SceneKind.TRAJECTORY, room_density=(150.0, 350.0), object_density=(150.0, 400.0))


# ============================================================================================ cameras


def _look_at(centres: np.ndarray, targets: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``T_world_from_cam`` ``(M, 4, 4)``, OpenCV axes, z toward the target, image up ≈ world z, then ``roll``."""
    z = targets - centres
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(z, _UP)
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1)  # columns = camera axes in world
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.zeros(roll.shape + (3, 3))
    Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1], Rz[..., 2, 2] = c, -s, s, c, 1.0
    T = np.tile(np.eye(4), (len(centres), 1, 1))
    T[:, :3, :3] = R @ Rz
    T[:, :3, 3] = centres
    return T


class _SmoothNoise:
    """A smooth random signal ``(n,) -> (n, channels)`` of unit RMS: a sum of random sinusoids."""

    def __init__(self, rng: np.random.Generator, channels: int, freq: tuple[float, float], terms: int = 5):
        self.f = rng.uniform(freq[0], freq[1], (terms, channels))
        self.phase = rng.uniform(0, 2 * np.pi, (terms, channels))
        a = rng.normal(size=(terms, channels))
        self.a = a / np.sqrt((a**2).sum(0) / 2)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)[:, None, None]
        return (self.a * np.sin(2 * np.pi * self.f * t + self.phase)).sum(1)


_ORBIT_RADIUS_WOBBLE = (0.8, 1.2)  # bounds of the orbit radius relative to its mean


@dataclass(frozen=True)
class _Orbit:
    """A noisy orbit: phase ``s`` in [0, 1] → pose. Radius, elevation, aim and roll wobble smoothly."""

    target: np.ndarray
    radius: float
    elevation: float
    azimuth0: float
    span: float
    radius_noise: _SmoothNoise
    angle_noise: _SmoothNoise
    aim_noise: _SmoothNoise

    def poses(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, float)
        ang = self.angle_noise(s)  # (M, 3): azimuth, elevation, roll wobble
        az = self.azimuth0 + self.span * s + np.radians(3.0) * ang[:, 0]
        el = np.clip(self.elevation + np.radians(6.0) * ang[:, 1], np.radians(3.0), np.radians(70.0))
        r = self.radius * np.clip(1 + 0.12 * self.radius_noise(s)[:, 0], *_ORBIT_RADIUS_WOBBLE)
        centres = self.target + r[:, None] * np.stack(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
        centres[:, 2] = np.maximum(centres[:, 2], 0.15)
        aim = self.target + 0.04 * self.radius * self.aim_noise(s)
        return _look_at(centres, aim, np.radians(3.0) * ang[:, 2])


def _random_orbit(rng: np.random.Generator, target: np.ndarray, radius_range: tuple[float, float]) -> _Orbit:
    return _Orbit(
        target=target,
        radius=float(rng.uniform(*radius_range)),
        elevation=float(np.radians(rng.uniform(12.0, 50.0))),
        azimuth0=float(rng.uniform(0, 2 * np.pi)),
        span=float(np.radians(rng.uniform(200.0, 360.0)) * rng.choice([-1, 1])),
        radius_noise=_SmoothNoise(rng, 1, (0.5, 2.0)),
        angle_noise=_SmoothNoise(rng, 3, (0.5, 3.0)),
        aim_noise=_SmoothNoise(rng, 3, (0.5, 3.0)),
    )


def _walk(rng: np.random.Generator, n_frames: int, dt: float, speed=(0.5, 1.5)) -> np.ndarray:
    """Hand-held walk ``T_world_from_cam`` ``(n, 4, 4)``: straights and turns, looking along the motion.

    Integrated on a fine clock (240 Hz) so the path does not depend on the frame rate; straights alternate
    with turns of 35–100° at 30–70 °/s (smoothed); speed, height, pitch and roll wobble; shake adds small noise.
    """
    duration = max((n_frames - 1) * dt, 1e-6)
    dt_f = 1.0 / 240.0
    t_f = np.arange(0.0, duration + 2 * dt_f, dt_f)
    rate = np.zeros_like(t_f)
    t0, turning = rng.uniform(0.2, 0.5), True  # short straight start, then turns alternate with straights
    while t0 < t_f[-1]:
        if turning:  # a turn of 35–100° at 30–70 °/s
            turn_rate = np.radians(rng.uniform(30.0, 70.0))
            dur = np.radians(rng.uniform(35.0, 100.0)) / turn_rate
            rate[(t_f >= t0) & (t_f < t0 + dur)] = turn_rate * rng.choice([-1, 1])
        else:
            dur = rng.uniform(0.4, 1.8)
        t0 += dur
        turning = not turning
    sigma = int(0.2 / dt_f)
    kernel = np.exp(-0.5 * (np.arange(-3 * sigma, 3 * sigma + 1) / sigma) ** 2)
    rate = np.convolve(np.pad(rate, 3 * sigma, mode="edge"), kernel / kernel.sum(), mode="valid")
    yaw = rng.uniform(0, 2 * np.pi) + np.cumsum(rate) * dt_f
    v = rng.uniform(*speed) * np.clip(1 + 0.25 * _SmoothNoise(rng, 1, (0.1, 0.6))(t_f)[:, 0], 0.3, None)
    xy = np.cumsum(v[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1), axis=0) * dt_f
    t = np.arange(n_frames) * dt
    wobble = _SmoothNoise(rng, 4, (0.1, 0.8))(t)  # height, pitch, roll, gaze yaw
    shake = _SmoothNoise(rng, 6, (2.0, 7.0), terms=8)(t)
    height = rng.uniform(1.1, 1.7) + 0.06 * wobble[:, 0]
    centres = np.stack([np.interp(t, t_f, xy[:, 0]), np.interp(t, t_f, xy[:, 1]), height], -1)
    centres += 0.004 * shake[:, 3:]
    heading = np.interp(t, t_f, yaw) + np.radians(3.0) * wobble[:, 3]
    pitch = np.radians(rng.uniform(-14.0, 0.0)) + np.radians(3.0) * wobble[:, 1]
    fwd = np.stack([np.cos(pitch) * np.cos(heading), np.cos(pitch) * np.sin(heading), np.sin(pitch)], -1)
    T = _look_at(centres, centres + fwd, np.radians(2.0) * wobble[:, 2])
    T[:, :3, :3] = T[:, :3, :3] @ _rodrigues(np.radians(0.4) * shake[:, :3])
    return T


def _intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    """K with horizontal field of view ``fov_deg``, square pixels, principal point at the image centre."""
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


# ============================================================================================ rendering

_RGBA_LANES = np.uint32(0x00FF00FF)  # R and B (or G and A) of packed RGBA, 16 bits apart: room for ·256


class _SurfaceTable(NamedTuple):
    """Per-surface constants, one row per surface (planar faces first, then spheres): one ``take`` per pixel.

    Columns: 0–7 world point (homogeneous) → texel u (0–3) and v (4–7); 8–10 normal (planar faces);
    11 log2 texels per metre; 12–14 RGB gain (tint × shading for planar faces, tint for spheres).
    """

    rows: np.ndarray  # (n, 16) float32
    salt: np.ndarray  # (n,) uint32: seeds the per-tile choice of bank texture and offset
    n_planar: int


def _uv_rotation(m: Materials) -> np.ndarray:
    """(n, 2, 2) texel-per-metre scale times rotation."""
    c, s = np.cos(m.angle), np.sin(m.angle)
    return m.texels_per_metre[:, None, None] * np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _shading(normal: np.ndarray) -> np.ndarray:
    """Lambertian-ish gain of a surface from its world normal ``(..., 3)``: view-independent."""
    return 0.6 + 0.4 * np.clip(normal @ _LIGHT_DIR, 0.0, None)


def _surface_table(scene: Scene, bank: _TextureBank) -> _SurfaceTable:
    nb, ns = len(scene.box_centre), len(scene.sphere_centre)
    n_planar = 6 + 6 * nb
    # planar faces: the room (world frame), then each box (its own frame); face 2a+s spans the other two axes
    R_all = np.concatenate([np.eye(3)[None], scene.box_R])  # (1+B, 3, 3) world from local
    c_all = np.concatenate([np.zeros((1, 3)), scene.box_centre])
    mats = [scene.room_materials, scene.box_materials]
    M = np.concatenate([_uv_rotation(m) for m in mats])  # (6 + 6B, 2, 2)
    offset = np.concatenate([m.offset for m in mats])
    rows = np.zeros((n_planar + ns, 16))
    for p in range(1 + nb):
        Rt = R_all[p].T
        for face in range(6):
            a, plus = divmod(face, 2)
            i = 6 * p + face
            E = Rt[[(a + 1) % 3, (a + 2) % 3]]  # (2, 3): world → in-face coordinates (metres)
            A = np.concatenate([M[i] @ E, (M[i] @ (-E @ c_all[p]) + offset[i])[:, None]], axis=1)  # (2, 4)
            rows[i, :8] = A.reshape(-1)
            sign = (1.0 if plus else -1.0) * (-1.0 if p == 0 else 1.0)  # room faces look inward
            rows[i, 8:11] = sign * R_all[p][:, a]
    rows[:n_planar, 11] = np.log2(np.concatenate([m.texels_per_metre for m in mats]))
    rows[n_planar:, 11] = np.log2(_sphere_rho(scene, bank))
    rows[:n_planar, 12:15] = np.concatenate([m.tint for m in mats]) * _shading(rows[:n_planar, 8:11])[:, None]
    rows[n_planar:, 12:15] = scene.sphere_materials.tint
    seeds = np.concatenate([m.texture_seed for m in mats] + [scene.sphere_materials.texture_seed])
    salt = ((seeds.astype(np.uint64) * np.uint64(0x9E3779B1) + np.uint64(0x7F4A7C15)) & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    return _SurfaceTable(rows.astype(np.float32), salt, n_planar)


def _sphere_wraps(scene: Scene, bank: _TextureBank) -> np.ndarray:
    """Whole number of texture periods around each sphere's equator (seamless longitude wrap)."""
    circ = 2 * np.pi * scene.sphere_radius * scene.sphere_materials.texels_per_metre
    return np.maximum(1, np.round(circ / bank.size))


def _sphere_rho(scene: Scene, bank: _TextureBank) -> np.ndarray:
    return _sphere_wraps(scene, bank) * bank.size / (2 * np.pi * np.maximum(scene.sphere_radius, 1e-9))


def _tile_texture(bank: _TextureBank, salt: np.ndarray, u: np.ndarray, v: np.ndarray):
    """Each texture-sized tile of a surface shows its own bank texture, shifted: no visible repetition.

    The tile index of (u, v) is hashed with the surface's ``salt`` into a texture and an offset. Returns the
    first texel of the chosen texture ``(P,)`` int32 and tile-local texel coordinates in [0, 2·size).
    """
    inv = np.float32(1.0 / bank.size)
    fu = np.floor(u * inv)
    fv = np.floor(v * inv)
    size = np.float32(bank.size)
    u = u - fu * size
    v = v - fv * size
    h = (fu.astype(np.int32).view(np.uint32) * np.uint32(0x85EBCA77)) ^ (
        fv.astype(np.int32).view(np.uint32) * np.uint32(0xC2B2AE3D)) ^ salt
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    base = (h % np.uint32(bank.count)).astype(np.int32) * np.int32(bank.stride)
    mask = np.uint32(bank.size - 1)
    u += ((h >> np.uint32(8)) & mask).astype(np.float32)
    v += ((h >> np.uint32(20)) & mask).astype(np.float32)
    return base, u, v


def _lerp_rgba(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Packed RGBA ``a + w/256 · (b − a)`` per channel, ``w`` uint32 in [0, 256]; two channels per multiply."""
    wa = np.uint32(256) - w
    rb = ((a & _RGBA_LANES) * wa + (b & _RGBA_LANES) * w) >> np.uint32(8)
    ga = (((a >> np.uint32(8)) & _RGBA_LANES) * wa + ((b >> np.uint32(8)) & _RGBA_LANES) * w) & ~_RGBA_LANES
    return (rb & _RGBA_LANES) | ga


def _bilinear(bank: _TextureBank, base: np.ndarray, u: np.ndarray, v: np.ndarray, lev: np.ndarray) -> np.ndarray:
    """Bilinear lookup at per-pixel mip level ``lev`` of tile-local level-0 coordinates ``u``, ``v`` ≥ 0."""
    size = bank.level_size.take(lev)
    scale = bank.level_scale.take(lev)
    x = u * scale + np.float32(-0.5 + bank.size)  # + size keeps it positive: truncation is floor
    y = v * scale + np.float32(-0.5 + bank.size)
    xi = x.astype(np.int32)
    yi = y.astype(np.int32)
    wx = ((x - xi) * np.float32(256)).astype(np.uint32)
    wy = ((y - yi) * np.float32(256)).astype(np.uint32)
    mask = size - 1
    x0 = xi & mask
    x1 = (xi + 1) & mask
    start = base + bank.level_offset32.take(lev)
    r0 = start + (yi & mask) * size
    r1 = start + ((yi + 1) & mask) * size
    t = bank.texels
    top = _lerp_rgba(t.take(r0 + x0), t.take(r0 + x1), wx)
    bottom = _lerp_rgba(t.take(r1 + x0), t.take(r1 + x1), wx)
    return _lerp_rgba(top, bottom, wy)


def _sample(bank: _TextureBank, base: np.ndarray, u: np.ndarray, v: np.ndarray, lvl: np.ndarray) -> np.ndarray:
    """Trilinear (mip-mapped bilinear) lookup → packed RGBA ``(P,)`` uint32; ``lvl`` = log2 texels per pixel."""
    lvl = np.clip(lvl, np.float32(0.0), np.float32(bank.max_level))
    l0 = np.minimum(lvl.astype(np.int32), np.int32(bank.max_level - 1))
    w = ((lvl - l0) * np.float32(256)).astype(np.uint32)
    return _lerp_rgba(_bilinear(bank, base, u, v, l0), _bilinear(bank, base, u, v, l0 + 1), w)


def _pixel_rays(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ray planes ``x/z``, ``y/z`` ``(H, W)`` float32 through pixel centres: ``K⁻¹ (u, v, 1)``."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    Kinv = np.linalg.inv(K)
    w = Kinv[2, 0] * u + Kinv[2, 1] * v + Kinv[2, 2]
    xs = (Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]) / w
    ys = (Kinv[1, 0] * u + Kinv[1, 1] * v + Kinv[1, 2]) / w
    return xs.astype(np.float32), ys.astype(np.float32)


_CUBE = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


class _View(NamedTuple):
    """Rows ``row0 …`` of one camera: world ray planes ``(h, W)`` (camera z = 1: a ray's parameter is z-depth)."""

    dx: np.ndarray  # (h, W) float32
    dy: np.ndarray
    dz: np.ndarray
    centre: np.ndarray  # (3,) float64
    row0: int

    def clip(self, rect: tuple[int, int, int, int]) -> tuple[slice, slice] | None:
        """A whole-image pixel rectangle (r0, r1, c0, c1) as slices of this band, None if outside it."""
        r0, r1 = max(rect[0] - self.row0, 0), min(rect[1] - self.row0, self.dx.shape[0])
        return (slice(r0, r1), slice(rect[2], rect[3])) if r0 < r1 else None


def _view(T_world_from_cam: np.ndarray, xs: np.ndarray, ys: np.ndarray, row0: int) -> _View:
    Rf = T_world_from_cam[:3, :3].astype(np.float32)
    d = [Rf[i, 0] * xs + Rf[i, 1] * ys + Rf[i, 2] for i in range(3)]
    return _View(d[0], d[1], d[2], T_world_from_cam[:3, 3], row0)


class _Visible(NamedTuple):
    """Primitives a camera may see, nearest first: (index, (r0, r1, c0, c1) pixel rectangle, nearest z)."""

    boxes: list[tuple[int, tuple[int, int, int, int], float]]
    spheres: list[tuple[int, tuple[int, int, int, int], float]]


def _screen_rect(corners_world: np.ndarray, T_cam_from_world: np.ndarray, K: np.ndarray, width: int,
                 height: int) -> tuple[tuple[int, int, int, int], float] | None:
    """Pixel rectangle covering convex ``corners_world`` ``(8, 3)`` and their nearest z; None if unseen.

    The whole image when the hull crosses the camera plane.
    """
    pc = corners_world @ T_cam_from_world[:3, :3].T + T_cam_from_world[:3, 3]
    z = pc[:, 2]
    if z.max() <= 1e-6:
        return None
    if z.min() <= 1e-6:
        return (0, height, 0, width), 0.0
    u = (K[0, 0] * pc[:, 0] + K[0, 1] * pc[:, 1]) / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    c0, c1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, width)
    r0, r1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, height)
    if c0 >= c1 or r0 >= r1:
        return None
    return (r0, r1, c0, c1), float(z.min())


def _visible(scene: Scene, K: np.ndarray, T_world_from_cam: np.ndarray, width: int, height: int) -> _Visible:
    T_cw = np.eye(4)
    R, c = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
    T_cw[:3, :3] = R.T
    T_cw[:3, 3] = -R.T @ c
    boxes, spheres = [], []
    for b in range(len(scene.box_centre)):
        corners = scene.box_centre[b] + (_CUBE * scene.box_half[b]) @ scene.box_R[b].T
        hit = _screen_rect(corners, T_cw, K, width, height)
        if hit is not None:
            boxes.append((b, *hit))
    for s in range(len(scene.sphere_centre)):
        hit = _screen_rect(scene.sphere_centre[s] + _CUBE * scene.sphere_radius[s], T_cw, K, width, height)
        if hit is not None:
            spheres.append((s, *hit))
    # front to back: later primitives are more often hidden, and skipped
    return _Visible(sorted(boxes, key=lambda x: x[2]), sorted(spheres, key=lambda x: x[2]))


def _trace_room(scene: Scene, view: _View) -> tuple[np.ndarray, np.ndarray]:
    """Exit of the rays from the room box: depth and surface id ``(H, W)``; the room face 2a+1 is the + face."""
    c, d = view.centre, (view.dx, view.dy, view.dz)
    t = []
    for a in range(3):
        inv = np.float32(1.0) / d[a]
        # max of the two slab distances: the one ahead of the camera (±inf handles d = ±0)
        t.append(np.maximum(np.float32(scene.room_hi[a] - c[a]) * inv, np.float32(scene.room_lo[a] - c[a]) * inv))
    x_first = (t[0] <= t[1]) & (t[0] <= t[2])
    y_first = ~x_first & (t[1] <= t[2])
    sid = np.where(x_first, view.dx > 0, np.where(y_first, 2 + (view.dy > 0), 4 + (view.dz > 0))).astype(np.int32)
    return np.minimum(np.minimum(t[0], t[1]), t[2]), sid


def _trace_boxes(scene: Scene, view: _View, visible: _Visible, tbuf: np.ndarray, sid: np.ndarray) -> None:
    """Slab test against every box in front of what is already hit; updates ``tbuf`` and ``sid`` in place."""
    c = view.centre
    for b, rect, z_near in visible.boxes:
        sl = view.clip(rect)
        if sl is None:
            continue
        rows, cols = sl
        tb = tbuf[rows, cols]
        if z_near >= tb.max():
            continue  # hidden behind what is already there
        Rb, cb, hb = scene.box_R[b], scene.box_centre[b], scene.box_half[b]
        o = Rb.T @ (c - cb)
        Rf = Rb.astype(np.float32)
        rdx, rdy, rdz = view.dx[rows, cols], view.dy[rows, cols], view.dz[rows, cols]
        t_near = t_far = None
        dl = []
        tn = []
        for a in range(3):
            da = Rf[0, a] * rdx + Rf[1, a] * rdy + Rf[2, a] * rdz  # (Rbᵀ d)_a
            inv = np.float32(1.0) / da
            t1 = np.float32(-hb[a] - o[a]) * inv
            t2 = np.float32(hb[a] - o[a]) * inv
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            t_near = lo if t_near is None else np.maximum(t_near, lo)
            t_far = hi if t_far is None else np.minimum(t_far, hi)
            dl.append(da)
            tn.append(lo)
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < tb)
        if not hit.any():
            continue
        x_first = (tn[0] >= tn[1]) & (tn[0] >= tn[2])
        y_first = ~x_first & (tn[1] >= tn[2])
        face = np.where(x_first, dl[0] < 0, np.where(y_first, 2 + (dl[1] < 0), 4 + (dl[2] < 0)))
        np.copyto(tb, t_near, where=hit)
        np.copyto(sid[rows, cols], face + np.int32(6 + 6 * b), where=hit, casting="unsafe")


def _trace_spheres(scene: Scene, view: _View, visible: _Visible, tbuf: np.ndarray, sid: np.ndarray,
                   n_planar: int) -> bool:
    """Ray-sphere tests; updates ``tbuf`` and ``sid`` in place; True if any sphere is visible."""
    c = view.centre
    seen = False
    for s, rect, z_near in visible.spheres:
        sl = view.clip(rect)
        if sl is None:
            continue
        rows, cols = sl
        tb = tbuf[rows, cols]
        if z_near >= tb.max():
            continue
        cs, r = scene.sphere_centre[s], scene.sphere_radius[s]
        oc = c - cs
        rdx, rdy, rdz = view.dx[rows, cols], view.dy[rows, cols], view.dz[rows, cols]
        a2 = rdx * rdx + rdy * rdy + rdz * rdz
        bb = np.float32(oc[0]) * rdx + np.float32(oc[1]) * rdy + np.float32(oc[2]) * rdz
        disc = bb * bb - a2 * np.float32(oc @ oc - r * r)
        t_hit = (-bb - np.sqrt(np.maximum(disc, 0))) / a2
        hit = (disc > 0) & (t_hit > 0) & (t_hit < tb)
        if not hit.any():
            continue
        seen = True
        np.copyto(tb, t_hit, where=hit)
        np.copyto(sid[rows, cols], np.int32(n_planar + s), where=hit)
    return seen


def _shade(scene: Scene, table: _SurfaceTable, bank: _TextureBank, view: _View, K: np.ndarray, tbuf: np.ndarray,
           sid: np.ndarray, any_sphere: bool) -> np.ndarray:
    """Colour of every hit ``(H, W, 3)`` uint8: texel coordinates, mip level, trilinear lookup, gain."""
    height, width = tbuf.shape
    c = view.centre
    t, s = tbuf.reshape(-1), sid.reshape(-1)
    fx, fy, fz = view.dx.reshape(-1), view.dy.reshape(-1), view.dz.reshape(-1)
    px = np.float32(c[0]) + t * fx
    py = np.float32(c[1]) + t * fy
    pz = np.float32(c[2]) + t * fz
    rows = table.rows.take(s, axis=0)  # (P, 16)
    u = rows[:, 0] * px + rows[:, 1] * py + rows[:, 2] * pz + rows[:, 3]
    v = rows[:, 4] * px + rows[:, 5] * py + rows[:, 6] * pz + rows[:, 7]
    nd = rows[:, 8] * fx + rows[:, 9] * fy + rows[:, 10] * fz
    gain = rows[:, 12:15]
    if any_sphere:
        on = np.nonzero(s >= table.n_planar)[0]
        k = s[on] - table.n_planar
        n_world = (np.stack([px[on], py[on], pz[on]], -1) - scene.sphere_centre[k]) / scene.sphere_radius[k, None]
        q = np.einsum("pji,pj->pi", scene.sphere_R[k], n_world)  # the sphere's texture frame
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        wraps = _sphere_wraps(scene, bank)[k] * bank.size
        u[on] = (np.arctan2(q[:, 1], q[:, 0]) / (2 * np.pi) + 0.5) * wraps
        v[on] = np.arccos(np.clip(q[:, 2], -1, 1)) / (2 * np.pi) * wraps
        nd[on] = (n_world * np.stack([fx[on], fy[on], fz[on]], -1)).sum(-1)
        gain = gain.copy()
        gain[on] *= _shading(n_world)[:, None].astype(np.float32)
    # footprint of a pixel in texels: z-depth / f, stretched by obliquity (geometric mean of the two axes)
    cos2 = np.maximum(nd * nd / (fx * fx + fy * fy + fz * fz), np.float32(4e-4))
    lvl = np.log2(t * t / cos2 ** np.float32(0.5)) * np.float32(0.5) + (rows[:, 11] - np.float32(math.log2(K[0, 0])))
    base, u, v = _tile_texture(bank, table.salt.take(s), u, v)
    rgba = _sample(bank, base, u, v, lvl).view(np.uint8).reshape(-1, 4)
    rgb = rgba[:, :3] * gain
    return np.minimum(rgb, np.float32(255)).astype(np.uint8).reshape(height, width, 3)


_BAND_PIXELS = 16384  # rendered at a time: the working set of a band stays in the CPU cache


def _render_band(scene: Scene, table: _SurfaceTable, bank: _TextureBank, visible: _Visible, xs: np.ndarray,
                 ys: np.ndarray, K: np.ndarray, T_world_from_cam: np.ndarray, row0: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``row0 …`` of one view (``xs``, ``ys`` are those rows): ``(h, W, 3)`` uint8 RGB, ``(h, W)`` depth."""
    view = _view(T_world_from_cam, xs, ys, row0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        tbuf, sid = _trace_room(scene, view)
        _trace_boxes(scene, view, visible, tbuf, sid)
        any_sphere = _trace_spheres(scene, view, visible, tbuf, sid, table.n_planar)
        image = _shade(scene, table, bank, view, K, tbuf, sid, any_sphere)
    return image, tbuf


def _check_poses(T: np.ndarray) -> None:
    """``vo.geometry.check_pose`` in plain numpy: this runs once per training window, torch costs ms here."""
    R = T[..., :3, :3]
    if not np.isfinite(T).all():
        raise ValueError("T_world_from_cam contains NaN or inf")
    err = np.abs(R.swapaxes(-1, -2) @ R - np.eye(3)).max()
    if err > 1e-4:
        raise ValueError(f"T_world_from_cam[..., :3, :3] is not orthonormal (max |RᵀR − I| = {err:.2e})")
    if (np.linalg.det(R) < 0).any():
        raise ValueError("T_world_from_cam[..., :3, :3] has determinant −1 (a reflection, not a rotation)")
    if np.abs(T[..., 3, :] - [0, 0, 0, 1]).max() > 1e-9:
        raise ValueError("T_world_from_cam last row must be [0, 0, 0, 1]")


def render_views_and_depth(scene: Scene, K: np.ndarray, T_world_from_cam: np.ndarray, width: int,
                           height: int) -> tuple[np.ndarray, np.ndarray]:
    """Render cameras ``T_world_from_cam`` ``(M, 4, 4)`` (or one ``(4, 4)``) with intrinsics ``K`` ``(3, 3)``.

    Any pinhole ``K`` (pixels, OpenCV) and any size. Cameras must be inside the room (``ValueError``
    otherwise); a camera inside a box sees through it. Returns images ``(M, H, W, 3)`` uint8 RGB and z-depth
    ``(M, H, W)`` float32 metres (leading axis dropped for a single pose). Output is a function of the
    inputs only: the same call gives the same bytes.
    """
    return _render(scene, K, T_world_from_cam, width, height, with_depth=True)


def _render(scene: Scene, K: np.ndarray, T_world_from_cam: np.ndarray, width: int, height: int,
            with_depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_world_from_cam, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must be a finite (3, 3) pinhole matrix with positive focal lengths, got {K.tolist()}")
    if T.ndim not in (2, 3):
        raise ValueError(f"T_world_from_cam must be (4, 4) or (M, 4, 4), got {T.shape}")
    _check_poses(T)
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    single = T.ndim == 2
    T = T[None] if single else T
    centres = T[:, :3, 3]
    outside = ~np.all((centres > scene.room_lo) & (centres < scene.room_hi), axis=1)
    if outside.any():
        raise ValueError(f"T_world_from_cam: camera {int(np.argmax(outside))} is outside the room "
                         f"[{scene.room_lo.tolist()}, {scene.room_hi.tolist()}]")
    bank = _texture_bank()
    table = _surface_table(scene, bank)
    xs, ys = _pixel_rays(K, width, height)
    images = np.empty((len(T), height, width, 3), np.uint8)
    depth = np.empty((len(T), height, width), np.float32) if with_depth else None
    band = max(1, _BAND_PIXELS // width)
    for i in range(len(T)):
        visible = _visible(scene, K, T[i], width, height)
        for r in range(0, height, band):
            rows = slice(r, min(r + band, height))
            images[i, rows], band_depth = _render_band(scene, table, bank, visible, xs[rows], ys[rows], K, T[i], r)
            if depth is not None:
                depth[i, rows] = band_depth
    if single:
        return images[0], None if depth is None else depth[0]
    return images, depth


def render_views(scene: Scene, K: np.ndarray, T_world_from_cam: np.ndarray, width: int, height: int) -> np.ndarray:
    """Images ``(M, H, W, 3)`` uint8 RGB of ``scene`` seen by cameras ``T_world_from_cam`` ``(M, 4, 4)``."""
    return _render(scene, K, T_world_from_cam, width, height, with_depth=False)[0]


# ============================================================================================ public API


@dataclass(frozen=True)
class SynthConfig:
    """What :func:`generate_sequence` renders.

    ``fov_deg`` fixes the horizontal field of view; otherwise it is drawn per sequence from ``fov_deg_range``.
    ``depth`` also returns z-depth maps. ``fps`` sets the timestamps (and, for trajectories, the step length).
    """

    scene: SceneKind = SceneKind.TRAJECTORY
    frames: int = 60
    width: int = 640
    height: int = 480
    seed: int = 0
    fov_deg_range: tuple[float, float] = (35.0, 65.0)
    fov_deg: float | None = None
    depth: bool = False
    fps: float = 30.0

    def __post_init__(self):
        if not isinstance(self.scene, SceneKind):
            raise ConfigError(f"scene must be a SceneKind, got {self.scene!r}")
        if self.frames < 1:
            raise ConfigError(f"frames must be >= 1, got {self.frames}")
        if self.width < 8 or self.height < 8:
            raise ConfigError(f"image size must be at least 8x8, got {self.width}x{self.height}")
        lo, hi = self.fov_deg_range
        if not 1.0 <= lo <= hi < 170.0:
            raise ConfigError(f"fov_deg_range must satisfy 1 <= lo <= hi < 170, got {self.fov_deg_range}")
        if self.fov_deg is not None and not 1.0 <= self.fov_deg < 170.0:
            raise ConfigError(f"fov_deg must be in [1, 170), got {self.fov_deg}")
        if not self.fps > 0:
            raise ConfigError(f"fps must be positive, got {self.fps}")


@dataclass(frozen=True)
class SynthSequence:
    """A rendered sequence with exact ground truth.

    ``images`` ``(M, H, W, 3)`` uint8 RGB; ``K`` ``(3, 3)`` float64 pixels (OpenCV); ``T_world_from_cam``
    ``(M, 4, 4)`` float64 (OpenCV camera axes, world z up); ``timestamps`` ``(M,)`` float64 seconds;
    ``depth`` ``(M, H, W)`` float32 z-depth in metres or ``None``; ``scene`` renders further views
    (:func:`render_views`).
    """

    images: np.ndarray
    K: np.ndarray
    T_world_from_cam: np.ndarray
    timestamps: np.ndarray
    depth: np.ndarray | None
    scene: Scene
    config: SynthConfig

    @property
    def intrinsics(self) -> CameraIntrinsics:
        h, w = self.images.shape[1:3]
        return CameraIntrinsics.from_K(self.K, w, h)

    def frames(self) -> Iterator[Frame]:
        """The sequence as :class:`vo.frames.Frame` objects with ground-truth poses."""
        intr = self.intrinsics
        for i in range(len(self.images)):
            yield Frame(i, float(self.timestamps[i]), self.images[i], intr, self.T_world_from_cam[i].copy())


class SynthWindow(NamedTuple):
    """A training window: ``images`` ``(N, S, S, 3)`` uint8, ``K`` ``(3, 3)``, ``T_world_from_cam`` ``(N, 4, 4)``,
    ``depth`` ``(N, S, S)`` float32 z-depth when asked for."""

    images: np.ndarray
    K: np.ndarray
    T_world_from_cam: np.ndarray
    depth: np.ndarray | None = None


def _draw_fov(rng: np.random.Generator, fov_deg_range: tuple[float, float], fov_deg: float | None) -> float:
    return float(fov_deg) if fov_deg is not None else float(rng.uniform(*fov_deg_range))


def _build(rng: np.random.Generator, kind: SceneKind, fov_deg: float, aspect: float, n: int,
           phases: np.ndarray | None, dt: float) -> tuple[Scene, np.ndarray]:
    """Scene and poses ``(n, 4, 4)``; ``phases`` picks orbit positions (default: evenly along the orbit)."""
    if kind is SceneKind.OBJECT:
        narrow_fov = math.degrees(2 * math.atan(math.tan(math.radians(fov_deg) / 2) * min(1.0, aspect)))
        scene, radii = _object_scene(rng, narrow_fov)
        orbit = _random_orbit(rng, scene.target, radii)
        s = np.linspace(0.0, 1.0, n) if phases is None else phases
        return scene, orbit.poses(s)
    T = _walk(rng, n, dt)
    return _room_around_path(rng, T[:, :3, 3]), T


def generate_sequence(cfg: SynthConfig) -> SynthSequence:
    """Render the sequence described by ``cfg``; identical bytes for identical configs."""
    rng = np.random.default_rng(cfg.seed)
    fov = _draw_fov(rng, cfg.fov_deg_range, cfg.fov_deg)
    K = _intrinsics(cfg.width, cfg.height, fov)
    scene, T = _build(rng, cfg.scene, fov, cfg.height / cfg.width, cfg.frames, None, 1.0 / cfg.fps)
    images, depth = _render(scene, K, T, cfg.width, cfg.height, with_depth=cfg.depth)
    timestamps = np.arange(cfg.frames, dtype=np.float64) / cfg.fps
    log.info("rendered %d %s frames at %dx%d (fov %.1f°)", cfg.frames, cfg.scene.value, cfg.width, cfg.height, fov)
    return SynthSequence(images, K, T, timestamps, depth, scene, cfg)


def sample_window(rng: np.random.Generator | int, kind: SceneKind | str, n_frames: int = 8, size: int = 128,
                  fov_deg_range: tuple[float, float] = (35.0, 65.0), stride_range: tuple[int, int] = (1, 6),
                  fps: float = 30.0, clip_frames: int | None = None, shuffle: bool = False,
                  static: bool = False, depth: bool = False) -> SynthWindow:
    """One random window of ``n_frames`` square ``size``² views of a fresh random scene.

    ``OBJECT``: views at random phases of a noisy orbit (unordered, wide baselines, as CO3D training draws).
    ``TRAJECTORY``: frames of a hand-held walk sub-sampled by a stride drawn from ``stride_range`` (frames at
    ``fps``); with ``clip_frames`` > ``n_frames`` the window's frames are drawn without replacement from a clip
    that long, so the spacing between them varies too. ``shuffle`` puts the frames in random order (so the
    first frame, the reference, is a random one). ``static``: ``n_frames`` copies of one view (no motion).
    ``depth`` also returns the z-depth of every view.
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    kind = SceneKind(kind)
    if n_frames < 1 or size < 8:
        raise ValueError(f"n_frames must be >= 1 and size >= 8, got {n_frames}, {size}")
    clip = n_frames if clip_frames is None else int(clip_frames)
    if clip < n_frames:
        raise ValueError(f"clip_frames ({clip}) must be >= n_frames ({n_frames})")
    fov = _draw_fov(rng, fov_deg_range, None)
    K = _intrinsics(size, size, fov)
    stride = int(rng.integers(stride_range[0], stride_range[1] + 1))
    phases = rng.random(clip) if kind is SceneKind.OBJECT else None
    scene, T = _build(rng, kind, fov, 1.0, clip, phases, stride / fps)
    if clip > n_frames:
        pick = np.sort(rng.choice(clip, size=n_frames, replace=False))
        T = T[pick]
    if static:
        T = np.repeat(T[int(rng.integers(len(T)))][None], n_frames, axis=0)
    if shuffle:
        T = T[rng.permutation(n_frames)]
    if static:  # render the view once
        image, z = _render(scene, K, T[0], size, size, with_depth=depth)
        images = np.repeat(image[None], n_frames, axis=0)
        z = None if z is None else np.repeat(z[None], n_frames, axis=0)
    else:
        images, z = _render(scene, K, T, size, size, with_depth=depth)
    return SynthWindow(images, K, T, z)


_FRAME_PNG = re.compile(r"^[0-9]{6}\.png$")


def write_tum_layout(seq: SynthSequence, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write ``seq`` as a TUM RGB-D style folder and return it.

    ``rgb/NNNNNN.png`` + ``rgb.txt``; ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera to
    world, :func:`vo.trajio.write_tum`); ``intrinsics.yaml`` (fx fy cx cy width height distortion); with
    depth, ``depth/NNNNNN.png`` (uint16, metres × 5000, 0 = beyond 13.1 m) + ``depth.txt``. A non-empty
    folder is refused (:class:`OutputError`) unless ``overwrite``: then the layout's own files are replaced
    and frames of an earlier, longer sequence removed; other files are left alone.
    """
    import cv2
    import yaml

    from vo.trajio import write_tum

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputError(f"{out}: folder is not empty (overwrite=True or --overwrite replaces its contents)")
    header = "# {kind} images\n# file: synthetic ({scene}, seed {seed})\n# timestamp filename\n"
    meta = dict(scene=seq.config.scene.value, seed=seq.config.seed)
    n = len(seq.timestamps)
    try:
        (out / "rgb").mkdir(parents=True, exist_ok=True)
        if seq.depth is not None:
            (out / "depth").mkdir(exist_ok=True)
        _remove_stale_frames(out, n, seq.depth is not None)
        rgb_lines, depth_lines = [], []
        for i, ts in enumerate(seq.timestamps):
            name = f"{i:06d}.png"
            if not cv2.imwrite(str(out / "rgb" / name), cv2.cvtColor(seq.images[i], cv2.COLOR_RGB2BGR)):
                raise OutputError(f"{out / 'rgb' / name}: cannot write image")
            rgb_lines.append(f"{ts:.6f} rgb/{name}\n")
            if seq.depth is not None:
                scaled = np.round(seq.depth[i].astype(np.float64) * TUM_DEPTH_FACTOR)
                png = np.where((scaled > 0) & (scaled <= 65535), scaled, 0).astype(np.uint16)
                if not cv2.imwrite(str(out / "depth" / name), png):
                    raise OutputError(f"{out / 'depth' / name}: cannot write image")
                depth_lines.append(f"{ts:.6f} depth/{name}\n")
        (out / "rgb.txt").write_text(header.format(kind="color", **meta) + "".join(rgb_lines))
        if seq.depth is not None:
            (out / "depth.txt").write_text(header.format(kind="depth", **meta) + "".join(depth_lines))
        intr = seq.intrinsics
        (out / "intrinsics.yaml").write_text(yaml.safe_dump(
            dict(fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy, width=intr.width, height=intr.height,
                 distortion=[]), sort_keys=False))
    except OSError as e:
        if isinstance(e, OutputError):
            raise
        raise OutputError(f"{e.filename or out}: cannot write ({e.strerror or e})") from e
    write_tum(out / "groundtruth.txt", seq.timestamps, seq.T_world_from_cam)
    return out


def _remove_stale_frames(out: Path, n_frames: int, with_depth: bool) -> None:
    """Frames numbered ≥ ``n_frames`` (and the depth files when no depth is written) of an earlier run."""
    for sub in ("rgb", "depth"):
        folder = out / sub
        if not folder.is_dir():
            continue
        for f in folder.iterdir():
            if _FRAME_PNG.match(f.name) and (int(f.stem) >= n_frames or (sub == "depth" and not with_depth)):
                f.unlink()
    if not with_depth:
        (out / "depth.txt").unlink(missing_ok=True)
