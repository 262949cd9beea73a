"""Intrinsics for an image folder or video that comes without an intrinsics file: a field of view the user
gives (``--fov``), else the focal length in the first image's EXIF data, else a one-line error.

The EXIF focal length in pixels is, in this order: ``FocalLengthIn35mmFilm`` × max(W, H) / 36 mm (the long
side of the 36 × 24 mm frame), or ``FocalLength`` × ``FocalPlaneXResolution`` (pixels per unit of
``FocalPlaneResolutionUnit``). Either way fx = fy, the principal point is the image centre and there is no
distortion: a guess good enough to start from, which is why it is logged as a warning.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

from vo.errors import ConfigError, InputError
from vo.frames import CameraIntrinsics
from vo.readers.base import OpenOptions, check_intrinsics

log = logging.getLogger(__name__)

EXIF_IFD = 0x8769
FOCAL_LENGTH = 0x920A
FOCAL_LENGTH_35MM = 0xA405
FOCAL_PLANE_X_RESOLUTION = 0xA20E
FOCAL_PLANE_RESOLUTION_UNIT = 0xA210
UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}  # inch, cm, mm, µm (EXIF's codes)
FILM_LONG_SIDE_MM = 36.0


def centred(f_px: float, size: tuple[int, int]) -> CameraIntrinsics:
    W, H = size
    return CameraIntrinsics(f_px, f_px, (W - 1) / 2.0, (H - 1) / 2.0, int(W), int(H))


def intrinsics_from_fov(fov_deg: float, size: tuple[int, int]) -> CameraIntrinsics:
    """fx = fy = W / (2 tan(fov / 2)) for a horizontal field of view, principal point at the centre."""
    if not (math.isfinite(fov_deg) and 0 < fov_deg < 180):
        raise ConfigError(f"--fov must be a horizontal field of view in degrees in (0, 180), got {fov_deg!r}")
    return centred(0.5 * size[0] / math.tan(math.radians(fov_deg) / 2.0), size)


def exif_focal_px(path: Path, size: tuple[int, int]) -> tuple[float, str] | None:
    """``(focal length in pixels, how it was found)`` from an image's EXIF data, or None."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    try:
        with Image.open(path) as im:
            exif = im.getexif().get_ifd(EXIF_IFD)
    except (OSError, ValueError, SyntaxError):
        return None

    def number(tag: int) -> float | None:
        v = exif.get(tag)
        try:
            v = float(v)
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return v if math.isfinite(v) and v > 0 else None

    f35 = number(FOCAL_LENGTH_35MM)
    if f35 is not None:
        return f35 * max(size) / FILM_LONG_SIDE_MM, f"{f35:g} mm (35 mm equivalent)"
    f_mm, res = number(FOCAL_LENGTH), number(FOCAL_PLANE_X_RESOLUTION)
    unit = UNIT_MM.get(int(exif.get(FOCAL_PLANE_RESOLUTION_UNIT, 2) or 2))
    if f_mm is not None and res is not None and unit is not None:
        return f_mm * res / unit, f"{f_mm:g} mm at {res:g} pixels per {unit:g} mm of the focal plane"
    return None


def missing_intrinsics(options: OpenOptions, size: tuple[int, int], first_image: Path | None,
                       where: Path, hint: str) -> tuple[CameraIntrinsics, str | None]:
    """Intrinsics when no file gives them, and the warning to keep when they are a guess: ``options.fov_deg``,
    else EXIF of ``first_image``, else an InputError naming ``where``, ``hint`` (where a file would be found),
    ``--intrinsics`` and ``--fov``."""
    if options.fov_deg is not None:
        return intrinsics_from_fov(options.fov_deg, size), None
    found = exif_focal_px(first_image, size) if first_image is not None else None
    if found is not None:
        f_px, how = found
        K = centred(f_px, size)
        check_intrinsics(K, first_image)
        note = (f"{where}: no intrinsics file; focal length {how} from the EXIF data of {first_image.name} gives "
                f"fx = fy = {f_px:.1f} px, principal point at the centre, no distortion (pass --intrinsics FILE "
                "for a calibration)")
        log.warning(note)
        return K, note
    raise InputError(f"missing intrinsics: {hint}, or pass --intrinsics FILE (fx fy cx cy) or --fov DEG "
                     "(horizontal field of view)", where)
