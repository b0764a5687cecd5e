#!/usr/bin/env bash
# Records the training, validation and test sets (not committed) and converts them:
#
#   scripts/record_datasets.sh [domain ...]      -> data/bags/<domain>/{train,valid,test}/, data/<domain>/
#
# Seeds (per domain base B: fluid_shake 1000, rice_grip 2000, box_bath 3000, fluid_fall 4000):
#   train B .. B+TRAIN-1 (TRAIN <= 800), valid B+800 .. B+819, test B+900 .. B+919.
# The ranges are disjoint from each other, from the other domains and from the shipped
# samples (9000), so test seeds are never seen in training or selection. The same seed
# gives a byte-identical bag, so the datasets are reproducible from this script alone.
#
# Environment: JOBS (parallel recorders, default 2 = both cores), TRAIN_<domain> (train
# episodes, defaults below), VALID / TEST (default 20 each), NICE (default 10).
# Resumes where it stopped: existing bags are skipped (bags are written atomically), and
# the datasets are rebuilt from whatever bags exist at the end. Valid and test sets come
# first, then train episodes in rounds of 10 across domains, so an interrupted run still
# leaves usable datasets of every domain. Log: .cache/record_datasets.log.
set -euo pipefail
cd "$(dirname "$0")/.."
export WARP_CACHE_PATH="$PWD/.cache/warp" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
declare -A BASE=([fluid_shake]=1000 [rice_grip]=2000 [box_bath]=3000 [fluid_fall]=4000)
declare -A TRAIN=([fluid_shake]=${TRAIN_fluid_shake:-200} [rice_grip]=${TRAIN_rice_grip:-400}
                  [box_bath]=${TRAIN_box_bath:-200} [fluid_fall]=${TRAIN_fluid_fall:-400})
VALID=${VALID:-20}; TEST=${TEST:-20}; CHUNK=10
domains=("$@"); [ ${#domains[@]} -gt 0 ] || domains=(fluid_shake box_bath rice_grip fluid_fall)
for d in "${domains[@]}"; do
  [ -n "${BASE[$d]:-}" ] || { echo "record_datasets: unknown domain '$d' (one of ${!BASE[*]})" >&2; exit 2; }
  [ "${TRAIN[$d]}" -le 800 ] || { echo "record_datasets: TRAIN_$d must be <= 800 (seeds above are valid/test)" >&2; exit 2; }
done
mkdir -p .cache
log=.cache/record_datasets.log

jobs_list() {  # one line per job: domain split first_seed count
  for d in "${domains[@]}"; do
    echo "$d test $((BASE[$d] + 900)) $TEST"
    echo "$d valid $((BASE[$d] + 800)) $VALID"
  done
  local round=0 more=1
  while [ $more = 1 ]; do
    more=0
    for d in "${domains[@]}"; do
      local start=$((round * CHUNK))
      if [ $start -lt "${TRAIN[$d]}" ]; then
        local n=$((TRAIN[$d] - start)); [ $n -le $CHUNK ] || n=$CHUNK
        echo "$d train $((BASE[$d] + start)) $n"; more=1
      fi
    done
    round=$((round + 1))
  done
}

record_one() {  # domain split first_seed count
  mkdir -p "data/bags/$1/$2"
  nice -n "${NICE:-10}" .venv/bin/python -m tie_ros.data.record "$1" -n "$4" --seed "$3" -o "data/bags/$1/$2" 2>&1 \
    | grep -v "exists, skipped" || true
}
export -f record_one

echo "record_datasets: $(date -Is) start (${domains[*]}; jobs ${JOBS:-2})" | tee -a "$log"
missing() {  # domain split first_seed count -> the job line, unless all its bags exist
  local seed
  for ((seed = $3; seed < $3 + $4; seed++)); do
    [ -d "data/bags/$1/$2/$(printf '%s_%05d' "$1" "$seed")" ] || { echo "$@"; return; }
  done
}
jobs_list | grep -v ' 0$' | while read -r job; do missing $job; done \
  | xargs -r -P "${JOBS:-2}" -L 1 bash -c 'record_one "$@"' _ >> "$log" 2>&1
for d in "${domains[@]}"; do
  # converted again only when a bag is newer than the dataset (or there is none)
  if [ ! -f "data/$d/dataset.json" ] || [ -n "$(find "data/bags/$d" -mindepth 2 -maxdepth 2 -newer "data/$d/dataset.json" | head -n 1)" ]; then
    nice -n "${NICE:-10}" .venv/bin/python -m tie_ros.data.bag2data "data/bags/$d" -o "data/$d" --force --split-by-folder \
      2>&1 | tee -a "$log" | tail -n 3
  else
    echo "record_datasets: data/$d is newer than every bag of data/bags/$d: not converted again" | tee -a "$log"
  fi
  for s in train valid test; do echo "$d $s: $(ls "data/bags/$d/$s" 2>/dev/null | wc -l) episodes"; done | tee -a "$log"
done
.venv/bin/python - "${domains[@]}" <<'PY'   # docs/datasets.md: what is on disk now
import json, subprocess, sys, time
from pathlib import Path
base = {"fluid_shake": 1000, "rice_grip": 2000, "box_bath": 3000, "fluid_fall": 4000}
lines = ["# Recorded datasets", "", f"Written by `scripts/record_datasets.sh` on {time.strftime('%Y-%m-%d')}: what "
         "data/ held then (bags in data/bags/<domain>/<split>/, datasets in data/<domain>/). Seeds per split: train "
         "B..B+TRAIN-1, valid B+800.., test B+900.. (B per domain below).", "",
         "| domain | B | train | valid | test | particles | bags | dataset |", "|---|---|---|---|---|---|---|---|"]
for d in sorted({p.name for p in Path("data/bags").iterdir() if p.is_dir()}):
    counts = [len(list((Path("data/bags") / d / s).glob("*"))) for s in ("train", "valid", "test")]
    size = lambda p: subprocess.run(["du", "-sh", p], capture_output=True, text=True).stdout.split()[0] if Path(p).exists() else "-"
    meta = Path("data") / d / "dataset.json"
    parts = "-"
    if meta.is_file():
        n = [e["particles"] for e in json.loads(meta.read_text())["episodes"].values()]
        parts = f"{min(n)}-{max(n)}"
    lines.append(f"| {d} | {base.get(d, '?')} | {counts[0]} | {counts[1]} | {counts[2]} | {parts} | "
                 f"{size(f'data/bags/{d}')} | {size(f'data/{d}')} |")
Path("docs/datasets.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "record_datasets: $(date -Is) done" | tee -a "$log"
