#!/usr/bin/env bash
# Train the shipped default weights (src/fovden/weights/default.pt) on this machine's CPU.
#
#   mkdir -p /work/runs/default
#   nohup scripts/train_default.sh > /work/runs/default/train.out 2>&1 &
#
# These are the settings of the run the shipped weights come from (/work/runs/v3: 2000 steps of
# 4 clips x 6 frames x 128 px, about 29 min on the 2-core CPU; see src/fovden/weights/TRAINING.md).
# Run ONE training
# at a time on a 2-core machine; with other jobs competing, THREADS=1 is much faster than 2 (measured:
# 0.4 s vs 1.2-1.6 s per 64 px step while the renderer ran).
#
# Safe to relaunch after a kill: it always passes --resume, which continues from
# RUN/checkpoint.pt when one exists (written every 50 steps) and starts fresh otherwise.
# Override with DATA=... VAL=... RUN=... STEPS=... THREADS=... in the environment.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-/work/data/train}
VAL=${VAL:-/work/data/val}
RUN=${RUN:-/work/runs/default}
STEPS=${STEPS:-2000}
THREADS=${THREADS:-2}
mkdir -p "$RUN"
export OMP_NUM_THREADS=$THREADS
exec .venv/bin/fovden train --data "$DATA" --val "$VAL" --out "$RUN" --steps "$STEPS" --resume \
    --batch-size 4 --crop 128 --frames 6 --lr 2e-3 --warmup 100 --threads "$THREADS" --workers 0 \
    --val-every 500 --val-clips 4 --val-crop 128 --ckpt-every 100 --log-every 10 --seed 1 --coarse-weight 1.0
