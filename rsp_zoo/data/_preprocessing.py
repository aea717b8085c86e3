"""The preprocessing that matches a loaded model, built from its ``pretrained_cfg``.

:func:`preprocess` reads the model's data config exactly as timm does
(``timm.data.resolve_model_data_config``) and reuses the transforms of
``timm.data.create_transform``: PIL images and NumPy uint8 arrays go through that very pipeline,
so they are bit-for-bit what timm gives. Tensors (on any device) go through the same steps on
tensors, where torchvision's ``Resize`` is ``F.interpolate(..., antialias=True)``: torch's
antialiased filter, written to follow PIL's. It is not PIL bit for bit, and that does not matter
for the embeddings: on real frames the [CLS] embeddings of the two paths differ by about what one
grey level of input noise changes, less than bf16 autocast does (``benchmarks/resize_parity.py``
measures it; ``docs/inference.md`` has the numbers). Upsampling differs more where the image has
detail at the pixel scale. An exact port of PIL's resampler would be a second resize to maintain.

The input range is explicit and never guessed from the values: uint8 is read as 0-255, float as
0-1, and a float outside [0, 1] is an error unless ``input_range`` states its range. 16-bit
greyscale PIL images (``I;16``, ``I``) are scaled to 8 bits (``rsp_zoo.fileio.pil_to_rgb``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import timm.data
import torch
from PIL import Image
from torchvision import transforms

from rsp_zoo.data._fileio import SIXTEEN_BIT_MODES, pil_to_rgb

_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
_UINT8_RANGE = (0.0, 255.0)


class Preprocess:
    """Callable images -> normalised float batch (B, 3, H, W); see :func:`preprocess`."""

    def __init__(
        self, data_config: dict[str, Any], patch_size: int, input_range: tuple[float, float] | None, resize: bool
    ) -> None:
        self.data_config = data_config
        self.patch_size = patch_size
        self.input_range = _check_range(input_range)
        self.resize = resize
        self.timm_transform = timm.data.create_transform(**data_config, is_training=False)
        steps = getattr(self.timm_transform, "transforms", [self.timm_transform])
        norms = [t for t in steps if isinstance(t, transforms.Normalize)]
        if len(norms) != 1:
            raise ValueError(f"unexpected timm eval transform {self.timm_transform}: expected one Normalize")
        self.normalize = norms[0]
        # The spatial steps (resize, crop) without tensor conversion and normalisation.
        self.spatial = [t for t in steps if not isinstance(t, (transforms.ToTensor, transforms.Normalize))]

    def __repr__(self) -> str:
        spatial = self.spatial if self.resize else "no resize"
        return f"Preprocess({spatial}, {self.normalize}, input_range={self.input_range})"

    def __call__(self, images: Any) -> torch.Tensor:
        """Convert images to a normalised float32 batch (B, 3, H, W).

        Args:
            images: a PIL image; an HxWx3 or TxHxWx3 array; a (3, H, W), (B, 3, H, W), (H, W, 3) or
                (T, H, W, 3) tensor; or a list/tuple of these (concatenated in order).
        """
        if isinstance(images, (list, tuple)):
            if not images:
                raise ValueError("got an empty list of images")
            parts = [self(item) for item in images]
            sizes = {tuple(p.shape[-2:]) for p in parts}
            if len(sizes) > 1:
                raise ValueError(f"images of different sizes {sorted(sizes)} cannot form one batch; use resize=True")
            devices = {p.device for p in parts}
            if len(devices) > 1:
                raise ValueError(f"images on different devices {sorted(map(str, devices))} cannot form one batch")
            return torch.cat(parts)
        if isinstance(images, Image.Image):
            return self._pil(images)
        if isinstance(images, np.ndarray):
            return self._array(images)
        if isinstance(images, torch.Tensor):
            return self._tensor(images)
        raise ValueError(
            f"cannot preprocess a {type(images).__name__}: expected a PIL image, a NumPy array, a tensor or a list"
        )

    # -- PIL and NumPy: timm's own pipeline -------------------------------------------------------

    def _pil(self, image: Image.Image) -> torch.Tensor:
        if image.mode in SIXTEEN_BIT_MODES or image.mode == "F":
            image = pil_to_rgb(image)  # convert("RGB") would clip 16-bit values at 255
        if image.mode != "RGB":
            raise ValueError(f"expected an RGB image, got PIL mode {image.mode!r}: use image.convert('RGB')")
        self._check_size(image.height, image.width)
        if self.input_range not in (None, _UINT8_RANGE):
            raise ValueError(f"a PIL image is 0-255; input_range={self.input_range} does not apply")
        if self.resize:
            return self.timm_transform(image).unsqueeze(0)
        return self.normalize(transforms.functional.to_tensor(image)).unsqueeze(0)

    def _array(self, array: np.ndarray) -> torch.Tensor:
        if array.ndim not in (3, 4) or array.shape[-1] != 3:
            raise ValueError(
                f"expected an HxWx3 or TxHxWx3 RGB array, got shape {array.shape} "
                f"({array.shape[-1] if array.ndim else 0} channels in the last axis)"
            )
        if array.ndim == 4 and array.shape[0] == 0:
            raise ValueError(f"got an empty batch of images (array shape {array.shape})")
        if array.dtype == np.uint8 and self.input_range in (None, _UINT8_RANGE):
            frames = array[None] if array.ndim == 3 else array
            return torch.cat([self._pil(Image.fromarray(np.ascontiguousarray(f))) for f in frames])
        if array.dtype.kind not in "uf":
            raise ValueError(f"unsupported array dtype {array.dtype}: use uint8 (0-255) or float (0-1)")
        return self._tensor(torch.from_numpy(np.ascontiguousarray(array)), channels_last=True)

    # -- tensors: the same steps on tensors, on the tensor's device -------------------------------

    def _tensor(self, tensor: torch.Tensor, channels_last: bool | None = None) -> torch.Tensor:
        if tensor.ndim not in (3, 4):
            raise ValueError(
                f"expected a (3, H, W), (B, 3, H, W), (H, W, 3) or (T, H, W, 3) tensor, got {tuple(tensor.shape)}"
            )
        if tensor.ndim == 4 and tensor.shape[0] == 0:
            raise ValueError(f"got an empty batch of images (tensor shape {tuple(tensor.shape)})")
        batch = tensor if tensor.ndim == 4 else tensor[None]
        if channels_last is None:
            # Channels-first is torch's convention; a trailing 3 with no 3 in front means HxWx3 frames.
            channels_last = batch.shape[1] != 3 and batch.shape[-1] == 3
        if channels_last:
            batch = batch.permute(0, 3, 1, 2)
        if batch.shape[1] != 3:
            shape = tuple(tensor.shape)
            raise ValueError(f"expected 3 (RGB) channels, got {batch.shape[1]} in a tensor of shape {shape}")
        self._check_size(batch.shape[-2], batch.shape[-1])
        low, high = self._value_range(batch)
        unit = (batch.to(torch.float32) - low) / (high - low)
        return self.normalize(self._spatial(unit).contiguous())

    def _spatial(self, batch: torch.Tensor) -> torch.Tensor:
        if not self.resize:
            return batch
        for step in self.spatial:
            batch = step(batch)
        return batch.clamp_(0.0, 1.0)  # bicubic overshoots; PIL clips as well

    def _value_range(self, batch: torch.Tensor) -> tuple[float, float]:
        """The (low, high) range the batch is read in, after checking its dtype and values."""
        if batch.dtype == torch.uint8:
            low, high = self.input_range or _UINT8_RANGE
        elif batch.dtype in _FLOAT_DTYPES:
            low, high = self.input_range or (0.0, 1.0)
        else:
            raise ValueError(f"unsupported tensor dtype {batch.dtype}: use uint8 (0-255) or a float dtype (0-1)")
        if batch.is_floating_point() and not torch.isfinite(batch).all():
            raise ValueError("the images contain NaN or infinite values")
        lo, hi = float(batch.min()), float(batch.max())
        if lo < low or hi > high:
            stated = f"the stated input_range {self.input_range}" if self.input_range else f"[{low:g}, {high:g}]"
            raise ValueError(
                f"image values span [{lo:g}, {hi:g}], outside {stated}; "
                "pass input_range=(low, high) with the range your images use, e.g. (0, 255)"
            )
        return low, high

    def _check_size(self, height: int, width: int) -> None:
        p = self.patch_size
        if height < p or width < p:
            raise ValueError(f"image of {height}x{width} is smaller than one {p}x{p} patch")
        if not self.resize and (height % p or width % p):
            raise ValueError(
                f"image size {height}x{width} is not a multiple of the patch size {p}: "
                f"crop or resize it (e.g. to {height // p * p}x{width // p * p}), or use resize=True"
            )


def _per_channel(values: Sequence[float], like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(values, dtype=like.dtype, device=like.device).view(1, -1, 1, 1)


def normalize(batch: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """Per-channel ``(x - mean) / std`` of a (B, 3, H, W) float batch of [0, 1] values.

    The tensor step the trainer, the label-propagation frames and the ONNX check share;
    :func:`preprocess` is the whole pipeline of a loaded model.
    """
    return (batch - _per_channel(mean, batch)) / _per_channel(std, batch)


def denormalize_to_uint8(batch: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """Inverse of :func:`normalize`, for display or uint8 inputs: (B, 3, H, W) -> (B, H, W, 3) uint8, clamped."""
    x = (batch * _per_channel(std, batch) + _per_channel(mean, batch)).clamp(0, 1)
    return (x * 255).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()


def _check_range(input_range: Sequence[float] | None) -> tuple[float, float] | None:
    if input_range is None:
        return None
    low, high = (float(v) for v in input_range)
    if not high > low:
        raise ValueError(f"input_range must be (low, high) with low < high, got {tuple(input_range)}")
    return low, high


def preprocess(
    model: torch.nn.Module, *, input_range: tuple[float, float] | None = None, resize: bool = True
) -> Preprocess:
    """The preprocessing matching ``model`` (from its ``pretrained_cfg``, as timm resolves it).

    Args:
        model: a model from :func:`rsp_zoo.load` (any timm model with a ``pretrained_cfg`` works).
        input_range: the (low, high) range of the input values when it is not the default
            (uint8: 0-255, float: 0-1), e.g. ``(0, 255)`` for float tensors holding 0-255 values.
        resize: resize the short side to ``input / crop_pct`` and centre-crop to the input size
            (timm's eval transform). False keeps the size (dense tasks at full resolution): the
            image sides must then be multiples of the patch size.

    Returns:
        A callable taking PIL images, HxWx3 / TxHxWx3 arrays, tensors or lists of them and returning
        a normalised float32 (B, 3, H, W) batch (on the input tensor's device, else the CPU).
    """
    data_config = timm.data.resolve_model_data_config(model)
    patch = model.patch_embed.patch_size[0] if hasattr(model, "patch_embed") else 1
    return Preprocess(data_config, patch, input_range, resize)
