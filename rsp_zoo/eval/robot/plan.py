"""Time to answer: a run's projected CPU time, wall time and half-width, known before it starts.

A run is made of a few kinds of work whose CPU seconds this module measures on the machine (or reads from
the last run's results): a rollout step with an encoder (render, encode, policy, physics) or without one
(the controls), an optimiser step of the policy, a recorded demo step and an embedded demo frame.
:func:`project` multiplies them by a protocol's counts. The half-width of the headline (the mean over
tasks of pretrained - random-init success) comes from variance components: those of the folder's last run
where it has them, else :data:`REFERENCE_VARIANCE`, the default model's, which apply to CortexBench's five
tasks.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch

from rsp_zoo.envs.metaworld import RobotEnv, scripted_policy
from rsp_zoo.eval.robot import stats
from rsp_zoo.eval.robot.demos import eval_layout_seed
from rsp_zoo.eval.robot.policy import BCPolicy
from rsp_zoo.eval.robot.protocol import ROLLOUT_SLOTS, Protocol, train_steps
from rsp_zoo.eval.robot.sources import CLSFeatures, frame_settings

# (between-seed, within-seed) variance of the paired pretrained - random-init success differences, points^2,
# summed over CortexBench's five tasks: the default model's run of docs/models/vit_t16_metaworld.md (section 1,
# protocol version 1, 3 seeds x 8 episodes), solved from what that run's projection stated: +-10.2 at 3 x 8
# gives 8 x between + within = 16,250; 13 seeds at 8 episodes and 8 at 17 for +-5 bound between to 346-653.
REFERENCE_VARIANCE = (500.0, 12_250.0)
REFERENCE_TASKS = 5
CALIBRATION_STEPS = 12  # rollout steps per calibration env; the first, which builds the renderer, is not timed
CALIBRATION_TRAIN_STEPS = 15
WORKER_START_CPU_S = 6.0  # importing torch and MuJoCo and loading the encoders, per worker process
ENV_START_CPU_S = 0.8  # building one RobotEnv and its renderer (measured on the 2-core AMD EPYC)


@dataclass(frozen=True)
class Costs:
    """CPU seconds of each kind of work on this machine, and where they come from."""

    image_step: float  # one episode's rollout step with an encoder: render, encode, policy, physics
    control_step: float  # the same without a frame (proprio-only, oracle-state)
    train_step_image: float  # one optimiser step of the policy on [CLS] inputs
    train_step_control: float  # one optimiser step on proprioception (or the oracle's state)
    demo_step: float  # one step of a scripted demo: render, expert, physics
    embed_frame: float  # one demo frame through the encoder, in batches
    steps_fraction: float  # mean steps of an episode / the horizon (1.0: every episode assumed to run to the end)
    source: str


def _cpu_timed(work: Callable[[], object], repeats: int) -> float:
    started = time.process_time()
    for _ in range(repeats):
        work()
    return (time.process_time() - started) / repeats


def _train_step_cost(in_dim: int, batch: int) -> float:
    policy = BCPolicy((in_dim - 4) // 3)
    optimiser = torch.optim.Adam(policy.parameters(), lr=1e-3)
    x, y = torch.randn(batch, in_dim), torch.randn(batch, 4)

    def step() -> None:
        loss = torch.nn.functional.mse_loss(policy(x), y)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    step()
    return _cpu_timed(step, CALIBRATION_TRAIN_STEPS)


def calibrate(encoder: CLSFeatures, protocol: Protocol, task: str, camera: str, slots: int) -> Costs:
    """A few seconds of the run's own work on this CPU: rendering two envs, the encoder at the rollouts' batch,
    and policy training steps.

    Args:
        encoder: one of the run's encoders (the twin costs what the model costs).
        protocol: a resolved protocol (its ``size`` set).
        task, camera, slots: what the rollouts render and how many episodes share an encoder call.
    """
    size, crop = frame_settings(protocol.render, protocol.size, encoder.model)
    envs = [RobotEnv(task, size=size, camera=camera, crop=crop) for _ in range(2)]
    expert = scripted_policy(task)
    try:
        for i, env in enumerate(envs):
            env.reset(eval_layout_seed(0, i))
            env.render()  # builds the renderer: not timed (ENV_START_CPU_S)

        def physics() -> None:
            for env in envs:
                env.step(np.clip(expert.get_action(env.obs), -1.0, 1.0))

        physics_step = _cpu_timed(physics, CALIBRATION_STEPS) / len(envs)
        render = _cpu_timed(lambda: [env.render() for env in envs], CALIBRATION_STEPS) / len(envs)
        frames = np.stack([envs[0].render()] * slots)
    finally:
        for env in envs:
            env.close()
    with torch.inference_mode():
        encoder(frames)
        embed = _cpu_timed(lambda: encoder(frames), 3) / slots
        image_policy = BCPolicy(int(encoder.model.num_features)).eval()
        inputs = torch.zeros(slots, 3 * int(encoder.model.num_features) + 4)
        policy_step = _cpu_timed(lambda: image_policy(inputs), 20) / slots
    return Costs(
        image_step=render + embed + physics_step + policy_step,
        control_step=physics_step + policy_step,
        train_step_image=_train_step_cost(inputs.shape[1], protocol.batch_size),
        train_step_control=_train_step_cost(4, protocol.batch_size),
        demo_step=render + physics_step,
        embed_frame=embed,
        steps_fraction=1.0,
        source=f"calibrated on this CPU just now ({CALIBRATION_STEPS} steps of 2 envs, the encoder at batch {slots})",
    )


def costs_from_summary(summary: dict[str, Any]) -> Costs | None:
    """The costs a finished run recorded (``summary["cost"]["per_unit"]``), or None when it has none."""
    unit = summary.get("cost", {}).get("per_unit")
    if not unit or None in unit.values():
        return None
    return Costs(**{**unit, "source": f"the last run's recorded cost ({summary.get('machine', {}).get('cpu')})"})


def episodes_per_seed(protocol: Protocol) -> int:
    """Episodes one (column, task, seed) rolls out: test episodes per checkpoint ("best") or once, plus validation."""
    if protocol.selection == "best":
        return protocol.episodes * len(protocol.eval_epochs)
    return protocol.episodes + protocol.val_episodes * len(protocol.eval_epochs)


@dataclass(frozen=True)
class Design:
    """What a protocol costs on a set of columns and tasks: CPU seconds per seed apart from the test episodes, per
    test episode across the columns and tasks, and once (demos)."""

    seed_fixed: float
    per_episode: float
    once: float
    jobs_per_seed: int


def design_costs(
    protocol: Protocol, costs: Costs, *, tasks: int, image_columns: int, control_columns: int, demos_cached: bool
) -> Design:
    """The protocol's work counted in :class:`Costs`."""
    steps = protocol.horizon * costs.steps_fraction
    extra = episodes_per_seed(protocol) - protocol.episodes  # validation (or the "best" rule's other checkpoints)
    column = {
        "image": (image_columns, costs.train_step_image, costs.image_step),
        "control": (control_columns, costs.train_step_control, costs.control_step),
    }
    seed_fixed = per_episode = 0.0
    for count, train, step in column.values():
        seed_fixed += tasks * count * (train_steps(protocol) * train + extra * steps * step)
        per_episode += tasks * count * steps * step
    demo_steps = protocol.demos * protocol.horizon
    once = 0.0 if demos_cached else tasks * demo_steps * (costs.demo_step + image_columns * costs.embed_frame)
    return Design(seed_fixed, per_episode, once, tasks)


