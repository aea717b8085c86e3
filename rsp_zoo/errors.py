"""Exceptions the zoo raises for problems a user can fix; the CLI prints them as one line."""

from __future__ import annotations


class RspZooError(Exception):
    """Base class: a problem with a clear fix, reported without a traceback by the CLI."""


class WeightsUnavailableError(RspZooError, RuntimeError):
    """The weights are not cached and cannot be fetched (offline, or no hosted copy yet)."""


class ChecksumError(RspZooError, RuntimeError):
    """A weights file does not have the sha256 (or size) the manifest records."""


class CheckpointError(RspZooError, ValueError):
    """A checkpoint file is unsafe, malformed, or does not fit the architecture."""


class DatasetError(RspZooError, ValueError):
    """A benchmark folder does not follow the expected layout, or one of its files cannot be read."""


class ImageTooLargeError(RspZooError, ValueError):
    """An image claims more pixels than Pillow decodes (its guard against decompression bombs)."""


class CachePathError(RspZooError, OSError):
    """A path of the zoo cache is a link that leads out of it: the zoo writes and deletes nothing through it."""


class OutputPathError(RspZooError, ValueError):
    """An output path is refused: a folder, a path under a file, or one inside an input it would overwrite."""


class OutputExistsError(OutputPathError, FileExistsError):
    """An output file (or a file written beside it) exists and replacing it was not asked for (``--overwrite``)."""


class RenderingError(RspZooError, RuntimeError):
    """MuJoCo cannot render off-screen here: no usable OpenGL (the message says what to install)."""
