#!/usr/bin/env bash
# Re-records the shipped sample bags in bags/ (held-out seed 9000, never in training sets):
# base domains at full length, generalisation variants shortened to keep the repository small.
set -euo pipefail
cd "$(dirname "$0")/.."
export WARP_CACHE_PATH="$PWD/.cache/warp"
tmp=$(mktemp -d)
record() {  # scene [frames]
  .venv/bin/python -m tie_ros.data.record "$1" --seed 9000 -o "$tmp" ${2:+--frames "$2"}
  rm -rf "bags/$1" && mv "$tmp/$1_09000" "bags/$1"
}
for scene in rice_grip fluid_fall box_bath fluid_shake; do record "$scene"; done
for scene in rice_grip_large fluid_shake_large box_bath_lfluid box_bath_lcube box_bath_ball box_bath_nonconvex; do
  record "$scene" 31
done
rm -rf "$tmp"
du -sh bags
