"""Engines that cost nothing and are never timed, for the calibration tests: each one's output is eager's
turned by a set angle (its [CLS] cosine to eager fp32), or scrambled (each image and patch given another's
features: the cosine stays high, the neighbours do not), or it cannot run."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from rsp_zoo.runtime import _calibrate as calibrate

SPREAD = 0.01  # how far apart the features are around their shared direction (ViT tokens share one)


def _features(values: torch.Tensor) -> torch.Tensor:
    """Unit vectors in the first 7 of 8 dimensions, close to one shared direction, from ``values`` (..., 6)."""
    base = torch.zeros(*values.shape[:-1], 8, dtype=torch.float64)
    base[..., 0] = 1.0
    base[..., 1:7] = SPREAD * values[..., :6].double()
    return F.normalize(base, dim=-1)


class FakeEngine:
    """An engine whose output is eager's turned by a set angle, or scrambled, or that cannot run."""

    cosines: dict[tuple[str, str], float] = {}
    broken: set[tuple[str, str]] = set()
    scrambled: set[tuple[str, str]] = set()

    def __init__(self, model, backend, precision):
        self.engine = (backend, precision)
        self.checks = [f"{backend} {precision} built"]
        if self.engine in self.broken:
            raise RuntimeError("this runtime cannot run the graph here\nsecond line")

    def __call__(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        flat = images.flatten(1)
        cls = _features(flat[:, :6])
        grid = _features(flat[:, 6:60].reshape(-1, 3, 3, 6))
        if self.engine in self.scrambled:
            cls, grid = cls.roll(1, dims=0), grid.flatten(1, 2).roll(1, dims=1).reshape(grid.shape)
        cos = self.cosines.get(self.engine, 1.0)
        turn = lambda t: torch.cat([cos * t[..., :7], t[..., :1] * 0 + (1 - cos**2) ** 0.5], dim=-1)  # noqa: E731
        return turn(cls), turn(grid).float()


def fake_engines(monkeypatch: pytest.MonkeyPatch, engines, seconds, cosines=None, broken=(), scrambled=()) -> None:
    """Calibrate over ``engines`` (FakeEngines) with ``seconds`` per call instead of a clock."""
    monkeypatch.setattr(calibrate, "candidates", lambda: list(engines))
    monkeypatch.setattr(calibrate, "Engine", FakeEngine)
    monkeypatch.setattr(FakeEngine, "cosines", cosines or {})
    monkeypatch.setattr(FakeEngine, "broken", set(broken))
    monkeypatch.setattr(FakeEngine, "scrambled", set(scrambled))
    monkeypatch.setattr(calibrate, "best_seconds", lambda built, x: {k: seconds[tuple(k.split())] for k in built})
