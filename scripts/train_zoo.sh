#!/usr/bin/env bash
# Trains the model zoo on the recorded datasets, two lanes in parallel (one torch thread
# each, the machine has 2 cores). Every run gets the same budget: MINUTES of wall time,
# batch 4, Adam 8e-4 with the paper's plateau schedule, validation every 150 steps.
#   MINUTES=15 scripts/train_zoo.sh            (datasets in data/<domain>, runs in runs/)
#   LANE_A="fluid_shake:tie_plus_small" LANE_B=none scripts/train_zoo.sh   (one lane, one job)
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${MINUTES:-15}
run() {  # domain config
  [ "$1" = none ] && return
  local out="runs/$1_$2"
  until [ -f "data/$1/dataset.json" ]; do sleep 20; done
  if [ -f "$out/last.pt" ]; then echo "skip $out (exists)"; return; fi
  .venv/bin/python -m tie_ros.tools.train --config "config/models/$2.yaml" --data "data/$1" out="$out" \
    max_minutes="$MINUTES" epochs=1000 steps_per_epoch=150 threads=1 > "$out.log" 2>&1 || echo "FAILED $out"
  grep -a "^trained" "$out.log" || true
}
lane_a() { for job in "$@"; do run ${job/:/ }; done; }
lane_a ${LANE_A:-fluid_shake:tie_plus_small fluid_shake:gns_small fluid_shake:tie_small fluid_fall:tie_plus_small} &
lane_a ${LANE_B:-fluid_shake:transformer_small box_bath:tie_plus_small fluid_shake:implicit_small} &
wait
