#!/usr/bin/env bash
# Train fovden on the real-scene sets of scripts/render_real.sh (issue 12), choosing on the
# selection set only:
#
#   nohup scripts/train_real.sh ab   > /work/runs/real/ab.out 2>&1 &    # A/B at an equal budget
#   nohup scripts/train_real.sh long > /work/runs/real/long.out 2>&1 &  # the winner, to the stop rule
#
# ab:   kernel vs direct prediction (docs/method.md), each a new run of $AB_STEPS steps from
#       scratch on the same data, clips and seeds: whole 384x216 frames, T = 8, every scale
#       trained, each coarse scale on its own loss (--detach-coarse, what the paper's per-layer
#       test asks of it). Compare with `fovden eval $SEL/* --weights RUN/ab-*/checkpoint.pt`
#       (mean FovVideoVDP first, relMSE second) and set WINNER=kernel|direct for `long`.
#       Both without the history-length feature (--no-history-length), which came later.
# long: a new run from the winner's A/B weights, warm-started with the history-length feature
#       (--history-length: its new first-layer weights start at zero) and blank-albedo surfaces
#       not demodulated (--unmodulated-blank-albedo; docs/method.md), T = 16 frames (temporal accumulation beyond the
#       A/B's 8), validated on the selection set every $VAL_EVERY steps, stopping after
#       $PATIENCE validations without a 0.5 % gain (best weights: RUN/long/best.pt), at most
#       $LONG_STEPS steps. Resumable: relaunching continues from RUN/long/checkpoint.pt, also on
#       another machine with the same folders (copy $RUN).
#
# Run ONE training at a time on a 2-core machine and nothing else beside it: with a second
# multi-threaded job the OpenMP barriers of both stall (a step then takes 5-20x longer).
set -euo pipefail
cd "$(dirname "$0")/.."
STAGE=${1:-ab}
DATA=${DATA:-/work/data/train-real}
SEL=${SEL:-/work/data/selection}
RUN=${RUN:-/work/runs/real}
AB_STEPS=${AB_STEPS:-250}
LONG_STEPS=${LONG_STEPS:-4000}
VAL_EVERY=${VAL_EVERY:-50}
PATIENCE=${PATIENCE:-6}
WINNER=${WINNER:-kernel}
INIT=${INIT:-$RUN/ab-$WINNER/checkpoint.pt}   # long: the weights it starts from
LONG=${LONG:-$RUN/long}                       # long: its run folder
THREADS=${THREADS:-2}
EXTRA=${EXTRA:-}                              # long: more `fovden train` options, e.g. "--loss-reference-floor 4"
# long: LR (default 1e-3), the peak learning rate
export OMP_NUM_THREADS=$THREADS
FOVDEN=.venv/bin/fovden
mkdir -p "$RUN"

COMMON=(--data "$DATA" --val "$SEL" --batch-size 1 --crop 0 --threads "$THREADS" --workers 0
        --val-clips 2 --val-crop 0 --ckpt-every 25 --log-every 5 --coarse-weight 1.0 --detach-coarse)
case "$STAGE" in
    ab)
        for pred in kernel direct; do
            echo "[$(date -Is)] A/B $pred: $RUN/ab-$pred"
            $FOVDEN train "${COMMON[@]}" --out "$RUN/ab-$pred" --resume --prediction "$pred" \
                --no-history-length --steps "$AB_STEPS" --frames 8 --lr 2e-3 --warmup 25 --val-every 0 \
                --seed 12 --no-progress
        done ;;
    long)
        echo "[$(date -Is)] long run from $INIT: $LONG"
        $FOVDEN train "${COMMON[@]}" --out "$LONG" --resume --init "$INIT" \
            --history-length --unmodulated-blank-albedo \
            --steps "$LONG_STEPS" --frames 16 --val-frames 12 --lr "${LR:-1e-3}" --warmup 25 --val-every "$VAL_EVERY" \
            --stop-patience "$PATIENCE" --stop-min-delta 0.005 --seed 13 --no-progress $EXTRA ;;
    *) echo "train_real.sh: unknown stage '$STAGE' (ab, long)" >&2; exit 2 ;;
esac
echo "[$(date -Is)] $STAGE done"
