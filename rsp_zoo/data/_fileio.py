"""Files in and out: the atomic writer (weights, manifests, masks, summaries, checkpoints) and image reading.

A file written with :func:`atomic_write` appears complete under its final name or not at all:
the bytes go to a temporary file in the same folder, are fsynced, and the file is renamed over
the target (``os.replace`` is atomic within a file system); the folder is fsynced as well so the
rename survives a power cut. On any error, interruption included, the temporary file is removed
and an existing file under the final name is left untouched.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from rsp_zoo.errors import ImageTooLargeError

if TYPE_CHECKING:  # NumPy and PIL are imported by the image functions: the writer serves torch-free commands
    import numpy as np
    import PIL.Image

Writer = Callable[[IO[bytes]], Any]
# Image files the zoo reads (``embed`` inputs, benchmark frames).
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff", ".gif"})
# PIL modes of 16-bit greyscale (a 16-bit PNG opens as I;16 or, in older Pillow, as 32-bit I).
SIXTEEN_BIT_MODES = frozenset({"I;16", "I;16L", "I;16B", "I;16N", "I"})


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


def pil_to_rgb(image: PIL.Image.Image) -> PIL.Image.Image:
    """An 8-bit RGB copy of a PIL image; 16-bit greyscale is scaled to 0-255, not clipped.

    ``Image.convert("RGB")`` clips 16-bit values (modes ``I;16*``, and ``I`` as 16-bit PNGs may
    open) at 255, which saturates almost every pixel; they are rescaled here (65535 -> 255).

    Raises:
        ValueError: for a 32-bit ``I`` image with values outside 0-65535, or a float (``F``) image,
            whose range is unknown.
    """
    import numpy as np
    from PIL import Image

    if image.mode == "RGB":
        return image
    if image.mode in SIXTEEN_BIT_MODES:
        values = np.asarray(image).astype(np.int64)
        if values.size and (values.min() < 0 or values.max() > 65535):
            raise ValueError(
                f"a mode {image.mode!r} image with values in [{values.min()}, {values.max()}] is not 16-bit: "
                "scale it to 0-255 yourself and pass an RGB image"
            )
        grey = ((values + 128) // 257).astype(np.uint8)  # round(v * 255 / 65535)
        return Image.fromarray(np.repeat(grey[..., None], 3, axis=-1))
    if image.mode == "F":
        raise ValueError("a float (mode 'F') image has no known range: scale it to 0-255 and pass an RGB image")
    return image.convert("RGB")


def open_image(path: str | os.PathLike[str]) -> PIL.Image.Image:
    """``PIL.Image.open``, with Pillow's refusal of a decompression bomb as one error naming the file.

    A PNG of 50 KB can claim 20000x20000 pixels (1.2 GB as RGB); Pillow refuses more than twice
    ``PIL.Image.MAX_IMAGE_PIXELS`` (warning above it). Its other errors pass through.

    Raises:
        ImageTooLargeError: the image has more pixels than Pillow decodes.
    """
    import math

    from PIL import Image

    try:
        return Image.open(path)
    except Image.DecompressionBombError as err:
        side = math.isqrt(2 * Image.MAX_IMAGE_PIXELS) // 1000 * 1000
        raise ImageTooLargeError(
            f"image {str(path)!r} is refused: {err} If it is a genuine image, downscale it (e.g. to {side}x{side})"
        ) from err


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """An image file as an (H, W, 3) uint8 RGB array (see :func:`pil_to_rgb`); ValueError naming a bad file."""
    import numpy as np
    from PIL import UnidentifiedImageError

    try:
        with open_image(path) as image:
            return np.asarray(pil_to_rgb(image))
    except ImageTooLargeError:
        raise  # names the file already
    except (UnidentifiedImageError, OSError) as err:
        raise ValueError(f"cannot read image {str(path)!r}: {err}; replace or re-extract this file") from err
    except ValueError as err:
        raise ValueError(f"image {str(path)!r}: {err}") from err


# (real path, size, mtime_ns, inode) -> sha256, so one process hashes a file once.
_SHA256_MEMO: dict[tuple[str, int, int, int], str] = {}


def sha256_file(path: str | os.PathLike[str], *, use_memo: bool = True) -> str:
    """Hex sha256 of a file; remembered per (path, size, mtime) within the process unless ``use_memo=False``."""
    stat = os.stat(path)
    key = (os.path.realpath(path), stat.st_size, stat.st_mtime_ns, stat.st_ino)
    if use_memo and key in _SHA256_MEMO:
        return _SHA256_MEMO[key]
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
    _SHA256_MEMO[key] = digest.hexdigest()
    return _SHA256_MEMO[key]


@contextmanager
def locked(lock_file: str | os.PathLike[str]) -> Iterator[None]:
    """Hold an inter-process lock on ``lock_file`` (created if missing, left in place) for the block."""
    from filelock import FileLock

    from rsp_zoo.errors import CachePathError

    Path(lock_file).parent.mkdir(parents=True, exist_ok=True)
    if os.path.islink(lock_file):  # the lock is opened with O_TRUNC: through a link it would empty another file
        raise CachePathError(f"the lock file {lock_file} is a symlink (to {os.readlink(lock_file)}): remove the link")
    with FileLock(str(lock_file)):
        yield
