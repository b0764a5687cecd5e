#!/usr/bin/env bash
# Records the training sets (not committed) and converts them:
#   EPISODES=100 scripts/record_datasets.sh [domain ...]     -> data/bags/<domain>/, data/<domain>/
# Seeds per domain are fixed, disjoint from each other and from the shipped samples (9000).
set -euo pipefail
cd "$(dirname "$0")/.."
export WARP_CACHE_PATH="$PWD/.cache/warp"
declare -A SEED=([rice_grip]=2000 [fluid_shake]=1000 [box_bath]=3000 [fluid_fall]=4000)
for domain in "${@:-rice_grip fluid_shake box_bath fluid_fall}"; do
  for d in $domain; do
    .venv/bin/python -m tie_ros.record "$d" -n "${EPISODES:-100}" --seed "${SEED[$d]}" -o "data/bags/$d"
    .venv/bin/python -m tie_ros.bag2data "data/bags/$d" -o "data/$d" --force
  done
done
