"""Constants shared by the trainer's tests (a uniquely named module: ``conftest`` is ambiguous)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

# A model small enough for a CPU test (the architecture's shapes, shrunk by flags).
TINY_FLAGS = [
    "--model", "rsp_vit_tiny_patch16", "--input_size", "64", "--depth", "2",
    "--decoder_embed_dim", "64", "--decoder_depth", "1", "--decoder_num_heads", "2",
    "--norm_pix_loss", "--device", "cpu", "--precision", "fp32", "--num_workers", "0", "--no_progress",
]  # fmt: skip
