"""What int8 changes in the tasks, beside the task gate's measures: the validation of its thresholds.

For each model (vit_t16_metaworld with its weights; ViT-S/16 random init, as the speed benchmark
builds it) and each feature path (eager fp32, ONNX Runtime dynamic int8, and eager fp32 with
Gaussian noise added to every token, at growing strengths: features that fail the gate, to show
where the tasks start to move), on the same frames:

- the gate's measures (``rsp_zoo.runtime._gate.agreement``) on a first batch of 16 frames of the
  job (the metaworld-davis frames, as an embedding job would see them);
- J&F (points) of DAVIS label propagation on metaworld-davis sequences (``rsp-zoo data
  metaworld-davis``, rendered with MuJoCo) and on generated DAVIS-layout sequences
  (``rsp_zoo.eval.synthetic``), and its change against eager fp32;
- R^2 of the MetaWorld state read-out (``rsp-zoo eval metaworld-state``'s protocol: noisy
  scripted episodes, ridge from [CLS] to hand, object and goal, cross-fitted by episode), and its
  change.

    MUJOCO_GL=egl python benchmarks/int8_tasks.py --davis out/mw-davis --json out/int8_tasks.json

Small on purpose (a few short sequences and episodes: a 2-core machine); the task differences are
paired (the same frames through every path), so they are meaningful at this size.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

import rsp_zoo

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference_paths import PathFeatures, make_sequences  # noqa: E402 (a sibling script)

from rsp_zoo.data import check_new_output  # noqa: E402
from rsp_zoo.data._fileio import atomic_write  # noqa: E402
from rsp_zoo.runtime._engine import Engine  # noqa: E402
from rsp_zoo.runtime._gate import EXACT, TASK, agreement, gate_problem  # noqa: E402

Features = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
MODELS = (("vit_t16_metaworld", True), ("vit_s16_k400", False))
NOISE = (0.01, 0.02, 0.05, 0.1, 0.2)  # noise std per coordinate, as a share of the token's RMS
GATE_BATCH = 16


class Memo:
    """Eager fp32 computed once per batch of frames: every noisy path reuses it."""

    def __init__(self, run: Features) -> None:
        self.run, self.seen = run, {}

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        key = (tuple(x.shape), float(x.double().sum()), float(x[..., ::7].double().sum()))
        if key not in self.seen:
            self.seen[key] = self.run(x)
        return self.seen[key]


def noisy(reference: Memo, strength: float) -> Features:
    """Eager fp32 plus seeded Gaussian noise of ``strength`` times each token's RMS (the same on every call)."""

    def run(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        generator = torch.Generator().manual_seed(int(abs(float(x.double().sum())) * 1e3) % (2**31))
        out = []
        for t in reference(x):
            rms = t.pow(2).mean(-1, keepdim=True).sqrt()
            out.append(t + strength * rms * torch.randn(t.shape, generator=generator))
        return out[0], out[1]

    return run


def paths(model: torch.nn.Module) -> dict[str, Features]:
    reference = Memo(Engine(model, "torch", "fp32"))
    found: dict[str, Features] = {"eager fp32": reference, "onnxruntime int8": Engine(model, "onnxruntime", "int8")}
    found |= {f"fp32 + noise {s:g}": noisy(reference, s) for s in NOISE}
    return found


def davis_jf(run: Features, patch: int, root: Path, short_side: int) -> float:
    from rsp_zoo.eval.pipeline import FrameSize
    from rsp_zoo.eval.run import evaluate

    with tempfile.TemporaryDirectory(prefix="rsp_int8_jf_") as out:
        summary = evaluate(
            "davis", root, out, PathFeatures(run, patch), frame_size=FrameSize(short_side=short_side), progress=False
        )
    return 100.0 * float(summary["global"]["J&F-Mean"])


def first_batch(model: torch.nn.Module, root: Path) -> torch.Tensor:
    """``GATE_BATCH`` frames of the metaworld-davis sequences, preprocessed as ``embed`` would."""
    from PIL import Image

    files = sorted((root / "JPEGImages" / "480p").glob("*/*.jpg"))
    step = max(1, len(files) // GATE_BATCH)
    frames = [np.asarray(Image.open(f).convert("RGB")) for f in files[::step][:GATE_BATCH]]
    return rsp_zoo.preprocess(model)(frames)


def state_data(model: torch.nn.Module, tasks: list[str], episodes: int, steps: int) -> dict[str, dict]:
    from rsp_zoo.eval.robot.sources import resize_size
    from rsp_zoo.eval.robot.state_probe import collect

    return {task: collect(task, episodes, steps, size=resize_size(model)) for task in tasks}


def state_r2(run: Features, model: torch.nn.Module, data: dict[str, dict]) -> dict[str, float]:
    """R^2 per target, the mean over tasks, of the read-out from ``run``'s [CLS] (state_probe's protocol)."""
    from rsp_zoo.eval.robot.state_probe import TARGETS, out_of_fold, r2

    transform = rsp_zoo.preprocess(model)
    scores: dict[str, list[float]] = {what: [] for what in TARGETS}
    for task in data.values():
        frames = task["frames"]
        feats = torch.cat([run(transform(list(frames[i : i + 32])))[0] for i in range(0, len(frames), 32)])
        for what, cols in TARGETS.items():
            y = task["states"][:, cols].astype(float)
            value = r2(out_of_fold(feats.numpy().astype(float), y, task["episode"]), y)
            if np.isfinite(value):
                scores[what].append(value)
    return {what: float(np.mean(v)) for what, v in scores.items() if v}


def _model(name: str, pretrained: bool) -> tuple[torch.nn.Module, str]:
    torch.manual_seed(0)  # the random-init ViT-S/16 of benchmarks/inference.py
    return rsp_zoo.load(name, pretrained=pretrained), f"{name} ({'its weights' if pretrained else 'random init'})"


def gate_measures(reference: tuple[torch.Tensor, torch.Tensor], output: tuple[torch.Tensor, torch.Tensor]) -> dict:
    agree = agreement(reference, output)
    return {"cls_cosine": agree.cls_cosine, **agree.measures}


def regate(rows: list[dict], davis: Path) -> None:
    """Measure the gate again for ``rows`` (an earlier run's) in place: its measures need only the first batch."""
    for name, pretrained in MODELS:
        model, label = _model(name, pretrained)
        if any(row["model"] == label for row in rows):
            batch, found = first_batch(model, davis), paths(model)
            reference = found["eager fp32"](batch)
            for row in (r for r in rows if r["model"] == label):
                row.update(gate_measures(reference, found[row["path"]](batch)))


def measure_model(name: str, pretrained: bool, args: argparse.Namespace, synthetic: Path) -> list[dict]:
    model, label = _model(name, pretrained)
    patch = int(model.patch_embed.patch_size[0])
    batch = first_batch(model, args.davis)
    data = state_data(model, args.tasks, args.episodes, args.steps)
    rows = []
    found = paths(model)
    reference = found["eager fp32"](batch)
    for path, run in found.items():
        start = time.perf_counter()
        row = {"model": label, "path": path, **gate_measures(reference, run(batch))}
        row["jf_metaworld"] = davis_jf(run, patch, args.davis, args.short_side)
        row["jf_synthetic"] = davis_jf(run, patch, synthetic, args.short_side)
        row |= {f"r2_{what}": value for what, value in state_r2(run, model, data).items()}
        row["seconds"] = time.perf_counter() - start
        rows.append(row)
        print(json.dumps(row), flush=True)
    base = rows[0]
    for row in rows:
        for key in [k for k in base if k.startswith(("jf_", "r2_"))]:
            row[f"{key}_change"] = row[key] - base[key]
    return rows


COLUMNS = [
    ["model", "model"],
    ["path", "features"],
    ["cls_cosine", "min [CLS] cosine", ".5f"],
    ["patch_neighbours", "patch top-7 kept", ".3f"],
    ["cls_neighbours", "[CLS] top-5 kept", ".3f"],
    ["cls_variation", "[CLS] variation kept", ".3f"],
    ["gate", "gate held"],
    ["jf_metaworld", "J&F metaworld-davis (change)"],
    ["jf_synthetic", "J&F generated (change)"],
    ["r2_hand", "R^2 hand (change)"],
    ["r2_object", "R^2 object (change)"],
    ["r2_goal", "R^2 goal (change)"],
]


def _listed(value: list[str] | str) -> list[str]:
    """A list argument as recorded: a list, or (by an earlier run of this script) its repr."""
    return value if isinstance(value, list) else ast.literal_eval(value)


def results_file(payload: dict, command: str) -> dict:
    """The rows as a results/ file (results/README.md), the gates judged by the code's thresholds now."""
    from rsp_zoo.runtime._gate import MEASURES, Agreement

    rows = []
    for raw in payload["rows"]:
        row = {k: raw.get(k) for k in ("model", "path", "cls_cosine", *MEASURES)}
        agree = Agreement(raw["cls_cosine"], {k: raw.get(k) for k in MEASURES})
        held = [g.name for g in (EXACT, TASK) if gate_problem(g, agree) is None]
        row["gate"] = " and ".join(held) if held else "neither"
        for key, fmt in (("jf_metaworld", ".2f"), ("jf_synthetic", ".2f"), ("r2_hand", ".3f")):
            row[key] = f"{raw[key]:{fmt}} ({raw[key + '_change']:+{fmt}})"
        for key in ("r2_object", "r2_goal"):
            row[key] = f"{raw[key]:.3f} ({raw[key + '_change']:+.3f})" if key in raw else None
        rows.append(row)
    args = payload["args"]
    conditions = (
        f"the machine was shared with other jobs (load average {payload['load_average'][0][0]:.1f} at the start, "
        f"{payload['load_average'][1][0]:.1f} at the end; {payload['threads']} torch threads); every path on the same "
        f"frames: label propagation (DAVIS preset, {args['short_side']} px short side) on 4 metaworld-davis sequences "
        f"of 16 frames and {args['synthetic']} generated sequences of {args['frames']} frames; the state read-out on "
        f"{args['episodes']} episodes of {args['steps']} steps of each of {', '.join(_listed(args['tasks']))} "
        "(every 3rd frame kept); "
        "the gate's measures on 16 metaworld-davis frames; noise: Gaussian, its std per coordinate that share of each "
        "token's RMS"
    )
    return {
        "benchmark": "int8 tasks",
        "title": "what int8 and noisier features change in the tasks, beside the gate's measures",
        "date": payload.get("date"),
        "cpu": payload["cpu"],
        "command": command,
        "conditions": conditions,
        "columns": COLUMNS,
        "rows": rows,
    }


def run_all(args: argparse.Namespace) -> dict:
    from rsp_zoo.runtime._precision import cpu_model

    load = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="rsp_int8_seq_") as root:
        synthetic = make_sequences(Path(root), args.synthetic, num_frames=args.frames)
        for name, pretrained in MODELS:
            if name in args.models:
                rows += measure_model(name, pretrained, args, synthetic)
    payload = {"cpu": f"{cpu_model()}, {os.cpu_count()} cores", "threads": torch.get_num_threads()}
    payload["load_average"] = [load, os.getloadavg()]
    payload["args"] = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
    return payload | {"rows": rows, "date": time.strftime("%Y-%m-%d")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--davis", type=Path, required=True, help="a metaworld-davis root (rsp-zoo data ...)")
    parser.add_argument("--synthetic", type=int, default=3, help="generated sequences (default 3)")
    parser.add_argument("--frames", type=int, default=8, help="frames per generated sequence (default 8)")
    parser.add_argument("--short-side", type=int, default=224, help="label-propagation frame size (default 224)")
    parser.add_argument("--tasks", nargs="+", default=["drawer-open", "hammer"], help="state read-out tasks")
    parser.add_argument("--episodes", type=int, default=10, help="state read-out episodes per task (>= 5)")
    parser.add_argument("--steps", type=int, default=60, help="steps per episode (every 3rd is kept)")
    parser.add_argument(
        "--models", nargs="+", default=[m for m, _ in MODELS], help="of vit_t16_metaworld, vit_s16_k400"
    )
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", type=Path, help="write the rows to this file (refused if it exists)")
    parser.add_argument("--results", type=Path, help="also write a results/ file (refused if it exists)")
    parser.add_argument(
        "--regate", type=Path, help="an earlier --json: keep its task figures, measure only the gate again"
    )
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args()
    for path in (args.json, args.results):
        if path:
            check_new_output(path, overwrite=args.overwrite)
    if args.threads:
        torch.set_num_threads(args.threads)
    command = "MUJOCO_GL=egl python benchmarks/int8_tasks.py " + " ".join(sys.argv[1:])
    if args.regate:
        payload = json.loads(args.regate.read_text())
        regate(payload["rows"], args.davis)
        ran = payload.get("command", "MUJOCO_GL=egl python benchmarks/int8_tasks.py --davis DIR --json FILE")
        payload["command"] = f"{ran}, then the gate's measures again: {command}"
    else:
        payload = run_all(args) | {"command": command}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(args.json, json.dumps(payload, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.results:
        atomic_write(args.results, json.dumps(results_file(payload, payload["command"]), indent=1) + "\n")
        print(f"wrote {args.results}")


if __name__ == "__main__":
    main()
