"""The accuracy gates an engine must hold against eager fp32 on the job's first batch before it runs a job.

A gate compares what an engine gives with what eager fp32 gives on the same frames:

- ``"exact"``: the lowest [CLS] cosine must be at least 0.9999. Only paths that compute nearly
  the same numbers pass (the fp32 graphs; bf16 weights on ViT-S/16); int8 on ViT-S/16 does not.
- ``"task"``: what downstream work reads, beside a looser cosine floor. Label propagation keeps
  each patch's top-k neighbours under the patch affinity (:mod:`rsp_zoo.eval.labelprop`), so the
  share of those neighbours an engine keeps is checked; a linear probe and retrieval read the
  [CLS] neighbourhoods, so the share of each image's nearest [CLS] neighbours in the batch that
  it keeps is checked too, and a linear read-out sees the [CLS] after its offset is removed, so
  the share of the batch's [CLS] variation the engine keeps (1 - the error's variance over the
  [CLS]'s, per standardised feature, averaged) is the third. The thresholds were validated against J&F and the
  MetaWorld state read-out (docs/inference.md, "int8 admitted by the tasks").

A high cosine does not imply kept neighbours: features that share a large common direction (as
ViT patch tokens do) stay at cosine 0.9999 while a small error reorders who is nearest to whom.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F

# Neighbours per patch as DAVIS label propagation keeps them (labelprop.PRESETS["davis"].topk), and
# per image among the batch's [CLS] (a k-NN probe's neighbourhood).
PATCH_TOPK = 7
CLS_TOPK = 5
# The [CLS] measures need this many images: with 2 the other is always the nearest, with 1 nothing varies.
CLS_MIN_BATCH = 3
# The task measures, by name, in words.
MEASURES = {
    "patch_neighbours": f"patch top-{PATCH_TOPK} neighbours kept",
    "cls_neighbours": f"[CLS] top-{CLS_TOPK} neighbours kept",
    "cls_variation": "[CLS] variation kept",
}


@dataclass(frozen=True)
class Gate:
    """The lowest [CLS] cosine to eager fp32 an engine must reach, and the lowest of each task measure
    (:data:`MEASURES`) where the gate checks it."""

    name: str
    min_cls_cosine: float
    minimums: dict[str, float] = field(default_factory=dict)

    def key(self) -> dict[str, object]:
        """What a cached choice was gated with (part of its cache key)."""
        return asdict(self)

    def describe(self) -> str:
        """What the gate asks of an engine against eager fp32, in words."""
        return ", ".join(
            [f"[CLS] cosine >= {self.min_cls_cosine}"] + [f"{MEASURES[k]} >= {v}" for k, v in self.minimums.items()]
        )


EXACT = Gate("exact", min_cls_cosine=0.9999)
# Set on vit_t16_metaworld and random-init ViT-S/16, int8 and noisier fp32 (docs/inference.md,
# results/int8-tasks_*.json): above 0.95 patch neighbours kept J&F moved < 0.4 points; above 0.998
# variation kept the state read-out moved <= 0.012 R^2 (below it, 0.02-0.1 and more).
TASK = Gate("task", 0.995, {"patch_neighbours": 0.95, "cls_neighbours": 0.95, "cls_variation": 0.998})
GATES = {gate.name: gate for gate in (EXACT, TASK)}


@dataclass
class Agreement:
    """How closely an engine's features follow eager fp32's on one batch: the lowest [CLS] cosine, and
    each of :data:`MEASURES` (None where the batch cannot give it: too few images or patches)."""

    cls_cosine: float
    measures: dict[str, float | None] = field(default_factory=dict)

    def describe(self) -> str:
        """One line: each measure, with what could not be measured named."""
        parts = [f"[CLS] cosine {self.cls_cosine:.6f}"]
        for name, what in MEASURES.items():
            value = self.measures.get(name)
            parts.append(f"{what} {value:.3f}" if value is not None else f"{what} not measurable on this batch")
        return ", ".join(parts)


def _kept(ref_scores: torch.Tensor, cand_scores: torch.Tensor, k: int) -> float:
    """Mean share of each row's top-``k`` columns under ``ref_scores`` that ``cand_scores`` also ranks top-``k``."""
    ref = torch.topk(ref_scores, k, dim=-1).indices
    cand = torch.topk(cand_scores, k, dim=-1).indices
    hits = (ref.unsqueeze(-1) == cand.unsqueeze(-2)).any(-1).sum(-1)
    return float(hits.double().mean() / k)


