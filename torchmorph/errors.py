"""One error hierarchy for torchmorph.

Every error raised on purpose by the library derives from :class:`TorchmorphError`, and
each also derives from the built-in exception a caller would naturally catch
(``ValueError`` for bad values, ``FileNotFoundError`` for missing files), so that
``except ValueError`` keeps working.
"""
from __future__ import annotations

from typing import Any, Optional


class TorchmorphError(Exception):
    """Base class of all torchmorph errors."""


class ShapeError(TorchmorphError, ValueError):
    """A tensor has the wrong shape.

    Attributes:
        expected: a human-readable description of the expected shape, e.g. ``"(B, L, 3)"``.
        actual: the shape that came in.
    """

    def __init__(self, message: str, expected: Any = None, actual: Any = None):
        self.expected = expected
        self.actual = tuple(actual) if actual is not None else None
        if expected is not None or actual is not None:
            message = f"{message} (expected {expected}, got {self.actual})"
        super().__init__(message)


class NonFiniteError(TorchmorphError, ValueError):
    """Input contains NaN or infinite values."""


class MeshError(TorchmorphError, ValueError):
    """A mesh is invalid: empty, faces out of range, or all of it removed."""


class LandmarkError(TorchmorphError, ValueError):
    """Landmarks are invalid: too few, mismatched counts, unknown names, cropped away."""


class MirroredLandmarksError(LandmarkError):
    """Landmarks that a reflection fits onto the reference's (or a model's) far better than any
    rotation: the scan is mirrored, or its landmarks' left and right are exchanged."""


class DegenerateError(TorchmorphError, ValueError):
    """Input is degenerate in a way that makes the problem ill-posed (e.g. coplanar TPS
    control points)."""


class FileFormatError(TorchmorphError, ValueError):
    """A file could not be read or written: unknown extension, corrupt or empty content.

    Attributes:
        path: the offending file.
    """

    def __init__(self, path: Any, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class MissingFileError(TorchmorphError, FileNotFoundError):
    """A file that was asked for does not exist."""

    def __init__(self, path: Any, what: str = "file", message: Optional[str] = None):
        self.path = str(path)
        super().__init__(f"{self.path}: {message if message is not None else what + ' does not exist'}")


class MeshTooLargeError(FileFormatError, MemoryError):
    """A mesh file would need more memory to load than the machine has available.

    Attributes:
        path: the file. needed, available: estimated and available bytes.
    """

    def __init__(self, path: Any, needed: int, available: int, counts: str):
        self.needed, self.available = needed, available
        super().__init__(path, f"too large to load: {counts} need about {needed / 2**30:.1f} GiB, "
                               f"{available / 2**30:.1f} GiB available")


class ModelFileError(FileFormatError):
    """A model file is corrupt, of an unknown version, or contains executable payload."""


class ConfigError(TorchmorphError, ValueError):
    """A configuration file or override is invalid (unknown key, wrong type, missing file)."""


class ConvergenceWarning(UserWarning):
    """An iterative algorithm stopped at its iteration cap before reaching its tolerance."""


class DegenerateWarning(UserWarning):
    """Valid but degenerate input (coincident or collinear points, ...)."""


class UnitsWarning(UserWarning):
    """An option given in absolute units is implausible for the data's size (other units?)."""


class LandmarkWarning(UserWarning):
    """Landmarks that look misplaced, swapped or out of order: valid input, but far likelier an
    annotation error than a face (see :func:`torchmorph.align.landmark_suspects`)."""
