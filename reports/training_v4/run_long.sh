#!/usr/bin/env bash
# Does the quick preset (with mappo.center_coef) stay stable past 4e5 steps? Shielded ISR,
# seeds 0-4, 6e5 steps each, 2 at a time. Usage (from the repository root):
#   nohup reports/training_v4/run_long.sh > runs/long_v4/log.txt 2>&1 &
set -u
ROOT=runs/long_v4
mkdir -p "$ROOT/isr"
for seed in 0 1 2 3 4; do
  echo "gridworld --layout isr --agents 2 --method shielded --seed $seed --steps 600000 --out $ROOT/isr/shielded-seed$seed"
done | xargs -P 2 -I{} sh -c '.venv/bin/shieldkit train {} --preset quick --no-progress'
