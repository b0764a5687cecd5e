#!/usr/bin/env bash
# The comparison of the training-at-scale issue: TIE+, TIE, the Transformer (A), implicit
# edges (B, the A-D ablation's extra model) and GNS, all at the small size, on the same
# data with the same budget: MINUTES (default 30) of the run's own CPU time (budget_clock=cpu,
# so other work on the machine does not shorten a run), one torch thread, seeds SEEDS
# (default "0 1"). One run at a time, queued; the same command resumes the queue where it
# stopped (a run with a `done` file is skipped, an interrupted one resumes from last.pt).
# Each run also keeps what a 10-minute run would have selected (best_rollout_10min.pt: the
# small-budget point of the same comparison, snapshot_minutes=10).
#
#   DATA_ROOT=data_now scripts/train_comparison.sh fluid_shake box_bath
#
# Regime (as scripts/train_at_scale.sh, with a time budget in place of a step count):
# weight average 0.999, Adam 8e-4 with the plateau schedule, selection on full-length
# rollouts of 8 validation episodes every 500 steps; FluidShake adds pushforward (3 steps).
# Runs: runs_compare/<domain>_<model>_seed<N>/; logs: .cache/compare/<same>.log.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 1 ] || { echo "usage: scripts/train_comparison.sh DOMAIN [DOMAIN ...]" >&2; exit 2; }
minutes=${MINUTES:-30}
models() {
  case $1 in
    fluid_shake) echo tie_plus_small tie_small transformer_small implicit_small gns_small ;;
    box_bath | rice_grip | fluid_fall) echo tie_plus_small tie_small transformer_small gns_small ;;
    *) echo "train_comparison: unknown domain '$1' (fluid_shake, box_bath, rice_grip, fluid_fall)" >&2; exit 2 ;;
  esac
}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1 TQDM_MININTERVAL=60
mkdir -p .cache/compare runs_compare
for seed in ${SEEDS:-0 1}; do
  for domain in "$@"; do
    data=${DATA_ROOT:-data}/$domain
    [ -f "$data/dataset.json" ] || { echo "train_comparison: no dataset in $data (scripts/record_datasets.sh $domain)" >&2; exit 2; }
    extra=()
    [ "$domain" = fluid_shake ] && extra=(pushforward_steps=3)
    for model in $(models "$domain"); do
      name=${domain}_${model}_seed$seed out=runs_compare/${domain}_${model}_seed$seed
      [ -f "$out/done" ] && continue
      resume=()
      [ -f "$out/last.pt" ] && resume=(resume="$out/last.pt")
      echo "train_comparison: $(date -Is) ${resume[*]:-start} $out" | tee -a ".cache/compare/$name.log"
      nice -n "${NICE:-10}" .venv/bin/python -m tie_ros.tools.train --config "config/models/$model.yaml" --data "$data" \
        seed="$seed" max_minutes="$minutes" budget_clock=cpu snapshot_minutes=10 ema_decay=0.999 epochs=100000 steps_per_epoch=500 \
        valid_rollouts=8 valid_rollout_steps=1000 threads=1 log_every=100 out="$out" "${extra[@]}" "${resume[@]}" \
        >> ".cache/compare/$name.log" 2>&1
      touch "$out/done"
    done
  done
done
