#!/usr/bin/env bash
# Does the quick preset (with mappo.center_coef) stay stable past 4e5 steps? Shielded ISR,
# seeds 0-4, 6e5 steps each. Usage (from the repository root):
#   nohup reports/training_v4/run_long.sh > runs/long_v4/log.txt 2>&1 &
exec reports/training/run_long_isr.sh runs/long_v4
