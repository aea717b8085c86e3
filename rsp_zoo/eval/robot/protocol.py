"""The probe's protocols (paper Sec. 5, robot learning; CortexBench's MetaWorld setting), their checkpoint rules,
the episode's scores and where they deviate from CortexBench.

A protocol's ``version`` changes whenever what the encoder sees or what an episode scores changes; it is
part of every result's settings, so a run folder never mixes versions (a resumed run with other settings
raises).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

# How a seed's reported checkpoint is chosen (recorded in summary.json with the protocol).
# The columns a run measures: the model and its random-init twin, and the two controls (sources.py).
ENCODERS = ("pretrained", "random-init")
CONTROLS = ("proprio-only", "oracle-state")
SELECTION_RULES: dict[str, str] = {
    "validation": "each evaluation checkpoint is rolled out on validation layouts; the checkpoint with the highest "
    "validation success (ties: the earlier epoch) is then rolled out once on the test layouts, which no choice saw, "
    "and that is the reported score (not inflated by selection)",
    "best": "every evaluation checkpoint is rolled out on the test layouts and the best one is reported, as "
    "CortexBench reports (the maximum over checkpoints of noisy scores: biased upwards)",
}

# What an episode scores (recorded in summary.json). Success as MetaWorld v3's own evaluation counts it
# (metaworld.evaluation toggles terminate_on_success): the episode stops at its first successful step.
SUCCESS_RULE = (
    "success: the task's success flag was set at some step; the episode stops at that step, as MetaWorld v3's "
    "own evaluation does (terminate_on_success), so the rest of the horizon is not simulated"
)
PROGRESS_RULE = (
    "progress: 1 for a successful episode, else the best shaped reward of its steps divided by MetaWorld's "
    "maximum (10): MetaWorld's own staged reward (reach, grasp, move to the goal) of the furthest stage the "
    "policy reached, on one 0-1 scale for every task; in points, x 100"
)
# Episodes rolled out side by side, sharing one encoder call per step. Not a protocol setting: an episode's
# outcome does not depend on it (probe.rollout); more slots buy little once the encoder's batch is 8.
ROLLOUT_SLOTS = 8
# How frames reach the encoder (Protocol.render).
RENDER_MODES: dict[str, str] = {
    "resize": "frames rendered at the protocol's size, then the model's preprocessing (resize the short side to "
    "input / crop_pct, centre crop)",
    "input": "frames rendered at exactly the encoder's input size with the camera's field narrowed to the centre "
    "crop the preprocessing would keep (the same pixel centres as rendering at input / crop_pct and cropping), "
    "then only normalised: no pixel is rendered that the encoder does not read",
}


@dataclass(frozen=True)
class Protocol:
    """The probe's settings; :data:`PROTOCOLS` holds the named ones."""

    name: str
    size: int | None  # rendered frame side (None: the model's resize size); its preprocessing then centre-crops
    demos: int
    horizon: int  # steps per demo and per evaluation episode
    episodes: int  # test episodes per task and seed (per checkpoint under the "best" rule)
    epochs: int
    eval_epochs: tuple[int, ...]
    seeds: int
    batch_size: int = 256
    lr: float = 1e-3
    demo_seed: int = 0
    selection: str = "validation"  # a key of SELECTION_RULES
    val_episodes: int = 0  # validation episodes per checkpoint ("validation" rule)
    render: str = "resize"  # a key of RENDER_MODES; "input" ignores size (the encoder's input size)
    version: int = 2  # 1: success at the last step, episodes ran to the horizon; 2: SUCCESS_RULE, PROGRESS_RULE

    def __post_init__(self) -> None:
        if self.render not in RENDER_MODES:
            raise ValueError(f"unknown render mode {self.render!r}: choose from {', '.join(RENDER_MODES)}")
        if self.selection not in SELECTION_RULES:
            raise ValueError(f"unknown checkpoint rule {self.selection!r}: choose from {', '.join(SELECTION_RULES)}")
        if self.selection == "validation" and self.val_episodes < 1 and len(self.eval_epochs) > 1:
            raise ValueError("the validation rule needs val_episodes >= 1 to choose between checkpoints")


