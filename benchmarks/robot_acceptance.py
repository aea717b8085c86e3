"""Read a MetaWorld probe run's summary.json against issue 32's targets: wall time, half-width, A/A.

Run the probe first (on an idle machine, nothing else running), then this on its folder::

    rsp-zoo eval metaworld --model vit_t16_metaworld --out out/mw_v2
    python benchmarks/robot_acceptance.py out/mw_v2 [--minutes 30 --half-width 5]
    rsp-zoo eval metaworld --model vit_t16_metaworld --aa --out out/mw_v2_aa
    python benchmarks/robot_acceptance.py out/mw_v2_aa

Prints each figure with the CPU it ran on and exits 1 when a target it can check is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def checks(summary: dict, minutes: float, target: float) -> list[tuple[str, bool | None, str]]:
    """(what, met or None when not applicable, the figures) for each target."""
    achieved = summary.get("achieved") or {}
    plan = summary.get("plan") or {}
    wall = summary.get("wall_s_this_invocation")
    half = achieved.get("half_width")
    rows = [
        (
            "wall time",
            wall is not None and wall <= 60 * minutes,
            f"{(wall or 0) / 60:.1f} min (projected "
            f"{(plan.get('wall_s') or 0) / 60:.0f}), {summary.get('cpu_s_this_invocation')} CPU-s, "
            f"{summary.get('workers')} workers",
        ),
        (
            "half-width",
            half is not None and half <= target,
            f"+-{half} points on the mean success (projected +-{plan.get('half_width')})",
        ),
    ]
    for score, section in (("success", summary), ("progress", summary.get("progress") or {})):
        aa = section.get("power", {}).get("aa_pretrained")
        rows.append(
            (
                f"A/A {score} holds 0",
                None if aa is None else aa["contains_zero"],
                "no A/A run (--aa)" if aa is None else f"half-width +-{aa['half_width']:.1f}",
            )
        )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="the probe's --out folder")
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--half-width", type=float, default=5.0)
    args = parser.parse_args()
    summary = json.loads((Path(args.run) / "summary.json").read_text())
    protocol, cost = summary["protocol"], summary["cost"]
    print(
        f"{summary['model']}, protocol {protocol['name']} v{protocol['version']}: {protocol['seeds']} seeds x "
        f"{protocol['episodes']} test episodes; {summary['machine']['cpu']}"
    )
    print(
        f"cost: {cost['cpu_s_per_episode_with_encoder']} CPU-s per episode with the encoder, "
        f"{cost['mean_steps_per_episode']} of {cost['steps_per_episode']} steps on average"
    )
    failed = False
    for what, met, figures in checks(summary, args.minutes, args.half_width):
        print(f"{what:<22}{'-' if met is None else ('met' if met else 'MISSED'):<8}{figures}")
        failed |= met is False
    return int(failed)


if __name__ == "__main__":
    sys.exit(main())
