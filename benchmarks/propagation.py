"""Label-propagation speed at DAVIS size: neighbourhood mask (vectorised vs four nested loops) and per-frame time.

For the 30x52 (480x832, the authors' resize) and 30x55 (480x880) patch grids, with the DAVIS
preset (queue 30, radius 30, top-k 7), it measures:

- building the (h*w, h*w) neighbourhood mask with ``labelprop.neighbourhood_mask`` and with the
  four-nested-loop construction of the authors' script (``reference_neighbourhood_mask``);
- one propagation step with a full queue (31 context frames): the authors' dense recipe
  (``reference_propagate_step``) against ``propagate_step`` (top-k before exp, gathered labels);
- one propagated frame, features excluded: the step plus decoding to a 480-row id map;
- the same plus the ViT-S/16 features of that frame (random weights: speed does not depend on them).

Run (about a minute on 2 CPU cores, most of it the loop construction)::

    .venv/bin/python benchmarks/propagation.py            # add --device cuda on a GPU
    .venv/bin/python benchmarks/propagation.py --skip-loops --repeats 5
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from rsp_zoo.eval import labelprop
from rsp_zoo.eval.pipeline import ModelFeatures

GRIDS = ((30, 52), (30, 55))
PATCH = 16
NUM_OBJECTS = 3  # labels: background + 3 objects


def _timeit(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Median wall time of ``fn`` in seconds, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(
    grid: tuple[int, int], *, device: torch.device, repeats: int, skip_loops: bool, model: torch.nn.Module
) -> dict:
    """All timings for one patch grid, in seconds."""
    h, w = grid
    cfg = labelprop.PRESETS["davis"]
    dim = model.embed_dim
    row: dict[str, float | str] = {"grid": f"{h}x{w}", "frame": f"{h * PATCH}x{w * PATCH}"}
    row["mask_vectorised_s"] = _timeit(
        lambda: labelprop.neighbourhood_mask(h, w, cfg.radius, device=device), repeats, device
    )
    if not skip_loops:
        start = time.perf_counter()  # once: it takes seconds
        labelprop.reference_neighbourhood_mask(h, w, cfg.radius)
        row["mask_loops_s"] = time.perf_counter() - start

    gen = torch.Generator().manual_seed(0)
    n, ctx = h * w, cfg.queue_size + 1
    target = F.normalize(torch.randn(n, dim, generator=gen), dim=-1).to(device)
    context = F.normalize(torch.randn(ctx, n, dim, generator=gen), dim=-1).to(device)
    labels = torch.softmax(torch.randn(ctx, n, NUM_OBJECTS + 1, generator=gen), dim=-1).to(device)
    mask = labelprop.neighbourhood_mask(h, w, cfg.radius, device=device)

    def one_frame() -> None:
        soft = labelprop.propagate_step(target, context, labels, cfg, mask)
        labelprop.labels_to_mask(soft.reshape(h, w, -1), PATCH, (h * PATCH, w * PATCH))

    row["propagate_frame_s"] = _timeit(one_frame, repeats, device)
    row["reference_step_s"] = _timeit(
        lambda: labelprop.reference_propagate_step(target, context, labels, cfg, mask), repeats, device
    )
    row["step_s"] = _timeit(lambda: labelprop.propagate_step(target, context, labels, cfg, mask), repeats, device)
    frames = torch.randn(1, 3, h * PATCH, w * PATCH, generator=gen)
    features = ModelFeatures(model, batch_size=1, device=device)
    row["features_frame_s"] = _timeit(lambda: features(frames), max(1, repeats // 2), device)
    return row


def format_rows(rows: list[dict]) -> str:
    """The markdown table, with the speed-ups over the authors' constructions and the features' share."""
    head = (
        "| grid (frame) | mask: 4 loops | mask: vectorised | speed-up | step: dense recipe | step: ours | speed-up "
        "| frame, no features | features | frame, with features |"
    )
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        loops = r.get("mask_loops_s")
        total = r["propagate_frame_s"] + r["features_frame_s"]
        cells = [
            f"{r['grid']} ({r['frame']})",
            f"{loops:.2f} s" if loops else "skipped",
            f"{r['mask_vectorised_s'] * 1e3:.2f} ms",
            f"{loops / r['mask_vectorised_s']:,.0f}x" if loops else "n/a",
            f"{r['reference_step_s'] * 1e3:.0f} ms",
            f"{r['step_s'] * 1e3:.0f} ms",
            f"{r['reference_step_s'] / r['step_s']:.1f}x",
            f"{r['propagate_frame_s'] * 1e3:.0f} ms",
            f"{r['features_frame_s'] * 1e3:.0f} ms",
            f"{total * 1e3:.0f} ms (propagation {r['propagate_frame_s'] / total:.0%})",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Parse options, measure both grids, print the table (and optionally write JSON)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats per measurement (median; default 3)")
    parser.add_argument("--skip-loops", action="store_true", help="do not time the slow four-loop construction")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--json", metavar="FILE", help="also write the raw timings as JSON")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    import rsp_zoo

    device = torch.device(args.device)
    model = rsp_zoo.load("vit_s16_k400", pretrained=False, device=device)
    rows = [measure(g, device=device, repeats=args.repeats, skip_loops=args.skip_loops, model=model) for g in GRIDS]
    cfg = labelprop.PRESETS["davis"]
    print(
        f"label propagation, DAVIS preset (queue {cfg.queue_size}, radius {cfg.radius}, top-k {cfg.topk}), "
        f"ViT-S/16, {NUM_OBJECTS} objects, device {device}, torch threads {torch.get_num_threads()}"
    )
    print(format_rows(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
