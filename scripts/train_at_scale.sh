#!/usr/bin/env bash
# The long training runs of the training-at-scale issue: one per call, resumable.
#
#   scripts/train_at_scale.sh DOMAIN [NAME] [key=value ...]    -> runs_scale/<DOMAIN>_<NAME>/
#
# TIE+ small (config/models/tie_plus_small.yaml: constraints and boundary features on) on
# data/<DOMAIN> (DATA=folder to use another), weight average 0.999, cosine schedule with
# 500 warm-up steps down to 1e-6 at 50,000 steps (200,000 samples of 4 scenes), selection
# on full-length rollouts of 8 validation episodes every 500 steps, one torch thread.
# FluidShake adds pushforward (3 steps), as its shipped model. Extra key=value pairs
# override any of it (train --help lists the keys).
#
# Stop it any time (kill, end of session): the same command resumes from last.pt with the
# schedule, data order and noise of an uninterrupted run (at most one epoch is redone).
# Log: .cache/train_at_scale_<DOMAIN>_<NAME>.log; NICE (default 10) sets its priority.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 1 ] || { echo "usage: scripts/train_at_scale.sh DOMAIN [NAME] [key=value ...]" >&2; exit 2; }
domain=$1; shift
name=seed0
if [ $# -ge 1 ] && [[ $1 != *=* ]]; then name=$1; shift; fi
case $domain in
  fluid_shake) extra=(pushforward_steps=3) ;;
  box_bath | rice_grip | fluid_fall) extra=() ;;
  *) echo "train_at_scale: unknown domain '$domain' (fluid_shake, box_bath, rice_grip, fluid_fall)" >&2; exit 2 ;;
esac
data=${DATA:-data/$domain}
[ -f "$data/dataset.json" ] || { echo "train_at_scale: no dataset in $data (make it with scripts/record_datasets.sh $domain)" >&2; exit 2; }
out=runs_scale/${domain}_$name
resume=()
[ -f "$out/last.pt" ] && resume=(resume="$out/last.pt")
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1 TQDM_MININTERVAL=60  # a bar line a minute in the log
mkdir -p .cache
log=.cache/train_at_scale_${domain}_$name.log
echo "train_at_scale: $(date -Is) ${resume[*]:-start} $out" >> "$log"
nice -n "${NICE:-10}" .venv/bin/python -m tie_ros.tools.train --config config/models/tie_plus_small.yaml --data "$data" \
  ema_decay=0.999 schedule=cosine warmup_steps=500 max_steps=50000 min_lr=1e-6 epochs=1000 steps_per_epoch=500 \
  valid_rollouts=8 valid_rollout_steps=1000 threads=1 log_every=100 out="$out" "${extra[@]}" "${resume[@]}" "$@" \
  >> "$log" 2>&1
