#!/usr/bin/env bash
# Render the fovden training and validation sets (procedural Mitsuba 3 scenes) - see docs/rendering.md.
#
#   scripts/render_dataset.sh                 # everything, into $DATA (default /work/data)
#   SHARD=0/4 scripts/render_dataset.sh       # one of 4 processes/machines (same folder tree)
#
# validation: seeds 1..4,        8 frames, 256x256, 1 spp color, 256 spp reference -> $DATA/val/seq_XXXX
# training:   seeds 1000..1191,  8 frames, 128x128, 1 spp color,  64 spp reference -> $DATA/train/seq_XXXX
# train540:   seeds 2000..2023,  5 frames, 960x540, 1 spp color,   8 spp reference -> $DATA/train540/seq_XXXX
#             (display-scale content for the coarse layers' stages of scripts/train_default.sh;
#             8 spp is enough for the Noise2Noise loss, whose target only has to be unbiased)
# EVAL_SETS=1 also renders BENCHMARKS.md's evaluation sets: val512 (seeds 1..4, 6 frames,
#             512x512, 128 spp) and val1080 (seeds 3..4, 4 frames, 1920x1080, 64 spp).
# Seeds are disjoint, so no validation scene is ever trained on. Re-running resumes (finished
# frames are skipped). Validation renders first so training can be evaluated early.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DATA="${DATA:-/work/data}"
FOVDEN="${FOVDEN:-$HERE/.venv/bin/fovden}"
SHARD="${SHARD:-0/1}"
VAL_COUNT="${VAL_COUNT:-4}"
TRAIN_COUNT="${TRAIN_COUNT:-192}"
TRAIN540_COUNT="${TRAIN540_COUNT:-24}"
EVAL_SETS="${EVAL_SETS:-0}"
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
stage train540 --scene procedural --seed 2000 --count "$TRAIN540_COUNT" --frames 5 --width 960 --height 540 \
            --spp 1 --reference-spp 8 --out "$DATA/train540"
if [ "$EVAL_SETS" = 1 ]; then
    stage val512  --scene procedural --seed 1 --count 4 --frames 6 --width 512 --height 512 \
                  --spp 1 --reference-spp 128 --out "$DATA/val512"
    stage val1080 --scene procedural --seed 3 --count 2 --frames 4 --width 1920 --height 1080 \
                  --spp 1 --reference-spp 64 --out "$DATA/val1080"
fi
echo "[$(date -Is)] data set complete in $(( $(date +%s) - T0 )) s: $DATA/val, $DATA/train, $DATA/train540"
