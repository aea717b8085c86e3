"""The MetaWorld behaviour-cloning probe: scripted demos -> frozen [CLS] -> BC policy -> rollouts.

For each encoder (the model, and its random-init twin as the baseline measured in the same run),
task and seed: embed the cached demos once, train :class:`~.policy.BCPolicy` with MSE on the
expert's actions, and at each evaluation epoch roll the policy out on fresh layouts. The episodes
of a task run side by side, the encoder called once per step on the whole batch. A task's score
for a seed is the success rate of its best checkpoint (CortexBench reports the best); the mean over
tasks gets a 95% t-interval over seeds. Every (encoder, task, seed) result is its own file, so a
killed run resumes where it stopped.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ...calibrate import weights_sha256
from ...engine import Encoder, check_engine
from ...fileio import atomic_write
from . import report
from .demos import Demo, DemoSettings, eval_layout_seed, load_or_record_demos
from .env import TASKS, RobotEnv, check_tasks
from .policy import BCPolicy, fuse_history, fuse_window, policy_input
from .protocol import PROTOCOLS, Protocol

ENCODERS = ("pretrained", "random-init")
EMBED_BATCH = 250


@dataclass
class EncoderRunner:
    """A frozen encoder with its preprocessing: uint8 frames in, [CLS] out, through ``engine``."""

    model: nn.Module
    transform: Callable[[Any], torch.Tensor]
    engine: Encoder
    weights_sha256: str  # of the encoder's weights: a resumed folder must hold results of the same weights

    @torch.inference_mode()
    def __call__(self, frames: np.ndarray) -> torch.Tensor:
        """(B, H, W, 3) uint8 frames -> (B, D) float32 [CLS]."""
        return self.engine(self.transform(torch.from_numpy(frames)))[0]

    def embed_all(self, frames: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 frames of any length -> (N, D) float32 [CLS], ``EMBED_BATCH`` frames a call."""
        return torch.cat([self(frames[i : i + EMBED_BATCH]) for i in range(0, len(frames), EMBED_BATCH)])


def load_encoders(
    model: str,
    *,
    baseline: bool = True,
    pretrained: bool = True,
    init_seed: int = 0,
    engine: tuple[str, str] = ("auto", "auto"),
) -> dict[str, EncoderRunner]:
    """The model (``pretrained``) and its random-init twin (``baseline``), the same architecture with seeded weights.

    ``engine`` is a (backend, precision) pair for :func:`rsp_zoo.engine.check_engine`; the default
    is the fastest verified path for this CPU (a rollout encodes one frame per env and step, so
    the seconds of building it are repaid within the first episodes).
    """
    import rsp_zoo

    if not (baseline or pretrained):
        raise ValueError("nothing to measure: keep the model, its random-init twin, or both")
    runners = {}
    for tag in [t for t, wanted in zip(ENCODERS, (pretrained, baseline), strict=True) if wanted]:
        torch.manual_seed(init_seed)  # the random twin is the same network on every run
        encoder = rsp_zoo.load(model, pretrained=tag == "pretrained")
        backend, precision = check_engine(*engine, next(encoder.parameters()).device)
        runner_engine = Encoder(encoder, backend, precision)
        runners[tag] = EncoderRunner(encoder, rsp_zoo.preprocess(encoder), runner_engine, weights_sha256(encoder))
    return runners


def resize_size(model: nn.Module) -> int:
    """The side timm's eval transform resizes to before its centre crop: floor(input / crop_pct)."""
    import timm

    config = timm.data.resolve_model_data_config(model)
    return math.floor(config["input_size"][-1] / config["crop_pct"])


def embed_demos(runner: EncoderRunner, demos: Sequence[Demo]) -> dict[str, torch.Tensor]:
    """Policy inputs and targets of all demos: ``x`` (N*T, 3D+4), ``y`` (N*T, 4)."""
    xs, ys = [], []
    for demo in demos:
        emb = runner.embed_all(demo.frames)
        xs.append(policy_input(fuse_history(emb), torch.from_numpy(demo.proprio)))
        ys.append(torch.from_numpy(demo.actions))
    return {"x": torch.cat(xs), "y": torch.cat(ys)}


