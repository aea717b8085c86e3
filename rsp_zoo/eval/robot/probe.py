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

import json
import multiprocessing
import multiprocessing.util
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from rsp_zoo.data._fileio import atomic_write, locked
from rsp_zoo.envs.metaworld import CAMERA, TASKS, RobotEnv, check_camera, check_tasks
from rsp_zoo.eval.robot import plan, report
from rsp_zoo.eval.robot.demos import Demo, DemoSettings, load_or_record_demos
from rsp_zoo.eval.robot.policy import BCPolicy, fuse_history, policy_input  # noqa: F401  (BCPolicy: re-exported)
from rsp_zoo.eval.robot.protocol import PROTOCOLS, ROLLOUT_SLOTS, SMOKE_TASKS, Protocol
from rsp_zoo.eval.robot.rollout import Episodes, rollout, run_test_episodes  # noqa: F401  (the probe's names before rollout.py)
from rsp_zoo.eval.robot.seed_run import Entry, SeedRun, layouts, train_policy  # noqa: F401  (likewise)
from rsp_zoo.eval.robot.sources import (  # noqa: F401  (re-exported: the probe's public names before sources.py existed)
    CONTROLS,
    ENCODERS,
    CLSFeatures,
    FeatureSource,
    OracleState,
    ProprioOnly,
    frame_settings,
    load_cls_features,
    resize_size,
    tensors_sha256,
)

AA_SUFFIX = "-aa"
AA_TAG = "pretrained-aa"  # the model again: the A/A run that sizes the headline's noise
AA_CONTROL_TAG = "proprio-only-aa"  # proprio-only again: a cheap A/A of the estimator itself, no rendering
AA_SEED_OFFSET = 1000  # an A/A copy's policy seeds: s + 1000 (same layouts, other init and minibatch order)
SMALL_RUN_CPU_S = 300.0  # below this projected CPU time a run stays in one process unless workers= says otherwise


