#!/usr/bin/env bash
# One stage of continued training of the default model (issue 33; docs/training.md, "Continuing a model"):
# vit_t16_metaworld.sh started from the default model's training state (training/assets/, where an earlier stage
# left it; the shipped encoder with a fresh decoder, posterior and prior before the first stage), trained, and
# exported under OUT both as the encoder and as the next training state, then measured beside random init.
#   bash training/recipes/vit_t16_metaworld_stage.sh [OUT]
# Give each stage its own OUT: in a folder that holds the last stage's checkpoints, --resume auto continues
# that run (a cut stage restarts this way) instead of starting the next stage from the asset.
# Keeping the stage (its compute is not lost even when it does not yet beat random init) and shipping the encoder
# are separate commands, printed at the end; the model card lists every stage.
# The defaults are stage 1's (2026-12-25): frames rendered and trained at 160 px instead of 128 and 112, so that
# the patch grid grows from 7 x 7 to 10 x 10 on the way to the 30 x 53 grid that label propagation reads at 480
# px, crops down to a fifth of the frame (--min_crop_scale 0.2) for the same reason, and half the first run's
# learning rate, since the encoder is trained already. STEPS fits a 3-hour session with its measurements on a
# 2-core AVX2 EPYC (fp32). The probe (54 min on that EPYC) is left out (CAMERAS empty) until the measurements
# here pass: the state read-out from random poses and from top_cap2, J&F from random poses at 480 and 160 px.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
cd "$HERE/../.."
ASSET=training/assets/vit_t16_metaworld.rsp.safetensors
OUT=${1:-out/stage}
if [ -f "$ASSET" ]; then export INIT_FROM=${INIT_FROM:-$ASSET}; else export INIT_FROM=${INIT_FROM:-vit_t16_metaworld}; fi
export RENDER_SIZE=${RENDER_SIZE:-160} INPUT_SIZE=${INPUT_SIZE:-160} LR=${LR:-5e-4} STEPS=${STEPS:-2000}
export TRAIN_FLAGS=${TRAIN_FLAGS:-"--min_crop_scale 0.2"}
export CAMERAS=${CAMERAS-} STATE_CAMERAS=${STATE_CAMERAS:-"random top_cap2"}
export REPORT_FLAGS=${REPORT_FLAGS:-"--davis_cameras random --davis_seeds 0 1 --short_sides 480 $INPUT_SIZE"}
export STATE_ASSET="$OUT/export/vit_t16_metaworld.rsp.safetensors"
bash "$HERE/vit_t16_metaworld.sh" "$OUT"
CKPT="$OUT/train_vit_t16_metaworld/checkpoint-$(printf %08d "$STEPS").pth"
echo "to keep this stage for the next one: ${PYTHON:-.venv/bin/python} -m training.export $CKPT --state" \
  "--out $ASSET --overwrite --note 'stage N: what changed, the machine, the wall time'"
