"""ONNX export and inference in ONNX Runtime.

Exports the encoder (graph input: uint8 camera frames, (B, H, W, 3); outputs ``cls`` and
``patch_tokens``), checks it against PyTorch, then runs it in onnxruntime alone, as a robot
controller without PyTorch would.

    python examples/onnx_export.py --out out/encoder.onnx
"""

from __future__ import annotations

import argparse

import numpy as np
import onnxruntime as ort
import torch
from _common import sample_clip
from PIL import Image

import rsp_zoo
from rsp_zoo.data._video import read_frames
from rsp_zoo.runtime._onnx_export import export_onnx


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=rsp_zoo.DEFAULT_MODEL)
    parser.add_argument("--img-size", type=int, default=224, help="input size (a multiple of 16)")
    parser.add_argument("--out", default="out/encoder.onnx")
    args = parser.parse_args()

    model = rsp_zoo.load(args.model)
    size = (args.img_size, args.img_size)
    # The same command as `rsp-zoo export NAME --onnx OUT --preprocess-in-graph`.
    report = export_onnx(model, args.out, img_size=size, preprocess_in_graph=True)
    print(
        f"wrote {report.path}; onnxruntime vs PyTorch max abs diff {report.max_abs_diff:.1e} "
        f"({'ok' if report.ok else 'FAILED'})"
    )

    # Inference with onnxruntime only: frames resized to the export size, fed as uint8 NHWC.
    frames = read_frames(sample_clip("bikes"), [0, 5, 10])
    frames = np.stack([np.asarray(Image.fromarray(f).resize(size[::-1], Image.BILINEAR)) for f in frames])
    session = ort.InferenceSession(str(report.path), providers=["CPUExecutionProvider"])
    cls, patch_tokens = session.run(["cls", "patch_tokens"], {"frames": frames})
    print(f"onnxruntime: frames {frames.shape} uint8 -> cls {cls.shape}, patch_tokens {patch_tokens.shape}")

    # The same frames through PyTorch (normalised without the crop, as the graph does).
    batch = rsp_zoo.preprocess(model, resize=False)(frames)  # (x / 255 - mean) / std, no resize or crop
    with torch.inference_mode():
        reference = rsp_zoo.extract_features(model, batch).cls.numpy()
    print(f"[CLS] max abs diff to PyTorch on these frames: {np.abs(cls - reference).max():.1e}")
    if not report.ok:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
