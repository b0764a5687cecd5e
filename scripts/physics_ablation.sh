#!/usr/bin/env bash
# The physical-twin ablation: TIE+ small with and without hard constraints (projection)
# and boundary features, on the same data and the same budget of optimiser steps:
#
#   none        constraints none,    no boundary features
#   projection  constraints project, no boundary features
#   features    constraints none,    boundary features
#   both        constraints project, boundary features
#
# The constraint setting is used in training too (pushforward steps and the full-length
# validation rollouts that pick best_rollout.pt), and stored in the checkpoint.
#   STEPS=2400 DOMAINS="fluid_shake box_bath" scripts/physics_ablation.sh    (after scripts/record_datasets.sh)
# Runs go to runs_physics/<domain>_<variant>/ (a finished run is skipped, an interrupted
# one resumes from its last.pt), two at a time (one per core), logs beside them;
# then scripts/physics_report.sh scores them on the test split.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-2400}
DOMAINS=${DOMAINS:-fluid_shake box_bath}
VARIANTS=${VARIANTS:-both projection features none}
RUNS=${RUNS:-runs_physics}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
mkdir -p "$RUNS"
declare -A PUSH=([fluid_shake]=3 [box_bath]=0 [rice_grip]=0 [fluid_fall]=0)   # as the shipped runs

train_one() {  # domain variant
  local d=$1 v=$2 out="$RUNS/$1_$2" extra=()
  case $v in
    none) extra=(physics.constraints=none model.boundary_features=false) ;;
    projection) extra=(physics.constraints=project model.boundary_features=false) ;;
    features) extra=(physics.constraints=none model.boundary_features=true) ;;   # each variant says both,
    both) extra=(physics.constraints=project model.boundary_features=true) ;;    # whatever the YAML's default
    *) echo "physics_ablation: unknown variant $v" >&2; return 2 ;;
  esac
  if grep -qs '^trained' "$out.log"; then return 0; fi
  local resume=()
  [ -f "$out/last.pt" ] && resume=(resume="$out/last.pt")
  nice -n "${NICE:-5}" .venv/bin/python -m tie_ros.tools.train --config config/models/tie_plus_small.yaml --data "data/$d" \
    out="$out" epochs=1000 steps_per_epoch=150 max_steps="$STEPS" threads=1 valid_rollouts=4 \
    valid_rollout_steps=1000 pushforward_steps="${PUSH[$d]}" "${extra[@]}" "${resume[@]}" >> "$out.log" 2>&1
}
export -f train_one
export RUNS STEPS NICE
declare -p PUSH > "$RUNS/.push"
for d in $DOMAINS; do for v in $VARIANTS; do echo "$d $v"; done; done |
  xargs -P "${JOBS:-2}" -L 1 bash -c 'source "$RUNS/.push"; train_one "$@"' _
grep -H '^trained' "$RUNS"/*.log || true
