#!/usr/bin/env bash
# Round 6 of issue 4's training evidence (the quick preset as described in this folder's
# README). Usage (from the repository root):
#   nohup reports/training_v6/run_evidence.sh > runs/training_v6/log.txt 2>&1 &
exec reports/training/run_quick_evidence.sh runs/training_v6 reports/training_v6
