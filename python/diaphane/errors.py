"""Exception types of diaphane.

Every error a user can cause names what was wrong (the file, the field, the
value).  The classes also derive from the matching builtin so that code which
catches ``ValueError`` or ``OSError`` keeps working.
"""

from __future__ import annotations


class DiaphaneError(Exception):
    """Base class of every error raised on purpose by diaphane."""


class DataError(DiaphaneError, ValueError):
    """Input data is unusable: bad header, size mismatch, unsupported dtype, ...

    The message starts with the path of the offending file when there is one.
    """


class DataFileNotFound(DataError, FileNotFoundError):
    """The input file or folder does not exist."""


class SceneError(DiaphaneError, ValueError):
    """A camera, transfer function, render setting or scene file is invalid."""


class ShapeError(DiaphaneError, ValueError):
    """Arrays or boxes have shapes that do not fit together."""


class RenderCancelled(DiaphaneError, KeyboardInterrupt):
    """A render was interrupted (Ctrl-C)."""


class ParallelError(DiaphaneError, RuntimeError):
    """A distributed run failed; the message names the rank and the cause."""


class DataWarning(UserWarning):
    """Something in the input is worth knowing but does not stop reading it.

    Raised for NaN voxels, grid axes that are not aligned with the world axes
    (the rotation is ignored), and ignored sidecar keys.
    """


class GpuUnavailable(DiaphaneError, RuntimeError):
    """No GPU adapter (or device) could be opened; the message says why."""


class MissingDependency(DiaphaneError, ImportError):
    """An optional package is missing; the message names the extra that brings it
    (``pip install 'diaphane[io]'``)."""
