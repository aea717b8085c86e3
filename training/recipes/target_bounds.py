"""How hard "beat copying the current frame" is under each pixel target, before any training.

    python -m training.recipes.target_bounds out/robot_data/train [--every 20]

On frame pairs drawn as the trainer draws them, the error of three predictors of the future frame that
need no model: copying the current frame, the future frame itself through a 4x down- and up-sampling
(an oracle that knows the future but keeps only what a small encoder could: 7 x 7 x 3 numbers per
16-px patch), and predicting zero; under per-patch normalised targets (``norm_pix_loss``) and plain
ImageNet-normalised pixels. If the oracle cannot beat copying, no small model will.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch
import torch.nn.functional as F

from training.data import FramePairDataset, build_index
from training.objectives import norm_pix_target, patch_mse


def low_pass(frames: torch.Tensor, factor: int = 4) -> torch.Tensor:
    small = F.interpolate(frames, scale_factor=1 / factor, mode="area")
    return F.interpolate(small, scale_factor=factor, mode="bilinear")


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path, help="a training video tree")
    p.add_argument("--every", type=int, default=20, help="use every N-th video")
    p.add_argument("--input_size", type=int, default=112)
    p.add_argument("--patch_size", type=int, default=16)
    args = p.parse_args(argv)
    videos = build_index(args.data)["videos"][:: args.every]
    data = FramePairDataset(args.data, videos, input_size=args.input_size, repeated_sampling=4, seed=0)
    errors: dict[str, list[float]] = {}
    for i in range(len(data)):
        x_t, x_tk, _ = data[i]
        for norm in (True, False):
            target = norm_pix_target(x_tk, args.patch_size, norm)
            for name, frames in (("copy current", x_t), ("oracle 4x low-pass future", low_pass(x_tk))):
                pred = norm_pix_target(frames, args.patch_size, norm)
                errors.setdefault(f"{'norm-pix' if norm else 'pixels'}: {name}", []).append(patch_mse(pred, target))
            errors.setdefault(f"{'norm-pix' if norm else 'pixels'}: zero", []).append(patch_mse(0 * target, target))
    table = {k: statistics.fmean(float(v) for v in vs) for k, vs in errors.items()}
    print(f"{len(data) * 4} pairs from {len(videos)} videos, gap 4-48 frames")
    for name, value in table.items():
        print(f"{name:40s} {value:.3f}")
    return table


if __name__ == "__main__":
    main()
