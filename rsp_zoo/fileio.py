"""Files in and out: the atomic writer (weights, manifests, masks, summaries, checkpoints) and image reading.

A file written with :func:`atomic_write` appears complete under its final name or not at all:
the bytes go to a temporary file in the same folder, are fsynced, and the file is renamed over
the target (``os.replace`` is atomic within a file system); the folder is fsynced as well so the
rename survives a power cut. On any error, interruption included, the temporary file is removed
and an existing file under the final name is left untouched.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

Writer = Callable[[IO[bytes]], Any]
# Image files the zoo reads (``embed`` inputs, benchmark frames).
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff", ".gif"})


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some platforms (Windows) cannot open a folder; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:  # file systems without directory fsync
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], content: bytes | str | Writer) -> Path:
    """Write ``path`` atomically (see the module docstring); its folder is created if needed.

    Args:
        path: the final file name.
        content: the bytes (a ``str`` is written as UTF-8), or a callable that writes to the open
            binary handle (e.g. ``lambda f: torch.save(state, f)``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A dot name ending in .partial: never mistaken for a finished file by a glob or a reader.
    handle = tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", suffix=".partial", delete=False)
    try:
        with handle:
            if callable(content):
                content(handle)
            else:
                handle.write(content.encode() if isinstance(content, str) else content)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(handle.name, 0o666 & ~_umask())  # NamedTemporaryFile is owner-only; give the usual mode
        os.replace(handle.name, path)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """An image file as an (H, W, 3) uint8 RGB array; ValueError naming the file if it cannot be decoded."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"))
    except (UnidentifiedImageError, OSError) as err:
        raise ValueError(f"cannot read image {str(path)!r}: {err}; replace or re-extract this file") from err
