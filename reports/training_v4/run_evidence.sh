#!/usr/bin/env bash
# Issue 4's training evidence with the quick preset as of this folder: ISR K=2, 5 seeds x 3
# methods, and cramped_room (shielded and unshielded, seeds 0-2); 2 runs at a time (one torch
# thread each). Re-running it resumes unfinished runs and skips finished ones. Then the report.
# Usage (from the repository root):
#   nohup reports/training_v4/run_evidence.sh > runs/training_v4/log.txt 2>&1 &
set -u
ROOT=runs/training_v4
mkdir -p "$ROOT/isr" "$ROOT/cramped_room"
{
  echo "overcooked --layout cramped_room --method shielded --seed 0 --out $ROOT/cramped_room/shielded-seed0"
  for method in shielded unshielded reward-aug; do
    for seed in 0 1 2 3 4; do
      echo "gridworld --layout isr --agents 2 --method $method --seed $seed --out $ROOT/isr/$method-seed$seed"
    done
  done
  echo "overcooked --layout cramped_room --method unshielded --seed 0 --out $ROOT/cramped_room/unshielded-seed0"
  for seed in 1 2; do
    for method in shielded unshielded; do
      echo "overcooked --layout cramped_room --method $method --seed $seed --out $ROOT/cramped_room/$method-seed$seed"
    done
  done
} | xargs -P 2 -I{} sh -c '.venv/bin/shieldkit train {} --preset quick --no-progress'
.venv/bin/python reports/training/make_report.py "$ROOT" reports/training_v4