# The default's split of seeds x test episodes: the episodes per seed that minimise the half-width per CPU-second,
# sqrt(var_episode x cost_seed / (var_seed x cost_episode)) (stats.best_episodes_for_costs), from the default
# model's variance components (plan.REFERENCE_VARIANCE) and the costs calibrated on a 2-core AMD EPYC: 18 with
# every episode run to the horizon, 22 with early stopping at 61% of the horizon (benchmarks/robot_episode_cost.py);
# then the seeds that fit 30 minutes on those 2 cores (projected 25-33 min, +-7.6 points). +-5 would take 7 seeds
# (51-68 min there): docs/robot-learning.md, "Protocols and cost".
DEFAULT_EPISODES = 20
DEFAULT_SEEDS = 3


def train_steps(protocol: Protocol) -> int:
    """Optimiser steps of one policy: epochs x the minibatches of the demos' steps (a last batch of one is skipped)."""
    samples = protocol.demos * protocol.horizon
    return protocol.epochs * (samples // protocol.batch_size + (samples % protocol.batch_size >= 2))


# The default, sized for 30 minutes on 2 cores: frames rendered at the encoder's input size, half
# CortexBench's horizon (the experts succeed by step 210), CortexBench's demos and training, the checkpoint
# chosen on validation layouts apart from the test layouts, and the cost-optimal seeds x episodes split.
_DEFAULT = Protocol(
    "default",
    size=None,
    demos=25,
    horizon=250,
    episodes=DEFAULT_EPISODES,
    epochs=100,
    eval_epochs=(50, 100),
    seeds=DEFAULT_SEEDS,
    val_episodes=2,
    render="input",
)

PROTOCOLS: dict[str, Protocol] = {
    "default": _DEFAULT,
    # The default's design with enough seeds for a projected half-width of at most 2.5 points on the 5-task mean
    # success (plan.REFERENCE_VARIANCE): hours, not minutes (rsp-zoo prints the projection before it starts).
    "precise": replace(_DEFAULT, name="precise", seeds=28),
    # CortexBench's MetaWorld setting (eai-vc cortexbench/mujoco_vc), on MetaWorld v3: the best checkpoint.
    "cortexbench": Protocol(
        "cortexbench",
        size=256,
        demos=25,
        horizon=500,
        episodes=25,
        epochs=100,
        eval_epochs=tuple(range(5, 101, 5)),
        seeds=3,
        selection="best",
    ),
    # The previous default (best checkpoint of two on the reported episodes), kept to reproduce older tables.
    "quick": Protocol(
        "quick",
        size=None,
        demos=25,
        horizon=250,
        episodes=10,
        epochs=100,
        eval_epochs=(50, 100),
        seeds=3,
        selection="best",
    ),
    # The whole path in about a minute: one task, 2 seeds, short episodes (for tests and reviewers; no result).
    "smoke": Protocol(
        "smoke",
        size=64,
        demos=2,
        horizon=30,
        episodes=3,
        epochs=4,
        eval_epochs=(2, 4),
        seeds=2,
        val_episodes=2,
    ),
}
SMOKE_TASKS = ("drawer-open",)

# Where a protocol differs from CortexBench's published runs (recorded in summary.json and docs/robot-learning.md).
DEVIATIONS: tuple[str, ...] = (
    "MetaWorld v3 environments (CortexBench used v2): same tasks, retuned physics and assets.",
    "Demos regenerated with MetaWorld v3's scripted policies, not CortexBench's released demo files.",
    "top_cap2 added to the v3 scene with mujoco.MjSpec at (0, 0.9, 0.6) aimed at the table body.",
    "Fast rendering: no multisampling, shadows or reflections (Mesa software renderer).",
    "Frames reach the encoder through the model's own preprocessing (resize to input/crop_pct, centre crop; "
    "or rendered at the input size with the field narrowed to that crop) instead of a fixed 256 -> 224 pipeline.",
)