@torch.inference_mode()
def rollout(
    runner: EncoderRunner,
    policy: nn.Module,
    envs: Sequence[RobotEnv],
    layout_seeds: Sequence[int],
    horizon: int,
    *,
    record: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Run one episode per env side by side: each step renders every env, encodes the batch once and acts.

    Returns:
        (success at the last step per episode (B,) bool, the first episode's frames (T, H, W, 3) or None).
    """
    policy.eval()
    for env, seed in zip(envs, layout_seeds, strict=True):
        env.reset(seed)
    window: torch.Tensor | None = None  # (B, 3, D): embeddings at t-2, t-1, t
    success = np.zeros(len(envs), dtype=bool)
    recorded = []
    for _ in range(horizon):
        frames = np.stack([env.render() for env in envs])
        if record:
            recorded.append(frames[0])
        emb = runner(frames)
        window = emb[:, None].expand(-1, 3, -1) if window is None else torch.cat([window[:, 1:], emb[:, None]], 1)
        proprio = torch.from_numpy(np.stack([env.proprio for env in envs]))
        actions = policy(policy_input(fuse_window(window), proprio)).numpy()
        success = np.array([env.step(a)[1] for env, a in zip(envs, actions, strict=True)])
    return success, np.stack(recorded) if record else None


def evaluate(
    runner: EncoderRunner,
    policy: nn.Module,
    envs: Sequence[RobotEnv],
    layout_seeds: Sequence[int],
    horizon: int,
    *,
    batched: bool = True,
    record: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Success of each episode: all envs in one :func:`rollout`, or (``batched=False``) one after another."""
    if batched:
        return rollout(runner, policy, envs, layout_seeds, horizon, record=record)
    results = [
        rollout(runner, policy, [e], [s], horizon, record=record and i == 0)
        for i, (e, s) in enumerate(zip(envs, layout_seeds, strict=True))
    ]
    return np.concatenate([r[0] for r in results]), results[0][1]


def train_policy(
    data: dict[str, torch.Tensor],
    protocol: Protocol,
    seed: int,
    on_eval: Callable[[nn.Module, int], None],
    on_epoch: Callable[[int], None] | None = None,
) -> BCPolicy:
    """CortexBench's BC training (MSE, Adam, ``protocol.epochs``), calling ``on_eval(policy, epoch)`` at eval epochs."""
    torch.manual_seed(seed)
    x, y = data["x"], data["y"]
    policy = BCPolicy((x.shape[1] - y.shape[1]) // 3)
    optimiser = torch.optim.Adam(policy.parameters(), lr=protocol.lr)
    generator = torch.Generator().manual_seed(seed)
    for epoch in range(1, protocol.epochs + 1):
        policy.train()
        order = torch.randperm(len(x), generator=generator)
        for start in range(0, len(x), protocol.batch_size):
            idx = order[start : start + protocol.batch_size]
            if len(idx) < 2:  # BatchNorm needs two samples to train on
                continue
            loss = nn.functional.mse_loss(policy(x[idx]), y[idx])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
        if epoch in protocol.eval_epochs:
            on_eval(policy, epoch)
        if on_epoch is not None:
            on_epoch(epoch)
    return policy


def _read_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def run_metaworld(
    model: str,
    out: str | os.PathLike[str],
    *,
    tasks: Sequence[str] | None = None,
    protocol: str | Protocol = "quick",
    seeds: int | None = None,
    baseline: bool = True,
    pretrained: bool = True,
    demo_cache: str | os.PathLike[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Measure ``model`` (and its random-init twin) on MetaWorld behaviour cloning; write the report to ``out``.

    Args:
        model: a registry name or a weights file, as :func:`rsp_zoo.load` takes.
        out: the run folder (results, ``summary.json``, ``results.csv``, ``success.png``, rollouts). An
            existing folder with the same settings resumes; other settings raise.
        tasks: MetaWorld tasks (default: CortexBench's five).
        protocol: ``"quick"``, ``"cortexbench"`` or a :class:`Protocol`.
        seeds: number of training/evaluation seeds (default: the protocol's).
        baseline: also measure the random-init twin (every published table should).
        pretrained: measure the model itself; False measures the twin alone, e.g. while the model
            still trains (the twin depends only on the architecture); a later run resumes the folder.
        demo_cache: where demos are cached (default: ``out/demos``); share it between runs.
        progress: tqdm progress bars.

    Torch runs on one thread (fastest on a shared 2-core CPU); ``RSP_ZOO_THREADS=N`` changes it.

    Returns:
        The summary (also written as ``out/summary.json``).
    """
    torch.set_num_threads(int(os.environ.get("RSP_ZOO_THREADS", "1")))  # 1 was fastest on a shared 2-core CPU
    if isinstance(protocol, str):
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {protocol!r}: choose from {', '.join(PROTOCOLS)}")
        protocol = PROTOCOLS[protocol]
    if seeds is not None:
        if seeds < 1:
            raise ValueError(f"--seeds must be at least 1, got {seeds}")
        protocol = replace(protocol, seeds=seeds)
    tasks = check_tasks(list(tasks) if tasks else list(TASKS))
    out = Path(out)
    started = time.perf_counter()
    runners = load_encoders(model, baseline=baseline, pretrained=pretrained)
    first = next(iter(runners.values()))
    engine = first.engine.label
    if progress:
        tqdm.write(f"encoder path: {engine} (the fastest verified one for this CPU; docs/inference.md)")
    if protocol.size is None:
        protocol = replace(protocol, size=resize_size(first.model))
    settings = {"model": str(model), "protocol": asdict(protocol)}
    for task in tqdm(tasks, desc="tasks", unit="task", disable=not progress):
        demo_settings = DemoSettings(task, protocol.demo_seed, protocol.size, protocol.horizon, protocol.demos)
        demos: list[Demo] | None = None
        envs: list[RobotEnv] = []
        try:
            for tag, runner in runners.items():
                runner_settings = {**settings, "weights_sha256": runner.weights_sha256}
                pending = [s for s in range(protocol.seeds) if not _done(out, tag, task, s, runner_settings)]
                if not pending:
                    continue
                if demos is None:
                    demos = load_or_record_demos(demo_settings, demo_cache or out / "demos", progress=progress)
                    envs = [RobotEnv(task, size=protocol.size) for _ in range(protocol.episodes)]
                data = embed_demos(runner, demos)
                for seed in pending:
                    result = _run_seed(runner, data, envs, task, tag, seed, protocol, out, progress)
                    result["demo_success"] = float(np.mean([d.success for d in demos]))
                    record = {**runner_settings, **result}
                    atomic_write(_result_path(out, tag, task, seed), json.dumps(record, indent=2))
        finally:
            for env in envs:
                env.close()
    summary = report.summarize(out, model=str(model), tasks=tasks, protocol=protocol, encoders=list(runners))
    summary["wall_s_this_invocation"] = round(time.perf_counter() - started, 1)
    summary["engine"] = engine
    report.write_report(out, summary)
    return summary


def _result_path(out: Path, tag: str, task: str, seed: int) -> Path:
    return out / "runs" / tag / task / f"seed{seed}.json"


def _done(out: Path, tag: str, task: str, seed: int, settings: dict[str, Any]) -> bool:
    """True when this result exists with these settings; a result of other settings raises."""
    found = _read_json(_result_path(out, tag, task, seed))
    if found is None:
        return False
    if "weights_sha256" not in found:
        raise ValueError(f"{out} holds results that do not record their weights (older rsp-zoo): use a new --out")
    if found["weights_sha256"] != settings["weights_sha256"]:
        raise ValueError(
            f"{out} holds {tag} results of other weights than {settings['model']!r} has now "
            "(retrained or replaced since): use a new --out folder"
        )
    if {k: found.get(k) for k in settings} != json.loads(json.dumps(settings)):
        raise ValueError(f"{out} holds a run with other settings ({found['protocol']['name']}): use a new --out folder")
    return True


def _run_seed(
    runner: EncoderRunner,
    data: dict[str, torch.Tensor],
    envs: list[RobotEnv],
    task: str,
    tag: str,
    seed: int,
    protocol: Protocol,
    out: Path,
    progress: bool,
) -> dict[str, Any]:
    layouts = [eval_layout_seed(seed, e) for e in range(protocol.episodes)]
    per_epoch: dict[str, float] = {}
    started = time.perf_counter()
    frames = 0

    def on_eval(policy: nn.Module, epoch: int) -> None:
        nonlocal frames
        record = seed == 0 and epoch == protocol.eval_epochs[-1]
        success, recorded = evaluate(runner, policy, envs, layouts, protocol.horizon, record=record)
        frames += len(envs) * protocol.horizon
        per_epoch[str(epoch)] = float(success.mean())
        if recorded is not None:
            report.save_rollout(out / "rollouts" / f"{tag}_{task}", recorded, bool(success[0]))

    with tqdm(total=protocol.epochs, desc=f"{tag} {task} seed {seed}", unit="epoch", disable=not progress) as bar:
        train_policy(data, protocol, seed, on_eval, on_epoch=lambda _: bar.update())
    wall = time.perf_counter() - started
    best = max(per_epoch, key=lambda e: (per_epoch[e], -int(e)))
    return {
        "encoder": tag,
        "engine": runner.engine.label,
        "engine_checks": runner.engine.checks,
        "task": task,
        "seed": seed,
        "success_by_epoch": per_epoch,
        "best_epoch": int(best),
        "success": per_epoch[best],
        "wall_s": round(wall, 1),
        "eval_frames": frames,
    }
