#!/usr/bin/env bash
# Does the unsafe count reach zero with twice the quick budget? Shielded ISR, seeds 0-4,
# 6e5 steps each. Usage (from the repository root):
#   nohup reports/training_v5/run_long.sh > runs/long_v5/log.txt 2>&1 &
exec reports/training/run_long_isr.sh runs/long_v5
