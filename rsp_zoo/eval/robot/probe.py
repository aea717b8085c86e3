"""The MetaWorld behaviour-cloning probe: scripted demos -> frozen features -> BC policy -> rollouts.

For each source (the model, its random-init twin, and the controls proprio-only and oracle-state,
all measured in the same run), task and seed: compute the demos' features once, train
:class:`~.policy.BCPolicy` with MSE on the expert's actions, and roll the policy out. The design is
paired with common random numbers: every source of a task gets the same demos, and for seed ``s``
the same policy-initialisation seed, the same minibatch order and the same validation and test
layouts (:func:`layouts`), so a difference between two sources is measured on identical episodes.
The checkpoint rule is the protocol's (:data:`~.protocol.SELECTION_RULES`). An A/A run adds the
model a second time with other policy seeds (``pretrained-aa``): its difference to the model
measures the noise. The episodes of a rollout run side by side, the encoder called once per step on
the whole batch. Every (source, task, seed) result is its own file, so a killed run resumes.
"""

from __future__ import annotations

import copy
import hashlib
import json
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

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.envs.metaworld import CAMERA, TASKS, RobotEnv, check_camera, check_tasks
from rsp_zoo.eval.robot import report
from rsp_zoo.eval.robot.demos import Demo, DemoSettings, eval_layout_seed, load_or_record_demos, val_layout_seed
from rsp_zoo.eval.robot.policy import BCPolicy, fuse_history, fuse_window, policy_input
from rsp_zoo.eval.robot.protocol import PROTOCOLS, SMOKE_TASKS, Protocol
from rsp_zoo.eval.robot.sources import (  # noqa: F401  (re-exported: the probe's public names before sources.py existed)
    CONTROLS,
    ENCODERS,
    EncoderRunner,
    FeatureSource,
    OracleState,
    ProprioOnly,
    load_encoders,
    resize_size,
    weights_sha256,
)

AA_SUFFIX = "-aa"
AA_TAG = "pretrained-aa"  # the model again: the A/A run that sizes the headline's noise
AA_CONTROL_TAG = "proprio-only-aa"  # proprio-only again: a cheap A/A of the estimator itself, no rendering
AA_SEED_OFFSET = 1000  # an A/A copy's policy seeds: s + 1000 (same layouts, other init and minibatch order)


@dataclass(frozen=True)
class Entry:
    """One measured column: a feature source and the offset of its policy seeds."""

    source: FeatureSource
    seed_offset: int = 0


def layouts(protocol: Protocol, seed: int) -> dict[str, list[int]]:
    """Seed ``seed``'s validation and test layouts: the same for every source (common random numbers)."""
    return {
        "val": [val_layout_seed(seed, e) for e in range(protocol.val_episodes)],
        "test": [eval_layout_seed(seed, e) for e in range(protocol.episodes)],
    }


def demo_features(
    source: FeatureSource, settings: DemoSettings, root: Path, progress: bool = True
) -> dict[str, torch.Tensor | float]:
    """:func:`embed_demos` of a task's demos, cached beside them by the source's weights (an A/A copy and a
    resumed or parallel run reuse it); the demos are recorded when missing."""
    path = root / settings.folder_name / f"features-{settings.count}-{source.weights_sha256[:24]}.pt"
    if path.is_file():
        return torch.load(path, weights_only=True)
    demos = load_or_record_demos(settings, root, progress=progress)
    data: dict[str, torch.Tensor | float] = {**embed_demos(source, demos)}
    data["demo_success"] = float(np.mean([d.success for d in demos]))
    atomic_write(path, lambda handle: torch.save(data, handle))
    return data


def embed_demos(source: FeatureSource, demos: Sequence[Demo]) -> dict[str, torch.Tensor]:
    """Policy inputs and targets of all demos: ``x`` (N*T, 3D+4), ``y`` (N*T, 4)."""
    xs, ys = [], []
    for demo in demos:
        emb = source.features(demo.frames if source.needs_frames else None, demo.obs)
        xs.append(policy_input(fuse_history(emb), torch.from_numpy(demo.proprio)))
        ys.append(torch.from_numpy(demo.actions))
    return {"x": torch.cat(xs), "y": torch.cat(ys)}


