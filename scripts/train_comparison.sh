#!/usr/bin/env bash
# The comparisons of the training-at-scale issue, as one queue of runs on the same data
# with the same budget: MINUTES (default 30) of each run's own CPU time (budget_clock=cpu,
# so other work on the machine does not shorten a run), one torch thread. One run at a
# time; the same command resumes the queue where it stopped (a run with a `done` file is
# skipped, an interrupted one resumes from last.pt), and two of them can share the queue
# (a run is locked while it trains; the other takes the next). Each run also keeps what
# a 10-minute run would have selected (best_rollout_10min.pt: the small-budget point,
# snapshot_minutes=10).
#
#   DATA_ROOT=data_now scripts/train_comparison.sh fluid_shake box_bath            (SET=compare)
#   SET=sweep DATA_ROOT=data_now scripts/train_comparison.sh fluid_shake box_bath
#   ONLY=fluid_shake_tie_plus_small_unroll3_seed0 SET=sweep ... (that one run of the queue)
#
# SET=compare: TIE+, TIE, the Transformer (A), implicit edges (B, FluidShake: the A-D
#   ablation) and GNS at the small size, seeds SEEDS (default "0 1").
# SET=sweep: TIE+ around the regime below, seed 0: the unrolled loss through 3 model
#   steps (unroll_steps=3, backpropagation through time), width (tiny), pushforward off on
#   FluidShake / on (3 steps) elsewhere, input noise x0.5 and x2 (model.input_noise),
#   mirror augmentation (augment=mirror: x -> -x, y -> -y at random).
# Every model gets the same inputs and physics: boundary features on (as TIE+ small has
# them; model.boundary_features=true) and the default hard constraints.
# Regime (as scripts/train_at_scale.sh, with a time budget in place of a step count):
# weight average 0.999, Adam 8e-4 with the plateau schedule, selection on full-length
# rollouts of 8 validation episodes every 500 steps; FluidShake adds pushforward (3 steps).
# Runs: $RUNS (default runs_compare)/<domain>_<model>[_<variant>]_seed<N>/; logs: $LOGS
# (default .cache/compare)/<same>.log.
# A finished run also goes to $KEEP (default results/$SET)/<same>/, committed, so that it
# outlives the machine (runs_compare/ is not committed; a kept run is not trained again):
# train_log.csv, and for SET=compare best_rollout.pt (exported: without the optimiser
# state), for SET=sweep the scores of best_rollout.pt on the test episodes (evaluate's
# metrics.csv and summary.md).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 1 ] || { echo "usage: [SET=compare|sweep] scripts/train_comparison.sh DOMAIN [DOMAIN ...]" >&2; exit 2; }
minutes=${MINUTES:-30}
# the queue, one run per line: name model seed [key=value ...]
jobs() {  # domain
  local d=$1 push=pushforward_steps=3 noise
  [ "$d" = fluid_shake ] || push=pushforward_steps=0
  case ${SET:-compare} in
    compare)
      local models="tie_plus_small tie_small transformer_small gns_small"
      [ "$d" = fluid_shake ] && models="tie_plus_small tie_small transformer_small implicit_small gns_small"
      for seed in ${SEEDS:-0 1}; do
        for m in $models; do echo "${d}_${m}_seed$seed $m $seed $push"; done
      done ;;
    sweep)
      noise=$(.venv/bin/python -c "import yaml; print(yaml.safe_load(open('config/models/tie_plus_small.yaml'))['model']['input_noise'])")
      echo "${d}_tie_plus_small_unroll3_seed0 tie_plus_small 0 $push unroll_steps=3"
      echo "${d}_tie_plus_tiny_seed0 tie_plus_tiny 0 $push"
      if [ "$d" = fluid_shake ]; then echo "${d}_tie_plus_small_nopush_seed0 tie_plus_small 0 pushforward_steps=0"
      else echo "${d}_tie_plus_small_push_seed0 tie_plus_small 0 pushforward_steps=3"; fi
      echo "${d}_tie_plus_small_noisehalf_seed0 tie_plus_small 0 $push model.input_noise=$(.venv/bin/python -c "print($noise / 2)")"
      echo "${d}_tie_plus_small_noisedouble_seed0 tie_plus_small 0 $push model.input_noise=$(.venv/bin/python -c "print($noise * 2)")"
      echo "${d}_tie_plus_small_mirror_seed0 tie_plus_small 0 $push augment=mirror" ;;
    *) echo "train_comparison: SET must be compare or sweep, got '$SET'" >&2; exit 2 ;;
  esac
}
for domain in "$@"; do
  case $domain in fluid_shake | box_bath | rice_grip | fluid_fall) ;;
    *) echo "train_comparison: unknown domain '$domain' (fluid_shake, box_bath, rice_grip, fluid_fall)" >&2; exit 2 ;;
  esac
  [ -f "${DATA_ROOT:-data}/$domain/dataset.json" ] || {
    echo "train_comparison: no dataset in ${DATA_ROOT:-data}/$domain (scripts/record_datasets.sh $domain)" >&2; exit 2; }
