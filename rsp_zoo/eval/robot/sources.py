"""What the policy sees besides proprioception: a frozen encoder's [CLS], or one of the two controls.

- :class:`CLSFeatures`: uint8 frames -> [CLS] of a frozen model (the pretrained model or its twin),
  embedded by :class:`rsp_zoo.envs.gym.FrameEmbedder`, the same path as the Gymnasium wrappers.
- :class:`ProprioOnly`: no features at all (the floor: how much a task needs vision). It never asks
  for a frame, so rollouts with it render nothing.
- :class:`OracleState`: the simulator's object poses and goal position in place of the image
  features (the ceiling), read from MetaWorld's observation, which the simulator fills each step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import nn

from rsp_zoo.envs.gym import FrameEmbedder
from rsp_zoo.eval.robot.protocol import CONTROLS, ENCODERS  # noqa: F401  (CONTROLS: re-exported)
from rsp_zoo.runtime._calibrate import tensors_sha256
from rsp_zoo.runtime._engine import Engine, fastest_engine

EMBED_BATCH = 250
# MetaWorld's 39-d observation: hand xyz, gripper, object 1 (xyz, quaternion), object 2 (xyz, quaternion),
# the previous step's 18, goal xyz. The oracle gets both objects' poses and the goal.
ORACLE_COLUMNS = np.r_[4:18, 36:39]


class FeatureSource(Protocol):
    """Per-step features for the policy: ``features(frames or None, observations)`` -> (B, D) float32."""

    needs_frames: bool
    tensors_sha256: str  # what a resumed result must have been measured with

    def features(self, frames: np.ndarray | None, obs: np.ndarray) -> torch.Tensor: ...


@dataclass
class CLSFeatures:
    """A frozen encoder's [CLS] of uint8 frames, through the wrappers' :class:`~rsp_zoo.envs.gym.FrameEmbedder`."""

    embedder: FrameEmbedder  # output "cls", history 1: the probe stacks its own window (policy.fuse_window)
    tensors_sha256: str  # of the encoder's weights: a resumed folder must hold results of the same weights
    needs_frames: bool = True
    resize: bool = True  # False: frames come at the input size (protocol render "input") and are only normalised

    @property
    def model(self) -> nn.Module:
        return self.embedder.model

    @property
    def engine(self) -> Engine:
        return self.embedder.engine

    def __call__(self, frames: np.ndarray) -> torch.Tensor:
        """(B, H, W, 3) uint8 frames -> (B, D) float32 [CLS]."""
        return torch.from_numpy(self.embedder.embed(frames))

    def embed_all(self, frames: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 frames of any length -> (N, D) float32 [CLS], ``EMBED_BATCH`` frames a call."""
        return torch.cat([self(frames[i : i + EMBED_BATCH]) for i in range(0, len(frames), EMBED_BATCH)])

    def features(self, frames: np.ndarray | None, obs: np.ndarray) -> torch.Tensor:
        if frames is None:
            raise ValueError("an encoder needs frames: render them")
        return self.embed_all(frames)


class ProprioOnly:
    """No image features: (B, 0). The policy's input is the proprioception alone."""

    needs_frames = False
    tensors_sha256 = "control:proprio-only"

    def features(self, frames: np.ndarray | None, obs: np.ndarray) -> torch.Tensor:
        return torch.zeros(len(obs), 0)


class OracleState:
    """The true object poses and goal position from the simulator, (B, 17), in place of the image features."""

    needs_frames = False
    tensors_sha256 = "control:oracle-state:" + ",".join(map(str, ORACLE_COLUMNS))

    def features(self, frames: np.ndarray | None, obs: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(obs, dtype=np.float32)[:, ORACLE_COLUMNS].copy())


def load_cls_features(
    model: str,
    *,
    baseline: bool = True,
    pretrained: bool = True,
    init_seed: int = 0,
    engine: tuple[str, str] | None = None,
    resize: bool = True,
) -> dict[str, CLSFeatures]:
    """The model (``pretrained``) and its random-init twin (``baseline``), the same architecture with seeded weights.

    ``engine`` is a (backend, precision) pair for :func:`rsp_zoo.runtime.check_engine`; the default
    is :func:`rsp_zoo.runtime.fastest_engine`'s verified, unmeasured path, the same for both encoders
    on every run (the protocol's; a calibrated choice could differ between the two and between runs).
    ``resize=False``: frames arrive at the model's input size (:func:`input_size`) and are only normalised.
    """
    import rsp_zoo

    if not (baseline or pretrained):
        raise ValueError("nothing to measure: keep the model, its random-init twin, or both")
    runners = {}
    for tag in [t for t, wanted in zip(ENCODERS, (pretrained, baseline), strict=True) if wanted]:
        torch.manual_seed(init_seed)  # the random twin is the same network on every run
        encoder = rsp_zoo.load(model, pretrained=tag == "pretrained")
        backend, precision = engine or fastest_engine(next(encoder.parameters()).device)
        embedder = FrameEmbedder(encoder, output="cls", backend=backend, precision=precision)
        if not resize:
            embedder.transform = rsp_zoo.preprocess(encoder, resize=False)
        runners[tag] = CLSFeatures(embedder, tensors_sha256(encoder), resize=resize)
    return runners


def frame_settings(render: str, size: int | None, model: nn.Module) -> tuple[int, float]:
    """(frame side, camera crop) of a protocol's ``render`` mode and ``size`` for ``model`` (RobotEnv's size, crop).

    ``"input"``: the encoder's input side, the field narrowed to the centre crop of its resize size;
    ``"resize"``: ``size`` (None: the resize size) and the whole field.
    """
    if render == "input":
        return input_size(model), input_size(model) / resize_size(model)
    return (size if size is not None else resize_size(model)), 1.0


def input_size(model: nn.Module) -> int:
    """The side of the square the encoder reads (after timm's centre crop)."""
    import timm

    return int(timm.data.resolve_model_data_config(model)["input_size"][-1])


def resize_size(model: nn.Module) -> int:
    """The side timm's eval transform resizes to before its centre crop: floor(input / crop_pct)."""
    import timm

    config = timm.data.resolve_model_data_config(model)
    return math.floor(config["input_size"][-1] / config["crop_pct"])
