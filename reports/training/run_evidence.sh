#!/usr/bin/env bash
# The first round of issue 4's training evidence: ISR K=2 at the quick preset, 5 seeds x 3
# methods, and cramped_room (shielded and unshielded, seed 0 only); then the report.
# Usage (from the repository root): nohup reports/training/run_evidence.sh > runs/training/log.txt 2>&1 &
exec reports/training/run_quick_evidence.sh runs/training reports/training 0
