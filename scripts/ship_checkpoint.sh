#!/usr/bin/env bash
# Ship a trained checkpoint as tie_ros/checkpoints/<DOMAIN>_tie_plus.pt, with the
# measurements that go with it:
#
#   [LABEL=...] scripts/ship_checkpoint.sh DOMAIN RUN_CHECKPOINT [DATA_ROOT]
#   e.g. scripts/ship_checkpoint.sh fluid_shake runs_scale/fluid_shake_seed0/best_rollout.pt
#   LABEL="comparison run, seed 0" scripts/ship_checkpoint.sh box_bath results/compare/box_bath_tie_plus_small_seed0/best_rollout.pt
#
# LABEL (default "trained at scale") names the run's checkpoint in the tables.
# 1. score the run's checkpoint beside the one shipped now on the test split of
#    DATA_ROOT/<DOMAIN> (default data/; full-length rollouts, both in one run), into
#    docs/physics_ablation_<DOMAIN>_scale.{md,json};
# 2. export it (without the optimiser state) over the shipped file;
# 3. regenerate docs/shipped_accuracy.json (the accuracy tests' numbers on the bundled bag),
#    the stability cases' containment (docs/containment.md) and the README's and
#    docs/history.md's generated tables.
# Then run `make test` and commit the checkpoint with the docs.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 2 ] || { echo "usage: scripts/ship_checkpoint.sh DOMAIN RUN_CHECKPOINT [DATA_ROOT]" >&2; exit 2; }
domain=$1 run=$2 data=${3:-data} label=${LABEL:-trained at scale}
case $label in *=*) echo "ship_checkpoint: LABEL may not hold '='" >&2; exit 2 ;; esac
[ -f "$run" ] || { echo "ship_checkpoint: no checkpoint $run" >&2; exit 2; }
[ -f "$data/$domain/dataset.json" ] || { echo "ship_checkpoint: no dataset $data/$domain (scripts/record_datasets.sh $domain)" >&2; exit 2; }
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
py=.venv/bin/python
empty=$(mktemp -d)   # no ablation runs: only the two checkpoints below are scored
$py -m tie_ros.tools.physics_report --runs "$empty" --domains "$domain" --data "$data" \
  --title "Training at scale: the run's checkpoint beside the one shipped before" \
  --shipped "$label=$run" --before "$(git rev-parse --short HEAD)" --out "docs/physics_ablation_${domain}_scale.md"
rmdir "$empty"
$py -c "import sys; from tie_ros.sim import checkpoint; checkpoint.export(sys.argv[1], sys.argv[2])" \
  "$run" "tie_ros/checkpoints/${domain}_tie_plus.pt"
$py -m tie_ros.tools.accuracy --write docs/shipped_accuracy.json
scripts/containment_check.sh "$domain"
$py -m tie_ros.tools.readme_table
