#!/usr/bin/env bash
# vit_t16_metaworld retrained for camera views it never saw (issue 21): vit_t16_metaworld.sh with every
# episode also filmed from random camera poses (training.robot_video.metaworld --views) under random lights and table
# and floor colours (--appearance), and measured from held-out cameras as well: the state read-out with
# --camera random, label propagation on metaworld-davis from the evaluation's random poses, each at DAVIS's
# 480-px short side and at 192, and frame prediction on the held-out views' videos.
#   bash training/recipes/vit_t16_metaworld_views.sh [OUT]
# Like vit_t16_metaworld.sh, it writes under OUT only (the encoder in OUT/export): ship it with the command it
# prints at the end only if it beats random init on the unseen views (issue 21).
set -euo pipefail
# VIEWS=3: 5 videos an episode instead of 2 (2,075 videos; rendering took 43 min on 2 processes of a 2-core
# AVX2 EPYC, beside the random-init measurements). --min_crop_scale 0.2 (the trainer's default, the paper's, is
# 0.5): crops down to a fifth of the frame, so a 16-px patch also covers the small part of the scene that it
# covers in a 480-px frame (DAVIS's size), not only the seventh it covers at 112 px. STEPS: 4,000 steps took
# 66 min (fp32, 0.99 s a step on that EPYC), which leaves the measurements room in one 3-hour session. The probe
# runs at top_cap2 without --aa (the A/A doubles the model's cost); the state read-out at top_cap2 and from
# random poses. Its run did not beat random init on unseen views (the model card's "What did not work", item 5).
export VIEWS=${VIEWS:-3} APPEARANCE=${APPEARANCE:-1} STEPS=${STEPS:-4000}
export TRAIN_FLAGS=${TRAIN_FLAGS:-"--min_crop_scale 0.2"}
export CAMERAS=${CAMERAS:-top_cap2} PROBE_FLAGS=${PROBE_FLAGS-} STATE_CAMERAS=${STATE_CAMERAS:-"top_cap2 random"}
export REPORT_FLAGS=${REPORT_FLAGS:-"--davis_cameras random --davis_seeds 0 1 --short_sides 480 192"}
exec bash "$(dirname "$0")/vit_t16_metaworld.sh" "${1:-out/views}"
