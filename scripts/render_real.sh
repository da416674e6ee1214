#!/usr/bin/env bash
# Render fovden's real-scene sets from the public Mitsuba 3 scenes in shared/scenes (issue 12).
#
#   scripts/render_real.sh                    # everything, into $DATA (default /work/data)
#   SETS="selection train-real" scripts/render_real.sh    # only some sets, in that order
#   SHARD=0/4 scripts/render_real.sh          # one of 4 processes/machines (same folder tree)
#   TRAIN_REAL_COUNT=3 scripts/render_real.sh # fewer train-real sequences per scene (a quick start;
#                                             # a later run with the default 6 adds the rest)
#
# The split is by whole scene, so no scene is in two sets:
#   train-real  bathroom glass-of-milk lamp living-room spaceship staircase
#               6 sequences each (seeds 100..105), 16 frames, 384x216, 1 spp, 16 spp reference
#               (a Noise2Noise target only has to be unbiased) -> $DATA/train-real/<scene>/seq_XXXX
#   train-proc  procedural scenes (seeds 3000..3023; emitters, glass, metals, moving objects) at the
#               same size: 24 sequences, 16 frames, 384x216, 16 spp -> $DATA/train-proc/seq_XXXX
#   selection   dining-room staircase2: every choice (kernel vs direct, widths, when to stop) is
#               made on these; 1 sequence each (seed 200), 12 frames, 384x216, 256 spp reference
#   val-real    classroom living-room-2 veach-ajar: used only to report; 1 sequence each (seed 300),
#               12 frames, 384x216, 512 spp reference
#   val-real-1080  classroom living-room-2 at 1920x1080, 4 frames, 128 spp reference (seed 300,
#               so the same camera path as val-real)
#   selection-1080 dining-room staircase2 at 1920x1080, 4 frames, 128 spp reference (seed 200, the
#               selection set's camera path): the display size, where the layout is the acuity
#               model's; kernel-real-v7 gained on the 384x216 selection set and lost at 1080p, so
#               later choices should see both (not in the default SETS: about 40 min a scene here)
# Every sequence's camera starts at the scene's own camera and moves by a motion drawn from its
# seed (--camera-motion random: pan / orbit / dolly / truck, 0.5-8 px a frame, checked never to
# pass through geometry; docs/rendering.md), with at most 8 bounces (--max-depth 8; the converted
# scenes' files default to 65). Re-running resumes: finished frames are skipped.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DATA="${DATA:-/work/data}"
SCENES="${SCENES:-$HERE/../shared/scenes}"
FOVDEN="${FOVDEN:-$HERE/.venv/bin/fovden}"
SHARD="${SHARD:-0/1}"
SETS="${SETS:-selection train-real train-proc val-real val-real-1080}"
MAX_DEPTH="${MAX_DEPTH:-8}"
export DRJIT_LIBLLVM_PATH="${DRJIT_LIBLLVM_PATH:-/usr/lib/x86_64-linux-gnu/libLLVM-19.so}"

TRAIN_SCENES="bathroom glass-of-milk lamp living-room spaceship staircase"
SELECTION_SCENES="dining-room staircase2"
VAL_SCENES="classroom living-room-2 veach-ajar"
VAL1080_SCENES="classroom living-room-2"

render_set() {  # render_set SET SCENES SEED COUNT FRAMES W H REF_SPP
    local set="$1" scenes="$2" seed="$3" count="$4" frames="$5" w="$6" h="$7" ref="$8"
    for scene in $scenes; do
        local xml="$SCENES/$scene/scene.xml"
        [ -f "$xml" ] || { echo "render_real.sh: $xml not found (set SCENES=.../shared/scenes)" >&2; exit 2; }
        local t0; t0=$(date +%s)
        echo "[$(date -Is)] $set/$scene: $count x $frames frames, ${w}x${h}, reference ${ref} spp"
        "$FOVDEN" render --scene-file "$xml" --camera-motion random --max-depth "$MAX_DEPTH" \
            --seed "$seed" --count "$count" --frames "$frames" --width "$w" --height "$h" \
            --spp 1 --reference-spp "$ref" --shard "$SHARD" --quiet --out "$DATA/$set/$scene" \
            --json "$DATA/$set/$scene.render.${SHARD/\//-of-}.json"
        echo "[$(date -Is)] $set/$scene: done in $(( $(date +%s) - t0 )) s"
    done
}

mkdir -p "$DATA"
for set in $SETS; do
    case "$set" in
        train-real)    render_set train-real "$TRAIN_SCENES" 100 "${TRAIN_REAL_COUNT:-6}" 16 384 216 16 ;;
        train-proc)
            echo "[$(date -Is)] train-proc: 24 x 16 frames, 384x216, reference 16 spp"
            "$FOVDEN" render --scene procedural --seed 3000 --count 24 --frames 16 --width 384 --height 216 \
                --spp 1 --reference-spp 16 --shard "$SHARD" --quiet --out "$DATA/train-proc" \
                --json "$DATA/train-proc.render.${SHARD/\//-of-}.json" ;;
        selection)     render_set selection "$SELECTION_SCENES" 200 1 12 384 216 256 ;;
        val-real)      render_set val-real "$VAL_SCENES" 300 1 12 384 216 512 ;;
        val-real-1080) render_set val-real-1080 "$VAL1080_SCENES" 300 1 4 1920 1080 128 ;;
        selection-1080) render_set selection-1080 "$SELECTION_SCENES" 200 1 4 1920 1080 128 ;;
        *) echo "render_real.sh: unknown set '$set' (selection, selection-1080, train-real, train-proc, val-real, val-real-1080)" >&2; exit 2 ;;
    esac
done
echo "[$(date -Is)] done: $SETS in $DATA"