done
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1 TQDM_MININTERVAL=60
runs=${RUNS:-runs_compare} logs=${LOGS:-.cache/compare} keep=${KEEP:-results/${SET:-compare}}
mkdir -p "$logs" "$runs"

kept() { [ -f "$keep/$1/best_rollout.pt" ] || [ -f "$keep/$1/metrics.csv" ]; }   # name

keep() {  # name out domain: what of a finished run outlives the machine (committed)
  if [ ! -f "$2/best_rollout.pt" ]; then
    echo "train_comparison: $2 has no best_rollout.pt (no validation rollout finished): not kept" | tee -a "$logs/$1.log"
    return 0
  fi
  if [ "${SET:-compare}" = compare ]; then   # exported (no optimiser state: a third of the size)
    mkdir -p "$keep/$1"
    .venv/bin/python -c "import sys; from tie_ros.sim import checkpoint; checkpoint.export(*sys.argv[1:])" \
      "$2/best_rollout.pt" "$keep/$1/best_rollout.pt"
  else   # the sweep keeps its scores on the test episodes, not its checkpoints (the repository's size)
    nice -n "${NICE:-10}" .venv/bin/python -m tie_ros.tools.evaluate -c "$2/best_rollout.pt" "${DATA_ROOT:-data}/$3" \
      --split test -o "$2/test" --pictures 0 >> "$logs/$1.log" 2>&1 < /dev/null \
      || { echo "train_comparison: evaluate failed on $2 (see $logs/$1.log): not kept" | tee -a "$logs/$1.log"; return 0; }
    mkdir -p "$keep/$1" && cp "$2/test/metrics.csv" "$2/test/summary.md" "$keep/$1/"
  fi
  cp "$2/train_log.csv" "$keep/$1/"
}
# seed 0 of all first, GNS last of all: its validation rollouts make a run take hours
queue=$(for domain in "$@"; do jobs "$domain" | sed "s/^/$domain /"; done \
  | awk '{ print ($3 == "gns_small"), $0 }' | sort -s -k1,1n -k5,5n | cut -d' ' -f2-)
while read -r domain name model seed overrides; do
  out=$runs/$name
  [ -z "${ONLY:-}" ] || [ "$name" = "$ONLY" ] || continue
  matched=1
  [ -f "$out/done" ] && continue
  kept "$name" && continue
  # Each run is locked while it trains, so two lanes can walk the same queue: a run that
  # another lane holds is skipped, and the next one is taken.
  rc=0
  (
    flock -n 8 || exit 75
    [ -f "$out/done" ] && exit 0
    resume=()
    [ -f "$out/last.pt" ] && resume=(resume="$out/last.pt")
    echo "train_comparison: $(date -Is) ${resume[*]:-start} $out" | tee -a "$logs/$name.log"
    # shellcheck disable=SC2086  # the overrides are separate key=value words
    nice -n "${NICE:-10}" .venv/bin/python -m tie_ros.tools.train --config "config/models/$model.yaml" \
      --data "${DATA_ROOT:-data}/$domain" seed="$seed" max_minutes="$minutes" budget_clock=cpu snapshot_minutes=10 \
      ema_decay=0.999 epochs=100000 steps_per_epoch=500 valid_rollouts=8 valid_rollout_steps=1000 threads=1 \
      log_every=100 model.boundary_features=true out="$out" $overrides "${resume[@]}" \
      >> "$logs/$name.log" 2>&1 < /dev/null
    keep "$name" "$out" "$domain"
    touch "$out/done"
  ) 8> "$runs/.$name.lock" || rc=$?
  case $rc in
    0) ;;
    75) echo "train_comparison: $(date -Is) $out is running in another lane, next" ;;
    *) exit "$rc" ;;
  esac
done <<< "$queue"
if [ -n "${ONLY:-}" ] && [ -z "${matched:-}" ]; then
  echo "train_comparison: ONLY=$ONLY is not a run of this queue (SET=${SET:-compare}, domains $*)" >&2; exit 2
fi
