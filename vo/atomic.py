"""Atomic output files: a result is the earlier file or the whole new one, never a torn one.

Every file the project writes goes through :func:`atomic_output`: the writer fills a hidden temporary beside the
target (``.<name>.tmp<pid><suffix>``), which is flushed to disk and renamed onto the target only when the writer
finished without error. A process killed before the rename leaves the target as it was (and, at worst, that
hidden temporary).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from vo.errors import OutputError


@contextmanager
def atomic_output(path: str | Path, *, what: str = "", suffix: str = "") -> Iterator[Path]:
    """Yields the temporary to write instead of ``path``; on success it is fsynced and renamed onto ``path``
    (the folder fsynced too), on any error removed. An ``OSError`` becomes an :class:`OutputError` naming
    ``path`` (``what`` says what it is, e.g. "checkpoint"). ``suffix`` ends the temporary's name, for writers
    that append their own (``np.savez`` adds ``.npz``)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        if not tmp.is_file():
            raise OSError(f"the writer left no file at {tmp}")
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with suppress(OSError):  # (no temporary where the folder cannot be made)
            tmp.unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise OutputError(f"{path}: cannot write{' ' + what if what else ''} ({e.strerror or e})") from None
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: str | Path, text: str, *, what: str = "") -> Path:
    """``text`` written to ``path`` atomically."""
    with atomic_output(path, what=what) as tmp:
        tmp.write_text(text)
    return Path(path)


def _fsync_dir(folder: Path) -> None:
    # Makes the rename durable; not every platform or filesystem lets a folder be opened.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
