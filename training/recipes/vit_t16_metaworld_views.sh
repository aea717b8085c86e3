#!/usr/bin/env bash
# vit_t16_metaworld retrained for camera views it never saw (issue 21): vit_t16_metaworld.sh with every
# episode also filmed from random camera poses (metaworld_video.py --views) under random lights and table
# and floor colours (--appearance), and measured from held-out cameras as well: the probe and the state
# read-out with --camera random, label propagation on metaworld-davis from the evaluation's random poses,
# each at DAVIS's 480-px short side and at 192, and frame prediction on the held-out views' videos.
#   bash training/recipes/vit_t16_metaworld_views.sh [OUT]
# Like vit_t16_metaworld.sh, it exports into the package (rsp_zoo/weights, weights_manifest.json): keep the
# result only if it beats random init on the unseen views (issue 21), else restore the files with git.
set -euo pipefail
# VIEWS=3: 5 videos an episode instead of 2. A view costs about 1 CPU-s per 125-frame episode at 128 px
# (physics and expert 0.5 CPU-s; measured on a shared 2-core EPYC), so rendering takes about 2,500 CPU-s,
# some 20 minutes on 2 processes. STEPS must fit the 120-minute training budget on 2 cores; a step costs
# the same with more videos. Measured: 0.51 s a step on a Xeon with AMX (bf16), 0.90 s on an AVX2-only
# EPYC (fp32, vit_t16_metaworld.sh's training command for 60 steps). 7,500 steps fit both (64 and 113 min); on the AMX Xeon
# STEPS=12000 also fits (about 102 min).
export VIEWS=${VIEWS:-3} APPEARANCE=${APPEARANCE:-1} STEPS=${STEPS:-7500} CAMERAS=${CAMERAS:-"top_cap2 random"}
export REPORT_FLAGS=${REPORT_FLAGS:-"--davis_cameras top_cap2 random --davis_seeds 0 1 --short_sides 480 192"}
exec bash "$(dirname "$0")/vit_t16_metaworld.sh" "${1:-out/views}"