def _patch_scores(grid: torch.Tensor) -> torch.Tensor:
    """(B, N, C) cosines of every patch to its context: the other patches of its frame and, in a batch of
    several, every patch of the next frame (as label propagation matches a frame against its predecessors)."""
    feats = F.normalize(grid.flatten(1, 2).double(), dim=-1)  # (B, N, D)
    context = feats if feats.shape[0] == 1 else torch.cat([feats, feats.roll(-1, dims=0)], dim=1)
    scores = feats @ context.transpose(1, 2)
    self_match = torch.eye(feats.shape[1], scores.shape[-1], dtype=torch.bool)
    return scores.masked_fill(self_match, -math.inf)


def _cls_scores(cls: torch.Tensor) -> torch.Tensor:
    feats = F.normalize(cls.double(), dim=-1)
    return (feats @ feats.T).fill_diagonal_(-math.inf)


def _variation_kept(reference: torch.Tensor, candidate: torch.Tensor) -> float:
    """1 - the error's variance over the reference's, per feature across the batch, averaged over the
    features: what a linear read-out of standardised features sees. An offset every [CLS] shares is no
    signal to it, and a feature that barely varies weighs as much as one that varies a lot (so an error
    in it, small beside the vector's length, can still ruin the read-out)."""
    ref = reference.double() - reference.double().mean(0)
    cand = candidate.double() - candidate.double().mean(0)
    spread = ref.pow(2).mean(0).clamp_min(torch.finfo(torch.float64).tiny)
    return float(1 - ((cand - ref).pow(2).mean(0) / spread).mean())


def agreement(reference: tuple[torch.Tensor, torch.Tensor], candidate: tuple[torch.Tensor, torch.Tensor]) -> Agreement:
    """How closely ``candidate``'s ([CLS] (B, D), patch grid (B, h, w, D)) follows ``reference``'s (eager
    fp32 on the same batch). Non-finite outputs give a NaN cosine, which no gate passes."""
    ref_cls, ref_grid = (t.detach().cpu() for t in reference)
    cls, grid = (t.detach().cpu() for t in candidate)
    if not bool(torch.isfinite(cls).all() and torch.isfinite(grid).all()):
        return Agreement(math.nan, dict.fromkeys(MEASURES, math.nan))
    cosine = float(F.cosine_similarity(cls.double(), ref_cls.double(), dim=-1).min())
    batch, patches = grid.shape[0], grid.shape[1] * grid.shape[2]
    contexts = patches - 1 + (patches if batch > 1 else 0)
    measures: dict[str, float | None] = dict.fromkeys(MEASURES)
    if contexts >= 1:
        measures["patch_neighbours"] = _kept(_patch_scores(ref_grid), _patch_scores(grid), min(PATCH_TOPK, contexts))
    if batch >= CLS_MIN_BATCH:
        measures["cls_neighbours"] = _kept(_cls_scores(ref_cls), _cls_scores(cls), min(CLS_TOPK, batch - 1))
        measures["cls_variation"] = _variation_kept(ref_cls, cls)
    return Agreement(cosine, measures)


def gate_problem(gate: Gate, measured: Agreement) -> str | None:
    """Why ``measured`` fails ``gate`` (None: it holds it). NaN fails every check. A measure the batch
    could not give (None: too few images) is no pass: an engine that strays further than the exact
    gate allows must show on a batch that it keeps what the tasks read."""
    if not measured.cls_cosine >= gate.min_cls_cosine:
        return f"[CLS] cosine to eager fp32 {measured.cls_cosine:.6f} < {gate.min_cls_cosine}"
    for name, minimum in gate.minimums.items():
        value = measured.measures.get(name, math.nan)
        if value is None and not measured.cls_cosine >= EXACT.min_cls_cosine:
            return (
                f"{MEASURES[name]} not measurable on this batch (it needs {CLS_MIN_BATCH} images), and the [CLS] "
                f"cosine {measured.cls_cosine:.6f} < {EXACT.min_cls_cosine} of the exact gate"
            )
        if value is not None and not value >= minimum:
            return f"{MEASURES[name]} {value:.3f} < {minimum} (the {gate.name} gate)"
    return None
