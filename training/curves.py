"""Training curves from a run's ``log.jsonl`` as one PNG: the prediction errors, and the KL against its floor.

    python -m training.curves OUTPUT_DIR/log.jsonl --out curves.png [--freebit 0.1]

Each series is a running mean over 2% of its points; the vertical scale fits the steps after the
first 5% (earlier values are clipped at the top). Top panel: the posterior's prediction error
(``loss_post``), the prior sample's (``loss_prior``) and copying the current frame (``loss_copy``), the
last two logged on logging steps; ``mae_loss`` beside them. Bottom panel: ``kl_value`` with the
free-bits floor, below which the KL gets no gradient. A posterior that carries information shows as
loss_post below loss_prior and kl_value above the floor.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from PIL import Image, ImageDraw

SIZE = (900, 620)
MARGIN = 60
COLOURS = {
    "loss_post": (31, 119, 180),
    "loss_prior": (255, 127, 14),
    "loss_copy": (44, 160, 44),
    "mae_loss": (148, 103, 189),
    "kl_value": (214, 39, 40),
}


def read_log(path: str | Path) -> list[dict]:
    """The per-step records of ``log.jsonl`` (event lines skipped)."""
    lines = Path(path).read_text().splitlines()
    return [r for r in map(json.loads, filter(None, lines)) if "step" in r and "loss" in r]


def _smooth(points: list[tuple[int, float]], share: float = 0.02) -> list[tuple[int, float]]:
    """A trailing running mean over ``share`` of the points (per-step losses are noisy)."""
    window = max(1, int(len(points) * share))
    values = [v for _, v in points]
    return [(s, sum(values[max(0, i - window + 1) : i + 1]) / (i + 1 - max(0, i - window + 1)))
            for i, (s, _) in enumerate(points)]  # fmt: skip


def _panel(draw: ImageDraw.ImageDraw, box: tuple[int, int, int, int], records: list[dict], keys: tuple[str, ...],
           floor: float | None) -> None:  # fmt: skip
    left, top, right, bottom = box
    series = {k: _smooth([(r["step"], r[k]) for r in records if k in r]) for k in keys}
    last = max(r["step"] for r in records)
    # The scale leaves out the first 5% of steps (the initial losses would flatten the rest; they are clipped).
    values = [v for points in series.values() for s, v in points if s > 0.05 * last]
    values += [floor] if floor is not None else []
    if not values:
        return
    high = max(values) * 1.05 or 1.0

    def xy(step: float, value: float) -> tuple[float, float]:
        return left + (right - left) * step / max(last, 1), bottom - (bottom - top) * min(value, high) / high

    draw.rectangle(box, outline=(0, 0, 0))
    for frac in (0.0, 0.5, 1.0):
        y = bottom - (bottom - top) * frac
        draw.text((left - MARGIN + 4, y - 6), f"{high * frac:.3g}", fill=(0, 0, 0))
    draw.text((right - 60, bottom + 4), f"step {last}", fill=(0, 0, 0))
    if floor is not None:
        draw.line([xy(0, floor), xy(last, floor)], fill=(120, 120, 120), width=1)
        draw.text((left + 4, xy(0, floor)[1] - 14), f"free-bits floor {floor}", fill=(120, 120, 120))
    for i, (key, points) in enumerate(series.items()):
        if len(points) > 1:
            draw.line([xy(s, v) for s, v in points], fill=COLOURS[key], width=2)
        draw.text((left + 8 + 130 * i, top + 6), key, fill=COLOURS[key])


def save_curves(records: list[dict], out: str | Path, freebit: float = 0.1) -> Path:
    """Draw the two panels of the module docstring into ``out`` (PNG); returns the path."""
    image = Image.new("RGB", SIZE, (255, 255, 255))
    draw = ImageDraw.Draw(image)
    width, height = SIZE
    middle = height // 2
    losses = ("loss_post", "loss_prior", "loss_copy", "mae_loss")
    _panel(draw, (MARGIN, 20, width - 20, middle - 30), records, losses, None)
    _panel(draw, (MARGIN, middle + 10, width - 20, height - 30), records, ("kl_value",), freebit)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    image.save(out)
    return out


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", type=Path, help="a run's log.jsonl")
    p.add_argument("--out", type=Path, required=True, help="the PNG to write")
    p.add_argument("--freebit", type=float, default=0.1, help="the run's --kl_freebit (drawn as a line)")
    args = p.parse_args(argv)
    records = read_log(args.log)
    if not records:
        raise SystemExit(f"{args.log} has no step records: is it a training/pretrain.py log.jsonl?")
    return save_curves(records, args.out, args.freebit)


if __name__ == "__main__":
    print(main())
