#!/usr/bin/env bash
# Shielded ISR (K = 2) at the quick preset for 6e5 steps (twice its budget), seeds 0-4, 2 at a
# time (one torch thread each). Re-running it resumes unfinished runs and skips finished ones.
# Usage (from the repository root): experiments/run_long_isr.sh RUNS_ROOT
set -u
ROOT=$1
mkdir -p "$ROOT/isr"
for seed in 0 1 2 3 4; do
  echo "gridworld --layout isr --agents 2 --method shielded --seed $seed --steps 600000 --out $ROOT/isr/shielded-seed$seed"
done | xargs -P 2 -I{} sh -c '.venv/bin/shieldkit train {} --preset quick --no-progress'
