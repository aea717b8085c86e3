"""The part of ``rsp_zoo`` the trainer uses, declared in one place.

The trainer's modules import ``rsp_zoo`` only through this module (``tests/test_structure.py``
enforces it), so what training depends on is this list: errors, file writes, the video and LeRobot readers,
preprocessing, the encoder factory and its position table, precision, and what export needs to
put an encoder into the zoo. ``rsp_zoo`` itself never imports ``training``.
"""

from __future__ import annotations

from pathlib import Path

import rsp_zoo
from rsp_zoo.data import (
    VIDEO_SUFFIXES,
    atomic_write,
    check_new_output,
    denormalize_to_uint8,
    is_lerobot_root,
    normalize,
    probe,
    read_dataset,
    read_frames,
    sha256_file,
)
from rsp_zoo.errors import CheckpointError, RspZooError
from rsp_zoo.hub import (
    DEFAULT_PREPROCESSING,
    IMAGENET_MEAN,
    IMAGENET_STD,
    VIT_SIZES,
    add_user_model,
    create_encoder,
    encoder_state_dict,
    golden_stats,
    safetensors_bytes,
    sincos_2d,
    validate_entry,
    validate_manifest,
)
from rsp_zoo.memory import reuse_freed_memory
from rsp_zoo.runtime._precision import TRAINING_PRECISIONS, autocast, training_precision

# Where the installed package lies (export records a file inside it by its package-relative path).
PACKAGE_DIR = Path(rsp_zoo.__file__).resolve().parent

__all__ = [
    "DEFAULT_PREPROCESSING",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PACKAGE_DIR",
    "TRAINING_PRECISIONS",
    "VIDEO_SUFFIXES",
    "VIT_SIZES",
    "CheckpointError",
    "RspZooError",
    "add_user_model",
    "atomic_write",
    "autocast",
    "check_new_output",
    "create_encoder",
    "denormalize_to_uint8",
    "encoder_state_dict",
    "golden_stats",
    "is_lerobot_root",
    "normalize",
    "probe",
    "read_dataset",
    "read_frames",
    "reuse_freed_memory",
    "safetensors_bytes",
    "sha256_file",
    "sincos_2d",
    "training_precision",
    "validate_entry",
    "validate_manifest",
]
