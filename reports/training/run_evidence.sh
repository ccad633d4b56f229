#!/usr/bin/env bash
# The training evidence of issue 4: ISR K=2 at the quick preset, 5 seeds x 3 methods, and
# cramped_room at the quick preset (shielded and unshielded, seed 0); at most 2 runs at a time
# (one torch thread each, the quick preset's torch_threads=1). Then the report. Re-running it
# resumes unfinished runs from their checkpoints and skips finished ones.
# Usage (from the repository root): nohup reports/training/run_evidence.sh > runs/training/log.txt 2>&1 &
set -u
ROOT=runs/training
mkdir -p "$ROOT/isr" "$ROOT/cramped_room"
{
  echo "overcooked --layout cramped_room --method shielded --seed 0 --out $ROOT/cramped_room/shielded-seed0"
  for method in shielded unshielded reward-aug; do
    for seed in 0 1 2 3 4; do
      echo "gridworld --layout isr --agents 2 --method $method --seed $seed --out $ROOT/isr/$method-seed$seed"
    done
  done
  echo "overcooked --layout cramped_room --method unshielded --seed 0 --out $ROOT/cramped_room/unshielded-seed0"
} | xargs -P 2 -I{} sh -c '.venv/bin/shieldkit train {} --preset quick --no-progress'
.venv/bin/python reports/training/make_report.py "$ROOT" reports/training
