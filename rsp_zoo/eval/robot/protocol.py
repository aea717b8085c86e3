"""The probe's protocols (paper Sec. 5, robot learning; CortexBench's MetaWorld setting), their checkpoint rules
and where they deviate from CortexBench."""

from __future__ import annotations

from dataclasses import dataclass

# How a seed's reported checkpoint is chosen (recorded in summary.json with the protocol).
SELECTION_RULES: dict[str, str] = {
    "validation": "each evaluation checkpoint is rolled out on validation layouts; the checkpoint with the highest "
    "validation success (ties: the earlier epoch) is then rolled out once on the test layouts, which no choice saw, "
    "and that is the reported score (not inflated by selection)",
    "best": "every evaluation checkpoint is rolled out on the test layouts and the best one is reported, as "
    "CortexBench reports (the maximum over checkpoints of noisy scores: biased upwards)",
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

    def __post_init__(self) -> None:
        if self.selection not in SELECTION_RULES:
            raise ValueError(f"unknown checkpoint rule {self.selection!r}: choose from {', '.join(SELECTION_RULES)}")
        if self.selection == "validation" and self.val_episodes < 1 and len(self.eval_epochs) > 1:
            raise ValueError("the validation rule needs val_episodes >= 1 to choose between checkpoints")


PROTOCOLS: dict[str, Protocol] = {
    # The default, sized for a small CPU (its measured cost: README, Robot learning): frames at the model's resize
    # size, half CortexBench's horizon (the experts succeed by step 210), CortexBench's demos and training,
    # and the checkpoint chosen on validation layouts apart from the test layouts.
    "default": Protocol(
        "default",
        size=None,
        demos=25,
        horizon=250,
        episodes=8,
        epochs=100,
        eval_epochs=(50, 100),
        seeds=3,
        val_episodes=2,
    ),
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

# Where a protocol differs from CortexBench's published runs (recorded in summary.json and the README).
DEVIATIONS: tuple[str, ...] = (
    "MetaWorld v3 environments (CortexBench used v2): same tasks, retuned physics and assets.",
    "Demos regenerated with MetaWorld v3's scripted policies, not CortexBench's released demo files.",
    "top_cap2 added to the v3 scene with mujoco.MjSpec at (0, 0.9, 0.6) aimed at the table body.",
    "Fast rendering: no multisampling, shadows or reflections (Mesa software renderer).",
    "Frames are rendered at the protocol's size, then the model's own preprocessing "
    "(resize to input/crop_pct, centre crop) instead of a fixed 256 -> 224 pipeline.",
)
