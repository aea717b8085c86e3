"""The probe's protocols (paper Sec. 5, robot learning; CortexBench's MetaWorld setting) and where they deviate."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Protocol:
    """The probe's settings; :data:`PROTOCOLS` holds the named ones."""

    name: str
    size: int | None  # rendered frame side (None: the model's resize size); its preprocessing then centre-crops
    demos: int
    horizon: int  # steps per demo and per evaluation episode
    episodes: int  # evaluation episodes per task and checkpoint
    epochs: int
    eval_epochs: tuple[int, ...]
    seeds: int
    batch_size: int = 256
    lr: float = 1e-3
    demo_seed: int = 0


PROTOCOLS: dict[str, Protocol] = {
    # CortexBench's MetaWorld setting (eai-vc cortexbench/mujoco_vc), on MetaWorld v3.
    "cortexbench": Protocol(
        "cortexbench",
        size=256,
        demos=25,
        horizon=500,
        episodes=25,
        epochs=100,
        eval_epochs=tuple(range(5, 101, 5)),
        seeds=3,
    ),
    # A 2-core CPU budget: half the horizon (the experts succeed by step 210), frames at the model's own
    # resize size (128 for a 112-px model, 256 for 224), 10 episodes and two checkpoints; CortexBench's training.
    "quick": Protocol(
        "quick", size=None, demos=25, horizon=250, episodes=10, epochs=100, eval_epochs=(50, 100), seeds=3
    ),
}

# Where a protocol differs from CortexBench's published runs (recorded in summary.json and the README).
DEVIATIONS: tuple[str, ...] = (
    "MetaWorld v3 environments (CortexBench used v2): same tasks, retuned physics and assets.",
    "Demos regenerated with MetaWorld v3's scripted policies, not CortexBench's released demo files.",
    "top_cap2 added to the v3 scene with mujoco.MjSpec at (0, 0.9, 0.6) aimed at the table body.",
    "Fast rendering: no multisampling, shadows or reflections (Mesa software renderer).",
    "Frames are rendered at the protocol's size, then the model's own preprocessing "
    "(resize to input/crop_pct, centre crop) instead of a fixed 256 -> 224 pipeline.",
)
