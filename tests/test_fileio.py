"""fileio: atomic_write (a file appears complete under its name or not at all) and image reading."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from rsp_zoo.data._fileio import atomic_write, pil_to_rgb


def test_bytes_text_and_writer_content(tmp_path):
    assert atomic_write(tmp_path / "sub" / "a.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert atomic_write(tmp_path / "b.txt", "héllo").read_text(encoding="utf-8") == "héllo"
    assert atomic_write(tmp_path / "c.bin", lambda handle: handle.write(b"xyz")).read_bytes() == b"xyz"
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["a.bin", "b.txt", "c.bin"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = atomic_write(tmp_path / "f.json", "old")

    def half_then_fail(handle):
        handle.write(b"half of the new")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, half_then_fail)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]


def test_pil_to_rgb_keeps_8bit_modes_and_scales_16bit():
    grey = Image.fromarray(np.array([[0, 128, 255]], np.uint8))
    assert np.asarray(pil_to_rgb(grey)).tolist() == [[[0, 0, 0], [128, 128, 128], [255, 255, 255]]]
    rgba = Image.new("RGBA", (2, 1), (10, 20, 30, 0))
    assert np.asarray(pil_to_rgb(rgba)).tolist() == [[[10, 20, 30], [10, 20, 30]]]
    sixteen = Image.fromarray(np.array([[0, 257, 32896, 65535]], np.uint16))
    assert np.asarray(pil_to_rgb(sixteen))[0, :, 0].tolist() == [0, 1, 128, 255]
    with pytest.raises(ValueError, match="no known range"):
        pil_to_rgb(Image.new("F", (2, 2)))
