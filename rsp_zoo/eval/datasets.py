"""Readers for the label-propagation benchmarks' standard layouts: DAVIS 2017, VIP and JHMDB.

Layouts (``root`` is what ``--data`` points to)::

    DAVIS   JPEGImages/480p/<seq>/00000.jpg   Annotations/480p/<seq>/00000.png (indexed)
            ImageSets/2017/val.txt            one sequence name per line
    VIP     Images/<video>/<frame>.jpg        Annotations/Category_ids/<video>/<frame>.png (ids 0..19)
            lists/val_videos.txt              optional; every video under Images/ otherwise
    JHMDB   Rename_Images/<action>/<video>/00001.png
            joint_positions/<action>/<video>/joint_positions.mat   (``pos_img``: 2 x 15 x T, 1-based pixels)
            splits/<action>_test_split<k>.txt  optional ("<video>.avi 2" marks a test video)

Every problem a user can fix (a missing folder, a frame without its annotation, an unreadable or
non-indexed image) raises :class:`DatasetError` naming the file and the fix.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from rsp_zoo.data._fileio import IMAGE_SUFFIXES, atomic_write, open_image, read_image
from rsp_zoo.errors import DatasetError

JHMDB_NUM_JOINTS = 15


@dataclass
class VideoSequence:
    """One video of a benchmark.

    Attributes:
        name: the benchmark's name for it (``bike-packing``; ``<action>/<video>`` for JHMDB).
        frames: frame image paths in temporal order.
        annotations: one label-map path per frame (DAVIS, VIP); empty for JHMDB.
        keypoints: (T, J, 2) joint (x, y) positions in 0-based pixels (JHMDB), else None.
    """

    name: str
    frames: list[Path]
    annotations: list[Path] = field(default_factory=list)
    keypoints: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def read_frames(self) -> list[np.ndarray]:
        """Every frame as (H, W, 3) uint8 RGB; DatasetError naming a file that cannot be decoded."""
        try:
            return [read_image(path) for path in self.frames]
        except ValueError as err:  # read_image's message names the file and says to replace it
            raise DatasetError(f"{self.name}: {err}") from err


def davis_palette() -> list[int]:
    """The 256-colour palette of DAVIS annotations (PASCAL VOC's bit-interleaved colour map), flat RGB."""
    palette = []
    for index in range(256):
        rgb = [0, 0, 0]
        value = index
        for shift in range(7, -1, -1):
            for channel in range(3):
                rgb[channel] |= ((value >> channel) & 1) << shift
            value >>= 3
        palette.extend(rgb)
    return palette


def write_indexed_png(path: str | os.PathLike, ids: np.ndarray) -> None:
    """Write a (H, W) id map as a palette ('P' mode) PNG with the DAVIS palette, atomically.

    The file appears complete or not at all, so an interrupted run never leaves a truncated mask.
    """
    path = Path(path)
    arr = np.asarray(ids)
    if arr.ndim != 2 or arr.min(initial=0) < 0 or arr.max(initial=0) > 255:
        raise ValueError(f"an indexed PNG needs a 2-D map of ids 0..255, got shape {arr.shape}")
    image = Image.fromarray(arr.astype(np.uint8), mode="P")
    image.putpalette(davis_palette())
    atomic_write(path, lambda handle: image.save(handle, format="PNG"))


def read_label_map(path: str | os.PathLike) -> np.ndarray:
    """A label map as (H, W) uint8 ids from an indexed ('P') or single-channel ('L') PNG.

    Colour (RGB) annotations are refused: their pixel colours are not object ids.
    """
    try:
        with open_image(path) as image:
            if image.mode not in ("P", "L"):
                raise DatasetError(
                    f"annotation {path} is a {image.mode!r} image, not an indexed ('P') or grey ('L') PNG of ids; "
                    "save it as a palette PNG whose pixel values are the object ids"
                )
            return np.asarray(image)
    except (UnidentifiedImageError, OSError) as exc:
        raise DatasetError(f"cannot read annotation {path}: {exc}") from exc


def _require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise DatasetError(f"{what} folder {path} does not exist; check --data points to the dataset root")
    return path


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def _paired(name: str, frame_dir: Path, label_dir: Path) -> VideoSequence:
    """Frames and label maps of one video, paired by file stem; errors name the first unpaired file."""
    frames = _images_in(_require_dir(frame_dir, f"frames of {name!r}"))
    labels = sorted(_require_dir(label_dir, f"annotations of {name!r}").glob("*.png"))
    if not frames:
        raise DatasetError(f"{frame_dir} holds no frame images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    by_stem = {p.stem: p for p in labels}
    missing = [f for f in frames if f.stem not in by_stem]
    if missing or len(labels) != len(frames):
        detail = f"no annotation for frame {missing[0]}" if missing else "annotations without a frame"
        raise DatasetError(
            f"sequence {name!r}: {len(frames)} frames in {frame_dir} but {len(labels)} annotations in {label_dir} "
            f"({detail}); every frame needs a same-named .png annotation"
        )
    return VideoSequence(name, frames, [by_stem[f.stem] for f in frames])


def _select(available: list[str], wanted: list[str] | None, source: str) -> list[str]:
    if wanted is None:
        return available
    unknown = [s for s in wanted if s not in available]
    if unknown:
        raise DatasetError(f"unknown sequence(s) {unknown} (not in {source}); available: {available[:10]}...")
    return list(wanted)


def _read_list(path: Path) -> list[str]:
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def load_davis(
    root: str | os.PathLike,
    *,
    split: str = "val",
    resolution: str = "480p",
    sequences: list[str] | None = None,
) -> list[VideoSequence]:
    """The sequences of a DAVIS 2017 split, each with all its frames and annotations.

    Args:
        root: the DAVIS folder (holding ``JPEGImages``, ``Annotations``, ``ImageSets``).
        split: the list ``ImageSets/2017/<split>.txt`` to read.
        resolution: the sub-folder of ``JPEGImages`` and ``Annotations`` (``480p`` or ``Full-Resolution``).
        sequences: a subset of the split's names, in the given order (default: all).
    """
    root = Path(root)
    _require_dir(root, "DAVIS root")
    list_file = root / "ImageSets" / "2017" / f"{split}.txt"
    if not list_file.is_file():
        raise DatasetError(
            f"split list {list_file} does not exist; is {root} a DAVIS 2017 folder and {split!r} a split?"
        )
    names = _select(_read_list(list_file), sequences, str(list_file))
    frames_root = _require_dir(root / "JPEGImages" / resolution, "DAVIS frames")
    labels_root = _require_dir(root / "Annotations" / resolution, "DAVIS annotations")
    return [_paired(n, frames_root / n, labels_root / n) for n in names]


def load_vip(root: str | os.PathLike, *, split: str = "val", sequences: list[str] | None = None) -> list[VideoSequence]:
    """The videos of VIP (Video Instance-level Parsing, the ``VIP_Fine`` folder) with their category maps.

    Args:
        root: the folder holding ``Images`` and ``Annotations/Category_ids``.
        split: reads ``lists/<split>_videos.txt`` when present, else takes every video under ``Images``.
        sequences: a subset of the videos (default: all of the split).
    """
    root = Path(root)
    images = _require_dir(root / "Images", "VIP images")
    labels = _require_dir(root / "Annotations" / "Category_ids", "VIP category annotations")
    list_file = root / "lists" / f"{split}_videos.txt"
    available = _read_list(list_file) if list_file.is_file() else sorted(p.name for p in images.iterdir() if p.is_dir())
    names = _select(available, sequences, str(list_file if list_file.is_file() else images))
    return [_paired(n, images / n, labels / n) for n in names]


def _jhmdb_test_videos(root: Path, split: int) -> set[str] | None:
    split_dir = root / "splits"
    if not split_dir.is_dir():
        return None
    names = set()
    for path in split_dir.glob(f"*_test_split{split}.txt"):
        action = path.name[: -len(f"_test_split{split}.txt")]
        for line in _read_list(path):
            video, _, flag = line.partition(" ")
            if flag.strip() == "2":
                names.add(f"{action}/{Path(video).stem}")
    return names


def read_jhmdb_joints(path: str | os.PathLike) -> np.ndarray:
    """JHMDB ``joint_positions.mat`` -> (T, 15, 2) 0-based pixel (x, y) (the file's ``pos_img`` minus 1)."""
    try:
        from scipy.io import loadmat
    except ImportError as exc:  # scipy is an optional dependency of the zoo
        raise DatasetError("reading JHMDB joint_positions.mat needs scipy: pip install scipy") from exc
    try:
        pos = np.asarray(loadmat(path)["pos_img"], dtype=np.float64)
    except (OSError, ValueError, KeyError) as exc:
        raise DatasetError(f"cannot read the joints 'pos_img' from {path}: {exc}") from exc
    if pos.ndim != 3 or pos.shape[0] != 2 or pos.shape[1] != JHMDB_NUM_JOINTS:
        raise DatasetError(f"{path}: pos_img must be 2 x {JHMDB_NUM_JOINTS} x T, got {pos.shape}")
    # MATLAB's 1-based pixel coordinates -> 0-based, the convention of the whole package.
    return pos.transpose(2, 1, 0) - 1.0


def load_jhmdb(root: str | os.PathLike, *, split: int = 1, sequences: list[str] | None = None) -> list[VideoSequence]:
    """JHMDB videos with their 15 joints per frame.

    Args:
        root: the folder holding ``Rename_Images`` and ``joint_positions`` (and optionally ``splits``).
        split: which official split's test videos to take when ``splits/`` exists (1, 2 or 3).
        sequences: ``<action>/<video>`` names (default: the split's test videos, or all).
    """
    root = Path(root)
    frames_root = _require_dir(root / "Rename_Images", "JHMDB frames")
    joints_root = _require_dir(root / "joint_positions", "JHMDB joint positions")
    available = sorted(
        f"{a.name}/{v.name}" for a in frames_root.iterdir() if a.is_dir() for v in a.iterdir() if v.is_dir()
    )
    test_videos = _jhmdb_test_videos(root, split)
    if test_videos is not None:
        available = [n for n in available if n in test_videos]
    result = []
    for name in _select(available, sequences, str(frames_root)):
        frames = _images_in(frames_root / name)
        mat = joints_root / name / "joint_positions.mat"
        if not mat.is_file():
            raise DatasetError(f"JHMDB video {name!r} has no joints file {mat}")
        joints = read_jhmdb_joints(mat)
        if len(joints) != len(frames):
            raise DatasetError(
                f"JHMDB video {name!r}: {len(frames)} frames in {frames_root / name} but {len(joints)} joint frames "
                f"in {mat}"
            )
        result.append(VideoSequence(name, frames, keypoints=joints))
    return result
