#!/usr/bin/env bash
# Render the fovden training and validation sets (procedural Mitsuba 3 scenes) - see docs/rendering.md.
#
#   scripts/render_dataset.sh                 # everything, into $DATA (default /work/data)
#   SHARD=0/4 scripts/render_dataset.sh       # one of 4 processes/machines (same folder tree)
#
# validation: seeds 1..4,        8 frames, 256x256, 1 spp color, 256 spp reference -> $DATA/val/seq_XXXX
# training:   seeds 1000..1191,  8 frames, 128x128, 1 spp color,  64 spp reference -> $DATA/train/seq_XXXX
# Seeds are disjoint, so no validation scene is ever trained on. Re-running resumes (finished
# frames are skipped). Validation renders first so training can be evaluated early.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DATA="${DATA:-/work/data}"
FOVDEN="${FOVDEN:-$HERE/.venv/bin/fovden}"
SHARD="${SHARD:-0/1}"
VAL_COUNT="${VAL_COUNT:-4}"
TRAIN_COUNT="${TRAIN_COUNT:-192}"
export DRJIT_LIBLLVM_PATH="${DRJIT_LIBLLVM_PATH:-/usr/lib/x86_64-linux-gnu/libLLVM-19.so}"
mkdir -p "$DATA"

stage() {  # stage NAME ARGS... : render one set and report its wall time
    local name="$1"; shift
    local t0; t0=$(date +%s)
    echo "[$(date -Is)] $name: fovden render $*"
    "$FOVDEN" render "$@" --shard "$SHARD" --quiet --json "$DATA/$name.render.${SHARD/\//-of-}.json"
    echo "[$(date -Is)] $name: done in $(( $(date +%s) - t0 )) s"
}

T0=$(date +%s)
stage val   --scene procedural --seed 1    --count "$VAL_COUNT"   --frames 8 --width 256 --height 256 \
            --spp 1 --reference-spp 256 --out "$DATA/val"
stage train --scene procedural --seed 1000 --count "$TRAIN_COUNT" --frames 8 --width 128 --height 128 \
            --spp 1 --reference-spp 64 --out "$DATA/train"
echo "[$(date -Is)] data set complete in $(( $(date +%s) - T0 )) s: $DATA/val, $DATA/train"
