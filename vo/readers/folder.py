"""A folder of images in natural order (frame2 < frame10) with an intrinsics yaml/json.

Intrinsics: the ``intrinsics`` option, else the ``fov_deg`` option, else ``intrinsics.yaml``/``.yml``/``.json``
in the folder or beside it (in its parent), else the first image's EXIF focal length (:mod:`vo.readers.exif`). No timestamps: a frame's timestamp is its index.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vo.errors import InputError
from vo.readers.base import (
    ImageFilesReader,
    OpenOptions,
    SequenceFormat,
    image_size,
    list_images,
    resolve_intrinsics,
)
from vo.readers.exif import missing_intrinsics


def open_reader(folder: Path, options: OpenOptions) -> ImageFilesReader:
    if not folder.is_dir():
        raise InputError("not a folder", folder)
    images = list_images(folder)
    if not images:
        raise InputError("folder has no images", folder)
    size = image_size(images[0])
    resolved = None if options.fov_deg is not None else resolve_intrinsics(options, size, folder, folder.parent)
    note = None
    if resolved is not None:
        intrinsics = resolved[0]
    else:
        intrinsics, note = missing_intrinsics(
            options, size, images[0], folder,
            "put intrinsics.yaml/.json (fx fy cx cy) in or beside the folder (the images have no EXIF focal length)")
    reader = ImageFilesReader(
        name=folder.resolve().name,
        fmt=SequenceFormat.FOLDER,
        source=folder,
        intrinsics=intrinsics,
        timestamps=np.arange(len(images), dtype=np.float64),
        ground_truth={},
        options=options,
        image_paths=images,
    )
    if note:
        reader.warnings.append(note)
    return reader
