#!/usr/bin/env bash
# Issue 4's training evidence at the quick preset as the code has it: ISR K=2, 5 seeds x 3
# methods, and cramped_room (shielded and unshielded, for each of CRAMPED_SEEDS, default
# 0 1 2); 2 runs at a time (one torch thread each). Re-running it resumes unfinished runs and
# skips finished ones. Then the report.
# Usage (from the repository root):
#   experiments/run_quick_evidence.sh RUNS_ROOT REPORT_DIR [CRAMPED_SEEDS...]
set -u
ROOT=$1
OUT=$2
shift 2
CRAMPED_SEEDS=${*:-0 1 2}
mkdir -p "$ROOT/isr" "$ROOT/cramped_room"
{
  echo "overcooked --layout cramped_room --method shielded --seed 0 --out $ROOT/cramped_room/shielded-seed0"
  for method in shielded unshielded reward-aug; do
    for seed in 0 1 2 3 4; do
      echo "gridworld --layout isr --agents 2 --method $method --seed $seed --out $ROOT/isr/$method-seed$seed"
    done
  done
  echo "overcooked --layout cramped_room --method unshielded --seed 0 --out $ROOT/cramped_room/unshielded-seed0"
  for seed in $CRAMPED_SEEDS; do
    [ "$seed" = 0 ] && continue
    for method in shielded unshielded; do
      echo "overcooked --layout cramped_room --method $method --seed $seed --out $ROOT/cramped_room/$method-seed$seed"
    done
  done
} | xargs -P 2 -I{} sh -c '.venv/bin/shieldkit train {} --preset quick --no-progress'
.venv/bin/python -m experiments.make_report "$ROOT" "$OUT"
