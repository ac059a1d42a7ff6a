#!/usr/bin/env bash
# What the policy issue measures, on one weights folder: what the car hits when the policy drives
# alone, where it sits in its lane and which exits it takes over whole runs, which exit it takes at
# junction approaches (one shot and in closed loop), and its min-of-8 final-waypoint error and the
# VAE's PSNR on held-out drives. CPU, ~4-6 h on two cores at the defaults; every script writes its
# own results file (names end in TAG; the runs go to experiments/results/runs_check_TAG).
#
#   bash scripts/check_policy.sh vanderer_jax/weights shipped
#   python scripts/cpu_train.py ... --export-checkpoint data/policy_partial   # a run in progress
#   bash scripts/check_policy.sh data/policy_partial partial --quick          # ~1 h: fewer states, calls
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 2 ]; then
  echo "usage: bash scripts/check_policy.sh WEIGHTS_DIR TAG [--quick]" >&2
  exit 2
fi
W=$1
TAG=$2
QUICK=${3:-}
[ -f "$W/policy.json" ] || { echo "check_policy: no policy.json in $W" >&2; exit 2; }
SEEDS=0,1,2; CALLS=300; STATES=50; LOOP_STATES=15; PF_CALLS=100
if [ "$QUICK" = "--quick" ]; then
  SEEDS=0; CALLS=150; STATES=20; LOOP_STATES=6; PF_CALLS=0
elif [ -n "$QUICK" ]; then
  echo "check_policy: the third argument can only be --quick" >&2; exit 2
fi
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
set -x
# PF of the policy driving alone, every collision onset classified
python experiments/collisions.py --method random --seeds "$SEEDS" --calls "$CALLS" --weights "$W" --tag "$TAG"
# whole runs of the policy alone (NoMaD*): the lane offset and the exits taken at every junction pass
RUNS=experiments/results/runs_check_$TAG
python experiments/table1.py --preset cpu --only random --seeds "$SEEDS" --calls "$CALLS" --weights "$W" \
  --runs "$RUNS" --processes 2 --tag "_check_$TAG"
python experiments/lane_offsets.py --runs "$RUNS" --methods random
python experiments/junction_passes.py --runs "$RUNS" --methods random
# exits at junction approaches: one shot (32 plans per state), then closed loop through one junction
python experiments/junction_exits.py --states-per-town "$STATES" --samples 32 --weights "$W" --tag "$TAG"
python experiments/junction_exits.py --states-per-town "$LOOP_STATES" --closed-loop 16 --weights "$W" --tag "$TAG"
# minFDE per town and the VAE's PSNR on held-out drives (PF too unless --quick)
python experiments/eval_policy.py --weights "$W" --methods ours --pf-calls-per-start "$PF_CALLS" \
  --out-dir "experiments/results/eval_policy_$TAG"