def demo_features(
    source: FeatureSource, settings: DemoSettings, root: Path, progress: bool = True
) -> dict[str, torch.Tensor | float]:
    """:func:`embed_demos` of a task's demos, cached beside them by the source's weights (an A/A copy and a
    resumed or parallel run reuse it); the demos are recorded when missing, by one process at a time."""
    folder = root / settings.folder_name
    resize = "" if getattr(source, "resize", True) else "-at-input"
    path = folder / f"features-{settings.count}-{source.tensors_sha256[:24]}{resize}.pt"
    with locked(root / f"{settings.folder_name}.lock"):  # parallel workers: one records, the others then read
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
    resize: bool = True,
) -> dict[str, Entry]:
    """The run's columns: the model, its twin, the controls and (``aa``) the model again with other seeds.

    ``only`` keeps just the named columns (processes sharing one run folder can split its columns);
    ``resize=False``: the encoders read frames rendered at their input size (protocol render ``"input"``).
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
    runners: dict[str, CLSFeatures] = {}
    if wanted & set(ENCODERS):
        runners = load_cls_features(
            model, baseline="random-init" in wanted, pretrained="pretrained" in wanted, resize=resize
        )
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
    workers: int | None = None,
    notify: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Measure ``model`` beside its random-init twin and the controls on MetaWorld behaviour cloning.

    Args:
        model: a registry name or a weights file, as :func:`rsp_zoo.load` takes.
        out: the run folder (results, ``summary.json``, ``summary.md``, ``results.csv``, ``paired.png``,
            rollouts). An existing folder with the same settings resumes; other settings raise.
        tasks: MetaWorld tasks (default: CortexBench's five; the ``smoke`` protocol: drawer-open).
        protocol: ``"default"``, ``"precise"``, ``"cortexbench"``, ``"quick"``, ``"smoke"`` or a :class:`Protocol`.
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
        workers: processes that run the (seed, task) jobs side by side (default: one per CPU core, at most
            one per job; one, this process, for a run projected under ``SMALL_RUN_CPU_S``). The results do
            not depend on it.
        notify: called with the projection before the run starts and the achieved half-width after
            (the command line prints them); the summary records both either way.

    Torch runs on one thread per process and Mesa's renderer on one (``LP_NUM_THREADS=1`` unless set): a
    rollout's encoder calls are small, and more threads contend with the other workers;
    ``RSP_ZOO_THREADS=N`` changes torch's.

    Returns:
        The summary (also written as ``out/summary.json``).
    """
    os.environ.setdefault("LP_NUM_THREADS", "1")  # before the first GL context, inherited by the workers
    torch.set_num_threads(int(os.environ.get("RSP_ZOO_THREADS", "1")))  # one thread: see the docstring
    protocol = resolve_protocol(protocol, seeds)
    camera = check_camera(camera)
    default_tasks = SMOKE_TASKS if protocol.name == "smoke" else TASKS
    tasks = check_tasks(list(tasks) if tasks is not None else list(default_tasks))
    out = Path(out)
    started, cpu_started = time.perf_counter(), _cpu_seconds()
    entries = build_entries(
        model,
        baseline=baseline,
        pretrained=pretrained,
        controls=controls,
        aa=aa,
        only=only,
        resize=protocol.render != "input",
    )
    first = next((e.source for e in entries.values() if isinstance(e.source, CLSFeatures)), None)
    first = first or load_cls_features(model, pretrained=False)["random-init"]  # the controls alone: its frame size
    engine = first.engine.label
    if progress:
        tqdm.write(f"encoder path: {engine} (the fastest verified one for this CPU; docs/inference.md)")
    protocol = replace(protocol, size=frame_settings(protocol.render, protocol.size, first.model)[0])
    settings = {"model": str(model), "protocol": asdict(protocol), "camera": camera}
    settings_of = {
        tag: {**settings, "tensors_sha256": e.source.tensors_sha256, "seed_offset": e.seed_offset}
        for tag, e in entries.items()
    }
    job = _Job(
        model=str(model),
        protocol=protocol,
        crop=frame_settings(protocol.render, protocol.size, first.model)[1],
        camera=camera,
        out=out,
        demo_root=Path(demo_cache or out / "demos"),
        columns=tuple(entries),
        settings_of=settings_of,
    )
    # Seed-major: a cut run has all tasks of its first seeds.
    todo = [] if report_only else [(seed, task) for seed in range(protocol.seeds) for task in tasks]
    todo = [
        (s, t, tags) for s, t in todo if (tags := tuple(c for c in entries if not _done(out, c, t, s, settings_of[c])))
    ]
    previous = _read_json(out / "summary.json")
    projection = None
    if todo:
        project = _planner(job, entries, first, tasks, previous)
        if workers is None:  # a worker's start (imports, encoders, envs) is not repaid by a run of a minute or two
            workers = 1 if project(1)["cpu_s"] < SMALL_RUN_CPU_S else _cpu_count()
        workers = max(1, min(workers, len(todo)))
        projection = project(workers)
        if notify is not None:
            notify(plan.describe(projection, protocol, tasks))
    workers = workers or 1
    _run_jobs(job, entries, todo, workers, progress)
    summary = report.summarize(out, model=str(model), tasks=tasks, protocol=protocol, encoders=list(entries))
    summary["protocol"]["camera"] = camera
    summary["wall_s_this_invocation"] = round(time.perf_counter() - started, 1)
    summary["cpu_s_this_invocation"] = round(_cpu_seconds() - cpu_started, 1)
    summary["workers"] = workers
    summary["engine"] = engine
    summary["plan"] = projection if projection is not None else (previous or {}).get("plan")
    summary["achieved"] = report.achieved(summary)
    if notify is not None and summary["achieved"] is not None:
        notify(report.describe_achieved(summary["achieved"], summary))
    report.write_report(out, summary)
    return summary


def _cpu_count() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS
        return os.cpu_count() or 1


