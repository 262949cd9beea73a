"""The project's one hierarchy of user-facing errors.

The ``vo`` command prints any :class:`VOError` as one line and exits with a non-zero code; everything else is
a bug and keeps its traceback. Errors about bad input name the file (or argument) and the reason.
"""

from __future__ import annotations

import re
from pathlib import Path

# ``np.float64(0.5)`` → ``0.5``: numpy ≥ 2 reprs of scalars that end up in messages through containers or !r.
_NUMPY_SCALAR_REPR = re.compile(r"np\.(?:float|int|uint|bool|complex|str)\w*\(([^()]*)\)")


class VOError(Exception):
    """Base of every error the command line reports as one line."""

    exit_code = 2

    def __str__(self) -> str:
        # One line whatever the input held (a file name or key with a newline in it).
        text = super().__str__().replace("\r", "\\r").replace("\n", "\\n")
        return _NUMPY_SCALAR_REPR.sub(r"\1", text)


class InputError(VOError, ValueError):
    """Bad input data: a file that is missing, malformed or inconsistent.

    Also a ``ValueError``, so library callers can catch either.
    """

    def __init__(self, reason: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}" if self.path is not None else reason)


class DegenerateGeometryError(VOError, ValueError):
    """A geometric problem without a unique solution (parallel optical axes, coincident cameras, ...)."""


class ConfigError(VOError, ValueError):
    """An option or configuration value that cannot be honoured."""


class CheckpointError(VOError):
    """A checkpoint that is missing, corrupt, or incompatible with this version or config."""


class SolverError(VOError, RuntimeError):
    """The pose-graph optimiser failed; raised, never swallowed."""


class OutputError(VOError, OSError):
    """An output path that cannot be written."""


def missing_reason(path: str | Path, what: str = "no such file or folder") -> str:
    """Why ``path`` cannot be opened: a symbolic-link loop, a broken link, or ``what`` when it does not exist."""
    import errno
    import os

    try:
        os.stat(path)
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "symbolic link loop"
        if os.path.islink(path):
            return f"broken symbolic link (to {os.readlink(path)})"
        if e.errno == errno.EACCES:
            return "permission denied"
        if e.errno == errno.ENOTDIR:
            return f"{what} (a parent is not a folder)"
        return what
    return what
