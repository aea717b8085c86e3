"""training/curves.py: the loss and KL curves of a run, as the model card shows them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from training import curves


def _log(path, steps=50):
    lines = [json.dumps({"event": "start", "step": 0})]
    for step in range(1, steps + 1):
        record = {"step": step, "loss": 2.0 / step, "loss_post": 1.0 / step, "mae_loss": 0.5 + 0.1 / step}
        record["kl_value"] = 0.5
        if step % 10 == 0:
            record |= {"loss_prior": 1.2 / step, "loss_copy": 0.3}
        lines.append(json.dumps(record))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_curves_draw_every_series_and_the_floor(tmp_path):
    out = curves.main([str(_log(tmp_path / "log.jsonl")), "--out", str(tmp_path / "c.png"), "--freebit", "0.1"])
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape == (curves.SIZE[1], curves.SIZE[0], 3)
    for key, colour in curves.COLOURS.items():
        assert (image == colour).all(axis=-1).sum() > 50, f"{key} is not drawn"


def test_the_running_mean_keeps_the_steps():
    points = [(1, 0.0), (2, 10.0), (3, 20.0)]
    assert curves._smooth(points, share=1.0) == [(1, 0.0), (2, 5.0), (3, 10.0)]
    assert curves._smooth(points, share=0.01) == points


def test_a_file_without_steps_is_refused(tmp_path):
    empty = tmp_path / "log.jsonl"
    empty.write_text(json.dumps({"event": "start"}) + "\n")
    with pytest.raises(SystemExit, match="no step records"):
        curves.main([str(empty), "--out", str(tmp_path / "c.png")])
