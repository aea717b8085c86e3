"""Engines that cost nothing and are never timed, for the calibration tests: each one's [CLS] is eager's
turned by a set angle (its cosine to eager fp32), or it cannot run."""

from __future__ import annotations

import pytest
import torch

from rsp_zoo.runtime import _calibrate as calibrate


class FakeEngine:
    """An engine whose [CLS] is eager's turned by a set angle, or that cannot run."""

    cosines: dict[tuple[str, str], float] = {}
    broken: set[tuple[str, str]] = set()

    def __init__(self, model, backend, precision):
        self.engine = (backend, precision)
        self.checks = [f"{backend} {precision} built"]
        if self.engine in self.broken:
            raise RuntimeError("this runtime cannot run the graph here\nsecond line")

    def __call__(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cos = self.cosines.get(self.engine, 1.0)
        cls = torch.zeros(images.shape[0], 2, dtype=torch.float64)
        cls[:, 0], cls[:, 1] = cos, (1 - cos**2) ** 0.5
        return cls, torch.zeros(images.shape[0], 1, 1, 2)


def fake_engines(monkeypatch: pytest.MonkeyPatch, engines, seconds, cosines=None, broken=()) -> None:
    """Calibrate over ``engines`` (FakeEngines) with ``seconds`` per call instead of a clock."""
    monkeypatch.setattr(calibrate, "candidates", lambda: list(engines))
    monkeypatch.setattr(calibrate, "Engine", FakeEngine)
    monkeypatch.setattr(FakeEngine, "cosines", cosines or {})
    monkeypatch.setattr(FakeEngine, "broken", set(broken))
    monkeypatch.setattr(calibrate, "best_seconds", lambda built, x: {k: seconds[tuple(k.split())] for k in built})
