#!/usr/bin/env bash
# Train the shipped default weights (src/fovden/weights/default.pt) on this machine's CPU.
#
#   nohup scripts/train_default.sh > /work/runs/default/train.out 2>&1 &
#
# Safe to relaunch after a kill: it always passes --resume, which continues from
# RUN/checkpoint.pt when one exists (written every 50 steps) and starts fresh otherwise.
# Override the folders / length with DATA=... VAL=... RUN=... STEPS=... in the environment.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-/work/data/train}
VAL=${VAL:-/work/data/val}
RUN=${RUN:-/work/runs/default}
STEPS=${STEPS:-900}
mkdir -p "$RUN"
export OMP_NUM_THREADS=2
exec .venv/bin/fovden train --data "$DATA" --val "$VAL" --out "$RUN" --steps "$STEPS" --resume \
    --batch-size 2 --crop 96 --frames 6 --lr 2e-3 --warmup 50 --threads 2 --workers 0 \
    --val-every 200 --val-clips 8 --val-crop 128 --ckpt-every 50 --log-every 10 --seed 0
