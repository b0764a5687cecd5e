#!/usr/bin/env bash
# Every long job of the training-at-scale work, in two lanes of one core each, in order;
# the same command resumes both lanes where they stopped (each job resumes or is skipped
# when done), on this machine or on a fresh one. Start it at the beginning of a session
# (the jobs run under nice) and develop beside it:
#
#   nohup scripts/long_jobs.sh > .cache/long_jobs.log 2>&1 &
#   scripts/long_jobs.sh stop       # stops every job of it (a run resumes from its last.pt)
#
# Lane 1 first records the first domain's datasets (BoxBath's unless DOMAINS says
# otherwise) on both cores while lane 2 waits for them (scripts/record_datasets.sh:
# deterministic, skipped where the bags exist; a fresh machine has none), so that training
# starts within half an hour. Then both lanes work through one queue, each run locked while
# it trains so that the other lane takes the next one: the comparison on BoxBath and
# FluidShake (scripts/train_comparison.sh: 2 seeds of TIE+, TIE, A, B, GNS; a finished run
# is kept in results/compare/, committed, and not trained again), then its sweep
# (SET=sweep, kept in results/sweep/), then the long runs (scripts/train_at_scale.sh).
# A domain's datasets are recorded, on both cores, by the first lane that needs them; the
# other lane waits for them when it gets there.
# LANES (default "1 2") runs only the lanes named; DOMAINS (default "box_bath fluid_shake")
# orders the comparison's and the sweep's domains (the first is recorded first).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ "${1:-}" = stop ]; then   # the queue runs in its own process group, recorders and trainers too
  pid=$(cat .cache/long_jobs.pid 2> /dev/null || true)
  if [ -n "$pid" ] && kill -TERM -- "-$pid" 2> /dev/null; then echo "long_jobs: stopped (process group $pid)"
  else echo "long_jobs: not running"; fi
  exit 0
fi
[ $# = 0 ] || { echo "usage: scripts/long_jobs.sh [stop]" >&2; exit 2; }
# The jobs run from a snapshot of HEAD (.cache/long_jobs_tree, a git worktree whose data,
# runs and caches are this checkout's), so that editing the code here never reaches a
# running job; one queue at a time (the lock is held until both lanes end).
if [ -z "${LONG_JOBS_TREE:-}" ]; then
  mkdir -p .cache
  exec 9> .cache/long_jobs.lock
  flock -n 9 || { echo "long_jobs: already running (.cache/long_jobs.lock is held)" >&2; exit 1; }
  tree=.cache/long_jobs_tree
  git worktree remove --force "$tree" 2> /dev/null || rm -rf "$tree"
  git worktree prune
  git worktree add -q --detach "$tree" HEAD
  mkdir -p data runs_scale runs_compare results
  rm -rf "$tree/results"   # the kept runs go to this checkout's results/, to be committed here
  for link in .venv data .cache runs_scale runs_compare results; do ln -sfn "$PWD/$link" "$tree/$link"; done
  echo "long_jobs: running from $tree at $(git rev-parse --short HEAD)"
  LONG_JOBS_TREE=1 exec setsid -w "$tree/scripts/long_jobs.sh"
fi
echo $$ > .cache/long_jobs.pid   # this process leads the group that `stop` ends

long_run() {  # domain data: one long run, skipped once it has reached its 50,000 steps
  local out=runs_scale/${1}_seed0 rc=0
  [ -f "$out/done" ] && return 0
  mkdir -p runs_scale
  (  # locked while it trains, as a comparison run: the other lane goes on to the next
    flock -n 8 || exit 75
    DATA=$2 scripts/train_at_scale.sh "$1"
    if .venv/bin/python -c "import sys; from tie_ros.sim.checkpoint import Checkpoint; \
sys.exit(Checkpoint.load('$out/last.pt').training['step'] < 50000)"; then touch "$out/done"; fi
  ) 8> "runs_scale/.${1}_seed0.lock" || rc=$?
  [ "$rc" = 0 ] || [ "$rc" = 75 ] || return "$rc"
}

dataset() {  # domain: record what its datasets lack on both cores (record_datasets.sh skips
  (           # the bags that exist, and a complete dataset in seconds); a lane that gets
    flock 7   # here while the other records them waits for it
    JOBS=2 scripts/record_datasets.sh "$1"
  ) 7> ".cache/record_$1.lock"
}

training() {  # what both lanes work through, each taking the next run the other does not hold
  for set in compare sweep; do
    for domain in $domains; do
      dataset "$domain"
      SET=$set DATA_ROOT=data scripts/train_comparison.sh "$domain"
    done
  done
  dataset rice_grip && dataset fluid_fall
  long_run rice_grip data/rice_grip
  long_run fluid_fall data/fluid_fall
  long_run fluid_shake data/fluid_shake
  long_run box_bath data/box_bath
}

lane_1() { dataset "${domains%% *}"; training; }

lane_2() { sleep 5; training; }   # lane 1 takes the first domain's lock first

domains=${DOMAINS:-box_bath fluid_shake}
for domain in $domains; do
  case $domain in box_bath | fluid_shake) ;;
    *) echo "long_jobs: DOMAINS names box_bath and fluid_shake, got '$domain'" >&2; exit 2 ;; esac
done

echo "long_jobs: $(date -Is) start (lanes ${LANES:-1 2})"
for lane in ${LANES:-1 2}; do
  case $lane in 1 | 2) "lane_$lane" >> ".cache/long_jobs_lane$lane.log" 2>&1 & ;;
    *) echo "long_jobs: LANES names lanes 1 and 2, got '$lane'" >&2; exit 2 ;; esac
done
wait
rm -f .cache/long_jobs.pid
echo "long_jobs: $(date -Is) done (lanes ${LANES:-1 2})"
