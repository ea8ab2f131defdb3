#!/usr/bin/env bash
# Long training in the background that survives interruption: resumes from the newest checkpoint
# (this run's, else the committed one in training/NAME/last.ckpt, else the config's init_weights),
# and copies the newest checkpoint back to training/NAME/ every few minutes (commit it to carry the
# run into the next session). Usage: scripts/train_background.sh [CONFIG] [NAME] [THREADS]
# Stop it with: pkill -TERM -f "python .venv/bin/rmvsnet fit --config CONFIG" (the pattern spares the timer, which
# then logs the CPU time; a background job ignores SIGINT). On any exit the newest checkpoint is copied to
# training/NAME/.
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG=${1:-rmvsnet/configs/finetune_gru.yaml}
NAME=${2:-finetune_gru}
THREADS=${3:-1}
RUN=runs/$NAME/checkpoints/last.ckpt
KEEP=training/$NAME
mkdir -p "$KEEP"
ckpt=()
if [ -f "$RUN" ]; then ckpt=(--ckpt_path "$RUN")
elif [ -f "$KEEP/last.ckpt" ]; then ckpt=(--ckpt_path "$KEEP/last.ckpt"); fi
( while sleep 300; do [ -f "$RUN" ] && cp "$RUN" "$KEEP/last.ckpt.tmp" && mv "$KEEP/last.ckpt.tmp" "$KEEP/last.ckpt"; done ) &
saver=$!
trap 'kill $saver 2>/dev/null; [ -f "$RUN" ] && cp "$RUN" "$KEEP/last.ckpt"' EXIT
# NICE (default 15) sets the niceness. Each run's CPU time is appended to $KEEP/cpu_time.log when /usr/bin/time exists (the curve counts CPU hours)
timer=()
if [ -x /usr/bin/time ]; then
  timer=(/usr/bin/time -a -o "$KEEP/cpu_time.log" -f "$(date -u +%FT%TZ) start: %e s wall, %U s user, %S s sys")
fi
OMP_NUM_THREADS=$THREADS nice -n ${NICE:-15} "${timer[@]}" .venv/bin/rmvsnet fit --config "$CONFIG" "${ckpt[@]}" \
  --trainer.enable_progress_bar false
