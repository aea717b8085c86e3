"""The part of ``rsp_zoo`` the trainer uses, declared in one place.

The trainer's modules import ``rsp_zoo`` only through this module (``tests/test_structure.py``
enforces it), so what training depends on is this list: errors, file writes, the video and LeRobot
readers, preprocessing, the encoder factory and its position table, native-bf16 detection, MetaWorld's
scenes (``robot_video/``; mujoco loads only when one is rendered), what export needs to put an
encoder into the zoo, and what ``--init_from`` reads weights with (the zoo's loader and its release
reader). ``rsp_zoo`` itself never imports ``training``.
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
from rsp_zoo.envs.metaworld import CAMERA, CAMERA_TARGET, TASKS, RobotEnv, all_tasks, scripted_policy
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
    load,
    read_release,
    safetensors_bytes,
    sincos_2d,
    validate_entry,
    validate_manifest,
)
from rsp_zoo.runtime import cpu_has_native_bf16

# Where the installed package lies (export records a file inside it by its package-relative path).
PACKAGE_DIR = Path(rsp_zoo.__file__).resolve().parent

__all__ = [
    "CAMERA",
    "CAMERA_TARGET",
    "TASKS",
    "RobotEnv",
    "all_tasks",
    "scripted_policy",
    "DEFAULT_PREPROCESSING",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PACKAGE_DIR",
    "VIDEO_SUFFIXES",
    "VIT_SIZES",
    "CheckpointError",
    "RspZooError",
    "add_user_model",
    "atomic_write",
    "check_new_output",
    "cpu_has_native_bf16",
    "create_encoder",
    "denormalize_to_uint8",
    "encoder_state_dict",
    "golden_stats",
    "is_lerobot_root",
    "load",
    "normalize",
    "probe",
    "read_dataset",
    "read_frames",
    "read_release",
    "safetensors_bytes",
    "sha256_file",
    "sincos_2d",
    "validate_entry",
    "validate_manifest",
]
