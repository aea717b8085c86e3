"""What goes into an encoder and what comes out: preprocessing, features, and the input readers.

Internals: ``_preprocessing`` (the model's transform, from ``model.pretrained_cfg``),
``_features`` (``extract_features``: [CLS], patch grid, intermediate layers), ``_fileio``
(atomic writes, locks, hashes, images), ``_video`` (PyAV reading with length checks) and
``_lerobot`` (the LeRobot dataset format, v2.x and v3.0, read inside its root).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rsp_zoo import lazy_exports

if TYPE_CHECKING:
    from rsp_zoo.data._features import Features, extract_features
    from rsp_zoo.data._fileio import IMAGE_SUFFIXES, atomic_write, read_image, sha256_file
    from rsp_zoo.data._lerobot import is_lerobot_root, read_dataset
    from rsp_zoo.data._preprocessing import Preprocess, denormalize_to_uint8, normalize, preprocess
    from rsp_zoo.data._video import (
        VIDEO_SUFFIXES,
        PartialVideoWarning,
        UncheckedLengthWarning,
        VideoInfo,
        iter_frames,
        probe,
        read_frames,
        sample_clips,
    )

_EXPORTS = {
    "Features": "_features",
    "extract_features": "_features",
    "Preprocess": "_preprocessing",
    "preprocess": "_preprocessing",
    "normalize": "_preprocessing",
    "denormalize_to_uint8": "_preprocessing",
    "atomic_write": "_fileio",
    "read_image": "_fileio",
    "sha256_file": "_fileio",
    "IMAGE_SUFFIXES": "_fileio",
    "read_dataset": "_lerobot",
    "is_lerobot_root": "_lerobot",
    "VIDEO_SUFFIXES": "_video",
    "PartialVideoWarning": "_video",
    "UncheckedLengthWarning": "_video",
    "VideoInfo": "_video",
    "iter_frames": "_video",
    "probe": "_video",
    "read_frames": "_video",
    "sample_clips": "_video",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = [
    "Features",
    "IMAGE_SUFFIXES",
    "PartialVideoWarning",
    "Preprocess",
    "UncheckedLengthWarning",
    "VIDEO_SUFFIXES",
    "VideoInfo",
    "atomic_write",
    "denormalize_to_uint8",
    "extract_features",
    "is_lerobot_root",
    "iter_frames",
    "normalize",
    "preprocess",
    "probe",
    "read_dataset",
    "read_frames",
    "read_image",
    "sample_clips",
    "sha256_file",
]