def project(
    protocol: Protocol,
    costs: Costs,
    *,
    tasks: Sequence[str],
    image_columns: int,
    control_columns: int,
    workers: int,
    variance: tuple[float, float] | None,
    variance_source: str,
    demos_cached: bool = False,
) -> dict[str, Any]:
    """The run's projected CPU seconds, wall seconds on ``workers`` processes and headline half-width.

    Wall time assumes the (seed, task) jobs spread evenly over the workers, plus half a job for the last
    one to finish and each worker's start; the half-width is None without variance components.
    """
    design = design_costs(
        protocol,
        costs,
        tasks=len(tasks),
        image_columns=image_columns,
        control_columns=control_columns,
        demos_cached=demos_cached,
    )
    per_seed = design.seed_fixed + protocol.episodes * design.per_episode
    cpu = protocol.seeds * per_seed + design.once
    jobs = protocol.seeds * design.jobs_per_seed
    workers = max(1, min(workers, jobs))
    start = WORKER_START_CPU_S + len(tasks) * ENV_START_CPU_S * ROLLOUT_SLOTS
    wall = cpu / workers + per_seed / design.jobs_per_seed / 2 + start
    half = None
    if variance is not None and image_columns:
        half = round(stats.half_width_of_design(*variance, len(tasks), protocol.seeds, protocol.episodes), 2)
    best = math.inf
    if variance is not None and variance[0] > 0:
        best = stats.best_episodes_for_costs(*variance, design.seed_fixed, design.per_episode)
    return {
        "cpu_s": round(cpu),
        "wall_s": round(wall),
        "workers": workers,
        "half_width": half,
        "seeds": protocol.seeds,
        "episodes": protocol.episodes,
        "cost_optimal_episodes": round(best, 1) if math.isfinite(best) else None,
        "costs": {k: (round(v, 5) if isinstance(v, float) else v) for k, v in asdict(costs).items()},
        "variance_components": list(variance) if variance is not None else None,
        "variance_source": variance_source,
        "assumes": "episodes of steps_fraction x the horizon; the (seed, task) jobs spread over the workers",
    }


def seeds_for(
    protocol: Protocol, costs: Costs, *, budget_wall_s: float, workers: int, **columns: Any
) -> tuple[Protocol, dict[str, Any]]:
    """The most seeds of ``protocol`` whose projected wall time fits ``budget_wall_s``, and that projection."""
    fit = replace(protocol, seeds=1)
    for seeds in range(1, 1000):
        trial = project(replace(protocol, seeds=seeds), costs, workers=workers, **columns)
        if trial["wall_s"] > budget_wall_s:
            break
        fit = replace(protocol, seeds=seeds)
    return fit, project(fit, costs, workers=workers, **columns)


def describe(projection: dict[str, Any], protocol: Protocol, tasks: Sequence[str]) -> str:
    """One line for the terminal: the projected wall time, CPU time and half-width."""
    half = projection["half_width"]
    mean = f"the {len(tasks)}-task mean" if len(tasks) > 1 else tasks[0]
    resolves = f"+-{half:.1f} points (95%) on {mean} success" if half is not None else "no half-width projected"
    return (
        f"protocol {protocol.name} (v{protocol.version}, {protocol.seeds} seeds x {protocol.episodes} test episodes): "
        f"projected {projection['wall_s'] / 60:.0f} min wall on {projection['workers']} worker(s), "
        f"{projection['cpu_s']:,} CPU-s; {resolves} (variance: {projection['variance_source']}; "
        f"cost: {projection['costs']['source']})"
    )