@torch.inference_mode()
def rollout(
    source: FeatureSource,
    policy: nn.Module,
    envs: Sequence[RobotEnv],
    layout_seeds: Sequence[int],
    horizon: int,
    *,
    record: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """One episode per layout side by side (on the first envs): each step renders (when the source needs
    frames), computes the batch's features once and acts.

    Returns:
        (success at the last step per episode (B,) bool, the first episode's frames (T, H, W, 3) or None).
    """
    policy.eval()
    envs = list(envs[: len(layout_seeds)])
    for env, seed in zip(envs, layout_seeds, strict=True):
        env.reset(seed)
    window: torch.Tensor | None = None  # (B, 3, D): features at t-2, t-1, t
    success = np.zeros(len(envs), dtype=bool)
    recorded = []
    for _ in range(horizon):
        frames = np.stack([env.render() for env in envs]) if source.needs_frames else None
        if record and frames is not None:
            recorded.append(frames[0])
        emb = source.features(frames, np.stack([env.obs for env in envs]))
        window = emb[:, None].expand(-1, 3, -1) if window is None else torch.cat([window[:, 1:], emb[:, None]], 1)
        proprio = torch.from_numpy(np.stack([env.proprio for env in envs]))
        actions = policy(policy_input(fuse_window(window), proprio)).numpy()
        success = np.array([env.step(a)[1] for env, a in zip(envs, actions, strict=True)])
    return success, np.stack(recorded) if recorded else None


def evaluate(
    source: FeatureSource,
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
        return rollout(source, policy, envs, layout_seeds, horizon, record=record)
    results = [
        rollout(source, policy, [e], [s], horizon, record=record and i == 0)
        for i, (e, s) in enumerate(zip(envs, layout_seeds, strict=True))
    ]
    return np.concatenate([r[0] for r in results]), results[0][1]


def train_policy(
    data: dict[str, torch.Tensor],
    protocol: Protocol,
    seed: int,
    on_eval: Callable[[nn.Module, int], None],
    on_epoch: Callable[[int], None] | None = None,
) -> tuple[BCPolicy, str]:
    """CortexBench's BC training (MSE, Adam, ``protocol.epochs``), calling ``on_eval(policy, epoch)`` at eval epochs.

    Returns:
        (the policy, sha256 of the minibatch order it was trained in: equal across sources of a seed).
    """
    torch.manual_seed(seed)
    x, y = data["x"], data["y"]
    policy = BCPolicy((x.shape[1] - y.shape[1]) // 3)
    optimiser = torch.optim.Adam(policy.parameters(), lr=protocol.lr)
    generator = torch.Generator().manual_seed(seed)
    order_digest = hashlib.sha256()
    for epoch in range(1, protocol.epochs + 1):
        policy.train()
        order = torch.randperm(len(x), generator=generator)
        order_digest.update(order.numpy().tobytes())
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
    return policy, order_digest.hexdigest()


def _read_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def resolve_protocol(protocol: str | Protocol, seeds: int | None = None) -> Protocol:
    """A named protocol (or the one given) with ``seeds`` replaced; an unknown name raises naming the valid ones."""
    if isinstance(protocol, str):
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {protocol!r}: choose from {', '.join(PROTOCOLS)}")
        protocol = PROTOCOLS[protocol]
    if seeds is not None:
        if seeds < 1:
            raise ValueError(f"--seeds must be at least 1, got {seeds}")
        protocol = replace(protocol, seeds=seeds)
    return protocol


def build_entries(
    model: str,
    *,
    baseline: bool = True,
    pretrained: bool = True,
    controls: bool = True,
    aa: bool = False,
    only: Sequence[str] | None = None,
) -> dict[str, Entry]:
    """The run's columns: the model, its twin, the controls and (``aa``) the model again with other seeds.

    ``only`` keeps just the named columns (processes sharing one run folder can split its columns).
    """
    columns = [ENCODERS[0]] * pretrained + [ENCODERS[1]] * baseline + [AA_TAG] * aa + list(CONTROLS) * controls
    columns += [AA_CONTROL_TAG] * (aa and controls)
    every = [*ENCODERS, AA_TAG, *CONTROLS, AA_CONTROL_TAG]
    if not (pretrained or baseline):
        raise ValueError("nothing to measure: keep the model, its random-init twin, or both")
    if only is not None:  # a share of a run: the controls alone are fine
        if not only or set(only) - set(every):
            raise ValueError(f"--only {','.join(only)}: name columns of {', '.join(every)}")
        columns = [c for c in columns if c in only]
    wanted = {c.removesuffix(AA_SUFFIX) for c in columns}
    runners: dict[str, EncoderRunner] = {}
    if wanted & set(ENCODERS):
        runners = load_encoders(model, baseline="random-init" in wanted, pretrained="pretrained" in wanted)
    sources: dict[str, FeatureSource] = {**runners, "proprio-only": ProprioOnly(), "oracle-state": OracleState()}
    return {
        c: Entry(sources[c.removesuffix(AA_SUFFIX)], AA_SEED_OFFSET if c.endswith(AA_SUFFIX) else 0) for c in columns
    }


def run_metaworld(
    model: str,
    out: str | os.PathLike[str],
    *,
    tasks: Sequence[str] | None = None,
    protocol: str | Protocol = "default",
    seeds: int | None = None,
    baseline: bool = True,
    pretrained: bool = True,
    controls: bool = True,
    aa: bool = False,
    only: Sequence[str] | None = None,
    camera: str = CAMERA,
    demo_cache: str | os.PathLike[str] | None = None,
    progress: bool = True,
    report_only: bool = False,
) -> dict[str, Any]:
    """Measure ``model`` beside its random-init twin and the controls on MetaWorld behaviour cloning.

    Args:
        model: a registry name or a weights file, as :func:`rsp_zoo.load` takes.
        out: the run folder (results, ``summary.json``, ``summary.md``, ``results.csv``, ``paired.png``,
            rollouts). An existing folder with the same settings resumes; other settings raise.
        tasks: MetaWorld tasks (default: CortexBench's five; the ``smoke`` protocol: drawer-open).
        protocol: ``"default"``, ``"cortexbench"``, ``"quick"``, ``"smoke"`` or a :class:`Protocol`.
        seeds: number of training/evaluation seeds (default: the protocol's).
        baseline: also measure the random-init twin (every published table should).
        pretrained: measure the model itself; False measures the twin alone, e.g. while the model
            still trains (the twin depends only on the architecture); a later run resumes the folder.
        controls: also measure proprio-only (the floor) and oracle-state (the ceiling); they cost no rendering.
        aa: also measure the model (and, with the controls, proprio-only) a second time with other
            policy seeds: A/A runs, whose differences measure the noise.
        only: measure just these columns (of ``pretrained``, ``random-init``, ``pretrained-aa``,
            ``proprio-only``, ``oracle-state``, ``proprio-only-aa``), e.g. to split a run folder over processes.
        camera: a scene camera, or ``"random"`` (a new pose per episode; demos and rollouts alike).
        demo_cache: where demos are cached (default: ``out/demos``); share it between runs.
        progress: tqdm progress bars.
        report_only: run nothing; summarise the results the folder holds (e.g. after split or cut runs).

    Torch runs on one thread (a rollout's encoder calls are small, and more threads contend with the
    renderer's); ``RSP_ZOO_THREADS=N`` changes it.

    Returns:
        The summary (also written as ``out/summary.json``).
    """
    torch.set_num_threads(int(os.environ.get("RSP_ZOO_THREADS", "1")))  # one thread: see the docstring
    protocol = resolve_protocol(protocol, seeds)
    camera = check_camera(camera)
    default_tasks = SMOKE_TASKS if protocol.name == "smoke" else TASKS
    tasks = check_tasks(list(tasks) if tasks is not None else list(default_tasks))
    out = Path(out)
    started = time.perf_counter()
    entries = build_entries(model, baseline=baseline, pretrained=pretrained, controls=controls, aa=aa, only=only)
    first = next((e.source for e in entries.values() if isinstance(e.source, EncoderRunner)), None)
    first = first or load_encoders(model, pretrained=False)["random-init"]  # the controls alone: its frame size
    engine = first.engine.label
    if progress:
        tqdm.write(f"encoder path: {engine} (the fastest verified one for this CPU; docs/inference.md)")
    if protocol.size is None:
        protocol = replace(protocol, size=resize_size(first.model))
    settings = {"model": str(model), "protocol": asdict(protocol), "camera": camera}
    settings_of = {
        tag: {**settings, "weights_sha256": e.source.weights_sha256, "seed_offset": e.seed_offset}
        for tag, e in entries.items()
    }
    demo_root = Path(demo_cache or out / "demos")
    for seed in range(0 if report_only else protocol.seeds):  # seed-major: a cut run has all tasks of its first seeds
        for task in tqdm(tasks, desc=f"seed {seed}", unit="task", disable=not progress):
            todo = [tag for tag in entries if not _done(out, tag, task, seed, settings_of[tag])]
            if not todo:
                continue
            demo_settings = DemoSettings(
                task, protocol.demo_seed, protocol.size, protocol.horizon, protocol.demos, camera=camera
            )
            count = max(protocol.episodes, protocol.val_episodes)
            envs = [RobotEnv(task, size=protocol.size, camera=camera) for _ in range(count)]
            try:
                for tag in todo:
                    data = demo_features(entries[tag].source, demo_settings, demo_root, progress)
                    result = _SeedRun(entries[tag], data, envs, task, tag, seed, protocol)(out, progress)
                    result["demo_success"] = data["demo_success"]
                    record = {**settings_of[tag], **result}
                    atomic_write(_result_path(out, tag, task, seed), json.dumps(record, indent=2))
            finally:
                for env in envs:
                    env.close()
    summary = report.summarize(out, model=str(model), tasks=tasks, protocol=protocol, encoders=list(entries))
    summary["protocol"]["camera"] = camera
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
    if "weights_sha256" not in found or "test_success" not in found:
        raise ValueError(f"{out} holds results of an older rsp-zoo (no per-episode results): use a new --out")
    if found["weights_sha256"] != settings["weights_sha256"]:
        raise ValueError(
            f"{out} holds {tag} results of other weights than {settings['model']!r} has now "
            "(retrained or replaced since): use a new --out folder"
        )
    if {k: found.get(k) for k in settings} != json.loads(json.dumps(settings)):
        raise ValueError(f"{out} holds a run with other settings ({found['protocol']['name']}): use a new --out folder")
    return True


@dataclass
class _SeedRun:
    """One (source, task, seed): train, evaluate the checkpoints by the protocol's rule, report the chosen one."""

    entry: Entry
    data: dict[str, torch.Tensor]
    envs: list[RobotEnv]
    task: str
    tag: str
    seed: int
    protocol: Protocol

    def _evaluate(self, policy: nn.Module, seeds: list[int], record: bool = False) -> np.ndarray:
        started, cpu_started = time.perf_counter(), time.process_time()
        source = self.entry.source
        success, frames = evaluate(source, policy, self.envs, seeds, self.protocol.horizon, record=record)
        self.rollout_s += time.perf_counter() - started
        self.rollout_cpu_s += time.process_time() - cpu_started
        self.episodes += len(seeds)
        if frames is not None:
            report.save_rollout(self.out / "rollouts" / f"{self.tag}_{self.task}", frames, bool(success[0]))
        return success

    def __call__(self, out: Path, progress: bool) -> dict[str, Any]:
        self.out, self.rollout_s, self.rollout_cpu_s, self.episodes = out, 0.0, 0.0, 0
        protocol, plan = self.protocol, layouts(self.protocol, self.seed)
        val: dict[str, list[bool]] = {}
        test: dict[str, list[bool]] = {}
        states: dict[str, dict[str, torch.Tensor]] = {}
        best_rule = protocol.selection == "best"
        record_at = self.seed == 0 and best_rule

        def on_eval(policy: nn.Module, epoch: int) -> None:
            if best_rule:
                record = record_at and epoch == protocol.eval_epochs[-1]
                test[str(epoch)] = self._evaluate(policy, plan["test"], record).tolist()
                return
            states[str(epoch)] = copy.deepcopy(policy.state_dict())
            if plan["val"]:
                val[str(epoch)] = self._evaluate(policy, plan["val"]).tolist()

        started, cpu_started = time.perf_counter(), time.process_time()
        policy_seed = self.seed + self.entry.seed_offset
        desc = f"{self.tag} {self.task} seed {self.seed}"
        with tqdm(total=protocol.epochs, desc=desc, unit="epoch", disable=not progress, leave=False) as bar:
            policy, order_sha = train_policy(self.data, protocol, policy_seed, on_eval, lambda _: bar.update())
        scored = test if best_rule else (val or {e: [] for e in states})
        chosen = max(scored, key=lambda e: (np.mean(scored[e]) if scored[e] else 0.0, -int(e)))
        if not best_rule:
            policy.load_state_dict(states[chosen])
            test[chosen] = self._evaluate(policy, plan["test"], record=self.seed == 0).tolist()
        return {
            "encoder": self.tag,
            "engine": getattr(getattr(self.entry.source, "engine", None), "label", "none"),
            "task": self.task,
            "seed": self.seed,
            "policy_seed": policy_seed,
            "minibatch_order_sha256": order_sha,
            "layouts": plan,
            "val_success_by_epoch": val,
            "test_success_by_epoch": test,
            "selected_epoch": int(chosen),
            "test_success": test[chosen],
            "success": float(np.mean(test[chosen])),
            "wall_s": round(time.perf_counter() - started, 1),
            "rollout_s": round(self.rollout_s, 2),
            # CPU seconds of this process (all its threads): the cost on a machine shared with other jobs.
            "cpu_s": round(time.process_time() - cpu_started, 1),
            "rollout_cpu_s": round(self.rollout_cpu_s, 2),
            "episodes_run": self.episodes,
        }
