#!/usr/bin/env bash
# Reproduce Figures 2 and 3 of the paper: 3 methods x 3 domains x TRIALS trials.
# The committed reproduction (reports/paper/) was made with the arguments in its README.
# On a Ray cluster: BACKEND=ray ADDRESS=ray://head:10001 examples/reproduce_paper.sh
set -euo pipefail
TRIALS=${TRIALS:-10}
PRESET=${PRESET:-paper}
BACKEND=${BACKEND:-local}
OUT=${OUT:-reports/paper}
args=(experiment paper --trials "$TRIALS" --preset "$PRESET" --backend "$BACKEND" --out "$OUT")
[ -n "${STEPS:-}" ] && args+=(--steps "$STEPS")
[ -n "${ADDRESS:-}" ] && args+=(--address "$ADDRESS")
exec shieldkit "${args[@]}"