def _cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (the workers)."""
    import resource

    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _planner(
    job: _Job,
    entries: dict[str, Entry],
    encoder: CLSFeatures,
    tasks: Sequence[str],
    previous: dict[str, Any] | None,
) -> Callable[[int], dict[str, Any]]:
    """The run's projection on a number of workers: costs from the folder's last summary, or a short calibration;
    the folder's variance components, or the reference ones for CortexBench's five tasks."""
    costs = plan.costs_from_summary(previous) if previous else None
    costs = costs or plan.calibrate(encoder, job.protocol, tasks[0], job.camera, ROLLOUT_SLOTS)
    components = ((previous or {}).get("power", {}).get("projection") or {}).get("variance_components")
    if components and set(components) == set(tasks):
        variance = (sum(c["seed"] for c in components.values()), sum(c["episode"] for c in components.values()))
        source = "this folder's last run"
    elif sorted(tasks) == sorted(TASKS):
        variance, source = plan.REFERENCE_VARIANCE, "the default model's run (plan.REFERENCE_VARIANCE)"
    else:
        variance, source = None, "none for these tasks yet"
    image = sum(e.source.needs_frames for e in entries.values())
    settings = DemoSettings(tasks[0], job.protocol.demo_seed, job.protocol.size, job.protocol.horizon, 1)
    cached = (job.demo_root / replace(settings, camera=job.camera, crop=job.crop).folder_name).is_dir()
    columns = dict(tasks=tasks, image_columns=image, control_columns=len(entries) - image)
    return lambda workers: plan.project(
        job.protocol,
        costs,
        workers=workers,
        variance=variance,
        variance_source=source,
        demos_cached=cached,
        **columns,
    )


@dataclass(frozen=True)
class _Job:
    """What every (seed, task) job of a run shares; picklable, for the worker processes."""

    model: str
    protocol: Protocol
    crop: float
    camera: str
    out: Path
    demo_root: Path
    columns: tuple[str, ...]
    settings_of: dict[str, dict[str, Any]]


# A worker's encoders and envs, built on its first job and reused by the next ones (building 8 envs and their
# renderers costs about 6 CPU-s).
_WORKER: dict[str, Any] = {}


def _run_jobs(
    job: _Job, entries: dict[str, Entry], todo: list[tuple[int, str, tuple[str, ...]]], workers: int, progress: bool
) -> None:
    """Run the (seed, task, columns) jobs here (one worker) or on ``workers`` processes, writing each result file."""
    bar = tqdm(total=len(todo), desc="seeds x tasks", unit="job", disable=not progress)
    envs: dict[str, list[RobotEnv]] = {}
    try:
        if workers == 1:
            for seed, task, tags in todo:
                _run_job(job, entries, envs, seed, task, tags, progress)
                bar.update()
            return
        context = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked GL or OpenMP state
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            futures = [pool.submit(_worker_job, job, seed, task, tags) for seed, task, tags in todo]
            try:
                for future in as_completed(futures):
                    future.result()
                    bar.update()
            except BaseException:
                pool.shutdown(cancel_futures=True)
                raise
    finally:
        bar.close()
        _close_envs(envs)


def _worker_job(job: _Job, seed: int, task: str, tags: tuple[str, ...]) -> None:
    """One job in a worker process: the run's encoders and envs built once per worker."""
    if _WORKER.get("key") != (job.model, job.columns, job.protocol.render):
        torch.set_num_threads(int(os.environ.get("RSP_ZOO_THREADS", "1")))
        resize = job.protocol.render != "input"
        _WORKER["entries"] = build_entries(job.model, aa=True, only=list(job.columns), resize=resize)
        _WORKER["key"] = (job.model, job.columns, job.protocol.render)
        _WORKER["envs"] = {}
        multiprocessing.util.Finalize(None, _close_envs, args=(_WORKER["envs"],), exitpriority=10)
    _run_job(job, _WORKER["entries"], _WORKER["envs"], seed, task, tags, progress=False)


def _close_envs(envs: dict[str, list[RobotEnv]]) -> None:
    for group in envs.values():
        for env in group:
            env.close()
    envs.clear()


def _run_job(
    job: _Job,
    entries: dict[str, Entry],
    envs: dict[str, list[RobotEnv]],
    seed: int,
    task: str,
    tags: tuple[str, ...],
    progress: bool,
) -> None:
    """Train and evaluate each column of ``tags`` on (seed, task), writing its result file."""
    protocol = job.protocol
    if task not in envs:
        count = min(ROLLOUT_SLOTS, max(protocol.episodes, protocol.val_episodes))
        envs[task] = [RobotEnv(task, size=protocol.size, camera=job.camera, crop=job.crop) for _ in range(count)]
    demo_settings = DemoSettings(
        task, protocol.demo_seed, protocol.size, protocol.horizon, protocol.demos, camera=job.camera, crop=job.crop
    )
    for tag in tags:
        data = demo_features(entries[tag].source, demo_settings, job.demo_root, progress)
        result = SeedRun(entries[tag], data, envs[task], task, tag, seed, protocol)(job.out, progress)
        result["demo_success"] = data["demo_success"]
        record = {**job.settings_of[tag], **result}
        atomic_write(_result_path(job.out, tag, task, seed), json.dumps(record, indent=2))


def _result_path(out: Path, tag: str, task: str, seed: int) -> Path:
    return out / "runs" / tag / task / f"seed{seed}.json"


def _done(out: Path, tag: str, task: str, seed: int, settings: dict[str, Any]) -> bool:
    """True when this result exists with these settings; a result of other settings raises."""
    found = _read_json(_result_path(out, tag, task, seed))
    if found is None:
        return False
    if "weights_sha256" in found:  # its earlier name: the same hash of the tensors
        found["tensors_sha256"] = found.pop("weights_sha256")
    if "tensors_sha256" not in found or "test_success" not in found:
        raise ValueError(f"{out} holds results of an older rsp-zoo (no per-episode results): use a new --out")
    if found["tensors_sha256"] != settings["tensors_sha256"]:
        raise ValueError(
            f"{out} holds {tag} results of other weights than {settings['model']!r} has now "
            "(retrained or replaced since): use a new --out folder"
        )
    if {k: found.get(k) for k in settings} != json.loads(json.dumps(settings)):
        raise ValueError(f"{out} holds a run with other settings ({found['protocol']['name']}): use a new --out folder")
    return True
