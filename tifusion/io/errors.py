"""The errors and warnings of :mod:`tifusion.io`.

Every error is a :class:`SequenceError` that names the file (``.path``) and, for a fault in one
frame, the frame index (``.index``); its message reads ``<path>: frame <index>: <fault>``.
Faults that ``on_bad_frame="skip"`` may skip (an unreadable, corrupt or wrongly sized frame) are
reported as :class:`SequenceWarning` instead, together with a ``logging`` record.
"""

from __future__ import annotations

__all__ = [
    "SequenceError",
    "MissingIntrinsicsError",
    "BadIntrinsicsError",
    "ImageReadError",
    "DepthFormatError",
    "SizeMismatchError",
    "MissingFramesError",
    "BadJSONError",
    "LayoutError",
    "NoFramesError",
    "SequenceWarning",
]


class SequenceError(Exception):
    """A sequence on disk cannot be read as asked.

    Attributes:
        path: the file or folder at fault, as a string (None only for in-memory data).
        index: the frame index the fault belongs to, or None for a fault of the whole sequence.
        reason: the fault alone, without the path and index prefix.
    """

    def __init__(self, path, reason: str, *, index: int | None = None):
        self.path = None if path is None else str(path)
        self.index = index
        self.reason = reason
        where = "<memory>" if self.path is None else self.path
        frame = "" if index is None else f"frame {index}: "
        super().__init__(f"{where}: {frame}{reason}")

    def __reduce__(self):
        # Keeps the keyword-only index through pickling (a process pool forwarding errors).
        return (_rebuild, (type(self), self.path, self.reason, self.index, self.__dict__))


def _rebuild(cls, path, reason, index, state):
    err = cls.__new__(cls)
    SequenceError.__init__(err, path, reason, index=index)
    err.__dict__.update(state)
    return err


class MissingIntrinsicsError(SequenceError):
    """No camera intrinsics: the layout's intrinsics file is absent and none were given."""


class BadIntrinsicsError(SequenceError):
    """An intrinsics file or value is missing a key or holds an invalid value (names the key)."""


class ImageReadError(SequenceError):
    """An image file cannot be read: missing, not a PNG, truncated or corrupt."""


class DepthFormatError(SequenceError):
    """A depth image is not a single-channel 16-bit image (8-bit, colour, float), or a depth
    array holds NaN, infinite or negative values."""


class SizeMismatchError(SequenceError):
    """Image sizes disagree: depth vs intrinsics, colour vs depth or mask vs depth."""


class MissingFramesError(SequenceError):
    """The frame numbers have gaps (or listed frame files are absent).

    Attributes:
        missing: the missing frame indices, ascending.
    """

    def __init__(self, path, reason: str, *, missing, index: int | None = None):
        self.missing = [int(i) for i in missing]
        super().__init__(path, reason, index=index)


class BadJSONError(SequenceError):
    """A JSON file (keypoints, intrinsics) is not valid JSON or not the expected structure.

    Attributes:
        line, column: 1-based position of a syntax error, or None for a structural fault.
    """

    def __init__(self, path, reason: str, *, line: int | None = None, column: int | None = None,
                 index: int | None = None):
        self.line = line
        self.column = column
        super().__init__(path, reason, index=index)


class LayoutError(SequenceError):
    """A folder is not a sequence in any known layout, or a layout's list file is malformed."""


class NoFramesError(SequenceError):
    """A sequence (or the selected range of it) has no frames."""


class SequenceWarning(UserWarning):
    """A frame was skipped, or one of its optional images (colour, mask, keypoints) is absent."""
